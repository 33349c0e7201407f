"""The planner's simulators: the cached learned-model step equals the uncached one, and the
enumerated exact simulator samples the exact Light World distribution."""

import math

import pytest
import torch

from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.oracle_simulators import EnumeratedSimulator, ExactSimulator
from vanir_torch.planner import PlannerConfig
from vanir_torch.rewards import RewardWeights
from vanir_torch.seen import SeenStateActions
from vanir_torch.simulator import LearnedModelSimulator, PredictionCache


def _simulators(world, seed, trials=2, capacity=256, scale="texplore_code", dependent=False):
    """A model and seen set shared by an uncached and a cached simulator, a generator and start states."""
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(max_experiences=200, dependent=dependent), trials, 17, 6,
                                spec.feature_low, spec.feature_high, seeds=3)
    seen = SeenStateActions(trials, 17, 200)
    weights = RewardWeights(variance=1.0, novelty=3.0, external=1.0)
    make = lambda capacity: LearnedModelSimulator(  # noqa: E731
        model, seen, weights, spec.feature_low, spec.feature_high, external_reward=world.task_reward,
        reward_scale=scale, cache_capacity=capacity,
    )
    generator = torch.Generator().manual_seed(seed)
    return model, seen, make(0), make(capacity), generator, world.initial_states(trials, generator)


def _random_step(world, model, seen, states, generator):
    """One random-walk experience per trial, recorded in the model and the seen set; the next states."""
    actions = torch.randint(6, (2,), generator=generator)
    next_states, _ = world.step(states, actions, generator)
    model.add(states, actions, next_states)
    seen.add(states, actions)
    return actions, next_states


def _assert_steps_agree(plain, cached, queries, query_actions, seed, label=None):
    """The uncached and cached simulators give the same next states and rewards on one random stream."""
    expected = plain.step(queries, query_actions, torch.Generator().manual_seed(seed))
    got = cached.step(queries, query_actions, torch.Generator().manual_seed(seed))
    assert torch.equal(expected[0], got[0]), label
    assert torch.equal(expected[1], got[1]), label


def _poison_value(dtype: torch.dtype) -> bool | float | int:
    if dtype == torch.bool:
        return True
    return -1e30 if dtype.is_floating_point else torch.iinfo(dtype).max


def _poison(made: torch.Tensor) -> torch.Tensor:
    return made.fill_(_poison_value(made.dtype))


@pytest.fixture
def unfilled_memory_is_poison(monkeypatch):
    """torch.empty fills what it returns with -1e30 (the largest integer for integer types), and
    so does the cache for a sampling table it makes in kept memory, so that a read of memory
    nothing wrote (the cache's tables are made unfilled) shows in the numbers (NaN would not:
    comparisons with it are false, and a NaN probability is never drawn)."""
    empty, new_table = torch.empty, PredictionCache._new_table
    monkeypatch.setattr(torch, "empty", lambda *args, **kwargs: _poison(empty(*args, **kwargs)))
    monkeypatch.setattr(PredictionCache, "_new_table", lambda *args: _poison(new_table(*args)))


@pytest.mark.parametrize("scale, dependent", [("texplore_code", False), ("literal", False), ("texplore_code", True)],
                         ids=["texplore_code", "literal", "dependent"])
def test_cached_steps_equal_uncached_steps_through_model_changes(world, scale, dependent, unfilled_memory_is_poison):
    """Through refits and vocabulary growth (new tables, unfilled), and for a dependent model's
    outcome tables (widened as outcomes grow); and the cache writes only the rows in use, as many
    as the fullest table has had (the rest of its memory is never touched)."""
    model, seen, plain, cached, generator, states = _simulators(world, seed=0, scale=scale, dependent=dependent)
    most_rows = 0
    for step in range(40):
        # learn from a random walk, then query both simulators with the same random stream
        actions, next_states = _random_step(world, model, seen, states, generator)
        changed = model.fit()
        cached.on_model_change(changed)
        cached.on_experience(states, actions)
        queries = world.sample_valid_states(2 * 8, generator).reshape(2, 8, 17)
        queries[:, :4] = states[:, None]  # repeated pairs exercise cache hits
        query_actions = torch.randint(6, (2, 8), generator=generator)
        seed = int(torch.randint(1 << 30, (1,), generator=generator))
        _assert_steps_agree(plain, cached, queries, query_actions, seed, step)
        most_rows = max(most_rows, int(cached.cache.table.size.max()))
        states = next_states
    assert int(cached.cache.table.size.sum()) > 0
    cache = cached.cache
    tables = [cache.states, cache.actions, cache.variance, cache.novelty, *cache.sampling.values()]
    assert 0 < most_rows < cache.variance.shape[0]
    for table in tables:
        assert (table[most_rows:] == _poison_value(table.dtype)).all()


def test_entries_kept_through_a_widening_of_the_outcome_tables_answer_like_the_model(world, unfilled_memory_is_poison):
    """A dependent model's query with more outcomes than any before widens the outcome tables
    while they hold entries: those entries, asked again, still answer as the model does."""
    model, seen, plain, cached, generator, states = _simulators(world, seed=6, dependent=True)
    for _ in range(40):
        actions, next_states = _random_step(world, model, seen, states, generator)
        previous, states = states, next_states
    model.fit()
    first, first_actions = previous[:, None], actions[:, None]  # pairs just seen: few outcomes, narrow tables
    _assert_steps_agree(plain, cached, first, first_actions, seed=0)
    widened_with_entries = 0
    for call in range(30):
        width = cached.cache.sampling["outcome_probs"].shape[2]
        queries = world.sample_valid_states(2 * 8, generator).reshape(2, 8, 17)
        query_actions = torch.randint(6, (2, 8), generator=generator)
        _assert_steps_agree(plain, cached, queries, query_actions, seed=call, label=call)
        widened_with_entries += cached.cache.sampling["outcome_probs"].shape[2] > width
        _assert_steps_agree(plain, cached, first, first_actions, seed=call, label=call)  # the kept entries
    assert widened_with_entries > 0


def test_a_growing_vocabulary_makes_its_sampling_tables_in_the_memory_of_the_last():
    """Each growth of the vocabulary makes the sampling table anew, in the memory kept from the
    last one while it fits (the storage has room for half as many classes again), else in new."""
    cache = PredictionCache(num_trials=2, num_features=3, capacity=8, device=torch.device("cpu"))
    storages = []
    for classes in (4, 5, 6, 7):
        cache.restart(classes)
        table = cache.fit_sampling("cumulative_probs", torch.zeros(1, 3, classes))
        assert table.shape == (4, 2, 3, classes) and table.is_contiguous()  # [C / 2 rows, B, F, K]
        storages.append(table.untyped_storage().data_ptr())
    assert storages[1] == storages[0] and storages[2] == storages[0]  # 4 x 2 x 3 x 6 fits in 1.5 x 4 x 2 x 3 x 4
    assert storages[3] != storages[0]


def test_the_variance_reward_refuses_a_mean_only_prediction(world):
    model, _, plain, _, generator, states = _simulators(world, seed=4)
    actions = torch.zeros(2, 1, dtype=torch.int64)
    assert plain.variance(model.predict(states[:, None], actions)).shape == (2, 1)
    with pytest.raises(ValueError, match="mean-only"):
        plain.variance(model.predict_mean(states[:, None], actions))


def test_a_full_cache_still_answers_every_query_like_the_model(world, unfilled_memory_is_poison):
    """A table holds 4 of the 8 slots' worth: the misses past them are answered, not kept."""
    model, seen, plain, cached, generator, states = _simulators(world, seed=2, capacity=8)
    for _ in range(10):
        _, states = _random_step(world, model, seen, states, generator)
    model.fit()
    for call in range(3):
        queries = world.sample_valid_states(2 * 8, generator).reshape(2, 8, 17)
        queries[1, 4:] = queries[1, 0]  # trial 1 repeats one pair: fewer distinct misses than trial 0
        query_actions = torch.randint(6, (2, 8), generator=generator)
        query_actions[1, 4:] = query_actions[1, 0]
        _assert_steps_agree(plain, cached, queries, query_actions, seed=call, label=call)
    assert cached.cache.table.size.tolist() == [4, 4]


def test_the_model_is_asked_once_about_each_new_pair_of_a_step(world):
    """Repeats of a pair in one step, and pairs already cached, are not asked of the model again;
    every query is still answered as the model does."""
    model, seen, plain, cached, generator, states = _simulators(world, seed=5)
    for _ in range(10):
        _, states = _random_step(world, model, seen, states, generator)
    model.fit()
    asked = []
    predict_pairs = model.predict_pairs
    model.predict_pairs = lambda trials, *pairs: asked.append(trials.tolist()) or predict_pairs(trials, *pairs)
    queries = world.sample_valid_states(2 * 6, generator).reshape(2, 6, 17)
    query_actions = torch.randint(6, (2, 6), generator=generator)
    queries[0, 3:], query_actions[0, 3:] = queries[0, 0], query_actions[0, 0]  # trial 0: 3 distinct pairs
    _assert_steps_agree(plain, cached, queries, query_actions, seed=0)
    queries[1, 3:] = world.sample_valid_states(3, generator)  # trial 1: 3 kept, 3 new
    _assert_steps_agree(plain, cached, queries, query_actions, seed=1)
    assert asked == [[0] * 3 + [1] * 6, [1] * 3]


@pytest.mark.parametrize("scale", ["texplore_code", "literal"])
def test_a_new_pair_lowers_the_cached_novelty_only_where_it_joined_and_the_cache_is_kept(world, scale):
    model, seen, plain, cached, generator, states = _simulators(world, seed=1, scale=scale)
    for _ in range(10):
        _, states = _random_step(world, model, seen, states, generator)
    model.fit()
    queries = world.sample_valid_states(2 * 8, generator).reshape(2, 8, 17)
    query_actions = torch.randint(6, (2, 8), generator=generator)
    cached.step(queries, query_actions, torch.Generator().manual_seed(0))  # fills both trials' caches
    cached.on_model_change(torch.tensor([False, True]))  # trial 1's cache is emptied
    kept = int(cached.cache.table.size[0])
    assert kept > 0 and cached.cache.table.size[1] == 0
    # A new pair (one of the queries, so its novelty drops to 0) joins trial 0's seen set only.
    new_states = torch.stack([queries[0, 3], states[1]])
    new_actions = torch.stack([query_actions[0, 3], torch.tensor(0)])
    is_new = seen.add_many(new_states[:, None], new_actions[:, None], valid=torch.tensor([[True], [False]]))[:, 0]
    assert is_new.tolist() == [True, False]
    cached.on_experience(new_states, new_actions, is_new)
    assert cached.cache.table.size[0] == kept  # the entries stay, their novelty lowered in place
    _assert_steps_agree(plain, cached, queries, query_actions, seed=5)


def test_enumerated_simulator_matches_the_exact_distribution(world):
    simulator = EnumeratedSimulator(world, world.task_reward)
    state = world.make_state(room=0, ns=1, ew=1, have_key=False, door_open=False, key=(3, 3))
    draws = 20_000
    for action in (0, 2, 4):
        states = state.expand(1, draws, 17).contiguous()
        generator = torch.Generator().manual_seed(action)
        next_states, _, _ = simulator.step(states, torch.full((1, draws), action), generator)
        outcomes, probs, mask = world.transition_distribution(state[None], torch.tensor([action]))
        for outcome, probability in zip(outcomes[0][mask[0]], probs[0][mask[0]], strict=True):
            frequency = (next_states[0] == outcome).all(dim=1).double().mean().item()
            # 5 standard errors of a binomial frequency
            standard_error = (probability.item() * (1 - probability.item()) / draws) ** 0.5
            assert abs(frequency - probability.item()) < 5 * standard_error + 1e-9


def test_exact_simulator_steps_the_world_and_rewards_with_its_reward_function(world):
    simulator = ExactSimulator(world, world.task_reward)
    generator = torch.Generator().manual_seed(0)
    states = world.sample_valid_states(2 * 5, generator).view(2, 5, 17)
    actions = torch.randint(6, (2, 5), generator=generator)
    next_states, rewards, ended = simulator.step(states, actions, torch.Generator().manual_seed(1))
    assert ended is None  # Light World never ends
    expected, _ = world.step(states.view(10, 17), actions.view(10), torch.Generator().manual_seed(1))
    assert torch.equal(next_states, expected.view(2, 5, 17))
    assert torch.equal(rewards, world.task_reward(states, actions, next_states))


def test_the_seen_set_keeps_each_pair_once_and_the_novelty_is_that_of_every_experience(world):
    """Deduplication changes nothing the novelty reward sees: the nearest seen pair is the same."""
    from test_rewards import brute_force_novelty
    from vanir_torch.rewards import novelty_reward

    generator = torch.Generator().manual_seed(5)
    trials, steps = 3, 60
    seen = SeenStateActions(trials, 17, steps)
    # a walk on few states, so pairs repeat: 4 states per trial, random actions among 3
    pool = world.sample_valid_states(trials * 4, generator).reshape(trials, 4, 17)
    visited_states, visited_actions, news = [], [], []
    for _ in range(steps):
        states = pool[torch.arange(trials), torch.randint(4, (trials,), generator=generator)]
        actions = torch.randint(3, (trials,), generator=generator)
        news.append(seen.add(states, actions))
        visited_states.append(states)
        visited_actions.append(actions)
    all_states, all_actions = torch.stack(visited_states, 1), torch.stack(visited_actions, 1)
    for trial in range(trials):
        distinct = {tuple(s.tolist()) + (int(a),) for s, a in zip(all_states[trial], all_actions[trial], strict=True)}
        assert int(seen.counts()[trial]) == len(distinct) == int(torch.stack(news, 1)[trial].sum())
        count = seen.counts()[trial]
        stored = {tuple(s.tolist()) + (int(a),)
                  for s, a in zip(seen.states[trial, :count], seen.actions[trial, :count], strict=True)}
        assert stored == distinct
    queries = world.sample_valid_states(trials * 20, generator).reshape(trials, 20, 17)
    query_actions = torch.randint(6, (trials, 20), generator=generator)
    spec = EnvSpec.of(world)
    feature_range = spec.feature_high - spec.feature_low
    for scale in ("texplore_code", "literal"):
        deduplicated = novelty_reward(queries, query_actions, seen.by_action, seen.rows_per_action, feature_range,
                                      scale)
        every = brute_force_novelty(queries, query_actions, all_states.tolist(), all_actions.tolist(), feature_range,
                                    scale)
        assert torch.allclose(deduplicated.double(), every, atol=1e-5)


def test_a_full_seen_set_refuses_a_new_pair_and_records_nothing():
    seen = SeenStateActions(2, 3, capacity=4)
    for value in range(4):
        assert seen.add(torch.full((2, 3), float(value)), torch.zeros(2, dtype=torch.int64)).all()
    assert not seen.add(torch.zeros(2, 3), torch.zeros(2, dtype=torch.int64)).any()  # a repeat still fits
    with pytest.raises(ValueError, match="seen set of trial 0 is full \\(4 distinct"):
        seen.add(torch.full((2, 3), 9.0), torch.zeros(2, dtype=torch.int64))
    assert seen.counts().tolist() == [4, 4]
    assert not seen.add(torch.full((2, 3), 3.0), torch.zeros(2, dtype=torch.int64)).any()  # the table is intact
    # a batch whose repeats keep it within the capacity is accepted
    roomy = SeenStateActions(1, 1, capacity=2)
    added = roomy.add_many(torch.tensor([[[1.0], [1.0], [2.0]]]), torch.zeros(1, 3, dtype=torch.int64))
    assert added.tolist() == [[True, False, True]] and roomy.counts().tolist() == [2]


def test_the_seen_set_grouped_by_action_holds_each_actions_states_in_order():
    seen = SeenStateActions(2, 1, capacity=40)
    # trial 0: actions 2, 0, 2 (and a repeat); trial 1: action 0 only, then a new action 3
    seen.add_many(torch.tensor([[[1.0], [2.0], [3.0], [1.0]], [[5.0], [6.0], [7.0], [8.0]]]),
                  torch.tensor([[2, 0, 2, 2], [0, 0, 0, 0]]))
    seen.add(torch.tensor([[4.0], [9.0]]), torch.tensor([0, 3]))
    assert seen.rows_per_action == [4, 0, 2, 1]
    grouped = seen.by_action[..., 0]  # [B, A', C]
    assert grouped.shape[:2] == (2, 4)
    assert grouped[0, 0, :2].tolist() == [2.0, 4.0] and grouped[0, 2, :2].tolist() == [1.0, 3.0]
    assert grouped[1, 0, :4].tolist() == [5.0, 6.0, 7.0, 8.0] and grouped[1, 3, :1].tolist() == [9.0]
    used = torch.tensor([[2, 0, 2, 0], [4, 0, 0, 1]])
    unused = torch.arange(grouped.shape[2])[None, None] >= used[..., None]
    assert torch.isinf(grouped[unused]).all() and torch.isfinite(grouped[~unused]).all()
    # rows grow past the first allocation, and a negative action is refused with nothing recorded
    for value in range(20):
        seen.add(torch.full((2, 1), 100.0 + value), torch.ones(2, dtype=torch.int64))
    assert seen.rows_per_action[1] == 20
    assert seen.by_action[:, 1, :20, 0].tolist() == [[100.0 + v for v in range(20)]] * 2
    with pytest.raises(ValueError, match="actions must be >= 0, got -1"):
        seen.add(torch.zeros(2, 1), torch.tensor([0, -1]))
    assert seen.counts().tolist() == [24, 25]
    bounded = SeenStateActions(1, 1, capacity=4, num_actions=3)
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 3\), got 7"):
        bounded.add(torch.zeros(1, 1), torch.tensor([7]))
    assert bounded.counts().tolist() == [0] and bounded.add(torch.zeros(1, 1), torch.tensor([2])).all()


@pytest.mark.parametrize("rule, expected", [("stay", [1.0, 0.5]), ("clamp", [2.0, 1.5])])
def test_an_imagined_state_outside_the_ranges_stays_or_is_clamped(rule, expected):
    """One experience (0, 0) -> (2, 1): the trees predict the changes (+2, +1) everywhere, which
    from (1, 0.5) overshoots feature 0's range [0, 2] only: "stay" keeps the current state whole
    (the authors' planner), "clamp" clips feature 0 and keeps feature 1's move."""
    low, high = torch.tensor([0.0, 0.0]), torch.tensor([2.0, 2.0])
    model = FactoredForestModel(FactoredModelConfig(max_experiences=4), 1, 2, 1, low, high, seeds=0)
    model.add(torch.tensor([[0.0, 0.0]]), torch.tensor([0]), torch.tensor([[2.0, 1.0]]))
    model.fit()
    simulator = LearnedModelSimulator(model, None, RewardWeights(0.0, 0.0, 1.0), low, high, out_of_range=rule)
    queries = torch.tensor([[[1.0, 0.5], [0.0, 0.5]]])  # the second stays in range: it moves either way
    next_states, _, _ = simulator.step(queries, torch.zeros(1, 2, dtype=torch.int64), torch.Generator().manual_seed(0))
    assert next_states[0, 0].tolist() == expected
    assert next_states[0, 1].tolist() == [2.0, 1.5]


def test_an_unknown_out_of_range_rule_is_refused(world):
    with pytest.raises(ValueError, match="planner out_of_range must be one of stay, clamp, got 'wrap'"):
        PlannerConfig(out_of_range="wrap")
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(max_experiences=4), 1, 17, 6, spec.feature_low, spec.feature_high,
                                seeds=0)
    with pytest.raises(ValueError, match="out_of_range must be one of stay, clamp, got 'wrap'"):
        LearnedModelSimulator(model, None, RewardWeights(0.0, 0.0, 1.0), spec.feature_low, spec.feature_high,
                              out_of_range="wrap")


def test_the_literal_reward_range_counts_the_models_trees(world):
    """Under "literal", D sums KL over the m (m - 1) ordered tree pairs of F features, each at most
    log 100; delta is an L1 distance over the ranges plus the action term 2."""
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(num_trees=4, max_experiences=4), 1, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=0)
    simulator = LearnedModelSimulator(model, SeenStateActions(1, 17, 4), RewardWeights(1.0, 2.0, 0.0),
                                      spec.feature_low, spec.feature_high, reward_scale="literal")
    assert model.num_trees == 4
    novelty_max = float(spec.feature_high.sum() - spec.feature_low.sum()) + 2.0
    assert simulator.reward_range == pytest.approx(17 * 4 * 3 * math.log(100.0) + 2.0 * novelty_max)
