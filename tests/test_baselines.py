"""The paper's baseline agents: random (forest / tabular model), least-taken, IAC."""

import pytest
import torch
from scipy import stats

from envs.lightworld import PICKUP, PRESS, LightWorld
from vanir_torch.agents.iac import IACAgent, IACConfig, RegionTreeModel, best_split, learning_progress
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
    return tuple(torch.stack(parts) for parts in zip(*trail, strict=True))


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
    if kind == "iac":  # a low split threshold, so that 30 steps grow a tree
        return IACAgent(IACConfig(split_threshold=6, max_experiences=64), spec, num_trials, seed)
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["random", "tabular", "least_taken", "iac"])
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


def test_iac_grows_regions_on_light_world(world):
    agent = make_agent("iac", EnvSpec.of(world), num_trials=3)
    run_steps(agent, world, num_trials=3, steps=30)
    assert (agent.model.num_leaves() >= 3).all()  # 30 exemplars, at most 6 per leaf before it splits
    assert (agent.model.region_sizes() <= 6).all()
    assert agent.step_log()["num_regions"].shape == (3,)


def test_best_split_finds_the_variance_minimising_cut():
    x = torch.tensor([4.0, 0.0, 5.0, 2.0, 1.0, 3.0])
    noise = torch.tensor([3.0, 1.0, 4.0, 1.0, 5.0, 9.0])
    inputs = torch.stack([torch.stack([x, noise], dim=1)] * 3)  # [G=3, N=6, D=2]
    outputs = torch.stack([
        (x >= 3).float(),  # a step at x = 3: cut between 2 and 3 on dimension 0
        (noise > 3.5).float(),  # a step in the second dimension: cut between 3 and 4
        (x >= 3).float(),
    ]).unsqueeze(2)
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[2] = torch.tensor([False, True, False, True, True, False])  # x in {0, 2, 1}, all outputs 0
    dims, cuts, found = best_split(inputs, outputs, mask)
    assert found.tolist() == [True, True, True]
    assert dims[:2].tolist() == [0, 1] and cuts[:2].tolist() == [2.5, 3.5]
    # Group 2: every cut scores 0; the most balanced one wins (dimension 0, between 0 and 1 or
    # 1 and 2 are equally balanced with 3 points: the first, 0.5; dimension 1 has values {1, 1, 5}).
    assert dims[2].item() == 0 and cuts[2].item() == 0.5
    same = best_split(torch.ones(1, 4, 2), torch.rand(1, 4, 1), torch.ones(1, 4, dtype=torch.bool))
    assert same[2].tolist() == [False]  # no two distinct inputs: no split


def test_region_splits_at_the_hand_cut_and_routes_by_it():
    spec = EnvSpec(1, 2, torch.tensor([0.0]), torch.tensor([10.0]))
    model = RegionTreeModel(IACConfig(split_threshold=5), 1, 1, 2, spec.feature_low, spec.feature_high)
    for value in [4.0, 0.0, 5.0, 2.0, 1.0, 3.0]:
        state = torch.tensor([[value]])
        model.add(state, torch.tensor([0]), state + float(value >= 3))  # change 0 below 3, +1 from 3
        model.fit()
    assert model.num_leaves().tolist() == [2]
    assert model.split_dim[0, 0].item() == 0 and model.cut[0, 0].item() == 2.5
    leaves = model.leaves(torch.tensor([[[2.0], [3.0], [0.0], [9.0]]]), torch.zeros(1, 4, dtype=torch.long))
    assert leaves[0, 0] == leaves[0, 2] and leaves[0, 1] == leaves[0, 3] and leaves[0, 0] != leaves[0, 1]
    # Each leaf's predictor extrapolates its own rule to unseen states.
    states = torch.tensor([[[0.5], [8.0]]])
    prediction = model.predict(states, torch.zeros(1, 2, dtype=torch.long))
    assert torch.equal(prediction.probability(states, states + torch.tensor([[[0.0], [1.0]]])), torch.ones(1, 2))


def test_region_predictor_gives_empirical_frequencies_and_errors_before_learning():
    model = RegionTreeModel(IACConfig(), 1, 2, 2, torch.zeros(2), torch.full((2,), 10.0))
    state, action = torch.tensor([[1.0, 1.0]]), torch.tensor([1])
    query = state.unsqueeze(1)
    assert torch.equal(model.predict(query, action.unsqueeze(1)).probability(query, query), torch.ones(1, 1))
    for outcome in ([2.0, 1.0], [2.0, 1.0], [2.0, 1.0], [0.0, 1.0]):
        model.add(state, action, torch.tensor([outcome]))
    # The first exemplar: feature 0 changed (predicted probability 0), feature 1 did not (1).
    # The fourth: feature 0 went -1 (never seen: 0), feature 1 as predicted.
    assert torch.allclose(model.errors[0, :4], torch.tensor([0.5, 0.0, 0.0, 0.5]))
    prediction = model.predict(query, action.unsqueeze(1))
    up = prediction.feature_probability(query, torch.tensor([[[2.0, 1.0]]]))
    assert torch.allclose(up, torch.tensor([[[0.75, 1.0]]]))
    # A state never seen with this action takes the nearest exemplar's distribution; another
    # action, never taken, also takes the (only) exemplars' distribution in the region.
    near = torch.tensor([[[1.0, 2.0]]])
    assert torch.allclose(model.predict(near, action.unsqueeze(1)).feature_probability(
        near, near + torch.tensor([1.0, 0.0])), torch.tensor([[[0.75, 1.0]]]))
    other = torch.tensor([[0]])
    assert torch.allclose(model.predict(query, other).feature_probability(
        query, query + torch.tensor([1.0, 0.0])), torch.tensor([[[0.75, 1.0]]]))


def test_learning_progress_on_a_hand_made_error_curve():
    # Region 0: 1.0 .. 0.5 (6 errors), region 1: 2 errors, region 2: 0.5, 0.5, 0.1, 0.3; interleaved.
    errors = torch.tensor([[1.0, 0.5, 0.9, 0.7, 0.5, 0.8, 0.1, 0.7, 0.6, 0.3, 0.5, 0.2]])
    regions = torch.tensor([[0, 2, 0, 1, 2, 0, 2, 0, 0, 2, 0, 1]])
    progress = learning_progress(errors, regions, num_regions=4, window=2, delay=2)
    # Region 0: mean(0.8, 0.7) - mean(0.6, 0.5) = 0.2; region 1: 2 errors <= delay: 0;
    # region 2: mean(0.5, 0.5) - mean(0.1, 0.3) = 0.3; region 3: empty.
    assert torch.allclose(progress, torch.tensor([[0.2, 0.0, 0.3, 0.0]]))
    # Windows reach past the curve's start: the delayed mean uses what there is.
    progress = learning_progress(errors, regions, num_regions=4, window=3, delay=4)
    assert torch.allclose(progress, torch.tensor([[(1.0 + 0.9) / 2 - (0.7 + 0.6 + 0.5) / 3, 0.0, 0.0, 0.0]]))


def test_iac_prefers_the_action_whose_region_error_decreases_fastest():
    spec = EnvSpec(1, 3, torch.tensor([0.0]), torch.tensor([10.0]))
    config = IACConfig(split_threshold=5, smoothing_window=2, progress_delay=2, random_action_prob=0.0)
    agent = IACAgent(config, spec, num_trials=2, seed=0)
    curves = {  # per action: trial 0's errors, trial 1's errors (trial 1 swaps actions 0 and 2)
        0: ([1.0, 0.8, 0.6, 0.4, 0.2, 0.1, 0.05, 0.0], [0.3] * 8),
        1: ([0.5 - 0.01 * i for i in range(8)], [0.5 - 0.01 * i for i in range(8)]),
        2: ([0.3] * 8, [1.0, 0.8, 0.6, 0.4, 0.2, 0.1, 0.05, 0.0]),
    }
    state = torch.full((2, 1), 5.0)
    for step in range(8):
        for action in range(3):
            # The outcome depends on the action only, so the regions split by action.
            next_state = state + (1.0 - action)
            errors = torch.tensor([curves[action][0][step], curves[action][1][step]])
            agent.model.record(state, torch.full((2,), action), next_state, errors)
            agent.model.fit()
    progress = agent.action_progress(state)
    assert torch.allclose(progress, torch.tensor([[0.125, 0.02, 0.0], [0.0, 0.02, 0.125]]))
    generator = torch.Generator().manual_seed(0)
    assert agent.act(state, generator).tolist() == [0, 2]


def test_iac_random_action_probability_one_is_uniform(world):
    agent = IACAgent(IACConfig(random_action_prob=1.0, max_experiences=1), EnvSpec.of(world), 600, 0)
    generator = torch.Generator().manual_seed(5)
    states = world.initial_states(600, generator)
    draws = torch.cat([agent.act(states, generator) for _ in range(10)])
    assert stats.chisquare(torch.bincount(draws, minlength=6).numpy()).pvalue > 1e-3


@pytest.mark.parametrize("field, value", [("split_threshold", 0), ("random_action_prob", 1.5), ("progress_delay", 0)])
def test_iac_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        IACConfig(**{field: value})


@pytest.mark.parametrize("kind", ["texplore_vanir", "random", "least_taken"])
def test_every_agent_with_a_forest_model_grows_the_forest_its_spec_names(kind, world):
    from vanir_torch.experiment import AgentSpec, ExperimentConfig, make_agent
    from vanir_torch.model.hard import HardForest
    from vanir_torch.model.soft import SoftForest

    config = ExperimentConfig(model=SMALL_MODEL, exploration_steps=64, task_steps=0, combined_steps=0)
    for forest, trees in (("hard", HardForest), ("soft", SoftForest)):
        agent = make_agent(AgentSpec(kind, kind=kind, forest=forest), config, EnvSpec.of(world), trials=2, seed=0)
        assert type(agent.model.forest) is trees
