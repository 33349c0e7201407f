"""Finite-horizon value iteration on the exact Light World model."""

import pytest
import torch

from envs.lightworld import EAST, LightWorld, LightWorldPreset
from envs.optimal import optimal_task_reward, optimal_task_values, transition_matrix


@pytest.fixture(scope="module")
def deterministic_world():
    """Same sensors as the paper, moves always succeed: optimal values are path counts."""
    return LightWorld(LightWorldPreset("deterministic", 20, 20.0, move_success_prob=1.0, action_failure_prob=0.0))


@pytest.fixture(scope="module")
def solution(world):
    return optimal_task_values(world, 40)


def value(solution, world, state, steps_to_go):
    return float(solution.values[steps_to_go, world.state_index(state)])


def test_transition_matrix_rows_are_distributions(world):
    matrix, expected_rewards = transition_matrix(world)
    assert matrix.shape == (world.num_reachable_states * 6, world.num_reachable_states)
    row_sums = matrix @ torch.ones(world.num_reachable_states, dtype=torch.float64)
    assert torch.allclose(row_sums, torch.ones_like(row_sums), atol=1e-12)
    assert ((expected_rewards >= 0) & (expected_rewards <= 1)).all()
    # Only the open door pays (1 state per room): the outward move w.p. 0.8 and the two moves
    # along the wall w.p. 0.1 (a slip outward).
    paying = expected_rewards.view(-1, 6)[expected_rewards.view(-1, 6).sum(dim=1) > 0]
    assert paying.shape == (4, 6)
    assert sorted(paying.flatten().tolist()) == pytest.approx([0.0] * 12 + [0.1] * 8 + [0.8] * 4)


@pytest.mark.parametrize("preset, success", [("paper", 0.8), ("texplore_code", 0.9)])
def test_one_and_two_steps_from_an_open_door(preset, success):
    env_world = LightWorld(preset)
    solution = optimal_task_values(env_world, 2)
    on_door = env_world.make_state(0, 5, 6, have_key=True, door_open=True)
    # One step: exit east. Two: exit now, or again after a blocked slip (the entry of room 1
    # is too far from anything to pay in the last step).
    assert value(solution, env_world, on_door, 1) == pytest.approx(success)
    assert value(solution, env_world, on_door, 2) == pytest.approx(success + (1 - success) * success)
    assert int(solution.action(env_world.state_index(on_door), 1)) == EAST
    beside_door = env_world.make_state(0, 5, 5, have_key=True, door_open=True)
    assert value(solution, env_world, beside_door, 1) == 0.0
    assert value(solution, env_world, beside_door, 2) == pytest.approx(success**2)
    assert int(solution.action(env_world.state_index(beside_door), 2)) == EAST


def test_shortest_paths_bound_the_first_reward(world, deterministic_world, solution):
    # Room 2's entry (7, 1) -> 7 moves to the lock (3, 4), press, 4 moves to the door (3, 0), exit:
    # 13 steps, 12 of them moves.
    room2_entry = world.make_state(2, 7, 1, have_key=True)
    assert value(solution, world, room2_entry, 12) == 0.0
    assert value(solution, world, room2_entry, 13) >= 0.8**12
    exact = optimal_task_values(deterministic_world, 13)
    assert value(exact, deterministic_world, room2_entry, 12) == 0.0
    assert value(exact, deterministic_world, room2_entry, 13) == 1.0
    # From the start distribution the quickest exit takes 9 steps: agent and key both at (2, 5):
    # pickup, east onto the lock, press, west, 3 x north, east onto the door, exit.
    assert optimal_task_reward(world, 8) == 0.0
    best_start = world.make_state(0, 2, 5, key=(2, 5))
    assert value(solution, world, best_start, 9) > 0.0
    assert value(optimal_task_values(deterministic_world, 9), deterministic_world, best_start, 9) == 1.0


def test_values_grow_with_the_horizon_by_at_most_one_per_step(solution):
    increments = solution.values[1:] - solution.values[:-1]
    assert (increments >= -1e-12).all() and (increments <= 1 + 1e-12).all()
    assert torch.equal(solution.values[0], torch.zeros_like(solution.values[0]))


def test_rewards_of_longer_horizons_are_consistent(world):
    short, long = optimal_task_values(world, 60), optimal_task_values(world, 120)
    # Backups do not depend on the final horizon: the first 60 rows agree.
    assert torch.allclose(short.values, long.values[:61])
    # optimal_task_reward averages over the start distribution: room 0, no key, the 900 cells.
    start_values = long.values[:, world.initial_state_indices()].mean(dim=1)
    reward = optimal_task_reward(world, 120)
    assert reward == pytest.approx(float(start_values[120]))
    assert reward > float(start_values[60]) > 0.0


@pytest.mark.parametrize("preset, horizon", [("paper", 1000), ("texplore_code", 300)])
def test_the_optimal_policy_earns_its_value_when_simulated(preset, horizon):
    env_world = LightWorld(preset)
    trials = 600
    solution = optimal_task_values(env_world, horizon)
    generator = torch.Generator().manual_seed(7)
    # Trials [0, trials) follow the optimal policy; [trials, 2 trials) take a random action 10%
    # of the time, which must show as a shortfall (the comparison has power).
    states = env_world.initial_states(2 * trials, generator)
    exploring = torch.arange(2 * trials) >= trials
    predicted = solution.values[horizon, env_world.state_index(states)]  # exact, per trial
    earned = torch.zeros(2 * trials, dtype=torch.float64)
    for steps_to_go in range(horizon, 0, -1):
        actions = solution.action(env_world.state_index(states), steps_to_go)
        random_actions = torch.randint(0, 6, actions.shape, generator=generator)
        deviates = exploring & (torch.rand(actions.shape, generator=generator) < 0.1)
        states, rewards = env_world.step(states, torch.where(deviates, random_actions, actions), generator)
        earned += rewards
    # Under the optimal policy, earned - predicted has mean 0.
    difference = earned - predicted
    optimal, epsilon_greedy = difference[:trials], difference[trials:]
    standard_error = float(optimal.std()) / trials**0.5
    assert abs(float(optimal.mean())) < 4 * standard_error
    assert float(epsilon_greedy.mean()) < -4 * standard_error
    assert abs(float(optimal.mean())) < 0.01 * float(predicted.mean())


def test_bad_arguments(world, solution):
    with pytest.raises(ValueError, match="horizon must be >= 1, got 0"):
        optimal_task_values(world, 0)
    with pytest.raises(ValueError, match=r"steps_to_go must be in 1..40, got 41"):
        solution.action(torch.tensor([0]), 41)
    with pytest.raises(ValueError, match="-1"):
        solution.action(torch.tensor([-1]), 1)
