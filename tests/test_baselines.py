"""The paper's baseline agents: random (forest / tabular model), least-taken, IAC."""

import math

import pytest
import torch
from scipy import stats

from envs.lightworld import PICKUP, PRESS, LightWorld
from vanir_torch.agents.least_taken import LeastTakenAgent, LeastTakenConfig, least_taken_actions
from vanir_torch.agents.random_agent import RandomAgent, RandomAgentConfig
from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredModelConfig

SMALL_MODEL = FactoredModelConfig(max_experiences=64)


@pytest.fixture(scope="module")
def world():
    return LightWorld()


def run_steps(agent, world, num_trials, steps, seed=0):
    """Run `steps` lockstep steps; returns the visited (states, actions, next_states), each [T, B, ...]."""
    generator = torch.Generator().manual_seed(seed)
    states = world.initial_states(num_trials, generator)
    trail = []
    for _ in range(steps):
        actions = agent.act(states, generator)
        next_states, rewards = world.step(states, actions, generator)
        agent.observe(states, actions, next_states, rewards)
        trail.append((states, actions, next_states))
        states = next_states
    return tuple(torch.stack(parts) for parts in zip(*trail))


def assert_valid_prediction(model, world, num_trials, generator):
    states = world.sample_valid_states(num_trials * 8, generator).view(num_trials, 8, -1)
    actions = torch.randint(0, world.num_actions, (num_trials, 8), generator=generator)
    prediction = model.predict(states, actions)
    probs = prediction.mean()  # [B, S, F, K]
    assert probs.shape[:3] == (num_trials, 8, world.num_features)
    assert (probs >= 0).all()
    assert torch.allclose(probs.sum(dim=3), torch.ones(probs.shape[:3]))
    assert not (probs * ~prediction.class_mask.unsqueeze(1)).any()  # no mass on padding classes
    next_states = prediction.sample(states, generator)
    assert next_states.shape == states.shape


def make_agent(kind, spec, num_trials, seed=0):
    if kind == "random":
        return RandomAgent(RandomAgentConfig("forest", SMALL_MODEL), spec, num_trials, seed)
    if kind == "tabular":
        return RandomAgent(RandomAgentConfig("tabular", SMALL_MODEL), spec, num_trials, seed)
    if kind == "least_taken":
        return LeastTakenAgent(LeastTakenConfig(SMALL_MODEL), spec, num_trials, seed)
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["random", "tabular", "least_taken"])
def test_baseline_runs_light_world_and_its_model_predicts_distributions(world, kind):
    agent = make_agent(kind, EnvSpec.of(world), num_trials=3)
    states, actions, _ = run_steps(agent, world, num_trials=3, steps=30)
    assert actions.shape == (30, 3) and actions.dtype == torch.int64
    assert ((actions >= 0) & (actions < world.num_actions)).all()
    assert world.is_valid(states).all()
    assert_valid_prediction(agent.model, world, 3, torch.Generator().manual_seed(1))


def test_random_actions_are_uniform(world):
    agent = RandomAgent(RandomAgentConfig("tabular", FactoredModelConfig(max_experiences=1)), EnvSpec.of(world), 500, 0)
    generator = torch.Generator().manual_seed(3)
    states = world.initial_states(500, generator)
    draws = torch.cat([agent.act(states, generator) for _ in range(12)])  # 6000 draws
    observed = torch.bincount(draws, minlength=world.num_actions).numpy()
    assert observed.sum() == 6000
    assert stats.chisquare(observed).pvalue > 1e-3


def test_random_agent_rejects_unknown_model_type():
    with pytest.raises(ValueError, match="knn"):
        RandomAgentConfig(model_type="knn")


def test_tabular_agent_is_exact_on_seen_deterministic_transitions(world):
    agent = make_agent("tabular", EnvSpec.of(world), num_trials=3, seed=4)
    states, actions, next_states = run_steps(agent, world, num_trials=3, steps=60, seed=4)
    flat_states, flat_actions = states.reshape(-1, world.num_features), actions.reshape(-1)
    _, probs, mask = world.transition_distribution(flat_states, flat_actions)
    deterministic = (mask.sum(dim=1) == 1).view(60, 3)  # pickup / press, and blocked moves
    assert deterministic.sum() >= 10
    prediction = agent.model.predict(states.transpose(0, 1), actions.transpose(0, 1))  # [B, S=60, ...]
    probability = prediction.probability(states.transpose(0, 1), next_states.transpose(0, 1))  # [B, 60]
    assert torch.equal(probability[deterministic.T], torch.ones(int(deterministic.sum())))


def test_least_taken_picks_the_least_counted_action_and_breaks_ties_only_among_minima():
    counts = torch.tensor([[3, 1, 2, 5, 1, 4], [0, 0, 0, 0, 0, 0], [2, 2, 7, 2, 9, 9]])
    generator = torch.Generator().manual_seed(0)
    draws = torch.stack([least_taken_actions(counts, generator) for _ in range(3000)])  # [T, B]
    assert set(draws[:, 0].tolist()) == {1, 4}
    assert set(draws[:, 2].tolist()) == {0, 1, 3}
    for trial, minima in ((0, [1, 4]), (1, [0, 1, 2, 3, 4, 5]), (2, [0, 1, 3])):
        observed = torch.bincount(draws[:, trial], minlength=6)[minima].numpy()
        assert stats.chisquare(observed).pvalue > 1e-3  # uniform among the minima


def test_least_taken_agent_counts_per_exact_state(world):
    spec = EnvSpec.of(world)
    agent = LeastTakenAgent(LeastTakenConfig(SMALL_MODEL), spec, num_trials=2, seed=0)
    generator = torch.Generator().manual_seed(0)
    state = world.make_state(room=0, ns=3, ew=3, key=(1, 1))
    other = world.make_state(room=0, ns=4, ew=3, key=(1, 1))
    states = torch.stack([state, other])
    # In trial 0's state, every action but PRESS has been taken once: PRESS must come next.
    for action in range(world.num_actions):
        if action != PRESS:
            agent.observe(states, torch.tensor([action, PICKUP]), states, torch.zeros(2))
    assert agent.state_counts(states).tolist() == [[1, 1, 1, 1, 1, 0], [0, 0, 0, 0, 5, 0]]
    for _ in range(20):
        actions = agent.act(states, generator)
        assert actions[0] == PRESS and actions[1] != PICKUP
    # An unseen state has all counts 0.
    fresh = torch.stack([world.make_state(room=0, ns=1, ew=1, key=(1, 2))] * 2)
    assert agent.state_counts(fresh).tolist() == [[0] * 6, [0] * 6]
