"""Light World: hand-made exact transitions, exact distributions against sampling, validation,
and the gymnasium wrapper."""

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chisquare

import envs  # noqa: F401  (registers vanir/LightWorld-v0)
from envs.lightworld import (
    EAST,
    NORTH,
    PICKUP,
    PRESS,
    SOUTH,
    WEST,
    LightWorld,
    LightWorldEnv,
    LightWorldPreset,
    PressCategory,
)
from vanir_torch.model.base import round_to_grid

HAVE_KEY, DOOR_OPEN, ROOM_ID = 2, 3, 4
KEY_SENSORS, LOCK_SENSORS, DOOR_SENSORS = slice(5, 9), slice(9, 13), slice(13, 17)




@pytest.fixture(scope="module")
def code_world():
    return LightWorld("texplore_code")


def distribution(world, state, action):
    """{(room, ns, ew, have_key, door_open): probability} of one state-action, summed over keys."""
    outcomes, probs, mask = world.transition_distribution(state.unsqueeze(0), torch.tensor([action]))
    result = {}
    for outcome, prob in zip(outcomes[0][mask[0]], probs[0][mask[0]], strict=True):
        cell = tuple(int(outcome[feature]) for feature in (ROOM_ID, 0, 1, HAVE_KEY, DOOR_OPEN))
        result[cell] = result.get(cell, 0.0) + float(prob)
    return result


def only_outcome(world, state, action):
    """The single next state of a deterministic state-action."""
    outcomes, probs, mask = world.transition_distribution(state.unsqueeze(0), torch.tensor([action]))
    assert int(mask.sum()) == 1 and float(probs[0, 0]) == 1.0
    return outcomes[0, 0]


def approx(expected):
    return pytest.approx(expected, abs=1e-12)


# ---------------------------------------------------------------- geometry and moves


def test_reachable_state_count_matches_hand_count(world, code_world):
    # Per room with a key (I interior cells): key not held: (I + 3 agent cells: interior, lock,
    # door, entry) * I key cells; key held: I + 2 cells with the door closed and as many open.
    # Room 2 (no key, I = 18): 21 closed + 20 open.
    expected = sum((i + 3) * i + 2 * (i + 2) for i in (30, 12, 20)) + 21 + 20
    assert expected == 1807
    assert world.num_reachable_states == expected
    assert code_world.num_reachable_states == expected
    assert torch.equal(world.state_index(world.reachable_states()), torch.arange(expected))


def test_walls_block(world):
    corner = world.make_state(0, 1, 1, key=(3, 3))
    # South into the wall stays; the east slip moves; the west slip hits the wall too.
    assert distribution(world, corner, SOUTH) == approx({(0, 1, 1, 0, 0): 0.9, (0, 1, 2, 0, 0): 0.1})
    assert distribution(world, corner, WEST) == approx({(0, 1, 1, 0, 0): 0.9, (0, 2, 1, 0, 0): 0.1})
    north_east = world.make_state(0, 6, 5, key=(3, 3))
    assert distribution(world, north_east, NORTH) == approx({(0, 6, 5, 0, 0): 0.9, (0, 6, 4, 0, 0): 0.1})


def test_lock_and_door_cells_are_entered_from_the_interior_while_locked(world):
    beside_lock = world.make_state(0, 2, 5, key=(3, 3))
    assert distribution(world, beside_lock, EAST) == approx(
        {(0, 2, 6, 0, 0): 0.8, (0, 3, 5, 0, 0): 0.1, (0, 1, 5, 0, 0): 0.1}
    )
    beside_door = world.make_state(0, 5, 5, key=(3, 3))
    assert distribution(world, beside_door, EAST) == approx(
        {(0, 5, 6, 0, 0): 0.8, (0, 6, 5, 0, 0): 0.1, (0, 4, 5, 0, 0): 0.1}
    )
    # Room 1: the door (0, 1) is reached by a slip south from (1, 1) while moving west into the wall.
    room1 = world.make_state(1, 1, 1, key=(3, 2))
    assert distribution(world, room1, WEST) == approx(
        {(1, 1, 1, 0, 0): 0.8, (1, 2, 1, 0, 0): 0.1, (1, 0, 1, 0, 0): 0.1}
    )


def test_wall_cells_only_lead_back_into_the_interior(world):
    on_lock = world.make_state(0, 2, 6, key=(3, 3))
    assert distribution(world, on_lock, NORTH) == approx({(0, 2, 6, 0, 0): 0.9, (0, 2, 5, 0, 0): 0.1})
    assert distribution(world, on_lock, WEST) == approx({(0, 2, 6, 0, 0): 0.2, (0, 2, 5, 0, 0): 0.8})
    # A closed door is a dead end like the lock: east does nothing.
    on_door = world.make_state(0, 5, 6, key=(3, 3))
    assert distribution(world, on_door, EAST) == approx({(0, 5, 6, 0, 0): 1.0})


def test_entry_cell_cannot_be_reentered(world):
    beside_entry = world.make_state(1, 3, 1, key=(2, 2))
    assert distribution(world, beside_entry, WEST) == approx(
        {(1, 3, 1, 0, 0): 0.8, (1, 4, 1, 0, 0): 0.1, (1, 2, 1, 0, 0): 0.1}
    )
    on_entry = world.make_state(1, 3, 0, key=(2, 2))
    assert distribution(world, on_entry, EAST) == approx({(1, 3, 1, 0, 0): 0.8, (1, 3, 0, 0, 0): 0.2})
    # Room 0's entry (0, 2) from (1, 2) going south.
    above_entry = world.make_state(0, 1, 2, key=(4, 4))
    assert distribution(world, above_entry, SOUTH) == approx(
        {(0, 1, 2, 0, 0): 0.8, (0, 1, 3, 0, 0): 0.1, (0, 1, 1, 0, 0): 0.1}
    )


@pytest.mark.parametrize(
    "room, door, exit_action, entry, next_has_key, num_keys",
    [
        (0, (5, 6), EAST, (3, 0), 0, 12),
        (1, (0, 1), SOUTH, (7, 1), 1, 1),
        (2, (3, 0), WEST, (3, 6), 0, 20),
        (3, (5, 2), NORTH, (0, 2), 0, 30),
    ],
)
def test_leaving_through_the_open_door(world, code_world, room, door, exit_action, entry, next_has_key, num_keys):
    for env_world, success in ((world, 0.8), (code_world, 0.9)):
        state = env_world.make_state(room, *door, have_key=True, door_open=True)
        outcomes, probs, mask = env_world.transition_distribution(state.unsqueeze(0), torch.tensor([exit_action]))
        left = outcomes[0, :, ROOM_ID] != room
        assert int((left & mask[0]).sum()) == num_keys  # one outcome per key cell of the new room
        assert float(probs[0][left & mask[0]].sum()) == pytest.approx(success)
        assert torch.allclose(probs[0][left & mask[0]], torch.tensor(success / num_keys, dtype=torch.float64))
        arrived = outcomes[0][left & mask[0]]
        assert (arrived[:, ROOM_ID] == (room + 1) % 4).all()
        assert (arrived[:, 0] == entry[0]).all() and (arrived[:, 1] == entry[1]).all()
        assert (arrived[:, HAVE_KEY] == next_has_key).all() and (arrived[:, DOOR_OPEN] == 0).all()
        assert (arrived[:, DOOR_SENSORS] == 0).all()
        # The reward is paid exactly on these outcomes.
        actions = torch.full((outcomes.shape[1],), exit_action)
        rewards = env_world.task_reward(state.expand_as(outcomes[0]), actions, outcomes[0])
        assert torch.equal(rewards.bool() & mask[0], left & mask[0])


def test_slip_out_through_the_door(world):
    # Moving north on room 0's open door: blocked, but the east slip leaves the room.
    state = world.make_state(0, 5, 6, have_key=True, door_open=True)
    dist = distribution(world, state, NORTH)
    assert dist == approx({(0, 5, 6, 1, 1): 0.8, (1, 3, 0, 0, 0): 0.1, (0, 5, 5, 1, 1): 0.1})


def test_pickup_only_on_the_key(world):
    on_key = world.make_state(0, 3, 3, key=(3, 3))
    picked = only_outcome(world, on_key, PICKUP)
    assert picked[HAVE_KEY] == 1 and (picked[KEY_SENSORS] == 0).all()
    assert torch.equal(picked, world.make_state(0, 3, 3, have_key=True))
    for elsewhere in (world.make_state(0, 3, 4, key=(3, 3)), world.make_state(0, 2, 6, key=(2, 5))):
        assert torch.equal(only_outcome(world, elsewhere, PICKUP), elsewhere)


def test_press_only_on_the_lock_with_the_key(world):
    with_key = world.make_state(0, 2, 6, have_key=True)
    opened = only_outcome(world, with_key, PRESS)
    assert torch.equal(opened, world.make_state(0, 2, 6, have_key=True, door_open=True))
    assert (opened[DOOR_SENSORS] > 0).any()
    without_key = world.make_state(0, 2, 6, key=(2, 5))
    assert torch.equal(only_outcome(world, without_key, PRESS), without_key)
    key_elsewhere = world.make_state(0, 2, 5, have_key=True)
    assert torch.equal(only_outcome(world, key_elsewhere, PRESS), key_elsewhere)
    room2 = world.make_state(2, 3, 4, have_key=True)
    assert only_outcome(world, room2, PRESS)[DOOR_OPEN] == 1


def test_pickup_and_press_fail_with_probability_0_1_in_the_code_preset(code_world):
    on_key = code_world.make_state(0, 3, 3, key=(3, 3))
    assert distribution(code_world, on_key, PICKUP) == approx({(0, 3, 3, 1, 0): 0.9, (0, 3, 3, 0, 0): 0.1})
    on_lock = code_world.make_state(3, 0, 4, have_key=True)
    assert distribution(code_world, on_lock, PRESS) == approx({(3, 0, 4, 1, 1): 0.9, (3, 0, 4, 1, 0): 0.1})


def test_sensor_values_at_a_known_position(world, code_world):
    # Room 0, agent (3, 2), key (1, 4): key 2 south and 2 east; lock (2, 6) 1 south and 4 east.
    paper = world.make_state(0, 3, 2, key=(1, 4))
    expected = [3, 2, 0, 0, 0, 0.0, 0.9, 0.0, 0.9, 0.0, 0.8, 0.0, 0.95, 0, 0, 0, 0]
    assert torch.equal(paper, torch.tensor(expected, dtype=torch.float32))
    code = code_world.make_state(0, 3, 2, key=(1, 4))
    assert torch.equal(code, torch.tensor([3, 2, 0, 0, 0, 0, 8, 0, 8, 0, 6, 0, 9, 0, 0, 0, 0], dtype=torch.float32))
    # Level with the lock: both ns sensors see it; the open door (5, 6) is 3 north, 4 east.
    level = world.make_state(0, 2, 2, have_key=True, door_open=True)
    assert level[LOCK_SENSORS].tolist() == pytest.approx([1.0, 0.8, 0.0, 1.0])
    assert torch.equal(level[DOOR_SENSORS], torch.tensor([0.85, 0.8, 0.0, 0.0], dtype=torch.float32))


def test_states_lie_on_the_decimal_grid(world, code_world):
    for env_world in (world, code_world):
        states = env_world.reachable_states()
        assert torch.equal(states, round_to_grid(states))
        assert (states >= env_world.feature_low).all() and (states <= env_world.feature_high).all()
        # The bounds are attained: they are the true ones.
        assert torch.equal(states.min(dim=0).values, env_world.feature_low)
        assert torch.equal(states.max(dim=0).values, env_world.feature_high)


def test_press_category(world):
    cases = [
        (world.make_state(0, 2, 6, have_key=True), PressCategory.LOCK_CORRECT),
        (world.make_state(0, 2, 6, key=(1, 1)), PressCategory.LOCK_INCORRECT),
        (world.make_state(0, 2, 6, have_key=True, door_open=True), PressCategory.LOCK_INCORRECT),
        (world.make_state(0, 1, 1, key=(1, 1)), PressCategory.KEY),
        (world.make_state(0, 5, 6, key=(1, 1)), PressCategory.DOOR),
        (world.make_state(0, 1, 1, have_key=True), PressCategory.OTHER),
    ]
    states = torch.stack([state for state, _ in cases])
    assert world.press_category(states).tolist() == [int(category) for _, category in cases]


# ---------------------------------------------------------------- exact distribution


@pytest.mark.parametrize("preset", ["paper", "texplore_code"])
def test_distribution_of_every_state_action_is_proper(preset):
    env_world = LightWorld(preset)
    states = env_world.reachable_states()
    num_states = len(states)
    outcomes, probs, mask = env_world.transition_distribution(
        states.repeat_interleave(6, dim=0), torch.arange(6).repeat(num_states)
    )
    assert torch.allclose(probs.sum(dim=1), torch.ones(num_states * 6, dtype=torch.float64), atol=1e-12)
    assert (probs[mask] > 0).all() and (probs[~mask] == 0).all()
    assert env_world.is_valid(outcomes[mask]).all()  # closed: every outcome is reachable
    indices = env_world.state_index(outcomes)
    indices = torch.where(mask, indices, -1 - torch.arange(mask.shape[1]))  # padding distinct
    assert (indices.sort(dim=1).values.diff(dim=1) != 0).all()  # duplicates are merged


def sample_counts(env_world, state, action, outcomes, mask, samples, seed):
    """Counts of each listed outcome among `samples` draws of step()."""
    generator = torch.Generator().manual_seed(seed)
    next_states, _ = env_world.step(state.expand(samples, -1), torch.full((samples,), action), generator)
    drawn = env_world.state_index(next_states)
    support = env_world.state_index(outcomes[mask])
    assert torch.isin(drawn, support).all()
    return (drawn.unsqueeze(1) == support.unsqueeze(0)).sum(dim=0).numpy()


CHI_SQUARE_CASES = [
    ("paper", (3, 5, 2, True, True, None), NORTH),  # room exit with the 30-cell key re-draw
    ("paper", (1, 1, 1, False, False, (3, 2)), WEST),  # into the wall, slips to the door cell
    ("paper", (0, 4, 3, False, False, (1, 1)), EAST),  # a free move
    ("texplore_code", (0, 5, 6, True, True, None), SOUTH),  # slip out through the door
    ("texplore_code", (0, 3, 3, False, False, (3, 3)), PICKUP),  # pickup that may fail
]


@pytest.mark.parametrize("preset, parts, action", CHI_SQUARE_CASES)
def test_step_samples_match_the_exact_distribution(preset, parts, action):
    env_world = LightWorld(preset)
    room, ns, ew, have_key, door_open, key = parts
    state = env_world.make_state(room, ns, ew, have_key, door_open, key)
    outcomes, probs, mask = env_world.transition_distribution(state.unsqueeze(0), torch.tensor([action]))
    outcomes, probs, mask = outcomes[0], probs[0], mask[0]
    samples = 100_000
    counts = sample_counts(env_world, state, action, outcomes, mask, samples, seed=len(preset) + action)
    expected = probs[mask].numpy() * samples
    assert chisquare(counts, expected).pvalue > 1e-3

    # Power: the same samples reject a wrong noise model (the other preset's move noise, and a
    # halved pickup / press failure): same sensors, so the same outcomes in the same order.
    true = env_world.preset
    wrong = LightWorld(
        LightWorldPreset(
            "wrong", true.sensor_range, true.sensor_divisor, 1.7 - true.move_success_prob, true.action_failure_prob / 2
        )
    )
    _, wrong_probs, wrong_mask = wrong.transition_distribution(state.unsqueeze(0), torch.tensor([action]))
    wrong_probs = wrong_probs[0][wrong_mask[0]].numpy()
    assert len(wrong_probs) == len(expected)
    assert chisquare(counts, wrong_probs * samples).pvalue < 1e-10


@pytest.mark.parametrize("preset", ["paper", "texplore_code"])
def test_every_sampled_step_lies_in_the_support_of_its_distribution(preset):
    env_world = LightWorld(preset)
    generator = torch.Generator().manual_seed(1)
    states = env_world.sample_valid_states(5000, generator)
    actions = torch.randint(0, 6, (5000,), generator=generator)
    next_states, rewards = env_world.step(states, actions, generator)
    outcomes, probs, mask = env_world.transition_distribution(states, actions)
    in_support = ((outcomes == next_states.unsqueeze(1)).all(dim=2) & mask).any(dim=1)
    assert in_support.all()
    assert torch.equal(rewards, env_world.task_reward(states, actions, next_states))


def test_key_redraw_is_uniform_and_the_room_is_entered(world):
    state = world.make_state(0, 5, 6, have_key=True, door_open=True)
    samples = 60_000
    actions = torch.full((samples,), EAST)
    next_states, rewards = world.step(state.expand(samples, -1), actions, torch.Generator().manual_seed(3))
    entered = next_states[:, ROOM_ID] == 1
    assert torch.equal(rewards.bool(), entered)
    keys = world.state_index(next_states[entered])
    counts = torch.bincount(keys - keys.min()).numpy()
    counts = counts[counts > 0]
    assert len(counts) == 12
    assert chisquare(counts).pvalue > 1e-3


def test_initial_and_valid_state_sampling_are_uniform(world):
    generator = torch.Generator().manual_seed(5)
    starts = world.initial_states(45_000, generator)
    start_indices = world.initial_state_indices()
    assert len(start_indices.unique()) == 900
    drawn = world.state_index(starts)
    assert torch.isin(drawn, start_indices).all()
    assert chisquare(torch.bincount(drawn, minlength=world.num_reachable_states)[start_indices].numpy()).pvalue > 1e-3
    valid = world.state_index(world.sample_valid_states(90_000, generator))
    assert chisquare(torch.bincount(valid, minlength=world.num_reachable_states).numpy()).pvalue > 1e-3


def test_step_is_batched_over_leading_dims_and_reproducible(world):
    states = world.sample_valid_states(24, torch.Generator().manual_seed(0)).view(2, 3, 4, 17)
    actions = torch.arange(24).remainder(6).view(2, 3, 4)
    first, rewards = world.step(states, actions, torch.Generator().manual_seed(9))
    second, _ = world.step(states, actions, torch.Generator().manual_seed(9))
    assert first.shape == (2, 3, 4, 17) and rewards.shape == (2, 3, 4)
    assert torch.equal(first, second)
    assert world.is_valid(first).all()
    # Each element is stepped with its own action: the same as the flat batch on the same stream.
    flat, flat_rewards = world.step(states.view(24, 17), actions.view(24), torch.Generator().manual_seed(9))
    assert torch.equal(first.view(24, 17), flat) and torch.equal(rewards.view(24), flat_rewards)


# ---------------------------------------------------------------- validation


@settings(max_examples=200, deadline=None)
@given(
    index=st.integers(0, 1806),
    feature=st.integers(0, 16),
    delta=st.sampled_from([-1.0, -0.05, 0.05, 1.0, 0.5, 1e-3, 2.0, float("nan")]),
)
def test_validity_of_a_state_with_one_feature_changed(world, index, feature, delta):
    reachable = world.reachable_states()
    state = reachable[index].clone()
    state[feature] = round_to_grid(state[feature] + delta)
    # Brute-force membership agrees with the decoder's verdict and index.
    matches = (reachable == state).all(dim=1).nonzero().flatten().tolist()
    assert world.state_index(state).tolist() == (matches[0] if matches else -1)
    if feature not in range(KEY_SENSORS.start, KEY_SENSORS.stop):
        # Only a key sensor on the key's side can move the key to another valid cell; any
        # other single change breaks the consistency of the features.
        assert not bool(world.is_valid(state))


def test_unknown_preset_is_rejected():
    with pytest.raises(ValueError, match=r"unknown Light World preset 'papr'.*paper.*texplore_code"):
        LightWorld("papr")
    with pytest.raises(ValueError, match="papr"):
        LightWorldEnv(preset="papr")


@pytest.mark.parametrize("bad_action", [6, -1])
def test_actions_out_of_range_are_rejected(world, bad_action):
    states = world.initial_states(2, torch.Generator().manual_seed(0))
    actions = torch.tensor([0, bad_action])
    with pytest.raises(ValueError, match=f"action {bad_action} is out of range 0..5"):
        world.step(states, actions)
    with pytest.raises(ValueError, match=f"action {bad_action} "):
        world.transition_distribution(states, actions)


def test_wrong_shapes_are_rejected(world):
    states = world.initial_states(2, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"last dimension 17, got shape \(2, 16\)"):
        world.transition_distribution(states[:, :16], torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"last dimension 17"):
        world.step(states[:, :16], torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"actions shape \(3,\)"):
        world.step(states, torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="integer"):
        world.step(states, torch.tensor([0.0, 1.0]))


def test_invalid_states_are_rejected(world):
    valid = world.make_state(0, 3, 2, key=(1, 4))
    outside = valid.clone()
    outside[0] = 7  # the north wall row, not a lock / door / entry cell
    inconsistent = valid.clone()
    inconsistent[7] = 0.85  # key_w sees a key that key_e places east
    for bad in (outside, inconsistent):
        with pytest.raises(ValueError, match=r"invalid Light World state at index \(1,\)"):
            world.transition_distribution(torch.stack([valid, bad]), torch.tensor([0, 0]))
    with pytest.raises(ValueError, match="unreachable Light World state"):
        world.make_state(1, 3, 0, have_key=True)  # the entry cell with the key
    with pytest.raises(ValueError, match="needs key"):
        world.make_state(0, 3, 3)


# ---------------------------------------------------------------- gymnasium


def test_env_checker_passes():
    check_env(LightWorldEnv(), skip_render_check=True)
    check_env(gymnasium.make("vanir/LightWorld-v0", preset="texplore_code", render_mode="ansi").unwrapped)


def trajectory(env, seed, steps=60):
    observation, _ = env.reset(seed=seed)
    observations, rewards = [observation], []
    for t in range(steps):
        observation, reward, terminated, truncated, _ = env.step(t * 7 % 6)
        assert not terminated and not truncated
        observations.append(observation)
        rewards.append(reward)
    return np.stack(observations), rewards


def test_same_seed_same_trajectory():
    env = LightWorldEnv()
    first, first_rewards = trajectory(env, seed=11)
    second, second_rewards = trajectory(LightWorldEnv(), seed=11)
    assert np.array_equal(first, second) and first_rewards == second_rewards
    other, _ = trajectory(env, seed=12)
    assert not np.array_equal(first, other)
    assert first.dtype == np.float32 and env.observation_space.contains(first[-1])


def test_make_with_preset_and_press_info():
    env = gymnasium.make("vanir/LightWorld-v0", preset="texplore_code", max_episode_steps=50)
    observation, _ = env.reset(seed=0)
    assert env.observation_space.high[5] == 10.0 and observation.shape == (17,)
    truncated = False
    steps = 0
    while not truncated:
        _, _, terminated, truncated, info = env.step(PRESS)
        assert not terminated and isinstance(info["press_category"], PressCategory)
        steps += 1
    assert steps == 50
    env.reset(seed=1)
    assert "press_category" not in env.step(NORTH)[4]


def test_render_draws_the_room():
    env = LightWorldEnv(render_mode="ansi")
    env.reset(seed=0)
    env.unwrapped._state = env.world.make_state(0, 3, 2, key=(1, 4))
    drawing = env.render()
    expected = "\n".join(
        [
            "#######",
            "#.....#",
            "#.....d",
            "#.....#",
            "#.A...#",
            "#.....L",
            "#...k.#",
            "#######",
            "room 0  ns=3 ew=2  have_key=0 door_open=0",
        ]
    )
    assert drawing == expected + "\n"
    open_door = env.world.render_ansi(env.world.make_state(0, 1, 1, have_key=True, door_open=True))
    grid = open_door.splitlines()[:8]
    assert grid[2] == "#.....D" and grid[6] == "#A....#" and not any("k" in row for row in grid)


def _python(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_importing_vanir_torch_registers_light_world(tmp_path):
    """In a fresh interpreter, `import vanir_torch` alone makes the env id known to gymnasium."""
    done = _python(
        "import gymnasium, vanir_torch; print(gymnasium.make('vanir/LightWorld-v0').reset(seed=0)[0][:5])", tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[1. 4. 0. 0. 0.]"


def test_a_folder_named_envs_that_shadows_the_package_is_one_clear_error(tmp_path):
    (tmp_path / "envs").mkdir()
    done = _python("import vanir_torch", tmp_path)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1] == (
        f"ImportError: {tmp_path / 'envs'} is not vanir-torch's envs package but shadows it: rename that envs folder "
        "or module, or run from another folder")
