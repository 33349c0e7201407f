"""Gymnasium's toy-text envs in factored form, their exact world, and a model's accuracy on them."""

import re
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs
from envs.toy_text import ToyTextWorld
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.environment import EnvSpec, GymBatchEnv
from vanir_torch.evaluation import AccuracyProbe, ExactMarginalModel, HeldOutTransitions, NoChangeModel
from vanir_torch.experiment import run_phase
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig

FACTORED_IDS = [envs.FACTORED_TAXI_ID, envs.FACTORED_FROZEN_LAKE_ID, envs.FACTORED_CLIFF_WALKING_ID]


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version")  # the wrapper is what we check
@pytest.mark.parametrize("env_id", FACTORED_IDS)
def test_each_factored_env_passes_gymnasiums_checker_and_starts_in_a_valid_state(env_id):
    env = gymnasium.make(env_id)
    check_env(env, skip_render_check=True)
    world = ToyTextWorld(env)
    starts = torch.tensor(np.stack([env.reset(seed=seed)[0] for seed in range(20)]), dtype=torch.float32)
    assert world.is_valid(starts).all()
    assert EnvSpec.of(GymBatchEnv(env_id, num_trials=1, seed=0)).num_features == world.num_features


def test_the_valid_states_are_those_an_episode_can_act_from():
    # Taxi: 25 cells x (4 passenger places x 3 other destinations + in the taxi x 4); the 100
    # states with the passenger delivered end the episode.
    assert ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID)).num_reachable_states == 25 * (4 * 3 + 4)
    lake = ToyTextWorld(gymnasium.make(envs.FACTORED_FROZEN_LAKE_ID))
    assert lake.num_reachable_states == 16 - 4 - 1  # no hole, no goal
    goal, hole, start = [3.0, 3.0], [1.0, 1.0], [0.0, 0.0]
    assert lake.is_valid(torch.tensor([goal, hole, start])).tolist() == [False, False, True]
    # Rows that are no state at all: off the grid of values, out of range.
    assert lake.state_index(torch.tensor([[0.5, 0.0], [4.0, 0.0], [3.0, 2.0]])).tolist() == [-1, -1, 14]


def distribution(outcomes, probs, mask) -> dict:
    """One query's exact distribution as {outcome: probability}."""
    return {tuple(outcome.tolist()): float(p) for outcome, p in zip(outcomes[mask], probs[mask], strict=True)}


def test_exact_distributions_merge_the_tables_repeated_entries():
    lake = ToyTextWorld(gymnasium.make(envs.FACTORED_FROZEN_LAKE_ID))  # slippery: 1/3 each way
    # From the corner (0, 0), "left" slips down w.p. 1/3 and otherwise stays (left and up both stay).
    outcomes, probs, mask = lake.transition_distribution(torch.tensor([[0.0, 0.0]]), torch.tensor([0]))
    got = distribution(outcomes[0], probs[0], mask[0])
    assert got == pytest.approx({(0.0, 0.0): 2 / 3, (1.0, 0.0): 1 / 3})
    # From (3, 2), "right" reaches the goal w.p. 1/3: an outcome, though not a state to act from.
    outcomes, probs, mask = lake.transition_distribution(torch.tensor([[3.0, 2.0]]), torch.tensor([2]))
    got = distribution(outcomes[0], probs[0], mask[0])
    assert got == pytest.approx({(3.0, 3.0): 1 / 3, (2.0, 2.0): 1 / 3, (3.0, 2.0): 1 / 3})
    taxi = ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID))
    # At (0, 0) with the passenger there (location 0, R) going to G (1): pickup puts it in the taxi.
    outcomes, probs, mask = taxi.transition_distribution(torch.tensor([[0.0, 0.0, 0.0, 1.0]]), torch.tensor([4]))
    assert outcomes[0, mask[0]].tolist() == [[0.0, 0.0, 4.0, 1.0]] and probs[0, mask[0]].tolist() == [1.0]
    with pytest.raises(ValueError, match="not a valid state"):
        lake.transition_distribution(torch.tensor([[1.0, 1.0]]), torch.tensor([0]))


def test_taxis_fickle_passenger_is_refused_in_one_line():
    with pytest.raises(ValueError, match="fickle_passenger=True"):
        gymnasium.make(envs.FACTORED_TAXI_ID, fickle_passenger=True)


def test_the_env_steps_as_the_exact_world_says():
    """Counts of the real env's next states from one state-action against the exact distribution."""
    env = gymnasium.make(envs.FACTORED_FROZEN_LAKE_ID)
    lake = ToyTextWorld(env)
    state, action, draws = torch.tensor([[1.0, 2.0]]), 1, 3000  # "down" from (1, 2): three outcomes
    outcomes, probs, mask = lake.transition_distribution(state, torch.tensor([action]))
    env.reset(seed=0)
    counts = torch.zeros(outcomes.shape[1])
    for _ in range(draws):
        env.unwrapped.s = int(lake.state_index(state[0]))
        observation = torch.tensor(env.step(action)[0], dtype=torch.float32)
        counts += ((outcomes[0] == observation).all(dim=1) & mask[0]).float()
    assert counts.sum() == draws  # every draw is one of the exact outcomes
    expected = probs[0, mask[0]] * draws
    sigma = (expected * (1 - probs[0, mask[0]])).sqrt()
    assert ((counts[mask[0]] - expected).abs() < 4 * sigma).all(), (counts, expected)


def test_the_exact_marginals_score_one_per_feature_and_no_change_less():
    world = ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID))
    probe = AccuracyProbe(world, num_samples=2000, seed=0)
    exact = probe.accuracy(ExactMarginalModel(world))
    nothing = probe.accuracy(NoChangeModel(1, world.num_features, world.num_actions))
    assert float(exact["per_feature"][0]) == pytest.approx(1.0, abs=1e-6)
    # Taxi is deterministic: the product of exact marginals is the exact joint.
    assert float(exact["joint"][0]) == pytest.approx(1.0, abs=1e-6)
    assert float(nothing["per_feature"][0]) < 0.9


def test_held_out_accuracy_is_the_exact_expectation_within_sampling_error():
    """On a noisy env both exist: the held-out score of a model (the mean probability it gives
    what happened) against its exact expectation on the same state-actions, sum_s' P(s') Q(s')."""
    env = GymBatchEnv(envs.FACTORED_FROZEN_LAKE_ID, num_trials=4, seed=0)
    held_out = HeldOutTransitions.collect(env, 4000, seed=0, batch_size=4)
    world = ToyTextWorld(gymnasium.make(envs.FACTORED_FROZEN_LAKE_ID))
    model = ExactMarginalModel(world)
    scored = held_out.accuracy(model)
    outcomes, probs, mask = world.transition_distribution(held_out.states, held_out.actions)
    prediction = model.predict(held_out.states[None], held_out.actions[None])
    # The model's probability of each possible outcome, per query: Q(s' | s, a) [N, K].
    outcome_q = torch.stack([
        prediction.probability(held_out.states[None], outcomes[None, :, slot])[0] for slot in range(outcomes.shape[1])
    ], dim=1)
    expected = (probs * outcome_q * mask).sum(dim=1).double()  # [N]
    observed = prediction.probability(held_out.states[None], held_out.next_states[None])[0].double()
    standard_error = (observed - expected).std() / held_out.num_transitions**0.5
    assert abs(float(scored["joint"][0]) - float(expected.mean())) < 4 * float(standard_error)
    assert float(standard_error) > 0  # the env is noisy: the two are not equal term by term


def test_texplore_vanir_explores_frozen_lake_and_learns_only_real_transitions():
    env_id, trials = envs.FACTORED_FROZEN_LAKE_ID, 2
    env = GymBatchEnv(env_id, num_trials=trials, seed=0)
    world = ToyTextWorld(gymnasium.make(env_id))
    config = TexploreVanirConfig(model=FactoredModelConfig(max_experiences=300),
                                 planner=PlannerConfig(num_simulations=8, parallel_rollouts=8, max_depth=8))
    agent = TexploreVanirAgent(config, EnvSpec.of(env), trials, seed=0)
    generator = torch.Generator().manual_seed(0)
    learned = []
    run_phase(agent, env, env.initial_states(trials, generator), 200, generator, show_progress=False,
              rewarded=False, on_step=lambda step, s, a, ns: learned.append((s.clone(), a.clone(), ns.clone())))
    states, actions, next_states = (torch.cat(part) for part in zip(*learned, strict=True))
    # Every learned transition has probability > 0 under the table: no reset (to the start, after
    # a hole, the goal or the 100-step limit) is ever learned as a next state.
    outcomes, probs, mask = world.transition_distribution(states, actions)
    possible = ((outcomes == next_states[:, None]).all(dim=2) & mask & (probs > 0)).any(dim=1)
    assert possible.all()
    ended = ~world.is_valid(next_states)
    assert ended.any()  # episodes did end (in a hole or at the goal) along the way
    probe = AccuracyProbe(world, num_samples=500, seed=0)
    learned_accuracy = probe.accuracy(agent.model)["per_feature"]
    nothing = probe.accuracy(NoChangeModel(trials, world.num_features, world.num_actions))["per_feature"]
    assert (learned_accuracy > nothing + 0.05).all(), (learned_accuracy, nothing)


def test_the_example_of_docs_environments_runs_and_its_agent_learns_taxi(capsys):
    """The Python example of docs/environments.md, run as written (4 trials, 300 steps)."""
    text = (Path(__file__).parents[1] / "docs" / "environments.md").read_text()
    example = next(block for block in re.findall(r"```python\n(.*?)```", text, re.S) if "run_phase(" in block)
    namespace: dict = {}
    exec(compile(example, "docs/environments.md", "exec"), namespace)  # noqa: S102 - the repository's own doc
    exact, sampled = namespace["exact"], namespace["sampled"]
    printed = capsys.readouterr().out
    assert "1 - TV per feature:" in printed and "held-out P(what happened), joint:" in printed
    # 300 curious steps teach every trial most of Taxi: well above predicting no change (< 0.9).
    assert (exact["per_feature"] > 0.95).all(), exact
    assert ((sampled["joint"] > 0.5) & (sampled["joint"] <= 1)).all(), sampled


def test_a_world_of_an_env_without_factored_features_is_refused_in_one_line():
    with pytest.raises(ValueError, match="needs an env with a FactoredToyText wrapper"):
        ToyTextWorld(gymnasium.make("FrozenLake-v1"))
