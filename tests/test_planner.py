"""The tensor state table and the batched UCT planner on small MDPs with known optima."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vanir_torch.planner import PlannerConfig, UCTPlanner, _rank_among_equal
from vanir_torch.state_table import StateTable, state_action_codes, state_codes, transition_codes


@settings(max_examples=30, deadline=None)
@given(codes=st.lists(st.lists(st.integers(0, 40), min_size=1, max_size=30), min_size=1, max_size=3))
def test_state_table_insert_then_lookup_finds_every_code_once(codes):
    width = max(len(row) for row in codes)
    padded = torch.tensor([row + [row[0]] * (width - len(row)) for row in codes])
    table = StateTable(len(codes), 128)
    slots, added = table.insert(padded)
    assert torch.equal(table.lookup(padded), slots)
    for row, row_slots in zip(padded.tolist(), slots.tolist(), strict=True):
        # equal codes share a slot, different codes do not
        by_code = {}
        for code, slot in zip(row, row_slots, strict=True):
            assert by_code.setdefault(code, slot) == slot
        assert len(set(by_code.values())) == len(by_code)
    assert table.size.tolist() == [len(set(row)) for row in codes]
    assert added.sum().item() == sum(len(set(row)) for row in codes)
    # a second insert adds nothing
    _, added_again = table.insert(padded)
    assert not added_again.any()


@settings(max_examples=30, deadline=None)
@given(batches=st.lists(st.lists(st.integers(0, 200), min_size=1, max_size=12), min_size=1, max_size=4),
       forget_after=st.integers(0, 4))
def test_state_table_rows_number_each_trials_codes_in_the_order_they_were_added(batches, forget_after):
    """Row r is the trial's r-th code added since its table was last emptied (within one insert,
    in query order), whatever slot probing gave it (codes up to 200 share home slots); -1 for a
    code the half-full table did not take."""
    table = StateTable(2, 32)  # takes 16 codes per trial
    order = [[], []]
    for step, batch in enumerate(batches):
        if step == forget_after:
            table.forget(torch.tensor([True, False]))
            order[0] = []
        codes = torch.tensor([batch, batch[::-1]])
        slots, _ = table.insert(codes)
        expected = []
        for trial, (row, row_slots) in enumerate(zip(codes.tolist(), slots.tolist(), strict=True)):
            for code, slot in zip(row, row_slots, strict=True):
                if slot >= 0 and code not in order[trial]:
                    order[trial].append(code)
            expected.append([order[trial].index(code) if slot >= 0 else -1
                             for code, slot in zip(row, row_slots, strict=True)])
        assert [len(added) for added in order] == table.size.tolist()
        assert table.rows(slots).tolist() == expected
        assert table.rows(table.lookup(codes)).tolist() == expected


@settings(max_examples=30, deadline=None)
@given(first=st.lists(st.integers(0, 60), min_size=1, max_size=40),
       second=st.lists(st.integers(0, 60), min_size=1, max_size=40),
       forgotten=st.lists(st.booleans(), min_size=3, max_size=3))
def test_state_table_forget_empties_exactly_the_forgotten_trials(first, second, forgotten):
    table = StateTable(3, 64)  # takes at most 32 codes per trial
    codes = torch.tensor([first, first[::-1], [7] * len(first)])
    table.insert(codes)
    table.insert(torch.tensor([second] * 3))
    before = table.keys.clone()
    forgotten = torch.tensor(forgotten)
    table.forget(forgotten)
    assert (table.keys[forgotten] == -1).all() and (table.size[forgotten] == 0).all()
    assert torch.equal(table.keys[~forgotten], before[~forgotten])
    # A forgotten table fills again from empty: the same slots as a fresh table.
    fresh = StateTable(3, 64)
    assert torch.equal(table.insert(codes)[0][forgotten], fresh.insert(codes)[0][forgotten])


def test_state_table_stops_at_half_full_and_reports_missing_codes():
    table = StateTable(1, 8)
    slots, _ = table.insert(torch.arange(10)[None])
    assert table.size.tolist() == [4]
    assert (slots >= 0).sum().item() == 4
    assert (table.lookup(torch.tensor([[100, 101]])) == -1).all()


@settings(max_examples=60, deadline=None)
@given(rows=st.lists(st.lists(st.tuples(st.integers(0, 12), st.booleans()), min_size=1, max_size=12),
                     min_size=1, max_size=3),
       already=st.lists(st.integers(0, 12), max_size=3), log_capacity=st.integers(1, 4))
def test_state_table_insert_adds_each_new_valid_code_once_while_there_is_room(rows, already, log_capacity):
    """Against a set per trial: a valid query finds its code's slot or adds the code, one slot per
    distinct code; an invalid one gets -1; a trial takes min(room, its new codes) codes; `filled`
    (what `forget` empties) lists exactly the occupied slots."""
    capacity = 1 << log_capacity
    width = max(len(row) for row in rows)
    rows = [row + [(0, False)] * (width - len(row)) for row in rows]
    codes = torch.tensor([[code for code, _ in row] for row in rows])
    valid = torch.tensor([[ok for _, ok in row] for row in rows])
    table = StateTable(len(rows), capacity)
    present = [set() for _ in rows]
    if already:
        first_slots, _ = table.insert(torch.tensor([already] * len(rows)))
        present = [{code for code, slot in zip(already, row, strict=True) if slot >= 0} for row in first_slots.tolist()]
    slots, added = table.insert(codes, valid)
    filled, real = table.filled(torch.arange(len(rows)))
    for trial, row in enumerate(rows):
        new_codes = {code for code, ok in row if ok} - present[trial]
        takes = min(capacity // 2 - len(present[trial]), len(new_codes))
        assert int(table.size[trial]) == len(present[trial]) + takes
        assert int(added[trial].sum()) == takes
        by_code = {}
        for (code, ok), slot, was_added in zip(row, slots[trial].tolist(), added[trial].tolist(), strict=True):
            if not ok:
                assert slot == -1 and not was_added
            elif code in present[trial] or slot >= 0:
                assert slot >= 0 and int(table.keys[trial, slot]) == code
                assert by_code.setdefault(code, slot) == slot
        occupied = (table.keys[trial] >= 0).nonzero().squeeze(1).tolist()
        assert sorted(filled[trial][real[trial]].tolist()) == occupied
    assert torch.equal(table.lookup(codes)[slots >= 0], slots[slots >= 0])


def test_state_codes_tell_states_apart_and_ignore_the_batch_layout():
    states = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.05, 1.0], [0.0, 1.0]])
    codes = state_codes(states)
    assert codes[0] == codes[3] and len(set(codes[:3].tolist())) == 3
    assert (codes >= 0).all()
    assert torch.equal(state_codes(states.reshape(2, 2, 2)).reshape(-1), codes)


def test_minus_zero_and_zero_are_one_state_and_a_state_action_is_its_own_key():
    """A feature computed as -0.0 (e.g. a small negative change rounded to the grid) is the state
    with 0.0 there; an action is part of a state-action's key, not a free feature."""
    assert state_codes(torch.tensor([[-0.0, 1.0]])).item() == state_codes(torch.tensor([[0.0, 1.0]])).item()
    states = torch.tensor([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]])
    keys = state_action_codes(states, torch.tensor([0, 1, 0]))
    assert len(set(keys.tolist())) == 3
    assert keys[0] == state_action_codes(torch.tensor([[-0.0, 1.0]]), torch.tensor([0]))[0]
    moves = transition_codes(states[:2], torch.tensor([0, 0]), torch.tensor([[1.0, 1.0], [0.0, 1.0]]))
    assert moves[0] != moves[1] and (moves >= 0).all()


class Chain:
    """States 0..length-1 on a line; action 1 moves right, others left; reaching the end pays 1
    and restarts at 0. The optimum earns one reward every `length` steps."""

    reward_range = 1.0

    def __init__(self, length: int):
        self.length = length

    def step(self, states, actions, generator):
        position = states[..., 0]
        moved = torch.where(actions == 1, position + 1, (position - 1).clamp_min(0))
        reward = (moved >= self.length).float()
        moved = torch.where(moved >= self.length, torch.zeros_like(moved), moved)
        return moved[..., None], reward, None


def _run(planner, simulator, steps, batch, generator):
    states = torch.zeros(batch, 1)
    total = torch.zeros(batch)
    for _ in range(steps):
        actions = planner.act(simulator, states, generator)
        states, rewards, _ = simulator.step(states[:, None], actions[:, None], generator)
        states, total = states[:, 0], total + rewards[:, 0]
    return total


def test_uct_finds_the_optimal_policy_on_a_chain_in_every_trial():
    generator = torch.Generator().manual_seed(0)
    planner = UCTPlanner(PlannerConfig(num_simulations=16, parallel_rollouts=16, max_depth=12), 4, 3)
    total = _run(planner, Chain(8), steps=160, batch=4, generator=generator)
    # 160 steps / 8 = 20 at best; the first rewards come after a little exploration
    assert (total >= 18).all(), total


def test_uct_values_persist_beyond_the_rollout_depth():
    # rollouts of depth 4 cannot see the reward 10 steps away; the persistent table carries it back
    generator = torch.Generator().manual_seed(1)
    planner = UCTPlanner(PlannerConfig(num_simulations=8, parallel_rollouts=8, max_depth=4), 2, 2)
    total = _run(planner, Chain(10), steps=400, batch=2, generator=generator)
    assert (total >= 30).all(), total


class EndOrStay:
    """One state: action 0 pays 1 and ends the episode, action 1 pays 0.5 and goes on."""

    reward_range = 1.0

    def step(self, states, actions, generator):
        return states.clone(), torch.where(actions == 0, 1.0, 0.5), actions == 0


def test_an_imagined_end_of_episode_is_not_bootstrapped_past():
    planner = UCTPlanner(PlannerConfig(num_simulations=32, parallel_rollouts=8, max_depth=10), 2, 2)
    states, generator = torch.zeros(2, 1), torch.Generator().manual_seed(0)
    for _ in range(20):
        planner.plan(EndOrStay(), states, generator)
    slots = planner.table.lookup(state_codes(states)[:, None])[:, 0]
    q = planner.q_values[torch.arange(2), slots]  # [B, A]
    # Ending pays 1 and nothing after it: its Q only ever moves toward 1 (were the end ignored, it
    # would approach 1 + 0.99 V > 1); going on pays 0.5 a step, worth far more.
    assert (planner.action_visits[torch.arange(2), slots, 0] > 0).all()
    assert (q[:, 0] <= 1.0 + 1e-6).all() and (q[:, 0] > 0.9).all(), q
    assert (q[:, 1] > 2.0).all() and planner.greedy_actions(states).tolist() == [1, 1]


def test_planner_is_deterministic_given_the_generator():
    totals = []
    for _ in range(2):
        generator = torch.Generator().manual_seed(5)
        planner = UCTPlanner(PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=5), 3, 3)
        totals.append(_run(planner, Chain(6), steps=40, batch=3, generator=generator))
    assert torch.equal(totals[0], totals[1])


def test_model_change_caps_the_counts_of_changed_trials_only():
    generator = torch.Generator().manual_seed(2)
    planner = UCTPlanner(PlannerConfig(num_simulations=64, parallel_rollouts=16, max_depth=10), 2, 3)
    planner.plan(Chain(5), torch.zeros(2, 1), generator)
    root = planner.table.lookup(state_codes(torch.zeros(2, 1, 1)))[:, 0]
    assert (planner.state_visits[torch.arange(2), root] > 60).all()
    q_before = planner.q_values.clone()
    planner.on_model_change(torch.tensor([True, False]))
    assert planner.state_visits[0, root[0]] == 60 and planner.state_visits[1, root[1]] > 60
    assert planner.action_visits[0].max() <= 10 and planner.action_visits[1].max() > 10
    assert torch.equal(planner.q_values, q_before)


class FreshStates:
    """Every step leads each rollout to a state never seen before (one counter per simulator); it
    records the actions taken in states other than the root."""

    reward_range = 1.0

    def __init__(self):
        self.next_state, self.actions_below_root = 1, []

    def step(self, states, actions, generator):
        self.actions_below_root.append(actions[states[..., 0] > 0])
        count = states[..., 0].numel()
        fresh = torch.arange(self.next_state, self.next_state + count, dtype=torch.float32).view(states.shape)
        self.next_state += count
        return fresh, torch.zeros(actions.shape), None


def test_a_new_states_untried_actions_come_in_a_random_order():
    """A rollout alone in a state it just reached takes the argmax of that state's random initial
    Q: uniform over the 6 actions (chi-square against uniform over 4 x 16 x 9 x 3 choices)."""
    from scipy.stats import chisquare

    simulator = FreshStates()
    planner = UCTPlanner(PlannerConfig(num_simulations=16, parallel_rollouts=16, max_depth=10), 4, 6)
    generator = torch.Generator().manual_seed(3)
    for _ in range(3):
        planner.plan(simulator, torch.zeros(4, 1), generator)
    actions = torch.cat(simulator.actions_below_root)
    assert actions.numel() == 4 * 16 * 9 * 3
    assert chisquare(torch.bincount(actions, minlength=6).numpy()).pvalue > 1e-3


def test_select_takes_untried_actions_by_q_then_tried_ones_by_ucb():
    """Six rollouts in one state take its actions in order: the untried (0, 2, 4) by Q, then the
    tried by Q + c * bonus_scale * sqrt(ln N(s) / N(s, a)), here led by the bonus (scale 100)."""
    planner = UCTPlanner(PlannerConfig(num_simulations=6, parallel_rollouts=6), 1, 6)
    codes = torch.full((1, 6), 12345)
    slot = planner._insert(codes[:, :1])[0, 0]
    planner.q_values[0, slot] = torch.tensor([0.3, 0.1, 0.5, 0.2, 0.9, 0.4])
    planner.action_visits[0, slot] = torch.tensor([0.0, 2.0, 0.0, 1.0, 0.0, 3.0])
    planner.state_visits[0, slot] = 6.0
    # UCB of the tried: 1: 0.1 + 200 sqrt(ln 6 / 2), 3: 0.2 + 200 sqrt(ln 6), 5: 0.4 + 200 sqrt(ln 6 / 3).
    assert planner._select(codes, bonus_scale=100.0).tolist() == [[4, 2, 0, 3, 1, 5]]


@pytest.mark.parametrize("num_simulations, parallel_rollouts", [(5, 2), (16, 16), (1, 16)])
def test_a_plan_runs_exactly_num_simulations_rollouts(num_simulations, parallel_rollouts):
    planner = UCTPlanner(PlannerConfig(num_simulations=num_simulations, parallel_rollouts=parallel_rollouts,
                                       max_depth=3), 2, 3)
    simulator = FreshStates()
    planner.plan(simulator, torch.zeros(2, 1), torch.Generator().manual_seed(0))
    assert simulator.next_state - 1 == 2 * num_simulations * 3  # states made: trials x rollouts x depth
    root = planner.table.lookup(state_codes(torch.zeros(2, 1, 1)))[:, 0]
    assert planner.state_visits[torch.arange(2), root].tolist() == [num_simulations] * 2


@pytest.mark.parametrize(
    "field, value",
    [("discount", 1.0), ("max_depth", 0), ("table_capacity", 1000), ("lambda_return", -0.1),
     ("exploration_constant", -1.0), ("learning_rate_offset", 0.0), ("initial_value_spread", -0.01),
     ("state_visit_cap", 0), ("action_visit_cap", 0), ("learning_rate_offset", float("nan"))],
)
def test_planner_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        PlannerConfig(**{field: value})


def test_a_table_that_could_not_take_a_decisions_states_is_emptied_before_it():
    config = PlannerConfig(num_simulations=2, parallel_rollouts=2, max_depth=3, table_capacity=32)
    assert config.states_per_plan == 9  # the root and 2 paths of 4 states
    planner = UCTPlanner(config, 2, 2)
    # 7 states in trial 0, 8 in trial 1; a table takes 16 (half its slots)
    planner._insert(torch.stack([torch.cat([torch.arange(7), torch.zeros(1, dtype=torch.int64)]), torch.arange(8)]))
    assert planner.table.size.tolist() == [7, 8]
    planner.make_room()  # trial 0 has room for 9 more, trial 1 for 8 only
    assert planner.table.size.tolist() == [7, 0]
    with pytest.raises(ValueError, match="table_capacity=16 cannot hold one decision"):
        PlannerConfig(num_simulations=2, parallel_rollouts=2, max_depth=3, table_capacity=16)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40).flatmap(
    lambda width: st.lists(st.lists(st.integers(0, 3), min_size=width, max_size=width), min_size=1, max_size=4)))
def test_rollouts_that_share_a_state_are_ranked_by_how_many_came_before_them(rows):
    """The rank of a wave's rollout among those in the same state: the number of earlier
    rollouts of its trial with the same code (the pairwise definition, O(R^2))."""
    codes = torch.tensor(rows, dtype=torch.int64)
    earlier = torch.ones(codes.shape[1], codes.shape[1], dtype=torch.bool).tril(-1)
    expected = ((codes[:, :, None] == codes[:, None, :]) & earlier).sum(dim=2)
    assert torch.equal(_rank_among_equal(codes), expected)
