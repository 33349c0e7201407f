"""The intrinsic rewards against hand computations (paper eqs. 3 and 5)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vanir_torch.model.chain import ChainLevel
from vanir_torch.rewards import (
    RewardWeights,
    chain_variance_reward,
    novelty_reward,
    planning_reward,
    variance_reward,
)
from vanir_torch.seen import SeenStateActions, pairs_by_action


def _one_query(tree_probs):
    """[m, K] tree distributions of one feature -> [B=1, S=1, F=1, m, K] plus an all-true mask."""
    probs = torch.tensor(tree_probs, dtype=torch.float32)[None, None, None]
    return probs, torch.ones(1, 1, probs.shape[-1], dtype=torch.bool)


def test_variance_is_zero_when_trees_agree_even_on_a_stochastic_distribution():
    probs, mask = _one_query([[0.3, 0.7], [0.3, 0.7], [0.3, 0.7]])
    assert variance_reward(probs, mask, scale="literal").item() == pytest.approx(0.0, abs=1e-7)
    assert variance_reward(probs, mask).item() == pytest.approx(0.0, abs=1e-7)


def test_variance_matches_a_hand_computation_for_two_trees_and_two_classes():
    probs, mask = _one_query([[0.2, 0.8], [0.6, 0.4]])
    p, q = (0.2, 0.8), (0.6, 0.4)
    kl_pq = sum(a * math.log(a / b) for a, b in zip(p, q, strict=True))
    kl_qp = sum(b * math.log(b / a) for a, b in zip(p, q, strict=True))
    literal = variance_reward(probs, mask, scale="literal").item()
    assert literal == pytest.approx(kl_pq + kl_qp, rel=1e-5)
    scaled = variance_reward(probs, mask).item()
    assert scaled == pytest.approx((kl_pq + kl_qp) / 2 / math.log(100.0), rel=1e-5)


def test_variance_of_three_trees_and_two_features_sums_or_averages_the_ordered_pairs():
    """m = 3 trees, F = 2 features: "literal" sums KL over the 6 ordered pairs and both features;
    the default divides each feature's sum by m(m-1) log 100 and averages the features."""
    features = [[[0.2, 0.8], [0.6, 0.4], [0.5, 0.5]], [[0.9, 0.1], [0.9, 0.1], [0.3, 0.7]]]
    probs = torch.tensor(features)[None, None]  # [B=1, S=1, F=2, m=3, K=2]
    mask = torch.ones(1, 2, 2, dtype=torch.bool)

    def kl(p, q):
        return sum(a * math.log(a / b) for a, b in zip(p, q, strict=True))

    pair_sums = [
        sum(kl(p, q) for i, p in enumerate(trees) for j, q in enumerate(trees) if i != j) for trees in features
    ]
    assert variance_reward(probs, mask, scale="literal").item() == pytest.approx(sum(pair_sums), rel=1e-5)
    expected = sum(pair_sum / (3 * 2 * math.log(100.0)) for pair_sum in pair_sums) / 2
    assert variance_reward(probs, mask).item() == pytest.approx(expected, rel=1e-5)


def test_variance_floors_zero_probabilities_instead_of_returning_inf():
    probs, mask = _one_query([[1.0, 0.0], [0.0, 1.0]])
    value = variance_reward(probs, mask, scale="literal").item()
    # each direction: 1 * log(1 / 0.01), the other tree's 0 taken as 0.01 (the authors' rule)
    assert math.isfinite(value) and value == pytest.approx(2 * math.log(100.0), rel=1e-5)
    # the scaled version of total disagreement is 1
    assert variance_reward(probs, mask).item() == pytest.approx(1.0, rel=1e-5)


def test_variance_floors_only_zeros_and_does_not_renormalise():
    """The authors' rule: KL(P || Q) sums over P's classes, a Q of 0 counts as 0.01; a probability
    below the floor (0.005) is used as it is. Three trees give every case of a pair."""
    trees = [(0.5, 0.5, 0.0), (1.0, 0.0, 0.0), (0.995, 0.005, 0.0)]
    probs, mask = _one_query([list(tree) for tree in trees])

    def kl(p, q):
        return sum(a * math.log(a / (b if b > 0 else 0.01)) for a, b in zip(p, q, strict=True) if a > 0)

    pair_sum = sum(kl(p, q) for i, p in enumerate(trees) for j, q in enumerate(trees) if i != j)
    assert variance_reward(probs, mask, scale="literal").item() == pytest.approx(pair_sum, rel=1e-5)
    assert variance_reward(probs, mask).item() == pytest.approx(pair_sum / (6 * math.log(100.0)), rel=1e-5)
    # Tree 3 from tree 2 by the rule alone is below 0 (0.005 log(0.005 / 0.01) outweighs the rest);
    # a total below 0 counts as 0.
    assert kl(trees[2], trees[1]) + kl(trees[1], trees[2]) < 0
    two_trees, two_mask = _one_query([list(trees[1]), list(trees[2])])
    assert variance_reward(two_trees, two_mask, scale="literal").item() == 0.0


def test_variance_can_exceed_its_nominal_range_below_the_floor():
    """A positive probability below the floor is not raised (as in the authors' code): a certain
    prediction against 0.005 costs log 200, so the default scale goes above 1."""
    probs, mask = _one_query([[1.0, 0.0], [0.005, 0.995]])
    expected = math.log(1 / 0.005) + 0.005 * math.log(0.005) + 0.995 * math.log(0.995 / 0.01)
    assert variance_reward(probs, mask, scale="literal").item() == pytest.approx(expected, rel=1e-5)
    assert variance_reward(probs, mask).item() == pytest.approx(expected / (2 * math.log(100.0)), rel=1e-5)
    assert variance_reward(probs, mask).item() > 1.05


def test_variance_ignores_padding_classes():
    probs, _ = _one_query([[0.2, 0.8, 0.3], [0.6, 0.4, 0.0]])  # mass on the padding class is ignored
    mask = torch.tensor([[[True, True, False]]])
    unpadded, unpadded_mask = _one_query([[0.2, 0.8], [0.6, 0.4]])
    assert variance_reward(probs, mask).item() == pytest.approx(variance_reward(unpadded, unpadded_mask).item())


@settings(max_examples=40, deadline=None)
@given(
    trees=st.integers(2, 5),
    classes=st.integers(2, 6),
    features=st.integers(1, 4),
    seed=st.integers(0, 10_000),
)
def test_variance_is_non_negative_and_zero_iff_identical(trees, classes, features, seed):
    generator = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 3, features, trees, classes, generator=generator)
    probs = logits.softmax(-1)
    mask = torch.ones(2, features, classes, dtype=torch.bool)
    # Trees with different (random) distributions disagree: strictly positive in both scales (two
    # random trees can be close: 3.7e-7 at trees=2, classes=2, seed=915).
    assert (variance_reward(probs, mask, scale="literal") > 0).all()
    assert (variance_reward(probs, mask) > 0).all()
    # the default's scale: at most 1 (a certain prediction against a tree that gives it no mass)
    # while every positive probability is >= 0.01; these softmax draws can go below it, but their
    # KLs stay far below log 100
    assert (variance_reward(probs, mask) <= 1.0).all()
    identical = probs[:, :, :, :1].expand_as(probs)
    assert variance_reward(identical, mask, scale="literal").abs().max().item() < 1e-5
    assert variance_reward(identical, mask).abs().max().item() < 1e-5


def test_variance_of_repeated_rows_equals_each_row_alone():
    """Distinct (tree distributions, class mask) rows are computed once: the values must be those of
    every row computed on its own, for repeated and unique rows, and rows that differ only in mask."""
    generator = torch.Generator().manual_seed(3)
    pool = torch.randn(4, 5, 3, generator=generator).softmax(-1)  # 4 distinct [m=5, K=3] rows
    picks = torch.randint(0, 4, (2, 6, 2), generator=generator)  # [B=2, S=6, F=2]
    probs = pool[picks]
    mask = torch.tensor([[[True, True, True], [True, True, False]], [[True, True, True], [True, True, True]]])
    probs[:, :, 1, :, 2] = 0.0  # feature 1's class 2 is padding in trial 0 (and has no mass anywhere)
    for scale in ("literal", "texplore_code"):
        batched = variance_reward(probs, mask, scale=scale)
        for b in range(2):
            for q in range(6):
                alone = variance_reward(probs[b : b + 1, q : q + 1], mask[b : b + 1], scale=scale)
                assert torch.equal(batched[b, q], alone[0, 0]), (scale, b, q)
        assert variance_reward(probs[:, :0], mask, scale=scale).shape == (2, 0)  # no queries
        # Keys whose equal values mark equal rows (as a model's leaf ids do) give the same values:
        # (trial, pool row, feature) determines the row and its mask.
        keys = (picks * 2 + torch.tensor([0, 1])) * 2 + torch.tensor([0, 1])[:, None, None]
        assert torch.equal(variance_reward(probs, mask, scale=scale, row_keys=keys), batched)
        assert variance_reward(probs[:, :0], mask, scale=scale, row_keys=keys[:, :0]).shape == (2, 0)
        # The rows are grouped by the keys, not by value: one key for all gives every query the first's terms.
        one_key = variance_reward(probs, mask, scale=scale, row_keys=torch.zeros_like(keys))
        assert torch.equal(one_key, torch.full_like(one_key, one_key[0, 0].item()))
        assert not torch.equal(one_key, batched)
        with pytest.raises(ValueError, match="row_keys"):
            variance_reward(probs, mask, scale=scale, row_keys=keys.transpose(1, 2))


def brute_force_novelty(query_states, query_actions, seen_states, seen_actions, feature_range, scale):
    """delta(s, a) [B, S] by the definition, pair by pair in float64 (seen_states [B][N_b][F] lists)."""
    batch, queries, features = query_states.shape
    range_safe = [r if r > 0 else 1.0 for r in feature_range.tolist()]
    largest = 1.0 if scale == "texplore_code" else float(feature_range.sum()) + 2.0
    out = torch.full((batch, queries), largest, dtype=torch.float64)
    for b in range(batch):
        for q in range(queries):
            point, action = query_states[b, q].tolist(), int(query_actions[b, q])
            for seen, seen_action in zip(seen_states[b], seen_actions[b], strict=True):
                if scale == "texplore_code":
                    if seen_action != action:
                        continue
                    distance = sum(abs(x - y) / r for x, y, r in zip(point, seen, range_safe, strict=True)) / features
                else:
                    distance = sum(abs(x - y) for x, y in zip(point, seen, strict=True)) + 2.0 * (seen_action != action)
                out[b, q] = min(out[b, q], distance)
    return out


def _novelty(query_states, query_actions, seen_states, seen_actions, scale, feature_range=(4.0, 2.0)):
    seen = SeenStateActions(1, 2, capacity=8)
    seen.add_many(torch.tensor([seen_states], dtype=torch.float32), torch.tensor([seen_actions]))
    return novelty_reward(torch.tensor([query_states], dtype=torch.float32), torch.tensor([query_actions]),
                          seen.by_action, seen.rows_per_action, torch.tensor(feature_range), scale)[0]


def test_novelty_is_zero_for_a_seen_pair():
    seen = [[1.0, 0.0], [3.0, 2.0]]
    for scale in ("literal", "texplore_code"):
        assert _novelty([[3.0, 2.0]], [1], seen, [2, 1], scale).tolist() == [0.0]


def test_novelty_literal_matches_a_hand_computation():
    # query (2, 1) with action 0; seen (1, 0) a0 -> |1|+|1| = 2; seen (2, 1) a2 -> 0 + one-hot 2 = 2;
    # seen (4, 2) a0 -> 2 + 1 = 3. Nearest: 2.
    value = _novelty([[2.0, 1.0]], [0], [[1.0, 0.0], [2.0, 1.0], [4.0, 2.0]], [0, 2, 0], "literal")
    assert value.tolist() == [2.0]
    # another action's pair only: 2 farther than the states' distance
    assert _novelty([[2.0, 1.0]], [1], [[1.0, 1.0]], [0], "literal").tolist() == [3.0]


def test_novelty_scaled_uses_same_action_pairs_and_feature_ranges():
    # same-action seen pairs only: (1, 0) -> (1/4 + 1/2) / 2 = 0.375; (4, 2) -> (2/4 + 1/2) / 2 = 0.5
    value = _novelty([[2.0, 1.0]], [0], [[1.0, 0.0], [2.0, 1.0], [4.0, 2.0]], [0, 2, 0], "texplore_code")
    assert value.tolist() == [pytest.approx(0.375)]
    # an action never taken is as novel as can be
    assert _novelty([[2.0, 1.0]], [1], [[1.0, 0.0]], [0], "texplore_code").tolist() == [1.0]


def test_with_nothing_seen_novelty_is_the_largest_distance_of_its_scale():
    seen = SeenStateActions(1, 2, capacity=4)
    queries, actions, feature_range = torch.zeros(1, 3, 2), torch.tensor([[0, 1, 2]]), torch.tensor([4.0, 2.0])
    for scale, largest in (("texplore_code", 1.0), ("literal", 8.0)):
        value = novelty_reward(queries, actions, seen.by_action, seen.rows_per_action, feature_range, scale)
        assert value.tolist() == [[largest] * 3]


@settings(max_examples=40, deadline=None)
@given(
    trials=st.integers(1, 3), features=st.integers(1, 4), num_actions=st.integers(1, 4),
    batches=st.lists(st.integers(0, 12), min_size=1, max_size=3), queries=st.integers(0, 15),
    scale=st.sampled_from(["texplore_code", "literal"]), seed=st.integers(0, 2**31 - 1),
)
def test_novelty_is_the_distance_to_the_nearest_seen_pair_by_its_definition(
    trials, features, num_actions, batches, queries, scale, seed
):
    """The action-grouped search (the planner's) against the definition, pair by pair, on a seen
    set filled in several calls with repeats; queries also take actions never seen, and states
    off the feature ranges."""
    generator = torch.Generator().manual_seed(seed)
    feature_range = torch.randint(0, 4, (features,), generator=generator).float()  # 0: a constant feature
    seen = SeenStateActions(trials, features, capacity=sum(batches) + 1)
    every_state, every_action = [[] for _ in range(trials)], [[] for _ in range(trials)]
    for size in batches:
        states = torch.randint(0, 4, (trials, size, features), generator=generator).float()
        actions = torch.randint(0, num_actions, (trials, size), generator=generator)
        seen.add_many(states, actions)
        for b in range(trials):
            every_state[b] += states[b].tolist()
            every_action[b] += actions[b].tolist()
    query_states = torch.randint(-1, 6, (trials, queries, features), generator=generator).float()
    query_actions = torch.randint(0, num_actions + 1, (trials, queries), generator=generator)
    value = novelty_reward(query_states, query_actions, seen.by_action, seen.rows_per_action, feature_range, scale)
    expected = brute_force_novelty(query_states, query_actions, every_state, every_action, feature_range, scale)
    assert torch.allclose(value.double(), expected, atol=1e-5)
    if scale == "texplore_code":
        assert bool(((value >= 0) & (value <= 1)).all())


def test_one_pair_per_trial_in_the_grouped_layout_is_a_seen_set_of_that_pair_bit_for_bit():
    """The prediction cache's update (`pairs_by_action`) and a seen set holding only that pair."""
    generator = torch.Generator().manual_seed(4)
    states, actions = torch.randint(0, 5, (3, 4), generator=generator).float(), torch.tensor([0, 2, 2])
    queries = torch.randint(0, 5, (3, 9, 4), generator=generator).float()
    query_actions = torch.randint(0, 3, (3, 9), generator=generator)
    seen = SeenStateActions(3, 4, capacity=2)
    seen.add(states, actions)
    grouped, rows = pairs_by_action(states, actions, num_actions=3)
    feature_range = torch.full((4,), 4.0)
    for scale in ("texplore_code", "literal"):
        expected = novelty_reward(queries, query_actions, seen.by_action, seen.rows_per_action, feature_range, scale)
        assert torch.equal(novelty_reward(queries, query_actions, grouped, rows, feature_range, scale), expected)


def test_planning_reward_combines_the_terms_and_rejects_negative_weights():
    weights = RewardWeights(variance=2.0, novelty=3.0, external=5.0)  # distinct, so a swap shows
    total = planning_reward(weights, torch.tensor([0.5]), torch.tensor([0.25]), torch.tensor([0.125]))
    assert total.tolist() == [pytest.approx(2.0 * 0.5 + 3.0 * 0.25 + 5.0 * 0.125)]
    with pytest.raises(ValueError, match="novelty"):
        RewardWeights(novelty=-1.0)
    with pytest.raises(ValueError, match="reward scale"):
        variance_reward(*_one_query([[0.5, 0.5], [0.5, 0.5]]), scale="paper")


def test_novelty_takes_any_float_type_and_calls_a_negative_action_unseen():
    seen = SeenStateActions(1, 2, capacity=4)
    seen.add_many(torch.tensor([[[1.0, 0.0], [4.0, 2.0]]]), torch.tensor([[0, 1]]))
    queries = torch.tensor([[[2.0, 1.0], [2.0, 1.0], [2.0, 1.0]]], dtype=torch.float64)
    feature_range = torch.tensor([4.0, 2.0], dtype=torch.float64)
    value = novelty_reward(queries, torch.tensor([[0, -1, 1]]), seen.by_action.double(), seen.rows_per_action,
                           feature_range)
    assert value.dtype == torch.float64
    # action 0: (1/4 + 1/2) / 2; no action -1 was seen; action 1: (2/4 + 1/2) / 2
    assert value.tolist() == [[0.375, 1.0, 0.5]]


def _random_chain(num_queries: int, num_features: int, generator: torch.Generator) -> list[ChainLevel]:
    """One chain level per feature, 1-3 prefixes per query, trees' distributions with zeros."""
    levels = []
    for feature in range(num_features):
        prefixes = torch.randint(1, 4, (num_queries,), generator=generator)
        query = torch.repeat_interleave(torch.arange(num_queries), prefixes)
        probs = torch.rand(query.numel(), 5, 6, generator=generator)
        probs = torch.where(probs < 0.3, 0.0, probs)
        probs = probs / probs.sum(dim=-1, keepdim=True).clamp_min(1e-9)
        levels.append(ChainLevel(feature, query, torch.rand(query.numel(), generator=generator), probs))
    return levels


@pytest.mark.parametrize("scale", ["texplore_code", "literal"])
def test_a_chains_variance_reward_of_a_query_does_not_depend_on_the_queries_asked_with_it(scale):
    """The prediction cache asks the model only about its new pairs, so a query's D must be the
    same bits in a batch of any size: here the first q of 300 queries alone, against all 300."""
    generator = torch.Generator().manual_seed(0)
    for _ in range(5):
        levels = _random_chain(300, 17, generator)
        class_mask = torch.rand(300, 17, 6, generator=generator) < 0.8
        first = int(torch.randint(1, 300, (1,), generator=generator))
        kept = [level.query < first for level in levels]
        alone = [ChainLevel(level.feature, level.query[keep], level.prefix_probs[keep], level.tree_probs[keep])
                 for level, keep in zip(levels, kept, strict=True)]
        everything = chain_variance_reward(levels, class_mask, scale=scale)
        assert torch.equal(chain_variance_reward(alone, class_mask[:first], scale=scale), everything[:first])
