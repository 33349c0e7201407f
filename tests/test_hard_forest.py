"""The tensorized hard forest: split scores by hand, agreement with sklearn, batching invariance."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.tree import DecisionTreeClassifier

from vanir_torch.model import fitted_forest, hard, routing, tree_growth, tree_tables
from vanir_torch.model.base import QueryMemo
from vanir_torch.model.fitted_forest import FittedForest
from vanir_torch.model.hard import HardForest, HardForestConfig
from vanir_torch.model.random_streams import uniform
from vanir_torch.model.tree_growth import Binning, compact_classes

NUM_TREES = HardForest().num_trees  # m of a forest built without num_trees


def every_count_in_int64(monkeypatch) -> None:
    """Counts and indices in int64 everywhere, as past INT32_LIMIT."""
    for module in (hard, tree_growth, tree_tables):
        monkeypatch.setattr(module, "INT32_LIMIT", 0)


def split_scores(
    histogram: torch.Tensor, criterion: str = "information_gain", candidate_tests: str = "threshold"
) -> torch.Tensor:
    """The score of every candidate test of C nodes, from their histograms.

    histogram [C, D, bins, K]: class counts of each node's samples per input and value bin (bins
    sorted by value). Returns [C, D, bins, T] in bits, where T = 1 ("threshold": test x <= v_b)
    or T = 2 ("threshold_and_equality": also x == v_b), -inf for impossible tests (a value bin
    with no sample at the node, or a test that sends every sample left). criterion
    "information_gain": H(node) - n_L/n H(left) - n_R/n H(right); "gain_ratio": that gain divided
    by the split information H(n_L/n, n_R/n).
    """
    # The dense reference of the sparse search in `HardForest._entry_scores`.
    xlogx = lambda values: torch.special.xlogy(values, values)  # noqa: E731
    left_counts = [histogram.cumsum(dim=2)]  # counts with x <= v_b, per input
    if candidate_tests == "threshold_and_equality":
        left_counts.append(histogram)  # counts with x == v_b
    node_counts = histogram[:, 0].sum(dim=1)  # [C, K]
    size, parent = (term[:, None, None] for term in tree_growth.node_terms(node_counts, xlogx))
    scores = [
        tree_growth.test_scores(left_count, node_counts[:, None, None], size, parent, criterion, xlogx)
        for left_count in left_counts
    ]
    empty_bin = (histogram.sum(dim=3) == 0).unsqueeze(3)
    return torch.stack(scores, dim=3).masked_fill(empty_bin, -math.inf)



def entropy_bits(counts):
    total = sum(counts)
    return -sum(c / total * math.log2(c / total) for c in counts if c > 0)


def split_gain(targets, goes_left):
    """Information gain in bits of sending targets[goes_left] left and the rest right."""
    def entropy_of(labels):
        return entropy_bits(torch.bincount(labels).tolist()) if labels.numel() else 0.0

    left, right = targets[goes_left], targets[~goes_left]
    size = targets.numel()
    return entropy_of(targets) - (left.numel() * entropy_of(left) + right.numel() * entropy_of(right)) / size


def fit_forest(config, inputs, targets, num_classes, tree_mask=None, seeds=None, refit=None, forest=None, num_trees=1):
    """A forest of num_trees trees (tree_mask's, if given) fitted on every experience."""
    groups, samples, _ = inputs.shape
    if tree_mask is None:
        tree_mask = torch.ones(groups, num_trees, samples, dtype=torch.bool)
    if seeds is None:
        seeds = torch.arange(groups)
    forest = forest if forest is not None else HardForest(config, num_trees=tree_mask.shape[1])
    class_mask = torch.ones(groups, num_classes, dtype=torch.bool)
    forest.fit(inputs, targets, tree_mask, class_mask, seeds, refit)
    return forest


def random_problem(generator, groups=3, samples=120, num_inputs=4, num_values=5, num_classes=3, noise=0.15):
    inputs = torch.randint(0, num_values, (groups, samples, num_inputs), generator=generator).float()
    clean = ((inputs[..., 0] > 1).long() + 2 * (inputs[..., 1] == 3).long()) % num_classes
    flip = torch.rand(groups, samples, generator=generator) < noise
    noisy = torch.randint(0, num_classes, (groups, samples), generator=generator)
    return inputs, torch.where(flip, noisy, clean)


# ---------------------------------------------------------------- split scores by hand
# One node, one input with values 0, 1, 2 and classes:  x=0: [a, a]  x=1: [a, b, b]  x=2: [b]
HAND_HISTOGRAM = torch.tensor([[[[2.0, 0.0], [1.0, 2.0], [0.0, 1.0]]]])  # [C=1, D=1, bins=3, K=2]


def test_information_gain_matches_hand_computation():
    parent = entropy_bits([3, 3])
    gain_x_le_0 = parent - (2 / 6) * entropy_bits([2, 0]) - (4 / 6) * entropy_bits([1, 3])
    gain_x_le_1 = parent - (5 / 6) * entropy_bits([3, 2]) - (1 / 6) * entropy_bits([0, 1])
    scores = split_scores(HAND_HISTOGRAM.double())[0, 0, :, 0]
    assert scores[0].item() == pytest.approx(gain_x_le_0, abs=1e-12)
    assert scores[1].item() == pytest.approx(gain_x_le_1, abs=1e-12)
    assert scores[2].item() == -math.inf  # x <= 2 sends everything left


def test_gain_ratio_and_equality_tests_match_hand_computation():
    parent = entropy_bits([3, 3])
    scores = split_scores(HAND_HISTOGRAM.double(), "gain_ratio", "threshold_and_equality")[0, 0]  # [bins, T]
    gain_x_le_0 = parent - (2 / 6) * entropy_bits([2, 0]) - (4 / 6) * entropy_bits([1, 3])
    assert scores[0, 0].item() == pytest.approx(gain_x_le_0 / entropy_bits([2, 4]), abs=1e-12)
    gain_x_eq_1 = parent - (3 / 6) * entropy_bits([1, 2]) - (3 / 6) * entropy_bits([2, 1])
    assert scores[1, 1].item() == pytest.approx(gain_x_eq_1 / entropy_bits([3, 3]), abs=1e-12)
    gain_x_eq_2 = parent - (1 / 6) * entropy_bits([0, 1]) - (5 / 6) * entropy_bits([3, 2])
    assert scores[2, 1].item() == pytest.approx(gain_x_eq_2 / entropy_bits([1, 5]), abs=1e-12)


@pytest.mark.parametrize("criterion", ["information_gain", "gain_ratio"])
def test_root_split_is_the_best_candidate(criterion):
    # Input 1 separates the classes better than input 0; the root must split on it.
    inputs = torch.tensor([[0, 0], [0, 1], [1, 2], [1, 3], [2, 4], [2, 5]], dtype=torch.float32)
    targets = torch.tensor([0, 0, 0, 1, 1, 1])
    config = HardForestConfig(split_dropout=0.0, criterion=criterion)
    forest = fit_forest(config, inputs.unsqueeze(0), targets.unsqueeze(0), 2)
    assert forest.trees.split_input[0, 0, 0].item() == 1
    assert forest.trees.threshold[0, 0, 0].item() == 2.0
    assert forest.trees.depth == 1


def test_equality_test_is_chosen_when_it_separates_best():
    inputs = torch.arange(5, dtype=torch.float32).view(1, 5, 1).repeat(1, 2, 1)
    targets = (inputs[..., 0] == 2).long()
    config = HardForestConfig.texplore_code(split_dropout=0.0)
    forest = fit_forest(config, inputs, targets, 2)
    assert bool(forest.trees.is_equality[0, 0, 0]) and forest.trees.threshold[0, 0, 0].item() == 2.0
    assert forest.trees.depth == 1
    probe = torch.tensor([[[2.0], [3.0], [1.5]]])
    assert forest.predict(probe)[0, 0, :, 1].tolist() == [1.0, 0.0, 0.0]


def dense_root_scores(inputs, targets, num_classes, criterion, candidate_tests):
    """`split_scores` of one group's root from a dense histogram: [D, values, T], with the values."""
    values = [torch.unique(inputs[:, column]) for column in range(inputs.shape[1])]
    num_bins = max(len(column_values) for column_values in values)
    histogram = torch.zeros(1, inputs.shape[1], num_bins, num_classes, dtype=torch.float64)
    for column, column_values in enumerate(values):
        bins = torch.searchsorted(column_values, inputs[:, column].contiguous())
        histogram[0, column].index_put_((bins, targets), torch.ones(len(targets), dtype=torch.float64), accumulate=True)
    return split_scores(histogram, criterion, candidate_tests)[0], values


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16), samples=st.integers(2, 60), num_values=st.integers(1, 5),
    num_classes=st.integers(2, 6), texplore=st.booleans(),
)
def test_every_root_split_is_a_best_test_of_the_dense_scores(seed, samples, num_values, num_classes, texplore):
    """The sparse split search (only occupied cells, only possible tests) picks a best test of
    the dense histogram's scores, and splits exactly when one gains."""
    generator = torch.Generator().manual_seed(seed)
    groups = 4
    inputs = torch.randint(0, num_values, (groups, samples, 3), generator=generator).float()
    targets = torch.randint(0, num_classes, (groups, samples), generator=generator)
    targets[1] = targets[1] % 2  # groups with fewer classes than K, and one pure group
    targets[2] = 0
    preset = HardForestConfig.texplore_code if texplore else HardForestConfig
    config = preset(split_dropout=0.0, min_gain=0.0)
    trees = fit_forest(config, inputs, targets, num_classes).trees
    for group in range(groups):
        scores, values = dense_root_scores(
            inputs[group], targets[group], num_classes, config.criterion, config.candidate_tests
        )
        best = scores.max().item()
        split_input = trees.split_input[group, 0, 0].item()
        if best <= 1e-9:
            assert split_input == -1
            continue
        assert split_input >= 0
        value_bin = torch.searchsorted(values[split_input], trees.threshold[group, 0, 0]).item()
        test = int(trees.is_equality[group, 0, 0])
        assert scores[split_input, value_bin, test].item() == pytest.approx(best, abs=1e-12)


@pytest.mark.parametrize("texplore", [False, True])
@pytest.mark.parametrize("histogram_budget", [1 << 24, 1])  # 1: every level in chunks of one node
def test_every_split_of_a_tree_is_a_best_test_of_its_samples(texplore, histogram_budget):
    """At every node, not only the root: the split is a best test of the dense scores of the
    node's samples, and a leaf is pure or has no test that gains. Two classes no sample has
    make every level renumber its classes (`compact_classes`)."""
    generator = torch.Generator().manual_seed(11)
    inputs, targets = random_problem(generator, groups=3, samples=150, num_classes=4, noise=0.3)
    preset = HardForestConfig.texplore_code if texplore else HardForestConfig
    config = preset(split_dropout=0.0, min_gain=0.0, histogram_budget=histogram_budget)
    trees = fit_forest(config, inputs, targets, num_classes=6).trees
    checked = 0
    for group in range(3):
        pending = [(0, torch.arange(150))]
        while pending:
            node, samples = pending.pop()
            scores, values = dense_root_scores(inputs[group, samples], targets[group, samples], 6,
                                               config.criterion, config.candidate_tests)
            split_input = trees.split_input[group, 0, node].item()
            if split_input < 0:
                assert targets[group, samples].unique().numel() == 1 or scores.max().item() <= 1e-9
                continue
            threshold = trees.threshold[group, 0, node]
            test = int(trees.is_equality[group, 0, node])
            value_bin = torch.searchsorted(values[split_input], threshold).item()
            assert scores[split_input, value_bin, test].item() == pytest.approx(scores.max().item(), abs=1e-12)
            column = inputs[group, samples, split_input]
            goes_right = column != threshold if test else column > threshold
            pending += [(trees.left[group, 0, node].item(), samples[~goes_right]),
                        (trees.right[group, 0, node].item(), samples[goes_right])]
            checked += 1
    assert checked > 20  # deep trees: the noise makes the groups hard to separate


def test_slot_counts_in_blocks_and_in_int64_equal_a_weighted_bincount(monkeypatch):
    generator = torch.Generator().manual_seed(5)
    row_cell = torch.randint(0, 6, (9, 4), generator=generator, dtype=torch.int32)
    rows = torch.randint(0, 9, (50,), generator=generator)
    sample_slot = torch.randint(0, 30, (50,), generator=generator, dtype=torch.int32) * 6  # 30 (class, node) x 6 cells
    weights = torch.randint(1, 4, (50,), generator=generator)
    total = int(weights.sum())
    slots = (row_cell[rows] + sample_slot[:, None]).view(-1).long()
    expected = torch.bincount(slots, weights=weights.repeat_interleave(4).double(), minlength=180).long()
    whole = tree_growth.slot_counts(row_cell, rows, sample_slot, weights, total, 180, tree_growth.ReusedMemory())
    assert whole.dtype == torch.int32 and torch.equal(whole.long(), expected)
    monkeypatch.setattr(tree_growth, "_SLOT_BLOCK", 7)  # 8 blocks, the last one short
    every_count_in_int64(monkeypatch)
    blocks = tree_growth.slot_counts(row_cell, rows, sample_slot, weights, total, 180, tree_growth.ReusedMemory())
    assert blocks.dtype == torch.int64 and torch.equal(blocks, expected)
    empty = tree_growth.slot_counts(row_cell, rows[:0], sample_slot[:0], weights[:0], 0, 180,
                                    tree_growth.ReusedMemory())
    assert torch.equal(empty, torch.zeros(180, dtype=torch.int64))
    # Reused memory: handed out zeroed again, also after a smaller and a larger use.
    memory = tree_growth.ReusedMemory()
    for num_slots in (300, 180, 300, 400):
        counts = tree_growth.slot_counts(row_cell, rows, sample_slot, weights, total, num_slots, memory)
        assert counts.shape == (num_slots,) and torch.equal(counts[:180].long(), expected) and not counts[180:].any()


@pytest.mark.parametrize("packed", [True, False])
def test_distinct_row_ids_number_each_rows_distinct_inputs_in_order(packed, monkeypatch):
    if not packed:
        monkeypatch.setattr(tree_growth, "_PACKED_KEY_LIMIT", 0)  # compared row by row
    # Row 0 (ids 0, 2, 4, 6): inputs [1, 0], [0, 2], [1, 0], [0, 0]; row 1: [1, 0] four times.
    bins = torch.tensor([[1, 0], [1, 0], [0, 2], [1, 0], [1, 0], [1, 0], [0, 0], [1, 0]])
    distinct = tree_growth.DistinctRows.of(bins, num_rows=2)
    assert distinct.ids.tolist() == [2, 0, 1, 0, 2, 0, 0, 0] and distinct.most == 3  # row 0: [0, 0] < [0, 2] < [1, 0]
    assert (distinct.keys is not None) == packed
    assert tree_growth.DistinctRows.of(bins[:0], num_rows=2).most == 0


def same_partition(ids, reference):
    """Whether two labellings group the same items together."""
    pairs = set(zip(ids.tolist(), reference.tolist(), strict=True))
    return len(pairs) == len(set(ids.tolist())) == len(set(reference.tolist()))


@given(st.integers(0, 10**6), st.integers(1, 30), st.integers(0, 30), st.integers(1, 4))
@settings(max_examples=40, deadline=None)
def test_extended_distinct_rows_number_the_new_experiences_like_a_fresh_count(seed, old, new, num_values):
    generator = torch.Generator().manual_seed(seed)
    num_rows = 3
    bins = torch.randint(0, num_values, ((old + new) * num_rows, 3), generator=generator)
    bins[0] = num_values - 1  # every bin value occurs among the old experiences, as in a Binning
    fresh = tree_growth.DistinctRows.of(bins, num_rows)
    before = tree_growth.DistinctRows.of(bins[: old * num_rows], num_rows)
    after = before.extended(bins[old * num_rows :], num_rows)
    assert torch.equal(after.ids[: old * num_rows], before.ids)  # old experiences keep their ids
    row = torch.arange(bins.shape[0]) % num_rows
    for r in range(num_rows):
        ours = after.ids[row == r]
        assert same_partition(ours, fresh.ids[row == r])
        assert sorted(set(ours.tolist())) == list(range(len(set(ours.tolist()))))  # ids 0, 1, ... per row
    assert after.most == fresh.most
    assert torch.equal(after.keys, fresh.keys) and torch.equal(after.per_row, fresh.per_row)


@given(st.integers(0, 10**6), st.integers(1, 40), st.integers(1, 3))
@settings(max_examples=40, deadline=None)
def test_merged_samples_are_the_trees_experiences_with_multiplicity(seed, samples, num_values):
    generator = torch.Generator().manual_seed(seed)
    groups, trees, num_classes = 3, 4, 3
    grown_mask = torch.rand(groups, trees, samples, generator=generator) < 0.6
    targets = torch.randint(0, num_classes, (groups, samples), generator=generator)
    row_id = torch.randint(0, num_values, (groups, samples), generator=generator)
    new_sample = torch.rand(groups, trees, samples, generator=generator) < 0.3
    pair_tree, pair_sample, weight, pair_new = tree_growth.merged_samples(
        grown_mask, targets, row_id, num_values, num_classes, new_sample
    )
    merged = {}
    for tree, sample, count, new in zip(
        pair_tree.tolist(), pair_sample.tolist(), weight.tolist(), pair_new.tolist(), strict=True
    ):
        g = tree // trees
        key = (tree, row_id[g, sample].item(), targets[g, sample].item())
        assert key not in merged and count >= 1 and grown_mask.any(dim=1)[g, sample]
        merged[key] = (count, new, sample)
    expected = {}
    for g, t, n in grown_mask.nonzero().tolist():
        key = (g * trees + t, row_id[g, n].item(), targets[g, n].item())
        count, new, first = expected.get(key, (0, False, n))
        expected[key] = (count + 1, new or bool(new_sample[g, t, n]), first)
    # The routed experience is the group's first with the key (used by some tree).
    used = grown_mask.any(dim=1)
    for (tree, row, target), (count, new, _) in expected.items():
        g = tree // trees
        first = next(n for n in range(samples) if used[g, n] and row_id[g, n] == row and targets[g, n] == target)
        expected[tree, row, target] = (count, new, first)
    assert merged == expected
    assert torch.equal(pair_tree, torch.sort(pair_tree).values)  # pairs in tree order


def test_merging_equal_experiences_leaves_the_trees_as_they_are(monkeypatch):
    generator = torch.Generator().manual_seed(15)
    inputs, targets = random_problem(generator, groups=3, samples=200, num_values=2, noise=0.3)  # many repeats
    tree_mask = torch.rand(3, 5, 200, generator=generator) < 0.55
    config = HardForestConfig(split_dropout=0.2)
    merged = fit_forest(config, inputs, targets, 3, tree_mask).trees.state_dict()
    # Every experience its own id: nothing is merged.
    monkeypatch.setattr(
        tree_growth.Binning, "distinct_row_ids",
        lambda binning: (torch.arange(binning.bins.shape[0]), binning.bins.shape[0]),
    )
    unmerged = fit_forest(config, inputs, targets, 3, tree_mask).trees.state_dict()
    assert all(torch.equal(merged[name], unmerged[name]) for name in merged)


def test_trees_and_predictions_do_not_depend_on_blocks_or_integer_types(monkeypatch):
    generator = torch.Generator().manual_seed(12)
    inputs, targets = random_problem(generator, groups=3, samples=150, num_classes=4, noise=0.3)
    queries = torch.randint(-1, 6, (3, 11, 4), generator=generator).float()
    config = HardForestConfig()

    def fit_and_predict():
        forest = fit_forest(config, inputs, targets, num_classes=4, num_trees=3)
        pairs, _ = forest.predict_pairs_with_keys(
            queries.reshape(-1, 4), torch.arange(3).repeat_interleave(11), torch.arange(3)
        )
        return forest, forest.trees.state_dict(), forest.predict(queries), pairs

    _, default, default_predict, default_pairs = fit_and_predict()
    monkeypatch.setattr(tree_growth, "_SLOT_BLOCK", 13)
    monkeypatch.setattr(fitted_forest, "_WALKERS_PER_BLOCK", 20)
    every_count_in_int64(monkeypatch)  # every count and index int64
    forest, small_blocks, small_predict, small_pairs = fit_and_predict()
    assert forest.fitted.flat().table.dtype == torch.int64
    assert default.keys() == small_blocks.keys()
    assert all(torch.equal(default[name], small_blocks[name]) for name in default)
    assert torch.equal(default_predict, small_predict) and torch.equal(default_pairs, small_pairs)


def test_compact_classes_renumbers_each_nodes_classes_in_order():
    node_counts = torch.tensor([[3, 0, 2, 0], [0, 1, 0, 4]])
    pair_node = torch.tensor([0, 0, 1, 1, 1])
    pair_target = torch.tensor([0, 2, 1, 3, 3])
    compact, local_target = compact_classes(node_counts, pair_node, pair_target)
    assert compact.tolist() == [[3, 2], [1, 4]]
    assert local_target.tolist() == [0, 1, 0, 1, 1]
    full = torch.tensor([[1, 2], [2, 1]])  # every class present somewhere: unchanged
    assert compact_classes(full, pair_node[:2], pair_target[:2] % 2)[0] is full


# ---------------------------------------------------------------- agreement with sklearn
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_tree_matches_sklearn_entropy_tree_on_its_training_set(seed):
    generator = torch.Generator().manual_seed(seed)
    inputs, targets = random_problem(generator, groups=4, num_classes=3)
    forest = fit_forest(HardForestConfig(split_dropout=0.0), inputs, targets, 3)
    ours = forest.predict(inputs)[:, 0].numpy()  # [G, N, K]
    for group in range(inputs.shape[0]):
        tree = DecisionTreeClassifier(criterion="entropy", random_state=0)
        tree.fit(inputs[group].numpy(), targets[group].numpy())
        theirs = np.zeros_like(ours[group])
        theirs[:, tree.classes_] = tree.predict_proba(inputs[group].numpy())
        np.testing.assert_allclose(ours[group], theirs, atol=1e-6)
        # Any tree grown to purity does that; the split choice shows at the root: ours gains as
        # much as sklearn's (which one wins a tie may differ).
        ours_left = inputs[group, :, forest.trees.split_input[group, 0, 0]] <= forest.trees.threshold[group, 0, 0]
        theirs_left = inputs[group, :, int(tree.tree_.feature[0])] <= float(tree.tree_.threshold[0])
        assert split_gain(targets[group], ours_left) == pytest.approx(
            split_gain(targets[group], theirs_left), abs=1e-12
        )


def test_tree_grown_to_purity_predicts_its_training_set_exactly():
    generator = torch.Generator().manual_seed(3)
    inputs, targets = random_problem(generator, groups=2, noise=0.0)
    forest = fit_forest(HardForestConfig(split_dropout=0.0), inputs, targets, 3)
    predicted = forest.predict(inputs)[:, 0]  # [G, N, K]
    expected = torch.nn.functional.one_hot(targets, 3).float()
    assert torch.equal(predicted, expected)


# ---------------------------------------------------------------- randomness and batching
def test_fitting_groups_together_equals_fitting_each_alone():
    generator = torch.Generator().manual_seed(4)
    inputs, targets = random_problem(generator, groups=4, samples=80)
    inputs[2] = inputs[2] * 0.5 + 7.0  # other values in one group must not change the others' trees
    tree_mask = torch.rand(4, 5, 80, generator=generator) < 0.55
    seeds = torch.tensor([11, 12, 13, 14])
    config = HardForestConfig(split_dropout=0.3)
    together = fit_forest(config, inputs, targets, 3, tree_mask, seeds).predict(inputs)
    for group in range(4):
        alone = fit_forest(
            config, inputs[group : group + 1], targets[group : group + 1], 3,
            tree_mask[group : group + 1], seeds[group : group + 1],
        ).predict(inputs[group : group + 1])
        assert torch.equal(together[group], alone[0])


def test_split_dropout_makes_trees_depend_on_the_seed():
    """The same data in 16 groups: the trees differ with the seed, and only with it (a seed
    repeated at another group position grows the same tree)."""
    generator = torch.Generator().manual_seed(5)
    inputs, targets = random_problem(generator, groups=1, samples=150)
    inputs, targets = inputs.expand(16, -1, -1), targets.expand(16, -1)
    seeds = torch.tensor([1000 + group // 2 for group in range(16)])  # each seed twice, at positions 2k and 2k + 1
    forest = fit_forest(HardForestConfig(split_dropout=0.5), inputs, targets, 3, seeds=seeds)
    roots = forest.trees.split_input[:, 0, 0] * 100 + forest.trees.threshold[:, 0, 0]
    assert roots.unique().numel() > 1
    assert torch.equal(forest.trees.split_input[0::2], forest.trees.split_input[1::2])
    again = fit_forest(HardForestConfig(split_dropout=0.5), inputs, targets, 3, seeds=seeds)
    assert torch.equal(forest.trees.split_input, again.trees.split_input)


def test_max_depth_bounds_every_tree_and_min_gain_stops_weak_splits():
    """Noisy data grows trees deeper than 2; max_depth = 2 stops every path there. A root whose
    best test gains g bits (computed by hand) splits at min_gain just below g, not just above."""
    generator = torch.Generator().manual_seed(11)
    inputs, targets = random_problem(generator, groups=3, samples=150, noise=0.4)
    deep = fit_forest(HardForestConfig(split_dropout=0.0), inputs, targets, 3, num_trees=2)
    assert (deep.trees.tree_depth > 2).any()
    bounded = fit_forest(HardForestConfig(split_dropout=0.0, max_depth=2), inputs, targets, 3, num_trees=2)
    assert bounded.trees.tree_depth.max() == 2
    goes_left = inputs[0, :, deep.trees.split_input[0, 0, 0]] <= deep.trees.threshold[0, 0, 0]
    gain = split_gain(targets[0], goes_left)
    for min_gain, splits in ((gain - 1e-3, True), (gain + 1e-3, False)):
        forest = fit_forest(
            HardForestConfig(split_dropout=0.0, min_gain=min_gain), inputs[:1], targets[:1], 3
        )
        assert bool(forest.trees.split_input[0, 0, 0] >= 0) == splits, min_gain


@pytest.mark.parametrize("split_dropout", [0.2, 0.5])
def test_split_dropout_leaves_out_its_fraction_of_the_candidate_tests(split_dropout):
    """At a root whose best test is unique (x0 <= 2 separates the classes), a tree picks another
    test exactly when the dropout leaves the best one out: in a fraction split_dropout of 600
    groups with their own seeds (5 sigma of a binomial)."""
    generator = torch.Generator().manual_seed(0)
    values = torch.randint(0, 6, (1, 80, 2), generator=generator).float()
    groups = 600
    inputs, targets = values.expand(groups, -1, -1), (values[..., 0] > 2).long().expand(groups, -1)
    forest = fit_forest(HardForestConfig(split_dropout=split_dropout), inputs, targets, 2,
                        seeds=1000 + torch.arange(groups))
    best = (forest.trees.split_input[:, 0, 0] == 0) & (forest.trees.threshold[:, 0, 0] == 2.0)
    dropped = (~best).float().mean().item()
    assert abs(dropped - split_dropout) < 5 * math.sqrt(split_dropout * (1 - split_dropout) / groups), dropped


def test_counter_based_uniforms_are_uniform():
    from scipy.stats import kstest

    draws = uniform(torch.tensor(7), torch.arange(20000))
    assert 0.0 <= draws.min() and draws.max() < 1.0
    # Kolmogorov-Smirnov against U(0, 1): the whole distribution, not one quantile.
    assert kstest(draws.numpy(), "uniform").pvalue > 1e-3
    # Neighbouring counters are independent: pairs (u_i, u_i+1) fill the unit square's 10 x 10 cells evenly.
    from scipy.stats import chisquare

    cells = (draws[0::2] * 10).long() * 10 + (draws[1::2] * 10).long()
    assert chisquare(torch.bincount(cells, minlength=100).numpy()).pvalue > 1e-3


def test_refit_keeps_the_other_groups_trees():
    generator = torch.Generator().manual_seed(6)
    inputs, targets = random_problem(generator, groups=3, samples=60)
    config = HardForestConfig()
    forest = fit_forest(config, inputs, targets, 3)
    before = forest.predict(inputs)
    shuffled = targets.roll(7, dims=1)
    refit = torch.tensor([False, True, False])
    fit_forest(config, inputs, shuffled, 3, refit=refit, forest=forest)
    after = forest.predict(inputs)
    assert torch.equal(after[0], before[0]) and torch.equal(after[2], before[2])
    expected = fit_forest(config, inputs, shuffled, 3).predict(inputs)
    assert torch.equal(after[1], expected[1])


def test_a_tree_without_samples_predicts_its_groups_class_distribution():
    inputs = torch.tensor([[[0.0], [1.0], [2.0], [3.0]]])
    targets = torch.tensor([[0, 0, 0, 1]])
    tree_mask = torch.tensor([[[True, True, True, True], [False, False, False, False]]])
    forest = fit_forest(HardForestConfig(split_dropout=0.0), inputs, targets, 3, tree_mask)
    empty_tree = forest.predict(inputs)[0, 1]
    assert torch.allclose(empty_tree, torch.tensor([0.75, 0.25, 0.0]).expand(4, 3))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    samples=st.integers(1, 40),
    num_classes=st.integers(1, 4),
    dropout=st.sampled_from([0.0, 0.2, 0.6]),
    texplore=st.booleans(),
)
def test_predictions_are_probability_distributions(seed, samples, num_classes, dropout, texplore):
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.randint(0, 4, (2, samples, 3), generator=generator).float()
    targets = torch.randint(0, num_classes, (2, samples), generator=generator)
    tree_mask = torch.rand(2, 3, samples, generator=generator) < 0.5
    config = (HardForestConfig.texplore_code if texplore else HardForestConfig)(split_dropout=dropout)
    forest = fit_forest(config, inputs, targets, num_classes, tree_mask)
    queries = torch.randint(-1, 5, (2, 7, 3), generator=generator).float()
    probs = forest.predict(queries)
    assert probs.shape == (2, 3, 7, num_classes)
    assert (probs >= 0).all()
    assert torch.allclose(probs.sum(dim=3), torch.ones(2, 3, 7))


def test_bad_input_raises_value_error():
    forest = HardForest(HardForestConfig(), num_trees=2)
    inputs = torch.zeros(1, 3, 2)
    ok = dict(
        targets=torch.zeros(1, 3, dtype=torch.long), tree_mask=torch.ones(1, 2, 3, dtype=torch.bool),
        class_mask=torch.ones(1, 2, dtype=torch.bool), seeds=torch.zeros(1, dtype=torch.long),
    )
    with pytest.raises(ValueError, match="tree_mask"):
        forest.fit(inputs, **{**ok, "tree_mask": torch.ones(1, 3, 3, dtype=torch.bool)})
    with pytest.raises(ValueError, match="targets"):
        forest.fit(inputs, **{**ok, "targets": torch.full((1, 3), 5)})
    with pytest.raises(ValueError, match="refit"):
        forest.fit(inputs, **ok, refit=torch.ones(1, dtype=torch.bool))
    with pytest.raises(ValueError, match="predict"):
        forest.predict(inputs)
    with pytest.raises(ValueError, match="predict_mean"):
        forest.predict_mean(inputs)
    with pytest.raises(ValueError, match="split_dropout"):
        HardForestConfig(split_dropout=1.0)
    with pytest.raises(ValueError, match="criterion"):
        HardForestConfig(criterion="gini")


def reference_leaves(trees, inputs):
    """Walk each tree node by node in Python: each query's leaf node, [G, m, Q]."""
    groups, num_trees, _ = trees.split_input.shape
    out = torch.zeros(groups, num_trees, inputs.shape[1], dtype=torch.int64)
    for group in range(groups):
        for tree in range(num_trees):
            for query in range(inputs.shape[1]):
                node = 0
                while trees.split_input[group, tree, node] >= 0:
                    value = inputs[group, query, trees.split_input[group, tree, node]]
                    threshold = trees.threshold[group, tree, node]
                    right = value != threshold if trees.is_equality[group, tree, node] else value > threshold
                    node = (trees.right if right else trees.left)[group, tree, node]
                out[group, tree, query] = node
    return out


def reference_predict(trees, inputs):
    """The node-by-node walk's leaf distributions: [G, m, Q, K]."""
    leaves = reference_leaves(trees, inputs)
    return torch.gather(trees.distribution, 2, leaves[..., None].expand(-1, -1, -1, trees.distribution.shape[3]))


@pytest.mark.parametrize("texplore", [False, True])
@pytest.mark.parametrize("walkers_per_block, routed", [(None, False), (1, False), (50, False), (None, True)])
@pytest.mark.parametrize("groups_per_sum", [None, 2])
def test_predict_matches_a_node_by_node_walk_and_tree_depths(texplore, walkers_per_block, routed, groups_per_sum,
                                                             monkeypatch):
    # Blocks of 1 query (fewer walkers than trees), and of 4 queries with a short last one.
    if walkers_per_block is not None:
        monkeypatch.setattr(fitted_forest, "_WALKERS_PER_BLOCK", walkers_per_block)
    if routed:  # the queries routed as bit sets, not walked
        monkeypatch.setattr(fitted_forest, "_MIN_ROUTED_QUERIES", 1)
    if groups_per_sum is not None:  # the mean summed 2 groups at a time (9 queries, 3 classes), a short last one
        monkeypatch.setattr(fitted_forest, "_SUMMED_FLOATS_PER_CALL", groups_per_sum * 9 * 3)
    generator = torch.Generator().manual_seed(7)
    inputs, targets = random_problem(generator, groups=3, samples=60)
    tree_mask = torch.rand(3, 4, 60, generator=generator) < 0.5
    config = (HardForestConfig.texplore_code if texplore else HardForestConfig)(split_dropout=0.3)
    forest = fit_forest(config, inputs, targets, 3, tree_mask)
    queries = torch.randint(-1, 6, (3, 9, 4), generator=generator).float()
    expected = reference_predict(forest.trees, queries)
    assert torch.equal(forest.predict(queries), expected)
    # The forest mean: the trees' sum in tree order over m, in every block size.
    tree_sum = expected[:, 0]
    for tree in range(1, 4):
        tree_sum = tree_sum + expected[:, tree]
    assert torch.equal(forest.predict_mean(queries), tree_sum / 4)
    # A tree's depth is the longest root-to-leaf path; the forest's is the largest.
    trees = forest.trees
    for group in range(3):
        for tree in range(4):
            depth_of = {0: 0}
            for node in range(trees.num_nodes):  # children have larger ids than their parent
                if node in depth_of and trees.split_input[group, tree, node] >= 0:
                    for child in (trees.left[group, tree, node], trees.right[group, tree, node]):
                        depth_of[int(child)] = depth_of[node] + 1
            assert trees.tree_depth[group, tree].item() == max(depth_of.values())
    assert trees.depth == trees.tree_depth.max().item()


def test_rows_share_one_copy_of_the_inputs():
    generator = torch.Generator().manual_seed(8)
    trial_inputs, _ = random_problem(generator, groups=2, samples=50)  # 2 trials, 3 groups each
    rows = torch.tensor([0, 0, 0, 1, 1, 1])
    targets = torch.randint(0, 3, (6, 50), generator=generator)
    tree_mask = torch.rand(6, 5, 50, generator=generator) < 0.55
    config = HardForestConfig()
    copied = fit_forest(config, trial_inputs[rows], targets, 3, tree_mask)
    shared = HardForest(config)
    shared.fit(trial_inputs, targets, tree_mask, torch.ones(6, 3, dtype=torch.bool), torch.arange(6), rows=rows)
    queries = torch.randint(0, 5, (2, 7, 4), generator=generator).float()
    assert torch.equal(shared.predict(queries, rows=rows), copied.predict(queries[rows]))
    assert shared.predict(queries[:, :0], rows=rows).shape == (6, 5, 0, 3)
    assert torch.equal(shared.predict(queries[rows]), copied.predict(queries[rows]))
    assert torch.equal(copied.predict(queries[:1].expand(6, -1, -1)), copied.predict(queries[[0] * 6]))
    assert torch.equal(shared.predict_mean(queries, rows=rows), copied.predict_mean(queries[rows]))
    assert shared.predict_mean(queries[:, :0], rows=rows).shape == (6, 0, 3)


def test_refit_reads_only_the_refitted_groups():
    generator = torch.Generator().manual_seed(9)
    inputs, targets = random_problem(generator, groups=3, samples=40)
    forest = fit_forest(HardForestConfig(), inputs, targets, 3)
    inputs[0, 0, 0] = math.nan  # a group that is not refitted is not read (nor validated)
    fit_forest(HardForestConfig(), inputs, targets, 3, refit=torch.tensor([False, True, False]), forest=forest)
    with pytest.raises(ValueError, match="finite"):
        fit_forest(HardForestConfig(), inputs, targets, 3, refit=torch.tensor([True, False, False]), forest=forest)


# num_values 2: most experiences repeat an earlier one (merged samples); all_int64: the int64 paths.
@pytest.mark.parametrize("texplore, num_values, all_int64",
                         [(False, 5, False), (True, 5, False), (False, 2, False), (True, 2, False), (True, 2, True)])
def test_appended_refit_regrows_the_same_trees_as_a_full_fit(texplore, num_values, all_int64, monkeypatch):
    """Refits after appending experiences (reusing the unchanged subtrees) equal fresh full fits."""
    if all_int64:
        every_count_in_int64(monkeypatch)
    generator = torch.Generator().manual_seed(7)
    config = HardForestConfig.texplore_code() if texplore else HardForestConfig()
    groups, total, num_classes = 4, 200, 3
    inputs, targets = random_problem(generator, groups=groups, samples=total, num_values=num_values,
                                     num_classes=num_classes)
    tree_mask = torch.rand(groups, NUM_TREES, total, generator=generator) < 0.55
    class_mask = torch.ones(groups, num_classes, dtype=torch.bool)
    seeds = torch.arange(groups)
    incremental = HardForest(config)
    incremental.fit(inputs[:, :120], targets[:, :120], tree_mask[..., :120], class_mask, seeds)
    queries = torch.randint(-1, 6, (groups, 9, inputs.shape[2]), generator=generator).float()
    for count in (121, 122, 140, 141, 200):  # some steps refit only some groups and trees
        refit = torch.arange(groups) != count % groups
        regrow = tree_mask[..., count - 1] | (torch.arange(NUM_TREES) == 0)
        incremental.predict(queries)  # builds the prediction table, which the refit then updates
        incremental.fit(inputs[:, :count], targets[:, :count], tree_mask[..., :count], class_mask, seeds,
                        refit=refit, regrow=regrow, appended=True)
        expected = reference_predict(incremental.trees, queries)  # [G, m, Q, K]
        assert torch.equal(incremental.predict(queries), expected), count
        pairs, _ = incremental.predict_pairs_with_keys(
            queries.reshape(-1, queries.shape[2]), torch.arange(groups).repeat_interleave(queries.shape[1]),
            torch.arange(groups),
        )
        assert torch.equal(pairs[:, 0], expected.permute(0, 2, 1, 3).reshape(-1, NUM_TREES, num_classes)), count
        # The reference: a full regrowth of the same trees.
        full = HardForest(config)
        full.fit(inputs[:, :count], targets[:, :count], tree_mask[..., :count], class_mask, seeds)
        reference = HardForest(config)
        reference.load_state_dict(incremental.state_dict())
        reference.fit(inputs[:, :count], targets[:, :count], tree_mask[..., :count], class_mask, seeds,
                      refit=refit, regrow=regrow)
        nodes = max(incremental.trees.num_nodes, reference.trees.num_nodes)
        ours, theirs = incremental.trees.padded(nodes, num_classes), reference.trees.padded(nodes, num_classes)
        for name in ("split_input", "threshold", "is_equality", "left", "right", "distribution", "tree_depth"):
            assert torch.equal(getattr(ours, name), getattr(theirs, name)), name
    # Regrowing every tree at last gives the full fit's trees.
    everything = torch.ones(groups, dtype=torch.bool)
    incremental.fit(inputs, targets, tree_mask, class_mask, seeds, refit=everything,
                    regrow=torch.ones(groups, NUM_TREES, dtype=torch.bool), appended=True)
    nodes = max(incremental.trees.num_nodes, full.trees.num_nodes)
    ours, theirs = incremental.trees.padded(nodes, num_classes), full.trees.padded(nodes, num_classes)
    for name in ("split_input", "threshold", "is_equality", "left", "right", "distribution", "tree_depth"):
        assert torch.equal(getattr(ours, name), getattr(theirs, name)), name


def test_an_appended_refit_of_no_group_changes_nothing_and_later_refits_still_match():
    generator = torch.Generator().manual_seed(14)
    config = HardForestConfig()
    inputs, targets = random_problem(generator, groups=3, samples=80)
    tree_mask = torch.rand(3, NUM_TREES, 80, generator=generator) < 0.55
    class_mask, seeds = torch.ones(3, 3, dtype=torch.bool), torch.arange(3)
    forest = HardForest(config)
    forest.fit(inputs[:, :60], targets[:, :60], tree_mask[..., :60], class_mask, seeds)
    before = forest.state_dict()  # a snapshot: later refits must not write into it
    nothing = torch.zeros(3, dtype=torch.bool)
    forest.fit(inputs[:, :70], targets[:, :70], tree_mask[..., :70], class_mask, seeds, refit=nothing, appended=True)
    assert all(torch.equal(before[name], tensor) for name, tensor in forest.state_dict().items())
    everything = torch.ones(3, dtype=torch.bool)
    forest.fit(inputs, targets, tree_mask, class_mask, seeds, refit=everything, appended=True)
    full = HardForest(config)
    full.fit(inputs, targets, tree_mask, class_mask, seeds)
    queries = torch.randint(-1, 6, (3, 9, inputs.shape[2]), generator=generator).float()
    assert torch.equal(forest.predict(queries), full.predict(queries))
    assert not all(torch.equal(before[name], tensor) for name, tensor in forest.state_dict().items())
    reloaded = HardForest(config)
    reloaded.load_state_dict(before)
    assert torch.equal(reloaded.trees.split_input, before["split_input"])
    # An appended refit bins the new experiences of every row, so it validates them all.
    grown = [torch.cat([table, table[..., :1]], dim=-1) for table in (targets, tree_mask)]
    grown_inputs = torch.cat([inputs, inputs[:, :1]], dim=1)
    grown_inputs[0, 80, 0] = math.nan  # group 0 is not refitted
    with pytest.raises(ValueError, match="finite"):
        forest.fit(grown_inputs, *grown, class_mask, seeds, refit=torch.tensor([False, True, True]), appended=True)


def test_the_group_walk_follows_trees_regrown_in_place():
    """`predict_in_groups` builds its node records on first use; a refit that regrows trees in
    the same layout (the same `FittedForest`, rewritten in place) must not leave them stale."""
    generator = torch.Generator().manual_seed(21)
    inputs, targets = random_problem(generator, groups=3, samples=80)
    tree_mask = torch.rand(3, NUM_TREES, 80, generator=generator) < 0.55
    class_mask, seeds = torch.ones(3, 3, dtype=torch.bool), torch.arange(3)
    shuffled = targets.clone()
    shuffled[1] = shuffled[1, torch.randperm(80, generator=generator)]  # noise: group 1's trees grow large
    forest = HardForest(HardForestConfig(), num_trees=NUM_TREES)
    forest.fit(inputs, shuffled, tree_mask, class_mask, seeds)
    queries = torch.randint(-1, 6, (12, inputs.shape[2]), generator=generator).float()
    groups = torch.arange(12) % 3
    forest.predict_in_groups(queries, groups)  # the records of the first trees
    fitted, noisy_splits = forest.fitted, forest.trees.split_input[1].clone()
    forest.fit(inputs, targets, tree_mask, class_mask, seeds, refit=torch.tensor([False, True, False]))
    assert forest.fitted is fitted  # smaller trees: regrown in place
    assert not torch.equal(forest.trees.split_input[1], noisy_splits)
    every_group = forest.predict(queries[None].expand(3, -1, -1))  # [G, m, Q, K]
    assert torch.equal(forest.predict_in_groups(queries, groups), every_group[groups, :, torch.arange(12)])


@pytest.mark.parametrize("new_value", [False, True])
def test_extending_a_binning_equals_binning_afresh(new_value):
    generator = torch.Generator().manual_seed(13)
    inputs = torch.randint(0, 4, (3, 30, 5), generator=generator).float()
    inputs[:, :, 0] = torch.arange(4).repeat(23)[:30].float()  # every value of input 0 occurs early
    if new_value:
        inputs[1, 27, 2] = 2.5  # appended later, between two old values
    old = Binning.of(inputs[:, :25], max_bins=16)
    extended, fresh = old.extended(inputs, max_bins=16), Binning.of(inputs, max_bins=16)
    assert extended.samples == 30 and extended.num_rows == 3
    assert torch.equal(extended.bins, fresh.bins) and torch.equal(extended.bin_values, fresh.bin_values)
    # Sample-major ids: experience n of row r is bins row n * R + r.
    assert torch.equal(fresh.bin_values[2, fresh.bins[27 * 3 + 1, 2]], inputs[1, 27, 2])
    with pytest.raises(ValueError, match="finite"):
        inputs[0, 29, 1] = math.nan
        old.extended(inputs, max_bins=16)


@pytest.mark.parametrize("texplore", [False, True])
def test_predict_pairs_asks_each_row_its_own_queries(texplore):
    generator = torch.Generator().manual_seed(12)
    trial_inputs, _ = random_problem(generator, groups=3, samples=60)  # 3 trials, 2 groups each
    rows = torch.tensor([0, 0, 1, 1, 2, 2])
    targets = torch.randint(0, 3, (6, 60), generator=generator)
    tree_mask = torch.rand(6, 5, 60, generator=generator) < 0.55
    forest = HardForest(HardForestConfig.texplore_code() if texplore else HardForestConfig())
    forest.fit(trial_inputs, targets, tree_mask, torch.ones(6, 3, dtype=torch.bool), torch.arange(6), rows=rows)
    query_rows = torch.tensor([0, 0, 0, 2, 2])  # trial 1 asks nothing
    queries = torch.randint(0, 5, (5, 4), generator=generator).float()
    probs, _ = forest.predict_pairs_with_keys(queries, query_rows, rows)
    assert probs.shape == (5, 2, 5, 3)
    dense = forest.predict(queries[None].expand(3, -1, -1), rows=rows)  # [G, m, Q, K]: every row asks all
    for query, row in enumerate(query_rows.tolist()):
        assert torch.equal(probs[query], dense[2 * row : 2 * row + 2, :, query])
    assert forest.predict_pairs_with_keys(queries[:0], query_rows[:0], rows)[0].shape == (0, 2, 5, 3)
    # Leaf keys: the group and its trees' leaves as the digits of a base-M number.
    same_probs, keys = forest.predict_pairs_with_keys(queries, query_rows, rows)
    assert torch.equal(same_probs, probs)
    num_nodes = forest.trees.num_nodes
    leaves = reference_leaves(forest.trees, queries[None].expand(6, -1, -1))  # [G, m, Q]
    for query, row in enumerate(query_rows.tolist()):
        for column in range(2):
            group = 2 * row + column
            expected = group * num_nodes**5 + sum(
                int(leaves[group, tree, query]) * num_nodes**tree for tree in range(5)
            )
            assert keys[query, column].item() == expected
    wide = HardForest(forest.config, num_trees=30)  # 6 x M^30 > 2^63: no keys
    wide.fit(trial_inputs, targets, tree_mask[:, :1].expand(-1, 30, -1), torch.ones(6, 3, dtype=torch.bool),
             torch.arange(6), rows=rows)
    assert wide.predict_pairs_with_keys(queries, query_rows, rows)[1] is None
    with pytest.raises(ValueError, match="query_rows"):
        forest.predict_pairs_with_keys(queries, query_rows.flip(0), rows)
    with pytest.raises(ValueError, match="rows"):
        forest.predict_pairs_with_keys(queries, query_rows, torch.tensor([0, 0, 1, 2, 2, 2]))


@pytest.mark.parametrize("walkers_per_block, int64_on_growth, routed", [(None, False, False), (7, True, False),
                                                                      (None, True, True)])
def test_a_memo_walks_only_the_trees_regrown_since_and_answers_as_without_it(walkers_per_block, int64_on_growth,
                                                                            routed, monkeypatch):
    """Refits regrow some trees (and make room for more nodes, once switching the table to int64);
    predictions with a memo equal those without, and only the regrown trees are walked again. Each
    way of asking (an expanded view, every group its own queries, groups sharing rows) has a memo."""
    if walkers_per_block is not None:  # subset walks over several blocks
        monkeypatch.setattr(fitted_forest, "_WALKERS_PER_BLOCK", walkers_per_block)
    if routed:  # subsets of trees routed as bit sets
        monkeypatch.setattr(fitted_forest, "_MIN_ROUTED_QUERIES", 1)
    generator = torch.Generator().manual_seed(21)
    config = HardForestConfig()
    groups, total, num_classes = 4, 260, 3
    num_trees = groups * NUM_TREES
    inputs, targets = random_problem(generator, groups=groups, samples=total, num_classes=num_classes)
    tree_mask = torch.rand(groups, NUM_TREES, total, generator=generator) < 0.55
    class_mask, seeds = torch.ones(groups, num_classes, dtype=torch.bool), torch.arange(groups)
    forest = HardForest(config)
    forest.fit(inputs[:, :40], targets[:, :40], tree_mask[..., :40], class_mask, seeds)
    if int64_on_growth:  # int32 table slots for the first layout only
        monkeypatch.setattr(tree_tables, "INT32_LIMIT", 4 * num_trees * forest.trees.num_nodes + 1)
    ways = [  # (inputs, rows) of each way of asking, with its memo
        (torch.randint(-1, 6, (1, 30, 4), generator=generator).float().expand(groups, -1, -1), None),
        (torch.randint(-1, 6, (groups, 30, 4), generator=generator).float(), None),
        (torch.randint(-1, 6, (2, 30, 4), generator=generator).float(), torch.tensor([0, 0, 1, 1])),
    ]
    memos = [QueryMemo() for _ in ways]
    walked = []
    leaf_blocks = FittedForest._leaf_blocks

    def recording_leaf_blocks(self, flat, inputs, rows, trees=None):
        walked.append(None if trees is None else trees.tolist())
        return leaf_blocks(self, flat, inputs, rows, trees)

    monkeypatch.setattr(FittedForest, "_leaf_blocks", recording_leaf_blocks)

    def check(expected_walk):
        for (queries, rows), memo in zip(ways, memos, strict=True):
            walked.clear()
            with_memo = forest.predict(queries, rows=rows, memo=memo)
            assert walked == ([] if expected_walk == [] else [expected_walk])  # nothing to walk: no walk
            assert torch.equal(with_memo, forest.predict(queries, rows=rows))
            assert torch.equal(
                forest.predict_mean(queries, rows=rows, memo=memo), forest.predict_mean(queries, rows=rows)
            )

    check(None)  # empty memos: every tree, as without one
    node_counts = {forest.trees.num_nodes}
    for count in (41, 42, 60, 61, 130, 260):
        refit = torch.arange(groups) != count % groups
        regrow = tree_mask[..., count - 1] | (torch.arange(NUM_TREES) == 0)
        forest.fit(inputs[:, :count], targets[:, :count], tree_mask[..., :count], class_mask, seeds,
                   refit=refit, regrow=regrow, appended=True)
        node_counts.add(forest.trees.num_nodes)
        check((refit[:, None] & regrow).reshape(-1).nonzero().squeeze(1).tolist())
    assert len(node_counts) > 1  # a refit made room for more nodes: the memos' slots moved
    assert forest.fitted.flat().table.dtype == (torch.int64 if int64_on_growth else torch.int32)
    check([])  # nothing regrown: nothing walked
    # Loaded trees are all new to a memo, whether another forest's or the forest's own.
    other = HardForest(config)
    other.fit(inputs, targets, tree_mask, class_mask, seeds + 10)
    for state in (other.state_dict(), forest.state_dict()):
        forest.load_state_dict(state)
        check(list(range(num_trees)))
    # Other rows, then other queries, refill a memo.
    queries, rows = ways[2]
    for changed_queries, changed_rows in ((queries, rows.flip(0)), (queries + 1, rows.flip(0))):
        walked.clear()
        assert torch.equal(forest.predict(changed_queries, rows=changed_rows, memo=memos[2]),
                           forest.predict(changed_queries, rows=changed_rows))
        assert walked == [None, None]


@pytest.mark.parametrize("words_per_block", [1, 2, 16])  # 2: a short last block in the first block's workspace
def test_queries_routed_as_bit_sets_reach_the_leaves_the_walk_reaches(words_per_block, monkeypatch):
    """Threshold and equality tests, every group its own queries or groups sharing rows, 150
    queries (3 words, the last one short), all trees or a subset in any order, trees of more than
    256 leaves (two bytes of code): the routed leaves are the walked ones."""
    monkeypatch.setattr(routing, "WORDS_PER_BLOCK", words_per_block)
    generator = torch.Generator().manual_seed(23)
    inputs, targets = random_problem(generator, groups=3, samples=200, num_values=6, noise=0.4)
    forest = fit_forest(HardForestConfig.texplore_code(), inputs, targets, 3, num_trees=4)
    # One tree grown to purity on 1500 random labels of 2 inputs with 40 values each: ~1000 leaves.
    many_inputs = torch.randint(0, 40, (1, 1500, 2), generator=generator).float()
    many_leaves = fit_forest(HardForestConfig(split_dropout=0.0), many_inputs,
                             torch.randint(0, 3, (1, 1500), generator=generator), 3,
                             torch.ones(1, 1, 1500, dtype=torch.bool))
    queries = torch.randint(-1, 7, (3, 150, 4), generator=generator).float()
    subset, other_subset = torch.tensor([11, 0, 5, 7]), torch.tensor([3, 4])
    asked = [
        (forest, queries, torch.arange(3), None),
        (forest, torch.randint(-1, 7, (2, 150, 4), generator=generator).float(), torch.tensor([1, 0, 1]), None),
        (forest, queries, torch.arange(3), subset),
        (forest, queries, torch.arange(3), other_subset),  # the kept plan is the last subset's only
        (forest, queries, torch.arange(3), subset),
        (many_leaves, torch.randint(-1, 41, (1, 150, 2), generator=generator).float(),
         torch.zeros(1, dtype=torch.int64), None),
    ]
    for model, queries, rows, trees in asked:
        flat = model.fitted.flat()
        monkeypatch.setattr(fitted_forest, "_MIN_ROUTED_QUERIES", 10**9)
        walked = torch.cat(list(model.fitted._leaf_blocks(flat, queries, rows, trees)), dim=1)
        monkeypatch.setattr(fitted_forest, "_MIN_ROUTED_QUERIES", 1)
        routed_blocks = list(model.fitted._leaf_blocks(flat, queries, rows, trees))
        assert len(routed_blocks) == -(-3 // words_per_block)
        assert torch.equal(torch.cat(routed_blocks, dim=1), walked)
        if trees is None:  # the forest mean, each block averaged as soon as it is routed
            every_tree = model.predict(queries, rows=rows)  # [G, m, Q, K]
            tree_sum = sum(every_tree.unbind(1)[1:], every_tree[:, 0])  # in tree order
            assert torch.equal(model.predict_mean(queries, rows=rows), tree_sum / every_tree.shape[1])
    assert many_leaves.fitted.flat().routing_plan().bits > 8


def chain_forest(num_leaves):
    """One tree that tests input 0 <= k + 0.5 for k = 0 .. n - 2, going right each time it fails:
    split k is node 2k, its left child the leaf 2k + 1, and the last right child the leaf 2(n - 1)."""
    splits = num_leaves - 1
    num_nodes = 2 * splits + 1
    node = torch.arange(num_nodes)
    is_split = (node % 2 == 0) & (node < 2 * splits)
    state = {
        "split_input": torch.where(is_split, 0, -1).view(1, 1, -1),
        "threshold": torch.where(is_split, node / 2 + 0.5, math.inf).float().view(1, 1, -1),
        "is_equality": torch.zeros(1, 1, num_nodes, dtype=torch.bool),
        "left": torch.where(is_split, node + 1, node).view(1, 1, -1),
        "right": torch.where(is_split, node + 2, node).view(1, 1, -1),
        "distribution": torch.ones(1, 1, num_nodes, 1),
        "tree_depth": torch.tensor([[splits]]),
        "depth": torch.tensor(splits),
    }
    forest = HardForest(HardForestConfig(), num_trees=1)
    forest.load_state_dict(state)
    return forest


@pytest.mark.parametrize("num_leaves", [1, 2, 3, 5, 9, 256, 257])
def test_routing_a_chain_of_splits_reaches_each_querys_leaf(num_leaves, monkeypatch):
    """Hand-made trees of 2^k and 2^k + 1 leaves (one more code bit; 257: a second byte): query x
    reaches leaf 2x + 1 for 0 <= x < n - 1 (leaf 1 below 0) and the last leaf 2(n - 1) after. 300 queries are routed by
    default (>= 256 per row), 255 walked."""
    forest = chain_forest(num_leaves)
    routed_calls = []
    leaf_slot_blocks = routing.leaf_slot_blocks
    monkeypatch.setattr(routing, "leaf_slot_blocks", lambda *args: routed_calls.append(1) or leaf_slot_blocks(*args))
    value = torch.arange(-2, 298)
    reached = value.clamp_min(0)  # the split that x fails first (below 0: the first)
    expected = torch.where(reached < num_leaves - 1, 2 * reached + 1, 2 * (num_leaves - 1))
    flat = forest.fitted.flat()
    leaves = torch.cat(
        list(forest.fitted._leaf_blocks(flat, value.float().view(1, -1, 1), torch.zeros(1, dtype=torch.int64))), dim=1
    )
    assert routed_calls == [1] and torch.equal(leaves[0].long(), expected)
    assert flat.routing_plan().bits == max(8, (num_leaves - 1).bit_length())
    walked = torch.cat(
        list(forest.fitted._leaf_blocks(flat, value[:255].float().view(1, -1, 1), torch.zeros(1, dtype=torch.int64))),
        dim=1,
    )
    assert routed_calls == [1] and torch.equal(walked[0].long(), expected[:255])


def balanced(shapes):
    """A balanced tree over the given subtree shapes (a power of two of them)."""
    if len(shapes) == 1:
        return shapes[0]
    return balanced(shapes[: len(shapes) // 2]), balanced(shapes[len(shapes) // 2 :])


def chain_sizes(shape):
    """The chains of a `hand_made_forest` shape, left to right."""
    return [shape] if isinstance(shape, int) else chain_sizes(shape[0]) + chain_sizes(shape[1])


def hand_made_forest(shape):
    """One tree of the given shape: an int n is a chain of n leaves, testing x1 <= j + 0.5 for
    j = 0 .. n - 2 with its j-th leaf on the left each time (x1 = j reaches leaf j, from n - 1
    on the last one); a pair (left, right) is a split on x0 between the chains on either side,
    which are numbered left to right (x0 = s reaches chain s). Nodes are numbered breadth first,
    each split's children taking the next pair."""

    # (node, the number of chains in it); node: ("leaf",) or ("split", input, value, left, right)
    def build(shape, first):
        if isinstance(shape, int):
            chain = ("leaf",)
            for j in reversed(range(shape - 1)):
                chain = ("split", 1, j + 0.5, ("leaf",), chain)
            return chain, 1
        left, left_chains = build(shape[0], first)
        right, right_chains = build(shape[1], first + left_chains)
        return ("split", 0, first + left_chains - 0.5, left, right), left_chains + right_chains

    def depth(node):
        return 0 if node[0] == "leaf" else 1 + max(depth(node[3]), depth(node[4]))

    nodes, left, right = [build(shape, 0)[0]], [], []
    for index, node in enumerate(nodes):  # (the list grows as the splits' children are numbered)
        children = (len(nodes), len(nodes) + 1) if node[0] == "split" else (index, index)
        left.append(children[0]), right.append(children[1])
        nodes += list(node[3:])
    is_split = [node[0] == "split" for node in nodes]
    tree_depth = depth(nodes[0])
    state = {
        "split_input": torch.tensor(
            [node[1] if split else -1 for node, split in zip(nodes, is_split, strict=True)]
        ).view(1, 1, -1),
        "threshold": torch.tensor(
            [node[2] if split else math.inf for node, split in zip(nodes, is_split, strict=True)], dtype=torch.float32
        ).view(1, 1, -1),
        "is_equality": torch.zeros(1, 1, len(nodes), dtype=torch.bool),
        "left": torch.tensor(left).view(1, 1, -1),
        "right": torch.tensor(right).view(1, 1, -1),
        "distribution": torch.ones(1, 1, len(nodes), 1),
        "tree_depth": torch.tensor([[tree_depth]]),
        "depth": torch.tensor(tree_depth),
    }
    forest = HardForest(HardForestConfig(), num_trees=1)
    forest.load_state_dict(state)
    return forest


@pytest.mark.parametrize("shape, path_bits, additions", [
    (balanced([8] * 8), 3, 79),  # 64 leaves: 7 splits + 8 subtrees x 9 set bits, against 145 with none
    # 33 leaves do not fit the 32 codes that 3 path bits leave; 2: 3 splits + 192 set bits for 64
    # leaves (all 6-bit codes) + 3 x 181 for 62
    (balanced([33] + [31] * 7), 2, 738),
    ((1, balanced([16] * 4)), 3, 104),  # a leaf at depth 1, shallower than the 3 path bits: 4 + 4 x 25
    (balanced([1, 2, 3, 40]), 0, 91),  # chains, whose splits each part one leaf: no path bits; 8 + 56 + 27
])
def test_routing_hand_made_trees_reaches_each_querys_leaf(shape, path_bits, additions, monkeypatch):
    """Every (chain, position) query reaches its leaf when routed, the tree takes the path bits
    that make the fewest additions that fit, and each level adds in plane order."""
    monkeypatch.setattr(fitted_forest, "_MIN_ROUTED_QUERIES", 1)
    chosen = []
    path_bits_of = routing._path_bits
    monkeypatch.setattr(routing, "_path_bits", lambda *args: chosen.append(path_bits_of(*args)) or chosen[-1])
    forest = hand_made_forest(shape)
    sizes = chain_sizes(shape)
    queries = torch.tensor([[s, j] for s, leaves in enumerate(sizes) for j in range(leaves)]).float().view(1, -1, 2)
    expected = reference_leaves(forest.trees, queries)[0, 0]
    assert torch.unique(expected).numel() == sum(sizes)  # every leaf reached once
    flat = forest.fitted.flat()
    routed = torch.cat(list(forest.fitted._leaf_blocks(flat, queries, torch.zeros(1, dtype=torch.int64))), dim=1)
    assert torch.equal(routed[0].long(), expected)
    plan = flat.routing_plan()
    assert chosen[-1].tolist() == [path_bits]
    assert sum(level.added_child.numel() for level in plan.levels) == additions
    assert all(torch.equal(level.added_plane, level.added_plane.sort().values) for level in plan.levels)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12), st.integers(1, 3), st.integers(0, 200), st.integers(0, 2**31))
def test_codes_of_planes_reads_each_querys_code_from_the_bit_planes(bits, trees, queries, seed):
    codes = torch.randint(0, 2**bits, (trees, queries), generator=torch.Generator().manual_seed(seed))
    planes = routing.pack_bits(((codes.unsqueeze(1) >> torch.arange(bits).view(1, bits, 1)) & 1).bool())
    read = routing.codes_of_planes(planes)
    assert read.dtype == (torch.uint8 if bits <= 8 else torch.int32)
    assert read.shape == (trees, 64 * -(-queries // 64))
    assert torch.equal(read[:, :queries].long(), codes) and not read[:, queries:].any()


def test_a_memo_works_with_loaded_trees_of_another_forest_size():
    generator = torch.Generator().manual_seed(22)
    inputs, targets = random_problem(generator, groups=2, samples=50)
    three = fit_forest(HardForestConfig(), inputs, targets, 3, num_trees=3)
    five = HardForest(HardForestConfig(), num_trees=5)
    five.load_state_dict(three.state_dict())
    memo, queries = QueryMemo(), inputs[:, :10]
    for _ in range(2):  # the second call reuses the memo
        assert torch.equal(five.predict_mean(queries, memo=memo), three.predict_mean(queries))
