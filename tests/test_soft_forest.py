"""Tests of the soft forest: the hard trees exactly at temperature 0, exact soft routing on
hand-made trees, a dense reference for the pruned walk, distributions, refits, independence of
groups, and accuracy on Light World transitions."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vanir_torch.model.hard import HardForest, HardForestConfig
from vanir_torch.model.soft import SoftForest, SoftForestConfig, _soften

GROWTHS = {"paper": HardForestConfig(), "texplore_code": HardForestConfig.texplore_code()}


def sigmoid(z: float) -> float:
    return 1 / (1 + math.exp(-z))


def lightworld_transitions(num_train: int, num_test: int, seed: int):
    """Random-agent transitions of Light World (uniform valid states, uniform actions).

    Returns inputs [n, 23] (state, one-hot action) and change-class targets [17, n] to train on;
    the held-out inputs [T, 23], their modal changes' classes [17, T] (the change of each query's
    most likely outcome), likely_effect [T, 17] (that outcome has probability >= 0.5 and changes
    the feature: a model that predicts "no change" is wrong on every one), the class of change 0
    per feature [17] and class_mask [17, K]; n = num_train, T = num_test.
    """
    from envs.lightworld import LightWorld
    from vanir_torch.model.base import round_to_grid

    env = LightWorld(preset="paper")
    generator = torch.Generator().manual_seed(seed)
    states = env.sample_valid_states(num_train + num_test, generator)
    actions = torch.randint(0, 6, (num_train + num_test,), generator=generator)
    next_states, _ = env.step(states, actions, generator)
    inputs = torch.cat([states, torch.nn.functional.one_hot(actions, 6).float()], dim=1)
    train_changes = round_to_grid(next_states[:num_train] - states[:num_train])  # [N, 17]
    outcomes, probs, outcome_mask = env.transition_distribution(states[num_train:], actions[num_train:])
    query = torch.arange(num_test)
    modal = probs.masked_fill(~outcome_mask, -1.0).argmax(dim=1)  # [T]
    modal_changes = round_to_grid(outcomes[query, modal] - states[num_train:])  # [T, 17]
    likely_effect = (probs[query, modal] >= 0.5)[:, None] & (modal_changes != 0)
    # The vocabulary of feature i: every change value seen in training or as a modal change.
    all_changes = torch.cat([train_changes, modal_changes], dim=0).T  # [17, N + T]
    vocabularies = [torch.unique(row, return_inverse=True) for row in all_changes]
    num_classes = max(len(values) for values, _ in vocabularies)
    class_mask = torch.stack([torch.arange(num_classes) < len(values) for values, _ in vocabularies])
    classes = torch.stack([index for _, index in vocabularies])  # [17, N + T]
    no_change = torch.stack([(values == 0).nonzero()[0, 0] for values, _ in vocabularies])  # [17]
    return (inputs[:num_train], classes[:, :num_train], inputs[num_train:], classes[:, num_train:], likely_effect,
            no_change, class_mask)


@pytest.fixture(scope="module")
def lightworld():
    """400 training and 500 held-out Light World transitions (seed 0), with bags for 5 trees."""
    data = lightworld_transitions(400, 500, 0)
    num_features = data[1].shape[0]
    bags = torch.rand(num_features, 5, 400, generator=torch.Generator().manual_seed(1)) < 0.55
    return data, bags


def fitted(forest, lightworld):
    (inputs, targets, _, _, _, _, class_mask), bags = lightworld
    num_features = targets.shape[0]
    forest.fit(inputs.expand(num_features, -1, -1), targets, bags, class_mask, torch.arange(num_features))
    return forest


def one_split_forest(temperature: float, tests: str = "threshold", min_path_probability: float = 1e-4,
                     values: tuple[float, ...] = (0, 1, 2, 3, 4, 5), at: float = 2.0, bag_without: float | None = None):
    """One tree over one input taking `values` (10 experiences each): class 1 exactly where x <= at
    (threshold tests) or x == at (equality tests, gain ratio): a single split, at v = at.
    bag_without: a value whose experiences the tree's bag leaves out."""
    inputs = torch.tensor(values, dtype=torch.float32).repeat(10)
    targets = (inputs <= at) if tests == "threshold" else (inputs == at)
    bag = torch.ones(inputs.numel(), dtype=torch.bool) if bag_without is None else inputs != bag_without
    growth = HardForestConfig(split_dropout=0.0, candidate_tests="threshold" if tests == "threshold"
                              else "threshold_and_equality", criterion="gain_ratio")
    forest = SoftForest(SoftForestConfig(temperature, min_path_probability), num_trees=1, growth=growth)
    forest.fit(inputs.view(1, -1, 1), targets.long().view(1, -1), bag.view(1, 1, -1),
               torch.ones(1, 2, dtype=torch.bool), torch.tensor([0]))
    assert int((forest.hard.trees.split_input >= 0).sum()) == 1 and float(forest.hard.trees.threshold[0, 0, 0]) == at
    return forest


def test_temperature_zero_is_the_hard_forest_bit_for_bit_through_refits(lightworld):
    """Every prediction path, both presets' trees (equality tests too), after a first fit and after
    an appended, partly regrown refit."""
    (inputs, targets, held_out, _, _, _, class_mask), bags = lightworld
    num_features = targets.shape[0]
    queries = torch.cat([held_out, held_out + 0.5])  # values the trees never saw too
    for growth in GROWTHS.values():
        hard, soft = HardForest(growth), SoftForest(SoftForestConfig(temperature=0.0), growth=growth)
        half = torch.rand(num_features, 5, generator=torch.Generator().manual_seed(2)) < 0.5
        for first, refit, regrow in ((300, None, None), (400, torch.arange(num_features) % 3 == 0, half)):
            for forest in (hard, soft):
                forest.fit(inputs[:first].expand(num_features, -1, -1), targets[:, :first], bags[..., :first],
                           class_mask, torch.arange(num_features), refit=refit, regrow=regrow,
                           appended=refit is not None)
            assert torch.equal(soft.predict(queries.expand(num_features, -1, -1)),
                               hard.predict(queries.expand(num_features, -1, -1)))
            groups = torch.arange(queries.shape[0]) % num_features
            assert torch.equal(soft.predict_in_groups(queries, groups), hard.predict_in_groups(queries, groups))
            trial_of_query = torch.zeros(queries.shape[0], dtype=torch.int64)
            rows = torch.zeros(num_features, dtype=torch.int64)
            assert torch.equal(soft.predict_pairs_with_keys(queries, trial_of_query, rows)[0],
                               hard.predict_pairs_with_keys(queries, trial_of_query, rows)[0])


@pytest.mark.parametrize("temperature", [0.1, 0.25])
def test_a_threshold_split_routes_by_the_sigmoid_halfway_between_its_values(temperature):
    forest = one_split_forest(temperature, min_path_probability=1e-12)
    queries = torch.tensor([[[0.0], [2.0], [2.5], [3.0], [2.25], [-7.0]]])
    p_class_one = forest.predict(queries)[0, 0, :, 1]
    # Left (x <= 2) leaf: class 1 only; right leaf: class 0 only. Boundary at 2.5, width T * 1.
    expected = [sigmoid((2.5 - x) / temperature) for x in (0.0, 2.0, 2.5, 3.0, 2.25, -7.0)]
    torch.testing.assert_close(p_class_one, torch.tensor(expected), atol=1e-6, rtol=1e-5)


def test_an_equality_split_routes_by_two_sigmoids():
    temperature = 0.2
    forest = one_split_forest(temperature, tests="equality", min_path_probability=1e-12)
    assert bool(forest.hard.trees.is_equality[0, 0, 0])
    queries = torch.tensor([[[2.0], [1.0], [2.4], [1.7], [3.0]]])
    p_class_one = forest.predict(queries)[0, 0, :, 1]
    expected = [sigmoid((x - 1.5) / temperature) * sigmoid((2.5 - x) / temperature) for x in (2.0, 1.0, 2.4, 1.7, 3.0)]
    torch.testing.assert_close(p_class_one, torch.tensor(expected), atol=1e-6, rtol=1e-5)


def test_a_gap_is_measured_in_the_trees_own_bag():
    """Without the experiences at x = 3 in its bag, the tree's next value above 2 is 4: the
    boundary moves to 3 and the width doubles."""
    temperature = 0.1
    forest = one_split_forest(temperature, min_path_probability=1e-12, bag_without=3.0)
    queries = torch.tensor([[[2.0], [2.5], [3.0], [4.0]]])
    expected = [sigmoid((3.0 - x) / (2 * temperature)) for x in (2.0, 2.5, 3.0, 4.0)]
    torch.testing.assert_close(forest.predict(queries)[0, 0, :, 1], torch.tensor(expected), atol=1e-6, rtol=1e-5)


def test_an_equality_splits_bounds_sit_halfway_to_its_neighbours():
    """x == 2 among the values 0, 1, 2, 4, 5: a gap of 1 below and 2 above."""
    temperature = 0.2
    forest = one_split_forest(temperature, tests="equality", min_path_probability=1e-12, values=(0, 1, 2, 4, 5))
    assert bool(forest.hard.trees.is_equality[0, 0, 0])
    assert (float(forest.tests.lower[0, 0, 0]), float(forest.tests.upper[0, 0, 0])) == (1.5, 3.0)
    queries = torch.tensor([[[2.0], [1.5], [3.0], [2.5], [1.0]]])
    expected = [sigmoid((x - 1.5) / temperature) * sigmoid((3.0 - x) / (2 * temperature))
                for x in queries.view(-1).tolist()]
    torch.testing.assert_close(forest.predict(queries)[0, 0, :, 1], torch.tensor(expected), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("value, lower, upper", [(5.0, 4.5, 5.5), (0.0, -0.5, 0.5)])
def test_an_equality_split_at_the_edge_of_its_bag_borrows_the_other_sides_gap(value, lower, upper):
    """Split dropout can leave a node only "x == v" at its bag's largest or smallest value."""
    forest = one_split_forest(0.2, tests="equality", values=(0, 1, 2, 3, 4, 5))
    trees = forest.hard.trees
    trees.threshold[0, 0, 0] = value
    inputs = torch.arange(6.0).repeat(10).view(1, -1, 1)
    _soften(forest.tests, trees, torch.ones(1, 1, dtype=torch.bool), inputs, torch.zeros(1, dtype=torch.int64),
            torch.ones(1, 1, 60, dtype=torch.bool), 0.2)
    assert (float(forest.tests.lower[0, 0, 0]), float(forest.tests.upper[0, 0, 0])) == (lower, upper)
    torch.testing.assert_close(forest.tests.lower_width[0, 0, 0], torch.tensor(0.2))
    torch.testing.assert_close(forest.tests.upper_width[0, 0, 0], torch.tensor(0.2))


def test_a_walker_always_keeps_its_heavier_branch():
    """A query on both boundaries of a depth-2 tree (class = 2 [x0 > 2] + [x1 > 2]): with
    min_path_probability 0.49 both root branches (0.5) go on, and their branches (0.25) would all be
    dropped; each walker keeps its heavier (at a tie, the left) one: two leaves at 1/2 each."""
    grid = torch.cartesian_prod(torch.arange(6.0), torch.arange(6.0)).repeat(4, 1)
    classes = 2 * (grid[:, 0] > 2).long() + (grid[:, 1] > 2).long()
    forest = SoftForest(SoftForestConfig(0.1, 0.49), num_trees=1, growth=HardForestConfig(split_dropout=0.0))
    forest.fit(grid[None], classes[None], torch.ones(1, 1, grid.shape[0], dtype=torch.bool),
               torch.ones(1, 4, dtype=torch.bool), torch.tensor([0]))
    assert forest.hard.trees.depth == 2
    probs = forest.predict(torch.tensor([[[2.5, 2.5]]]))[0, 0, 0]
    assert sorted(probs.tolist()) == [0.0, 0.0, 0.5, 0.5]


def test_infinite_queries_go_where_the_hard_tests_send_them():
    forest = one_split_forest(0.1)
    probs = forest.predict(torch.tensor([[[-math.inf], [math.inf]]]))[0, 0, :, 1]
    assert probs.tolist() == [1.0, 0.0]
    equality = one_split_forest(0.1, tests="equality")
    assert equality.predict(torch.tensor([[[-math.inf], [math.inf]]]))[0, 0, :, 1].tolist() == [0.0, 0.0]


def dense_reference(forest: SoftForest, queries: torch.Tensor) -> torch.Tensor:
    """The first G groups' trees' unpruned soft predictions [G, m, Q, K] for queries [G, Q, D], by
    recursion over their nodes (a test's P(left | x) as the module docstring defines it), in float64."""
    trees, tests = forest.hard.trees, forest.tests
    groups, trees_per_group = queries.shape[0], forest.num_trees
    out = torch.zeros(groups, trees_per_group, queries.shape[1], trees.distribution.shape[3], dtype=torch.float64)

    def visit(g: int, t: int, q: int, node: int, weight: float) -> None:
        split = int(trees.split_input[g, t, node])
        if split < 0:
            out[g, t, q] += weight * trees.distribution[g, t, node].double()
            return
        x = float(queries[g, q, split])
        lower, lower_width, upper, upper_width = (float(getattr(tests, name)[g, t, node])
                                                  for name in ("lower", "lower_width", "upper", "upper_width"))
        left = (1.0 if lower == -math.inf else sigmoid((x - lower) / lower_width)) * sigmoid((upper - x) / upper_width)
        visit(g, t, q, int(trees.left[g, t, node]), weight * left)
        visit(g, t, q, int(trees.right[g, t, node]), weight * (1 - left))

    for g in range(groups):
        for t in range(trees_per_group):
            for q in range(queries.shape[1]):
                visit(g, t, q, 0, 1.0)
    return out


@pytest.mark.parametrize("preset", list(GROWTHS))
def test_the_pruned_walk_is_the_dense_mixture_within_its_dropped_mass(lightworld, preset):
    """Unpruned (min_path_probability 1e-30) the walk equals the recursion; pruned at the default,
    each tree loses at most depth x min_path_probability before renormalising."""
    (inputs, _, held_out, _, _, _, _), _ = lightworld
    num_features = 17
    queries = (held_out[:12] + torch.rand(12, 23, generator=torch.Generator().manual_seed(3)) * 0.6)
    queries = queries.expand(num_features, -1, -1)
    unpruned = fitted(SoftForest(SoftForestConfig(0.3, 1e-30), growth=GROWTHS[preset]), lightworld)
    reference = dense_reference(unpruned, queries[:3])  # three features' forests keep the recursion short
    torch.testing.assert_close(unpruned.predict(queries)[:3].double(), reference, atol=1e-5, rtol=0)
    default = SoftForestConfig(0.3)
    pruned = fitted(SoftForest(default, growth=GROWTHS[preset]), lightworld)
    bound = 2 * (pruned.hard.trees.depth + 1) * default.min_path_probability
    difference = (pruned.predict(queries)[:3].double() - reference).abs().max()
    assert difference <= bound, f"{difference} > {bound}"


@settings(max_examples=20, deadline=None)
@given(
    num_groups=st.integers(1, 3),
    num_trees=st.integers(1, 3),
    num_samples=st.integers(0, 12),
    num_inputs=st.integers(1, 4),
    num_classes=st.integers(1, 4),
    temperature=st.sampled_from([0.0, 0.05, 0.5, 3.0]),
    seed=st.integers(0, 2**31),
)
def test_predictions_are_distributions_over_the_existing_classes(
    num_groups, num_trees, num_samples, num_inputs, num_classes, temperature, seed
):
    generator = torch.Generator().manual_seed(seed)
    class_mask = torch.rand(num_groups, num_classes, generator=generator) < 0.6
    class_mask[:, 0] = True  # every group has at least one class
    drawn = torch.multinomial(class_mask.float(), max(num_samples, 1), replacement=True, generator=generator)
    inputs = torch.randint(0, 4, (num_groups, num_samples, num_inputs), generator=generator).float()
    tree_mask = torch.rand(num_groups, num_trees, num_samples, generator=generator) < 0.5
    forest = SoftForest(SoftForestConfig(temperature), num_trees=num_trees)
    forest.fit(inputs, drawn[:, :num_samples], tree_mask, class_mask, torch.arange(num_groups))

    queries = 3 * torch.randn(num_groups, 5, num_inputs, generator=generator)  # also outside the range
    probs = forest.predict(queries)
    assert probs.shape == (num_groups, num_trees, 5, num_classes)
    assert torch.all(probs >= 0)
    torch.testing.assert_close(probs.sum(-1), torch.ones(num_groups, num_trees, 5))
    assert torch.all(probs.masked_select(~class_mask[:, None, None, :]) == 0)


def test_a_group_does_not_depend_on_the_groups_fitted_beside_it(lightworld):
    """Fitted beside the others or alone, a feature's soft forest predicts the same numbers (its
    gaps come from its own bags, not from values other groups bring)."""
    (inputs, targets, held_out, _, _, _, class_mask), bags = lightworld
    together = fitted(SoftForest(), lightworld)
    alone = SoftForest()
    alone.fit(inputs[None], targets[4:5], bags[4:5], class_mask[4:5], torch.tensor([4]))
    assert torch.equal(together.predict(held_out.expand(17, -1, -1))[4:5], alone.predict(held_out[None]))


def test_a_refit_softens_only_the_trees_it_regrows(lightworld):
    (inputs, targets, held_out, _, _, _, class_mask), bags = lightworld
    forest = SoftForest()
    forest.fit(inputs[:300].expand(17, -1, -1), targets[:, :300], bags[..., :300], class_mask, torch.arange(17))
    before = forest.predict(held_out.expand(17, -1, -1)).clone()
    refit = torch.arange(17) == 3
    forest.fit(inputs.expand(17, -1, -1), targets, bags, class_mask, torch.arange(17), refit=refit)
    after = forest.predict(held_out.expand(17, -1, -1))
    assert torch.equal(after[~refit], before[~refit])
    fresh = SoftForest()
    fresh.fit(inputs[None], targets[3:4], bags[3:4], class_mask[3:4], torch.tensor([3]))
    assert torch.equal(after[3:4], fresh.predict(held_out[None]))


def test_a_partial_regrowth_softens_the_regrown_trees_as_a_fresh_fit_and_keeps_the_others(lightworld):
    (inputs, targets, _, _, _, _, class_mask), bags = lightworld
    forest = SoftForest()
    forest.fit(inputs[:100].expand(17, -1, -1), targets[:, :100], bags[..., :100], class_mask, torch.arange(17))
    before = {name: getattr(forest.tests, name).clone() for name in ("lower", "upper", "upper_width")}
    refit = torch.arange(17) % 2 == 0
    regrow = torch.rand(17, 5, generator=torch.Generator().manual_seed(4)) < 0.5
    forest.fit(inputs.expand(17, -1, -1), targets, bags, class_mask, torch.arange(17), refit=refit, regrow=regrow,
               appended=True)
    fresh = fitted(SoftForest(), lightworld)
    assert forest.hard.trees.num_nodes > before["upper"].shape[2]  # the table was laid out anew
    regrown = refit[:, None] & regrow
    for name, old in before.items():
        now, new = getattr(forest.tests, name), getattr(fresh.tests, name)
        split, fresh_split = forest.hard.trees.split_input >= 0, fresh.hard.trees.split_input >= 0
        nodes = min(now.shape[2], new.shape[2])
        both = (split[..., :nodes] & regrown[..., None])
        assert torch.equal(split[..., :nodes][regrown], fresh_split[..., :nodes][regrown])
        assert torch.equal(now[..., :nodes][both], new[..., :nodes][both]), name
        kept = (split[..., : old.shape[2]] & ~regrown[..., None])
        assert torch.equal(now[..., : old.shape[2]][kept], old[kept]), name


def test_state_dict_round_trip_after_a_relayout_predicts_the_same(lightworld):
    (inputs, targets, held_out, _, _, _, class_mask), bags = lightworld
    forest = SoftForest(SoftForestConfig(0.2), growth=GROWTHS["texplore_code"])
    forest.fit(inputs[:100].expand(17, -1, -1), targets[:, :100], bags[..., :100], class_mask, torch.arange(17))
    forest.fit(inputs.expand(17, -1, -1), targets, bags, class_mask, torch.arange(17),
               refit=torch.arange(17) % 3 == 0, appended=True)
    loaded = SoftForest(SoftForestConfig(0.2), growth=GROWTHS["texplore_code"])
    loaded.load_state_dict(forest.state_dict())
    assert torch.equal(loaded.predict(held_out.expand(17, -1, -1)), forest.predict(held_out.expand(17, -1, -1)))


def test_pair_queries_are_asked_of_their_own_rows_groups(lightworld):
    """Two trials (rows) of 17 forests each: a query asked of its row's forests gets what `predict`
    gives it there; malformed rows are refused as by the hard forest."""
    (inputs, targets, held_out, _, _, _, class_mask), bags = lightworld
    rows = torch.arange(2).repeat_interleave(17)
    two_trials = torch.stack([inputs[:200], inputs[200:]])
    forest = SoftForest()
    forest.fit(two_trials, torch.cat([targets[:, :200], targets[:, 200:]]),
               torch.cat([bags[..., :200], bags[..., 200:]]), class_mask.repeat(2, 1), torch.arange(34), rows=rows)
    query_rows = torch.tensor([0, 0, 1, 1, 1])
    pairs, keys = forest.predict_pairs_with_keys(held_out[:5], query_rows, rows)
    dense = forest.predict(held_out[:5].expand(2, -1, -1), rows=rows)  # [34, m, 5, K]
    assert keys is None and pairs.shape == (5, 17, 5, dense.shape[-1])
    expected = dense.view(2, 17, 5, 5, -1).permute(0, 3, 1, 2, 4)[query_rows, torch.arange(5)]
    torch.testing.assert_close(pairs, expected, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="same number of groups in every row"):
        forest.predict_pairs_with_keys(held_out[:5], query_rows, torch.cat([torch.zeros(18), torch.ones(16)]).long())
    with pytest.raises(ValueError, match=r"query_rows must be nondecreasing row ids in \[0, 2\)"):
        forest.predict_pairs_with_keys(held_out[:5], torch.tensor([0, 0, 1, 1, 2]), rows)


def test_bad_config_and_calls_raise_one_clear_error():
    with pytest.raises(ValueError, match="temperature must be a finite number >= 0, got -0.1"):
        SoftForestConfig(temperature=-0.1)
    with pytest.raises(ValueError, match="temperature must be a finite number >= 0, got inf"):
        SoftForestConfig(temperature=math.inf)
    with pytest.raises(ValueError, match=r"min_path_probability must be in \(0, 0.5\), got 0.7"):
        SoftForestConfig(min_path_probability=0.7)
    with pytest.raises(ValueError, match="predict called before fit"):
        SoftForest().predict(torch.zeros(1, 2, 3))
    forest = one_split_forest(0.1)
    with pytest.raises(ValueError, match=r"inputs must be \[G=1, Q, D\]"):
        forest.predict(torch.zeros(2, 3, 1))
    with pytest.raises(ValueError, match=r"groups must be in \[0, 1\)"):
        forest.predict_in_groups(torch.zeros(2, 1), torch.tensor([0, 1]))


def test_lightworld_accuracy_stays_the_hard_forests(lightworld):
    """Measured (seed 0, N = 400, docs/soft_trees.md): the forest mean's argmax is the modal
    change on 0.830 of the 905 held-out likely effects for the hard forest, 0.825 for the soft
    one at the default T = 0.1 (0.830 at T = 0.05, 0.793 at T = 0.2), and on 0.9654 / 0.9659 of
    all (query, feature) pairs."""
    (_, _, held_out, modal_classes, likely_effect, _, _), _ = lightworld
    scores = {}
    for name, forest in (("hard", HardForest()), ("soft", SoftForest())):
        predicted = fitted(forest, lightworld).predict(held_out.expand(17, -1, -1)).mean(dim=1).argmax(-1)
        correct = (predicted == modal_classes).T  # [T, 17]
        scores[name] = (correct[likely_effect].float().mean(), correct.float().mean())
    assert scores["soft"][0] >= 0.8, scores
    assert abs(scores["soft"][0] - scores["hard"][0]) <= 0.01, scores
    assert abs(scores["soft"][1] - scores["hard"][1]) <= 0.005, scores
