"""Tensorized C4.5-style random forests: every tree of every group grown at once, level by level.

A group is one independent forest problem (one trial's model of one state feature); G groups of
m trees each are grown together. The inputs of a Light World model take few distinct values, so
split finding works on histograms of binned inputs:

1. Bin: each input column is ranked by its sorted distinct values (over the rows being fitted;
   every row once appended refits carry the binning over, binning only the new experiences), so
   an input value becomes a small integer bin and "x <= v" becomes "bin <= b" (`Binning`). Every
   (input, bin) that occurs is a cell; an input's cells are consecutive, in value order.
2. Samples: every (tree, experience) pair with `tree_mask` set is routed, a group's experiences
   with the same binned inputs and target as one sample per tree, weighted by their number.
3. Level loop (the only Python loop, over depth): count classes per node; a node is a leaf when
   it is pure or at `max_depth`; otherwise its samples build a sparse histogram, the occupied
   (node, cell) entries with their class counts, whose cumulative sum within each (node, input)
   gives the left/right class counts of every threshold test at once. Entropies give the
   information gain (or gain ratio) of every candidate; candidates are dropped at random
   (`split_dropout`, redrawn per node); the first argmax is the split unless it gains nothing
   (`min_gain`). Samples move to the children.

Candidates at a node are only the values observed among the node's samples (a bin with no sample
at the node is no test), so a group's trees do not depend on the values other groups bring into
the binning. Dropout is counter-based: a candidate is dropped when
`uniform(seed[g], tree, node path, input, value bits, test kind) < split_dropout`, a function of
the group's own seed and the candidate's identity. Fitting B trials together therefore gives the
same trees as fitting each alone.

The fitted forest is flat tensors [G, m, M] (M >= the most nodes of any tree): the split input, the
threshold value, the test kind, the child ids and the leaf class distribution [G, m, M, K]. For
prediction they are mirrored in a `FlatForest`: one node table of all trees, walked deepest trees
first by a fixed number of branch-free gather steps (a leaf's children are itself); from a few
hundred queries on, the queries are routed through it as bit sets instead (`routing`). A refit
rewrites the table rows of the trees it regrew; M grows with room to spare, so a new layout, which
rebuilds the table, is rare.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor

from vanir_torch.model import routing
from vanir_torch.model.base import Forest, QueryMemo
from vanir_torch.model.indices import flatnonzero
from vanir_torch.model.random_streams import float_bits, shift_right_logical, splitmix64

CRITERIA = ("information_gain", "gain_ratio")
CANDIDATE_TESTS = ("threshold", "threshold_and_equality")

# A best score must beat min_gain by this much: a split whose true gain is 0 can come out as
# 1e-16 in floating point, and "nothing gains" must still stop the tree.
_GAIN_TOLERANCE = 1e-9
# Counts and indices are int32 while the values they can take stay below this (int32 gathers
# and index_add_ are faster than int64), int64 past it: a level's histogram counts while its
# total count (sample weights x inputs) does, the routed samples' arrays, the walk's offsets.
_INT32_LIMIT = 2**31
# A level's histogram is counted this many samples at a time (`_slot_counts`).
_SLOT_BLOCK = 65536
# `predict` walks this many (tree, query) walkers at a time (their int32 arrays: 4 MB each).
_WALKERS_PER_BLOCK = 2**20
# From this many queries per row, `predict` routes the queries as bit sets (`routing`) instead of
# walking them: from here routing wins even when its plan is rebuilt after every refit
# (docs/model.md, "Speed").
_MIN_ROUTED_QUERIES = 256
# `predict_mean` sums about this many floats (bags x classes) per `embedding_bag` call: 1 MB,
# which stays in cache until divided into the output (18 groups of 2048 queries at K = 7).
_SUMMED_FLOATS_PER_CALL = 2**18
# Numbers for grown trees, unique across forests: a tree keeps its number until it is regrown.
_TREE_VERSIONS = itertools.count(1)
_LN2 = math.log(2.0)
# Experiences' binned inputs are compared as one packed int64 key (mixed radix) while the number
# of possible keys stays below this, else row by row.
_PACKED_KEY_LIMIT = 2**62


@dataclass(frozen=True)
class HardForestConfig:
    """Hyperparameters of the hard (C4.5-style) random forest."""

    num_trees: int = 5
    """Trees per forest (m)."""
    split_dropout: float = 0.2
    """Fraction of the candidate splits left out at random at each node, redrawn per node."""
    criterion: str = "information_gain"
    """Split score: "information_gain" (the paper) or "gain_ratio" (C4.5 gain ratio, texplore_code)."""
    candidate_tests: str = "threshold"
    """"threshold" (x <= v, the paper) or "threshold_and_equality" (x <= v and x == v, texplore_code)."""
    min_gain: float = 0.0
    """A node splits only if its best score exceeds this (0: stop when nothing gains; texplore_code 1e-4)."""
    max_depth: int = 32
    """Safety bound on tree depth (not a tuning knob; at most 62 so node path codes fit int64)."""
    max_bins: int = 4096
    """Most distinct values one input may take in a fit; more raises ValueError."""
    histogram_budget: int = 1 << 24
    """Most histogram cells built at once (< 2**31); nodes of a level are processed in chunks to respect it."""

    def __post_init__(self) -> None:
        if self.num_trees < 1:
            raise ValueError(f"num_trees must be >= 1, got {self.num_trees}")
        if not 0.0 <= self.split_dropout < 1.0:
            raise ValueError(f"split_dropout must be in [0, 1), got {self.split_dropout}")
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")
        if self.candidate_tests not in CANDIDATE_TESTS:
            raise ValueError(f"candidate_tests must be one of {CANDIDATE_TESTS}, got {self.candidate_tests!r}")
        if self.min_gain < 0.0:
            raise ValueError(f"min_gain must be >= 0, got {self.min_gain}")
        if not 1 <= self.max_depth <= 62:
            raise ValueError(f"max_depth must be in [1, 62], got {self.max_depth}")
        if self.max_bins < 2:
            raise ValueError(f"max_bins must be >= 2, got {self.max_bins}")
        if not 1 <= self.histogram_budget < 2**31:
            raise ValueError(f"histogram_budget must be in [1, 2**31), got {self.histogram_budget}")

    @classmethod
    def texplore_code(cls, **overrides) -> "HardForestConfig":
        """The behaviour of the authors' C++ C45Tree: gain ratio, x <= v and x == v, min gain 1e-4."""
        preset = cls(criterion="gain_ratio", candidate_tests="threshold_and_equality", min_gain=1e-4)
        return replace(preset, **overrides)


@dataclass
class HardTrees:
    """A fitted forest as flat tensors; node 0 of each tree is its root.

    split_input [G, m, M] int64: the input a node tests, -1 at a leaf. threshold [G, m, M] float32:
    the test's value v (+inf at a leaf, so every query goes "left" to itself). is_equality
    [G, m, M] bool: the test is x == v instead of x <= v. left, right [G, m, M] int64: child node ids
    (a leaf's children are itself). distribution [G, m, M, K] float32: the class distribution of
    the node's training samples. tree_depth [G, m] int64: each tree's depth (0 for a single leaf).
    depth: the depth of the deepest tree (prediction steps).
    """

    split_input: Tensor
    threshold: Tensor
    is_equality: Tensor
    left: Tensor
    right: Tensor
    distribution: Tensor
    tree_depth: Tensor
    depth: int

    @property
    def num_nodes(self) -> int:
        """M, the node slots per tree."""
        return self.split_input.shape[2]

    def padded(self, num_nodes: int, num_classes: int) -> "HardTrees":
        """The same trees with M raised to `num_nodes` and K to `num_classes` (new slots unused)."""
        groups, trees, nodes = self.split_input.shape
        extra_nodes = num_nodes - nodes
        extra_classes = num_classes - self.distribution.shape[3]
        if extra_nodes == 0 and extra_classes == 0:
            return self
        device = self.split_input.device
        self_ids = torch.arange(nodes, num_nodes, device=device).expand(groups, trees, extra_nodes)

        def pad(table: Tensor, fill: float | int | bool) -> Tensor:
            filler = torch.full((groups, trees, extra_nodes), fill, dtype=table.dtype, device=device)
            return torch.cat([table, filler], dim=2)

        distribution = torch.nn.functional.pad(self.distribution, (0, extra_classes, 0, extra_nodes))
        return HardTrees(
            split_input=pad(self.split_input, -1),
            threshold=pad(self.threshold, math.inf),
            is_equality=pad(self.is_equality, False),
            left=torch.cat([self.left, self_ids], dim=2),
            right=torch.cat([self.right, self_ids], dim=2),
            distribution=distribution,
            tree_depth=self.tree_depth.clone(),
            depth=self.depth,
        )

    def index_select(self, groups: Tensor) -> "HardTrees":
        """The trees of the given groups [g] (depth stays that of all trees)."""
        tables = {
            field.name: getattr(self, field.name).index_select(0, groups)
            for field in fields(self)
            if field.name != "depth"
        }
        return HardTrees(**tables, depth=self.depth)

    def state_dict(self) -> dict[str, Tensor]:
        """The tables as plain tensors (depth as a 0-d int64 tensor)."""
        # Copies: later refits rewrite the fitted tables in place.
        state = {field.name: getattr(self, field.name).clone() for field in fields(self) if field.name != "depth"}
        state["depth"] = torch.tensor(self.depth, dtype=torch.int64)
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> "HardTrees":
        """Inverse of `state_dict` (a state without tree_depth gets every tree the deepest depth)."""
        tables = {name: tensor for name, tensor in state.items() if name != "depth"}
        depth = int(state["depth"])
        if "tree_depth" not in tables:
            tables["tree_depth"] = torch.full(tables["split_input"].shape[:2], depth, dtype=torch.int64)
        return cls(**tables, depth=depth)


@dataclass
class FlatForest:
    """`HardTrees` as a node table for prediction, kept in step with the trees by `update`.

    A node is 4 consecutive int32 (int64 if too big) entries `[test, left, right, 0]`, so a step's
    two lookups hit one cache line, at slot tree * M + node: the trees' own [T, M] layout, so a
    refit that regrows a few trees rewrites only their slots instead of rebuilding the table. A
    walker holds its node's address a = 4 * slot: its test is `table[a]`, its child r is
    `table[a + 1 + r]` (an address again). Walkers go in position order, deepest tree first, so
    step k of the gather loop moves only the walkers of the `active_trees[k]` trees deeper than k
    (a prefix, no compaction). The distinct (input, value, kind) tests of the split nodes are
    numbered as they first appear: an update appends its new ones and keeps the old numbers (a
    number no tree uses any more stays taken until a rebuild; there is at most one per distinct
    test). A query's outcome of every test is computed once per call. A leaf's children are
    itself and its test is test 0 (input 0 <= +inf: always "left").

    test_key [U] int64: (input << 34) | (value bits << 1) | is_equality of each test;
    test_input [U] int64, test_value [U] float32, test_is_equality [U] bool: the same, unpacked.
    table [4 * T * M]. root [T]: the roots' addresses in position order. distribution [T * M, K]:
    the trees' distributions (rebound at every update). position_tree [T]: the tree g * m + t at
    each position, tree_group [T] its group, position_depth [T] its depth (nonincreasing);
    tree_position [T]: the position of tree g * m + t.
    """

    test_key: Tensor
    test_input: Tensor
    test_value: Tensor
    test_is_equality: Tensor
    has_equality: bool
    table: Tensor
    root: Tensor
    distribution: Tensor
    position_tree: Tensor
    tree_group: Tensor
    tree_position: Tensor
    position_depth: Tensor
    active_trees: list[int]
    # Routing plans, built on first use until the next update: every tree's, and the last subset's.
    _routing_plan: routing.RoutingPlan | None = field(default=None, repr=False, compare=False)
    _subset_plan: tuple[Tensor, routing.RoutingPlan] | None = field(default=None, repr=False, compare=False)

    @classmethod
    def of(cls, trees: HardTrees) -> "FlatForest":
        groups, trees_per_group, num_nodes = trees.split_input.shape
        num_slots = groups * trees_per_group * num_nodes
        device = trees.split_input.device
        index_type = torch.int32 if 4 * num_slots < _INT32_LIMIT else torch.int64
        leaf_key = _test_keys(torch.zeros(1, dtype=torch.int64, device=device), torch.tensor([math.inf], device=device),
                              torch.zeros(1, dtype=torch.bool, device=device))
        empty = torch.empty(0, device=device)
        flat = cls(
            test_key=empty, test_input=empty, test_value=empty, test_is_equality=empty, has_equality=False,
            table=torch.zeros(4 * num_slots, dtype=index_type, device=device), root=empty, distribution=empty,
            position_tree=empty, tree_group=empty, tree_position=empty, position_depth=empty, active_trees=[],
        )
        flat._set_tests(leaf_key)
        flat.update(trees, torch.arange(groups * trees_per_group, device=device))
        return flat

    def update(self, trees: HardTrees, changed_trees: Tensor) -> None:
        """Rewrite the slots of the trees `changed_trees` [c] (ids g * m + t) from `trees`, which
        has the layout (G, m, M, K) this table was built for, and re-sort the trees by depth."""
        groups, trees_per_group, num_nodes = trees.split_input.shape
        device = trees.split_input.device
        # Only the used slots: a tree with s splits uses local ids 0 .. 2s (children take
        # consecutive ids); the slots past them are never reached.
        splits = (trees.split_input.reshape(-1, num_nodes).index_select(0, changed_trees) >= 0).sum(dim=1)
        used = 1 + 2 * splits
        first = torch.cumsum(used, dim=0) - used
        tree_of_slot = torch.repeat_interleave(used)
        local = torch.arange(tree_of_slot.numel(), device=device) - first.index_select(0, tree_of_slot)
        slot = changed_trees.index_select(0, tree_of_slot) * num_nodes + local
        split_input, threshold, is_equality, left, right = (
            getattr(trees, name).reshape(-1).index_select(0, slot)
            for name in ("split_input", "threshold", "is_equality", "left", "right")
        )
        tree_start = slot - slot % num_nodes
        # A leaf's key (input -1 -> 0, +inf, "<=") is test 0's; split thresholds are finite.
        test = self._number_tests(_test_keys(split_input.clamp_min(0), threshold, is_equality))
        rows = torch.stack([test, 4 * (tree_start + left), 4 * (tree_start + right), torch.zeros_like(test)], dim=1)
        self.table.view(-1, 4).index_copy_(0, slot, rows.to(self.table.dtype))
        self.distribution = trees.distribution.reshape(-1, trees.distribution.shape[3])  # rebound at every update

        num_trees = groups * trees_per_group
        tree_depth = trees.tree_depth.reshape(num_trees)
        order = torch.sort(tree_depth, descending=True, stable=True).indices  # position -> tree
        self.position_tree = order
        self.tree_group = order // trees_per_group
        self.tree_position = torch.empty_like(order)
        self.tree_position[order] = torch.arange(num_trees, device=device)
        self.root = (4 * num_nodes * order).to(self.table.dtype)
        self.position_depth = tree_depth.index_select(0, order)
        self.active_trees = _deeper_than_each_step(self.position_depth)
        self._routing_plan = self._subset_plan = None

    def routing_plan(self, trees: Tensor | None = None) -> routing.RoutingPlan:
        """The bit-set routing plan of trees [P] (ids g * m + t; None: all, in id order). The last
        one of each kind is kept until the next update (a probe asks chunk after chunk)."""
        if trees is not None:
            if self._subset_plan is None or not torch.equal(self._subset_plan[0], trees):
                roots = self.root.index_select(0, self.tree_position.index_select(0, trees))
                self._subset_plan = (trees.clone(), routing.RoutingPlan.of(self.table, roots))
            return self._subset_plan[1]
        if self._routing_plan is None:
            self._routing_plan = routing.RoutingPlan.of(self.table, self.root.index_select(0, self.tree_position))
        return self._routing_plan

    def _set_tests(self, test_key: Tensor) -> None:
        """Number the tests with keys test_key [U] 0 .. U-1 (the unpacked fields follow)."""
        self.test_key = test_key
        value_bits = ((test_key >> 1) & 0xFFFFFFFF).to(torch.int32)  # low 32 bits: the float's pattern
        self.test_input = test_key >> 34
        self.test_value = value_bits.view(torch.float32)
        self.test_is_equality = (test_key & 1).bool()
        self.has_equality = bool(self.test_is_equality.any())

    def _number_tests(self, keys: Tensor) -> Tensor:
        """The test number of each key [n], numbering the keys not seen before after the others."""
        known, position = torch.sort(self.test_key)
        index = torch.searchsorted(known, keys).clamp_max(known.numel() - 1)
        found = known.index_select(0, index) == keys
        if not bool(found.all()):
            self._set_tests(torch.cat([self.test_key, torch.unique(keys[~found])]))
            known, position = torch.sort(self.test_key)
            index = torch.searchsorted(known, keys)
        return position.index_select(0, index)

    def test_outcomes(self, inputs: Tensor) -> Tensor:
        """The outcome of every distinct test for every query, [R, Q, U] bool ("right" is True):
        inputs [R, Q, D]."""
        tested = inputs.float().index_select(2, self.test_input)
        if self.has_equality:
            outcome = torch.where(self.test_is_equality, tested != self.test_value, tested > self.test_value)
        else:
            outcome = tested > self.test_value
        return outcome

    def walk_block(self, outcome: Tensor, root: Tensor, tree_row: Tensor, active_trees: list[int]) -> Tensor:
        """Some trees' leaves for a block of queries: outcome [R, q, U] (`test_outcomes`); the
        trees' roots [P] in position order (`root`, or a subsequence of it), the outcome row each
        reads tree_row [P], and how many are deeper than each step k, active_trees (see
        `active_trees`) -> leaf nodes [P, q]."""
        rows, queries, num_tests = outcome.shape
        # Added to addresses, so converted to the address type once, not per step. A block's
        # outcomes fit in cache, so their layout [R, q, U] (a test's offset is the test itself)
        # costs nothing.
        outcome = outcome.reshape(-1).to(self.table.dtype)
        # base: offset of each walker's (row, query, test 0) in `outcome`; walkers [T, q] in depth order.
        base_type = torch.int32 if outcome.numel() < _INT32_LIMIT else torch.int64
        query_offset = torch.arange(0, queries * num_tests, num_tests, dtype=base_type, device=outcome.device)
        base = (tree_row.to(base_type) * (queries * num_tests)).unsqueeze(1).add(query_offset).view(-1)
        address = root.repeat_interleave(queries)
        active_walkers = [trees * queries for trees in active_trees]
        return self.walk(outcome, address, base, active_walkers).view(root.numel(), queries)

    def walk(self, outcome: Tensor, address: Tensor, base: Tensor, active_walkers: list[int]) -> Tensor:
        """The depth-bounded gather loop: walkers start at `address` (their trees' roots, in
        position order, so step k moves the prefix `active_walkers[k]` of the walkers whose trees
        are deeper than k); a walker at node a goes right where outcome[base + test(a)] is 1.
        Returns each walker's leaf node [W]."""
        children = self.table[1:]  # children[a + r] = table[a + 1 + r]
        for count in active_walkers:
            walkers = address[:count]
            test = self.table.index_select(0, walkers).to(base.dtype).add_(base[:count])
            goes_right = outcome.index_select(0, test)
            torch.index_select(children, 0, walkers + goes_right, out=walkers)
        return address >> 2


def _deeper_than_each_step(depth: Tensor) -> list[int]:
    """How many of the trees of depths [P] (nonincreasing) are deeper than k, for each step k of
    the deepest's walk: the prefix of walkers that step k moves."""
    shallower = torch.cumsum(torch.bincount(depth), dim=0)  # [deepest + 1]: trees of depth <= k
    return (depth.numel() - shallower[:-1]).tolist()


@dataclass
class Binning:
    """The inputs of a fit as value bins: each input's values ranked among its distinct values (over
    the rows binned), so "x <= v" becomes "bin <= b".

    Experiences are numbered sample-major, id = sample * R + row (inputs [R, N, D]), so the
    experiences appended since a fit take the ids after the old ones and `extended` bins only them.
    bins [N * R, D] int64; bin_values [D, bins] float32, each input's distinct values ascending,
    +inf past its last.
    """

    bins: Tensor
    bin_values: Tensor
    num_rows: int
    samples: int
    _distinct_rows: "DistinctRows | None" = field(default=None, repr=False, compare=False)

    def distinct_row_ids(self) -> tuple[Tensor, int]:
        """Each experience's id among the distinct binned inputs of its row, [N * R] int64 (ids
        0, 1, ... per row), and the most distinct inputs a row has. Computed once per binning,
        and carried over to an extended binning, which numbers only the new experiences."""
        if self._distinct_rows is None:
            self._distinct_rows = DistinctRows.of(self.bins, self.num_rows)
        return self._distinct_rows.ids, self._distinct_rows.most

    @classmethod
    def of(cls, inputs: Tensor, max_bins: int) -> "Binning":
        """Bin inputs [R, N, D] (ValueError if one is not finite or an input has > max_bins values)."""
        num_rows, samples, num_inputs = inputs.shape
        columns = _sample_major_columns(inputs)
        if columns.shape[1] == 0:
            return cls(columns.T.long(), torch.full((num_inputs, 1), math.inf, device=columns.device), num_rows, 0)
        sorted_values, order = columns.sort(dim=1)  # rows are contiguous: a fast sort per input
        is_new = torch.ones_like(sorted_values, dtype=torch.bool)
        is_new[:, 1:] = sorted_values[:, 1:] != sorted_values[:, :-1]
        rank_sorted = torch.cumsum(is_new, dim=1) - 1
        num_bins = int(rank_sorted[:, -1].max()) + 1
        if num_bins > max_bins:
            raise ValueError(f"an input takes {num_bins} distinct values, more than max_bins={max_bins}")
        bins = torch.empty_like(rank_sorted).scatter_(1, order, rank_sorted)
        bin_values = torch.full((num_inputs, num_bins), math.inf, device=columns.device)
        bin_values.scatter_(1, rank_sorted, sorted_values)
        return cls(bins.T.contiguous(), bin_values, num_rows, samples)

    def extends_to(self, inputs: Tensor) -> bool:
        """Whether inputs [R, N', D] could be these inputs with samples appended (same R and D, N' >= N)."""
        num_rows, samples, num_inputs = inputs.shape
        return num_rows == self.num_rows and num_inputs == self.bins.shape[1] and samples >= self.samples

    def extended(self, inputs: Tensor, max_bins: int) -> "Binning":
        """The binning of inputs [R, N', D] whose first N samples are the ones binned here: the new
        samples' bins are found by search; a value not seen before rebins everything."""
        new = _sample_major_columns(inputs[:, self.samples :])
        bin_of_new = torch.searchsorted(self.bin_values, new)
        found = self.bin_values.gather(1, bin_of_new.clamp_max(self.bin_values.shape[1] - 1)) == new
        if not bool(found.all()):
            return Binning.of(inputs, max_bins)
        distinct_rows = None
        if self._distinct_rows is not None and self._distinct_rows.keys is not None:
            distinct_rows = self._distinct_rows.extended(bin_of_new.T, self.num_rows)
        return Binning(torch.cat([self.bins, bin_of_new.T]), self.bin_values, self.num_rows, inputs.shape[1],
                       distinct_rows)


@dataclass
class DistinctRows:
    """Each experience's id among the distinct binned inputs of its row, kept as experiences are
    appended (experience n * R + r is row r's n-th).

    ids [N * R] int64: ids 0, 1, ... within each row; most: the most ids a row has. When an
    experience's bins pack into one int64 key (mixed radix, `radix` = bins per input, the row
    most significant), the keys seen are kept sorted (keys [U]) with their ids (key_ids [U]) and
    each row's count of ids (per_row [R]), so that `extended` numbers only the new experiences;
    otherwise (keys None) rows are compared whole and a new binning starts afresh.
    """

    ids: Tensor
    most: int
    radix: list[int] | None = None
    keys: Tensor | None = None
    key_ids: Tensor | None = None
    per_row: Tensor | None = None

    @classmethod
    def of(cls, bins: Tensor, num_rows: int) -> "DistinctRows":
        device = bins.device
        if bins.shape[0] == 0:
            return cls(torch.zeros(0, dtype=torch.int64, device=device), 0)
        row = torch.arange(bins.shape[0], device=device) % num_rows
        radix = (bins.amax(dim=0) + 1).tolist()
        if math.prod(radix) * num_rows >= _PACKED_KEY_LIMIT:  # too many values to pack: rows compared whole
            distinct, inverse = torch.unique(torch.cat([row.unsqueeze(1), bins], dim=1), dim=0, return_inverse=True)
            ids, _ = _rank_within_rows(inverse, distinct[:, 0], num_rows)
            return cls(ids, int(torch.bincount(distinct[:, 0], minlength=num_rows).max()))
        keys, inverse = torch.unique(_packed_keys(bins, row, radix), return_inverse=True)
        key_row = keys // math.prod(radix)
        ids, key_ids = _rank_within_rows(inverse, key_row, num_rows)
        per_row = torch.bincount(key_row, minlength=num_rows)
        return cls(ids, int(per_row.max()), radix, keys, key_ids, per_row)

    def extended(self, new_bins: Tensor, num_rows: int) -> "DistinctRows":
        """The ids after appending experiences with bins new_bins [n * R, D] (the same bins'
        layout): a key seen before keeps its id, a new one takes its row's next ids."""
        assert self.keys is not None and self.key_ids is not None and self.per_row is not None and self.radix
        device = new_bins.device
        row = (self.ids.numel() + torch.arange(new_bins.shape[0], device=device)) % num_rows
        key = _packed_keys(new_bins, row, self.radix)
        at = torch.searchsorted(self.keys, key).clamp_max(self.keys.numel() - 1)  # keys: never empty
        found = self.keys.index_select(0, at) == key
        new_ids = self.key_ids.index_select(0, at)
        keys, key_ids, per_row = self.keys, self.key_ids, self.per_row
        if not bool(found.all()):
            unseen = flatnonzero(~found)
            fresh, inverse = torch.unique(key.index_select(0, unseen), return_inverse=True)
            fresh_row = fresh // math.prod(self.radix)
            _, rank = _rank_within_rows(inverse, fresh_row, num_rows)
            fresh_ids = per_row.index_select(0, fresh_row) + rank
            new_ids = new_ids.index_copy(0, unseen, fresh_ids.index_select(0, inverse))
            keys, order = torch.sort(torch.cat([keys, fresh]))
            key_ids = torch.cat([key_ids, fresh_ids]).index_select(0, order)
            per_row = per_row + torch.bincount(fresh_row, minlength=num_rows)
        return DistinctRows(torch.cat([self.ids, new_ids]), int(per_row.max()), self.radix, keys, key_ids, per_row)


def _packed_keys(bins: Tensor, row: Tensor, radix: list[int]) -> Tensor:
    """One int64 key per experience, bins [n, D] of rows row [n]: row, then the bins, in mixed radix."""
    place_values = torch.tensor([math.prod(radix[d + 1 :]) for d in range(len(radix))], device=bins.device)
    return row * math.prod(radix) + (bins * place_values).sum(dim=1)


def _rank_within_rows(inverse: Tensor, distinct_row: Tensor, num_rows: int) -> tuple[Tensor, Tensor]:
    """Distinct values sorted by row first (distinct_row [U] nondecreasing: each value's row), each
    item's value inverse [n] -> each item's value's rank within its row [n], and each value's [U]."""
    per_row = torch.bincount(distinct_row, minlength=num_rows)
    first = torch.cumsum(per_row, dim=0) - per_row
    value_rank = torch.arange(distinct_row.numel(), device=distinct_row.device) - first.index_select(0, distinct_row)
    return value_rank.index_select(0, inverse), value_rank


def _sample_major_columns(inputs: Tensor) -> Tensor:
    """inputs [R, N, D] -> float32 columns [D, N * R], value n * R + r of column d being
    inputs[r, n, d]; ValueError if one is not finite."""
    num_rows, samples, num_inputs = inputs.shape
    # + 0.0: -0.0 becomes 0.0, so the two zeros are one value.
    rows = inputs.transpose(0, 1).reshape(samples * num_rows, num_inputs).float() + 0.0
    if not torch.isfinite(rows).all():
        raise ValueError("inputs must be finite, got NaN or inf")
    return rows.T.contiguous()  # each input's values contiguous, for its sort


def _test_keys(split_input: Tensor, threshold: Tensor, is_equality: Tensor) -> Tensor:
    """One int64 key per test (input, value, kind): (input << 34) | (value bits << 1) | is_equality."""
    return (split_input << 34) | ((float_bits(threshold) & 0xFFFFFFFF) << 1) | is_equality.long()


@dataclass
class Cells:
    """The histogram layout of one fit: every (input, value bin) pair that occurs is a cell, the
    cells of an input consecutive in value order (an input with few values takes few cells).

    input, bin, value_key [cells] int64: the cell's input, its bin, the value's bits (for the
    dropout hash). row_cell [rows, D] int32: the cell of each experience row's value of each input.
    """

    input: Tensor
    bin: Tensor
    value_key: Tensor
    row_cell: Tensor
    num_inputs: int

    @classmethod
    def of(cls, bins: Tensor, bin_values: Tensor) -> "Cells":
        num_inputs = bin_values.shape[0]
        device = bin_values.device
        bins_per_input = torch.isfinite(bin_values).sum(dim=1).clamp_min(1)  # [D]
        first_cell = torch.cumsum(bins_per_input, dim=0) - bins_per_input
        cell_input = torch.arange(num_inputs, device=device).repeat_interleave(bins_per_input)
        cell_bin = torch.arange(cell_input.numel(), device=device) - first_cell[cell_input]
        # int32: a chunk's (class, node, cell) slots stay below histogram_budget (< 2**31).
        row_cell = (bins + first_cell).int()
        return cls(
            input=cell_input,
            bin=cell_bin,
            value_key=float_bits(bin_values[cell_input, cell_bin]),
            row_cell=row_cell,
            num_inputs=num_inputs,
        )


@dataclass
class _RememberedLeaves:
    """A hard forest's `QueryMemo` contents: every tree's leaf [T, Q] (table slots tree * M + node,
    trees in id order) for the queries inputs [R, Q, D] read by rows [G], walked when the trees
    had the versions tree_version [T] and M = num_nodes node slots each."""

    inputs: Tensor
    rows: Tensor
    tree_version: Tensor
    num_nodes: int
    leaf: Tensor

    def matches(self, inputs: Tensor, rows: Tensor, num_trees: int) -> bool:
        """Whether these are leaves of num_trees trees (some perhaps regrown since) for the same
        queries."""
        return (
            self.inputs.device == inputs.device and torch.equal(self.inputs, inputs)
            and torch.equal(self.rows, rows) and self.tree_version.numel() == num_trees
        )

    def slots(self, num_nodes: int, dtype: torch.dtype) -> Tensor:
        """The leaves as slots of a table with num_nodes slots per tree (a refit may have made
        room for more nodes; node ids stay)."""
        leaf = self.leaf.to(dtype)
        if num_nodes == self.num_nodes:
            return leaf
        # Row t holds tree t's slots t * M_old + node: moved by t * (M_new - M_old).
        tree = torch.arange(leaf.shape[0], dtype=dtype, device=leaf.device)
        return leaf + tree.mul_(num_nodes - self.num_nodes).unsqueeze(1)


class HardForest(Forest):
    """G independent C4.5-style random forests of m trees, fitted and queried as tensors."""

    def __init__(self, config: HardForestConfig | None = None, device: torch.device | str = "cpu") -> None:
        self.config = config if config is not None else HardForestConfig()
        self.num_trees = self.config.num_trees
        self.device = torch.device(device)
        self.trees: HardTrees | None = None
        self._flat: FlatForest | None = None  # the prediction table of `trees`, built on first use
        self._node_records: Tensor | None = None  # `predict_in_groups`' node table, built on first use
        # [G, m] int64: N of the fit that last grew each tree (None: unknown, e.g. after a load).
        self._grown_samples: Tensor | None = None
        self._binning: Binning | None = None  # the last fit's binned inputs, for appended refits
        # [G * m] int64: each tree's number from _TREE_VERSIONS, new whenever the tree is grown, so
        # that a QueryMemo's leaves of a tree are valid while its number is the same.
        self._tree_version: Tensor | None = None
        self._histogram_memory = _ReusedMemory()  # every level's histogram, in turn

    @property
    def num_groups(self) -> int:
        return 0 if self.trees is None else self.trees.split_input.shape[0]

    # ------------------------------------------------------------------ fitting
    def fit(
        self,
        inputs: Tensor,
        targets: Tensor,
        tree_mask: Tensor,
        class_mask: Tensor,
        seeds: Tensor,
        refit: Tensor | None = None,
        rows: Tensor | None = None,
        regrow: Tensor | None = None,
        appended: bool = False,
        input_mask: Tensor | None = None,
    ) -> None:
        """Grow every tree of the selected groups (see `Forest.fit` for the shapes, and for
        input_mask [G, D] bool, the inputs each group's trees may split on).

        rows [G] int64 (optional): group g's experiences are inputs[rows[g]], so inputs is
        [R, N, D] for any R (a trial's features share one copy). Only the selected groups' data
        is read, so a refit costs what the refitted groups cost (an appended refit also bins and
        validates the new experiences of the other rows, so that its binning carries over). regrow
        [G, m] bool (optional, with refit): in the refitted groups, only these trees are regrown; the caller vouches
        that the others would come out as they are (their samples did not change). appended (with
        refit): the caller vouches that since the last fit experiences were only appended (the
        first N' inputs, targets and tree_mask entries, N' that fit's N, are unchanged); a regrown
        tree then regrows only the nodes whose samples changed, reusing the rest of its old tree
        (the same trees a full regrowth gives: a node's subtree depends only on its samples).

        A tree with no samples is a single leaf holding the class distribution of all of its
        group's experiences (those in any tree), or the uniform distribution over the existing
        classes when the group has none.
        """
        groups, num_classes = self._check_fit_shapes(inputs, targets, tree_mask, class_mask, seeds, refit, rows)
        self._node_records = None
        if rows is None and groups > 1 and inputs.stride(0) == 0:  # an expanded view: one shared copy
            inputs, rows = inputs[:1], torch.zeros(groups, dtype=torch.int64, device=inputs.device)
        if rows is None:
            rows = torch.arange(groups, device=inputs.device)
        selected = None if refit is None else refit.nonzero().squeeze(1)
        if regrow is not None and (
            refit is None or regrow.shape != (groups, self.num_trees) or regrow.dtype != torch.bool
        ):
            raise ValueError(f"regrow must be bool [G, m] = ({groups}, {self.num_trees}) and come with refit")
        if input_mask is not None and (input_mask.shape != (groups, inputs.shape[2]) or input_mask.dtype != torch.bool):
            raise ValueError(f"input_mask must be bool [G, D] = ({groups}, {inputs.shape[2]}), got "
                             f"{input_mask.dtype} {tuple(input_mask.shape)}")
        if selected is not None:
            regrow = torch.ones(groups, self.num_trees, dtype=torch.bool) if regrow is None else regrow
            rows, targets, tree_mask, class_mask, seeds, regrow = (
                table.index_select(0, selected.to(table.device))
                for table in (rows, targets, tree_mask, class_mask, seeds, regrow)
            )
            if input_mask is not None:
                input_mask = input_mask.index_select(0, selected.to(input_mask.device))
        used = _in_some_tree(tree_mask)  # [g, N]: the experiences in some tree
        self._check_fit_values(targets, used, class_mask)
        prior = self._prior_distribution(targets, used, class_mask)
        samples = targets.shape[1]
        if selected is None:
            self._flat = None
            self._new_versions(groups * self.num_trees)  # first: a memo never trusts trees grown after
            self.trees = self._grow(*self._binned(inputs, rows, appended), targets, tree_mask, prior, seeds,
                                    input_mask=input_mask)
            self._grown_samples = torch.full((groups, self.num_trees), samples, dtype=torch.int64, device=self.device)
            return
        assert self.trees is not None  # _check_fit_shapes guarantees it
        num_nodes = self.trees.num_nodes
        regrow = regrow.to(self.device)
        if selected.numel() > 0:
            previous = None
            if appended and self._grown_samples is not None:
                selected_here = selected.to(self.device)
                previous = (
                    self.trees.index_select(selected_here), self._grown_samples.index_select(0, selected_here)
                )
            binning, group_row = self._binned(inputs, rows, appended)
            grown = self._grow(binning, group_row, targets, tree_mask, prior, seeds, regrow, previous, input_mask)
            if grown.num_nodes > num_nodes:  # with room to spare: a new layout rebuilds the prediction table
                num_nodes = grown.num_nodes + grown.num_nodes // 4
        kept = self.trees.padded(num_nodes, num_classes)
        if selected.numel() > 0:
            grown = grown.padded(num_nodes, num_classes)
            group, tree = regrow.nonzero(as_tuple=True)
            kept_group = selected.to(self.device)[group]
            self._tree_version[kept_group * self.num_trees + tree] = next(_TREE_VERSIONS)  # before the trees change
            for name in ("split_input", "threshold", "is_equality", "left", "right", "distribution", "tree_depth"):
                getattr(kept, name)[kept_group, tree] = getattr(grown, name)[group, tree]
            kept.depth = int(kept.tree_depth.max())
            if self._grown_samples is not None:
                self._grown_samples[kept_group, tree] = samples
            if self._flat is not None and kept is self.trees:  # same layout: rewrite the regrown trees only
                self._flat.update(kept, kept_group * self.num_trees + tree)
        if kept is not self.trees:
            self._flat = None  # a new layout (more nodes or classes): rebuilt on the next predict
        self.trees = kept

    def _new_versions(self, num_trees: int) -> None:
        """Number all num_trees trees anew (they are all being grown, or loaded)."""
        self._tree_version = torch.full((num_trees,), next(_TREE_VERSIONS), dtype=torch.int64, device=self.device)

    def _binned(self, inputs: Tensor, rows: Tensor, appended: bool) -> tuple[Binning, Tensor]:
        """The binned inputs and each grown group's row in them. An appended refit extends the last
        fit's binning, which covers every row (so it bins and validates the new experiences of all
        rows); otherwise only the rows the groups read are binned, and kept if that is all of them."""
        if appended and self._binning is not None and self._binning.extends_to(inputs):
            binning, group_row = self._binning.extended(inputs.to(self.device), self.config.max_bins), rows
        else:
            used_rows, group_row = torch.unique(rows, return_inverse=True)
            read = inputs.index_select(0, used_rows.to(inputs.device)).to(self.device)
            binning = Binning.of(read, self.config.max_bins)
        self._binning = binning if binning.num_rows == inputs.shape[0] else None
        return binning, group_row

    def _check_fit_shapes(self, inputs, targets, tree_mask, class_mask, seeds, refit, rows) -> tuple[int, int]:
        """ValueError on bad shapes or dtypes (no tensor work); returns G, K."""
        if inputs.dim() != 3:
            raise ValueError(f"inputs must be [G, N, D], got shape {tuple(inputs.shape)}")
        groups = targets.shape[0] if targets.dim() == 2 else inputs.shape[0]
        samples = inputs.shape[1]
        if rows is None and inputs.shape[0] != groups:
            raise ValueError(f"inputs must be [G={groups}, N, D] without rows, got shape {tuple(inputs.shape)}")
        if rows is not None and (rows.shape != (groups,) or rows.dtype != torch.int64):
            raise ValueError(f"rows must be int64 [G] = ({groups},), got {rows.dtype} {tuple(rows.shape)}")
        if targets.shape != (groups, samples):
            raise ValueError(f"targets must be [G, N] = {(groups, samples)}, got {tuple(targets.shape)}")
        if tree_mask.shape != (groups, self.num_trees, samples) or tree_mask.dtype != torch.bool:
            raise ValueError(
                f"tree_mask must be bool [G, m, N] = {(groups, self.num_trees, samples)}, "
                f"got {tree_mask.dtype} {tuple(tree_mask.shape)}"
            )
        if class_mask.dim() != 2 or class_mask.shape[0] != groups or class_mask.dtype != torch.bool:
            raise ValueError(f"class_mask must be bool [G, K], got {class_mask.dtype} {tuple(class_mask.shape)}")
        if seeds.shape != (groups,):
            raise ValueError(f"seeds must be [G] = ({groups},), got {tuple(seeds.shape)}")
        num_classes = class_mask.shape[1]
        if refit is not None:
            if refit.shape != (groups,) or refit.dtype != torch.bool:
                raise ValueError(f"refit must be bool [G] = ({groups},), got {refit.dtype} {tuple(refit.shape)}")
            if self.trees is None or self.trees.split_input.shape[0] != groups:
                raise ValueError("refit needs a previous fit of the same G groups; pass refit=None first")
            if num_classes < self.trees.distribution.shape[3]:
                raise ValueError(
                    f"class_mask has K={num_classes}, fewer classes than the fitted trees' "
                    f"{self.trees.distribution.shape[3]}"
                )
        return groups, num_classes

    @staticmethod
    def _check_fit_values(targets: Tensor, used: Tensor, class_mask: Tensor) -> None:
        """ValueError on targets outside class_mask (the groups being grown); used [g, N]: the
        experiences in some tree."""
        num_classes = class_mask.shape[1]
        if targets.shape[1] > 0:
            bad = used & ((targets < 0) | (targets >= num_classes))
            if bad.any():
                raise ValueError(f"targets must be class ids in [0, {num_classes}), got {targets[bad][0]}")
            target_exists = class_mask.gather(1, targets.clamp(0, num_classes - 1))
            if (used & ~target_exists).any():
                raise ValueError("targets use a class that class_mask marks as absent")

    def _grow(
        self, binning: Binning, group_row: Tensor, targets: Tensor, tree_mask: Tensor, prior: Tensor, seeds: Tensor,
        regrow: Tensor | None = None,
        previous: tuple[HardTrees, Tensor] | None = None,
        input_mask: Tensor | None = None,
    ) -> HardTrees:
        """Grow all m trees of the g given groups. binning: the binned inputs [r, N, D], group_row
        [g] (group i's experiences are input row group_row[i]), targets [g, N], tree_mask [g, m, N],
        prior [g, K] (what a tree without samples predicts), seeds [g] -> HardTrees [g, m, M].
        regrow [g, m] (optional): grow only these trees (the others come out as single leaves, to be
        discarded). previous (optional): the g groups' current trees [g, m, M'] and grown_samples
        [g, m], the N of the fit that grew each; experiences before it are unchanged. A node whose samples are
        those it had then (no sample at or after grown_samples) is clean: its split and distribution are
        copied from the old tree and its samples are not routed further; only dirty nodes are histogrammed. A
        dirty node that picks its old split keeps its old children (dirty if a new sample reaches them).
        input_mask [g, D] bool (optional): the inputs each group's trees may split on."""
        config = self.config
        device = self.device
        group_row = group_row.to(device)
        targets = targets.to(device)
        tree_mask = tree_mask.to(device)
        prior = prior.to(device)
        seeds = seeds.to(device)
        input_mask = None if input_mask is None else input_mask.to(device)
        groups, samples = targets.shape
        trees_per_group = self.num_trees
        num_classes = prior.shape[1]
        num_trees = groups * trees_per_group

        bins, bin_values = binning.bins, binning.bin_values  # [N * r, D], [D, bins]
        num_inputs = bins.shape[1]
        cells = Cells.of(bins, bin_values)
        xlogx = torch.arange(samples + 1, dtype=torch.float64, device=device)
        xlogx = torch.special.xlogy(xlogx, xlogx)  # c log c of every possible count

        # Routed samples: one per (tree, distinct experience) with the tree's mask set, weighted.
        grown_mask = tree_mask if regrow is None else tree_mask & regrow.unsqueeze(2)
        sample_row = torch.arange(samples, device=device) * binning.num_rows + group_row.unsqueeze(1)  # [g, N]
        row_id, num_row_ids = binning.distinct_row_ids()
        new_sample = None
        if previous is not None:  # an appended refit: the experiences since each tree was grown
            new_sample = torch.arange(samples, device=device) >= previous[1].to(device).unsqueeze(2)  # [g, m, N]
        pair_tree, pair_sample, pair_weight, pair_new = _merged_samples(
            grown_mask, targets, row_id.index_select(0, sample_row.view(-1)).view(groups, samples), num_row_ids,
            num_classes, new_sample,
        )
        total_weight = int(pair_weight.sum())  # an upper bound of every level's total count
        pair_group = pair_tree // trees_per_group
        # The pair arrays in int32 when they fit: rows of `bins`, and (node, class) slots, a level
        # having fewer nodes than num_trees + 2 * total_weight (a split node's children each get
        # some of its weight; an appended refit's clean nodes are old ones, grown on fewer).
        largest = max(bins.numel(), (num_trees + 2 * total_weight) * num_classes)
        pair_type = torch.int32 if largest < _INT32_LIMIT else torch.int64
        pair_row = (pair_sample * binning.num_rows + group_row[pair_group]).to(pair_type)  # row of `bins`
        pair_target = targets.reshape(-1)[pair_group * samples + pair_sample].to(pair_type)
        pair_weight = pair_weight.to(pair_type)
        pair_slot = pair_tree.to(pair_type)  # index of the sample's node in the current level
        # The split dropout's hash chain starts with (seed, tree): hashed once per tree, not per node.
        tree_ids = torch.arange(num_trees, device=device)
        tree_seeds = seeds.index_select(0, tree_ids // trees_per_group)
        tree_key = splitmix64(splitmix64(tree_seeds) ^ (tree_ids % trees_per_group))
        incremental = previous is not None
        if incremental:
            old_trees, grown_samples = previous
            old_nodes = old_trees.num_nodes
            old_split_input = old_trees.split_input.reshape(-1).to(device)
            old_threshold = old_trees.threshold.reshape(-1).to(device)
            old_is_equality = old_trees.is_equality.reshape(-1).to(device)
            old_left = old_trees.left.reshape(-1).to(device)
            old_right = old_trees.right.reshape(-1).to(device)
            old_distribution = old_trees.distribution.reshape(num_trees * old_nodes, -1).to(device)
            node_old = torch.zeros(num_trees, dtype=torch.int64, device=device)  # old local id, -1: none
            node_dirty = torch.ones(num_trees, dtype=torch.bool, device=device)

        # The current level's nodes, ordered by (tree, local id).
        node_tree = torch.arange(num_trees, device=device)
        node_local = torch.zeros(num_trees, dtype=torch.int64, device=device)
        node_path = torch.ones(num_trees, dtype=torch.int64, device=device)  # root 1, children 2p, 2p+1
        next_free_local = torch.ones(num_trees, dtype=torch.int64, device=device)
        tree_depth = torch.zeros(num_trees, dtype=torch.int64, device=device)

        records: list[tuple[Tensor, ...]] = []
        depth = 0
        while node_tree.numel() > 0:  # one iteration per tree level
            num_level_nodes = node_tree.numel()
            class_counts = torch.zeros(num_level_nodes * num_classes, dtype=pair_type, device=device).index_add_(
                0, pair_slot * num_classes + pair_target, pair_weight
            ).view(num_level_nodes, num_classes)
            splittable = ((class_counts > 0).sum(dim=1) > 1) & (depth < config.max_depth)
            # Where a node's distribution comes from: its class counts, or (a clean node) its old
            # node's slot; computed for all levels at once after the loop.
            old_source = torch.full_like(node_tree, -1)
            if incremental:  # a clean node keeps its old split and distribution (elementwise, no masks)
                splittable &= node_dirty
                clean = ~node_dirty
                old_slot = node_tree * old_nodes + node_old.clamp_min(0)
                old_source = torch.where(clean, old_slot, -1)
                old_split_here = old_split_input.index_select(0, old_slot)
                old_equality_here = old_is_equality.index_select(0, old_slot)
                old_threshold_here = old_threshold.index_select(0, old_slot).double()

            split_input = torch.full((num_level_nodes,), -1, dtype=torch.int64, device=device)
            split_bin = torch.zeros(num_level_nodes, dtype=torch.int64, device=device)
            split_is_equality = torch.zeros(num_level_nodes, dtype=torch.bool, device=device)
            candidates = flatnonzero(splittable)
            if candidates.numel() > 0:
                best_score, best_input, best_bin, best_equality = self._best_splits(
                    candidates, pair_slot, pair_row, pair_target, pair_weight, total_weight, cells, class_counts,
                    tree_key.index_select(0, node_tree), node_path, xlogx,
                    None if input_mask is None else input_mask.index_select(0, node_tree // trees_per_group),
                )
                does_split = best_score > config.min_gain + _GAIN_TOLERANCE
                split_input[candidates] = torch.where(does_split, best_input, -1)
                split_bin[candidates] = torch.where(does_split, best_bin, 0)
                split_is_equality[candidates] = best_equality & does_split
            if incremental:
                split_input = torch.where(clean, old_split_here, split_input)
                split_is_equality = torch.where(clean, old_equality_here, split_is_equality)
            is_split = split_input >= 0
            tree_depth[node_tree[is_split]] = depth + 1  # levels only grow: the last write is the max

            # Child ids: within a tree, split nodes (in level order) take consecutive id pairs.
            splits_before = torch.cumsum(is_split.long(), dim=0) - is_split.long()
            tree_start = torch.searchsorted(node_tree, node_tree)
            rank_in_tree = splits_before - splits_before.index_select(0, tree_start)
            left_local = next_free_local.index_select(0, node_tree) + 2 * rank_in_tree
            next_free_local.index_add_(0, node_tree, 2 * is_split.long())
            left_local = torch.where(is_split, left_local, node_local)
            right_local = torch.where(is_split, left_local + 1, node_local)
            threshold = torch.where(
                is_split, bin_values[split_input.clamp_min(0), split_bin],
                torch.full((num_level_nodes,), math.inf, dtype=torch.float64, device=device),
            )
            if incremental:
                threshold = torch.where(clean, old_threshold_here, threshold)
                # Children keep their old ids when the node is clean or picked its old split.
                same_split = (node_old >= 0) & (
                    clean | (
                        (split_input == old_split_here)
                        & (threshold == old_threshold_here)
                        & (split_is_equality == old_equality_here)
                    )
                )
                left_old = torch.where(same_split, old_left.index_select(0, old_slot), -1)
                right_old = torch.where(same_split, old_right.index_select(0, old_slot), -1)
            records.append(
                (node_tree, node_local, split_input, threshold, split_is_equality, left_local, right_local,
                 class_counts, old_source)
            )

            # Route the samples of split nodes to their children; samples at leaves are done.
            # (One index per compaction, shared by the pair arrays: boolean masks would each
            # recount it.)
            kept = flatnonzero(is_split.index_select(0, pair_slot))
            pair_slot, pair_row, pair_target, pair_weight = (
                t.index_select(0, kept) for t in (pair_slot, pair_row, pair_target, pair_weight)
            )
            if incremental:
                pair_new = pair_new.index_select(0, kept)
            pair_split_input = split_input.to(pair_type).index_select(0, pair_slot)
            sample_bin = bins.view(-1).index_select(0, pair_row * num_inputs + pair_split_input)
            pair_split_bin = split_bin.index_select(0, pair_slot)
            goes_left = torch.where(
                split_is_equality.index_select(0, pair_slot), sample_bin == pair_split_bin, sample_bin <= pair_split_bin
            )
            split_position = torch.cumsum(is_split, dim=0, dtype=pair_type) - 1  # index among this level's splits
            pair_slot = 2 * split_position.index_select(0, pair_slot) + (~goes_left).to(pair_type)
            splitting = flatnonzero(is_split)
            node_tree = node_tree.index_select(0, splitting).repeat_interleave(2)
            node_local = torch.stack([left_local, right_local], dim=1).index_select(0, splitting).reshape(-1)
            parent_path = node_path.index_select(0, splitting)
            node_path = torch.stack([2 * parent_path, 2 * parent_path + 1], dim=1).reshape(-1)
            if incremental:
                node_old = torch.stack([left_old, right_old], dim=1).index_select(0, splitting).reshape(-1)
                # A child is dirty unless it is an old node that no new sample reaches.
                new_samples = torch.bincount(pair_slot[pair_new], minlength=node_old.numel())  # few are new
                node_dirty = (node_old < 0) | (new_samples > 0)
                # Samples at clean nodes are done: the old subtree below is reused.
                kept = flatnonzero(node_dirty.index_select(0, pair_slot))
                pair_slot, pair_row, pair_target, pair_weight, pair_new = (
                    t.index_select(0, kept) for t in (pair_slot, pair_row, pair_target, pair_weight, pair_new)
                )
            if node_tree.numel() > 0:
                depth += 1
        tree, local, split_input, threshold, is_equality, left, right, class_counts, old_source = (
            torch.cat(parts) for parts in zip(*records, strict=True)
        )
        distribution = _node_distributions(
            class_counts, prior.index_select(0, tree // trees_per_group), old_source,
            old_distribution if incremental else None,
        )
        nodes = (tree, local, split_input, threshold, is_equality, left, right, distribution)
        return self._assemble(nodes, groups, num_classes, tree_depth, depth)

    @staticmethod
    def _prior_distribution(targets: Tensor, used: Tensor, class_mask: Tensor) -> Tensor:
        """The class distribution of each group's experiences in any tree (used [g, N]), [g, K]
        (empty trees predict it); uniform over the existing classes for a group with no experience."""
        groups, num_classes = class_mask.shape
        group_ids = torch.arange(groups, device=targets.device).unsqueeze(1).expand_as(targets)
        counts = torch.bincount(
            (group_ids * num_classes + targets)[used], minlength=groups * num_classes
        ).view(groups, num_classes).double()
        uniform_over_classes = class_mask.double() / class_mask.double().sum(dim=1, keepdim=True).clamp_min(1)
        total = counts.sum(dim=1, keepdim=True)
        return torch.where(total > 0, counts / total.clamp_min(1), uniform_over_classes)

    def _best_splits(
        self,
        candidates: Tensor,
        pair_slot: Tensor,
        pair_row: Tensor,
        pair_target: Tensor,
        pair_weight: Tensor,
        total_weight: int,
        cells: "Cells",
        class_counts: Tensor,
        node_tree_key: Tensor,
        node_path: Tensor,
        xlogx: Tensor,
        node_inputs: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The best test of each candidate node (the level's impure nodes), [C] each:
        score (-inf when no test is possible), input, bin, is_equality. class_counts [nodes, K]
        (integers, the pair arrays' type); xlogx: the table of c log c for the counts 0..N;
        node_inputs [nodes, D] bool (optional): the inputs each node may test."""
        num_cells = cells.input.numel()
        num_tests = 2 if self.config.candidate_tests == "threshold_and_equality" else 1

        position = torch.full((class_counts.shape[0],), -1, dtype=pair_slot.dtype, device=candidates.device)
        position[candidates] = torch.arange(candidates.numel(), dtype=pair_slot.dtype, device=candidates.device)
        pair_position = position.index_select(0, pair_slot)
        kept = flatnonzero(pair_position >= 0)
        pair_position, pair_row, pair_target, pair_weight = (
            t.index_select(0, kept) for t in (pair_position, pair_row, pair_target, pair_weight)
        )
        node_counts, pair_target = compact_classes(class_counts.index_select(0, candidates), pair_position, pair_target)
        level_classes = node_counts.shape[1]  # K'
        chunk = max(1, self.config.histogram_budget // (num_cells * level_classes * (num_tests + 1)))

        results = []
        for start in range(0, candidates.numel(), chunk):  # chunks bound memory, usually one
            nodes = candidates[start : start + chunk]
            if start == 0 and nodes.numel() == candidates.numel():
                local, rows, targets, weights = pair_position, pair_row, pair_target, pair_weight
            else:
                in_chunk = (pair_position >= start) & (pair_position < start + nodes.numel())
                local, rows, targets, weights = (
                    pair_position[in_chunk] - start, pair_row[in_chunk], pair_target[in_chunk], pair_weight[in_chunk]
                )
            # Histogram [K', nodes, cells]: the class counts of every (node, cell). Its entries are
            # the (node, cell) pairs with samples (deep nodes see few values among few samples),
            # in (node, cell) order, each a column of K' counts: class-major, so that a sum over
            # the classes adds K' rows (a sum over a short last axis is several times slower).
            level_cells = nodes.numel() * num_cells
            sample_slot = (targets * level_cells + local * num_cells).to(cells.row_cell.dtype)
            histogram = _slot_counts(
                cells.row_cell, rows, sample_slot, weights, total_weight, level_classes * level_cells,
                self._histogram_memory,
            ).view(level_classes, level_cells)
            occupied = flatnonzero(histogram.amax(dim=0) > 0)
            entry_node = occupied // num_cells
            entry_cell = occupied - entry_node * num_cells
            counts = _columns(histogram, occupied)
            score, entry_node, entry_cell = self._entry_scores(
                counts, node_counts[start : start + chunk].T.contiguous(), entry_node, entry_cell, cells, xlogx
            )
            if node_inputs is not None:  # a test of an input the node's group may not use scores nothing
                usable = node_inputs[nodes.index_select(0, entry_node), cells.input.index_select(0, entry_cell)]
                score = score.masked_fill(~usable[:, None], -math.inf)
            if self.config.split_dropout > 0:
                dropped = self._dropped(
                    node_tree_key[nodes], node_path[nodes], entry_node, entry_cell, cells, num_tests
                )
                score = score.masked_fill(dropped, -math.inf)
            results.append(first_max_per_node(score, entry_node, entry_cell, nodes.numel()))
        best_score, best_cell, best_test = (torch.cat(parts) for parts in zip(*results, strict=True))
        return best_score, cells.input.index_select(0, best_cell), cells.bin.index_select(0, best_cell), best_test == 1

    def _entry_scores(
        self, counts: Tensor, node_counts: Tensor, entry_node: Tensor, entry_cell: Tensor, cells: "Cells", xlogx: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The scores [E', T] of the possible tests at the entries (node, cell) with class counts
        [K', E] (integers; entries in (node, cell) order), with those entries' node and cell [E'];
        node_counts [K', C]; xlogx: the table of c log c.

        An entry whose tests all send every sample left is left out: the last value of an input
        at a node for "x <= v", an input with one value at the node for "x == v" too (a quarter
        of the entries at the root, two thirds at depth 8, in a Light World agent's refits)."""
        # x <= v_b: the sum of the entries of the same node and input up to this one.
        segment = entry_node * cells.num_inputs + cells.input.index_select(0, entry_cell)
        order = torch.arange(segment.numel(), device=segment.device)
        is_first = torch.ones_like(segment, dtype=torch.bool)
        is_first[1:] = segment[1:] != segment[:-1]
        is_last = torch.ones_like(is_first)
        is_last[:-1] = is_first[1:]
        segment_start = torch.cummax(torch.where(is_first, order, 0), dim=0).values
        cumulative = torch.nn.functional.pad(counts, (1, 0)).cumsum_(dim=1)  # [K, 1 + E]
        with_equality = self.config.candidate_tests == "threshold_and_equality"
        possible = ~(is_last & is_first) if with_equality else ~is_last
        kept = flatnonzero(possible)
        left_counts = [_columns(cumulative, kept + 1) - _columns(cumulative, segment_start.index_select(0, kept))]
        if with_equality:
            left_counts.append(_columns(counts, kept))  # x == v_b
        entry_node, entry_cell = entry_node.index_select(0, kept), entry_cell.index_select(0, kept)
        xlogx = _table_xlogx(xlogx)
        # In the entries' count type (int32 unless the level is huge): the table lookups below
        # then all take int32 indices, which index_select gathers about 3x faster than int64.
        node_counts = node_counts.to(counts.dtype)
        # The node's own terms once per node, then per entry.
        size, parent = (term.index_select(0, entry_node) for term in node_terms(node_counts, xlogx, class_dim=0))
        node_counts = _columns(node_counts, entry_node)  # [K, E']
        scores = torch.stack([
            test_scores(left_count, node_counts, size, parent, self.config.criterion, xlogx, class_dim=0)
            for left_count in left_counts
        ], dim=1)
        return scores, entry_node, entry_cell

    def _dropped(
        self, tree_key: Tensor, path: Tensor, entry_node: Tensor, entry_cell: Tensor, cells: "Cells",
        num_tests: int,
    ) -> Tensor:
        """[E, T] bool: uniform(seed, tree, path, input, value bits, test) < split_dropout at the
        entries (node, cell), hashed key by key (`hash_keys`' chain) so the node part is hashed
        once per node, the input part once per (node, input). tree_key [C]: the chain's state after
        (seed, tree) for each node's tree."""
        state = splitmix64(tree_key ^ path)  # [C]
        input_ids = torch.arange(cells.num_inputs, device=path.device)
        state = splitmix64(state.unsqueeze(1) ^ input_ids).view(-1)  # [C * D]
        entry_input, entry_value = (table.index_select(0, entry_cell) for table in (cells.input, cells.value_key))
        state = splitmix64(state.index_select(0, entry_node * cells.num_inputs + entry_input) ^ entry_value)
        tests = torch.arange(num_tests, device=path.device)
        state = splitmix64(state.unsqueeze(1) ^ tests)  # [E, T]
        # uniform = (state >>> 11) * 2**-53 < p  <=>  (state >>> 11) < ceil(p * 2**53)
        return shift_right_logical(state, 11) < math.ceil(self.config.split_dropout * 2.0**53)

    def _assemble(
        self, nodes: tuple[Tensor, ...], groups: int, num_classes: int, tree_depth: Tensor, depth: int
    ) -> HardTrees:
        """Scatter the grown nodes (tree, local id, split input, threshold, is_equality, left,
        right, distribution, one entry per node) into the flat [g, m, M] tables."""
        tree, local, split_input, threshold, is_equality, left, right, distribution = nodes
        num_trees = groups * self.num_trees
        num_nodes = int(local.max()) + 1
        device = tree.device
        slot = tree * num_nodes + local
        self_ids = torch.arange(num_nodes, device=device).repeat(num_trees)

        def table(values: Tensor, fill: Tensor) -> Tensor:
            return fill.index_put((slot,), values).view(groups, self.num_trees, num_nodes, *values.shape[1:])

        return HardTrees(
            split_input=table(split_input, torch.full((num_trees * num_nodes,), -1, dtype=torch.int64, device=device)),
            threshold=table(threshold.float(), torch.full((num_trees * num_nodes,), math.inf, device=device)),
            is_equality=table(is_equality, torch.zeros(num_trees * num_nodes, dtype=torch.bool, device=device)),
            left=table(left, self_ids),
            right=table(right, self_ids.clone()),
            distribution=table(distribution.float(), torch.zeros(num_trees * num_nodes, num_classes, device=device)),
            tree_depth=tree_depth.view(groups, self.num_trees),
            depth=depth,
        )

    # ---------------------------------------------------------------- prediction
    def predict(self, inputs: Tensor, rows: Tensor | None = None, memo: QueryMemo | None = None) -> Tensor:
        """inputs [G, Q, D] (may be an expanded view) -> leaf distributions [G, m, Q, K].

        rows [G] int64 (optional): group g reads its queries from inputs[rows[g]], so inputs is
        [R, Q, D] for any R; groups that share queries (a trial's features) then share one copy.
        memo (optional): for queries that will be asked again; only the trees regrown since the
        memo last saw these queries are walked (see `_remembered_leaves`).
        """
        flat = self._flat_forest("predict")
        groups, trees_per_group, _ = self.trees.split_input.shape
        leaf = torch.cat(list(self._leaves(flat, inputs, rows, memo)), dim=1)  # [T, Q], trees in id order g * m + t
        return self._leaf_distributions(leaf.view(groups, trees_per_group, -1))

    def predict_mean(self, inputs: Tensor, rows: Tensor | None = None, memo: QueryMemo | None = None) -> Tensor:
        """The forests' mean distributions [G, Q, K] (`predict`'s arguments), without the m
        times larger tensor of every tree's distribution: each (group, query) averages its m
        leaves' distributions in one `embedding_bag` sum, then divides by m. Equal to
        `predict(inputs, rows).mean(dim=1)` up to float32 rounding (a sum in tree order, whatever
        the batch)."""
        flat = self._flat_forest("predict_mean")
        groups, trees_per_group, _ = self.trees.split_input.shape
        blocks = self._leaves(flat, inputs, rows, memo)  # leaves [G * m, q]
        distribution = flat.distribution
        mean = torch.empty(groups, inputs.shape[1], distribution.shape[1], dtype=distribution.dtype, device=self.device)
        start = 0
        # Each block of leaves is averaged as soon as it is found, while it is in cache, a few
        # groups at a time, so that their sums stay in cache until divided into `mean`.
        for leaf in blocks:
            queries = leaf.shape[1]
            bags = leaf.view(groups, trees_per_group, queries).transpose(1, 2)  # [G, q, m]
            groups_per_sum = max(1, _SUMMED_FLOATS_PER_CALL // max(queries * distribution.shape[1], 1))
            for first in range(0, groups, groups_per_sum):
                group_bags = bags[first : first + groups_per_sum]
                # "sum", then a division: twice as fast as mode="mean" on CPU (torch 2.13, B = 30).
                block_sum = torch.nn.functional.embedding_bag(group_bags.reshape(-1, trees_per_group), distribution,
                                                              mode="sum")
                block_mean = mean[first : first + groups_per_sum, start : start + queries]
                torch.div(block_sum.view(block_mean.shape), trees_per_group, out=block_mean)
            start += queries
        return mean

    def _flat_forest(self, caller: str) -> FlatForest:
        """The prediction table of the fitted trees (built on first use); `caller` names the
        method in the error raised before any fit."""
        if self.trees is None:
            raise ValueError(f"{caller} called before fit")
        if self._flat is None:
            self._flat = FlatForest.of(self.trees)
        return self._flat

    def _leaves(
        self, flat: FlatForest, inputs: Tensor, rows: Tensor | None, memo: QueryMemo | None
    ) -> Iterator[Tensor]:
        """Every tree's leaf for `predict`'s arguments: leaves [T, q] (trees in id order g * m + t)
        for consecutive blocks of the queries, each found when asked for."""
        groups = self.trees.split_input.shape[0]
        if inputs.dim() != 3 or (rows is None and inputs.shape[0] != groups):
            raise ValueError(f"inputs must be [G={groups}, Q, D], got shape {tuple(inputs.shape)}")
        if rows is not None and rows.shape != (groups,):
            raise ValueError(f"rows must be [G={groups}], got shape {tuple(rows.shape)}")
        inputs = inputs.to(self.device)
        if inputs.shape[0] > 1 and inputs.stride(0) == 0:  # every group asks the same queries
            inputs, rows = inputs[:1], torch.zeros(groups, dtype=torch.int64, device=self.device)
        rows = torch.arange(groups, device=self.device) if rows is None else rows.to(self.device)
        if memo is None:
            return self._leaf_blocks(flat, inputs, rows)
        return iter([self._remembered_leaves(flat, inputs, rows, memo)])

    def _leaf_blocks(
        self, flat: FlatForest, inputs: Tensor, rows: Tensor, trees: Tensor | None = None
    ) -> Iterator[Tensor]:
        """The leaves of trees [P] (ids g * m + t; None: all, in id order) for inputs [R, Q, D]
        read by rows [G], a block of queries at a time: leaves [P, q], the trees in the order
        given, for consecutive blocks of the queries, each found when asked for."""
        queries = inputs.shape[1]
        # Outcome of every distinct test for every query: [R, Q, U]; "right" is True.
        outcome = flat.test_outcomes(inputs)
        if queries >= _MIN_ROUTED_QUERIES and routing.LITTLE_ENDIAN:
            groups, trees_per_group, _ = self.trees.split_input.shape
            tree_ids = torch.arange(groups * trees_per_group, device=self.device) if trees is None else trees
            outcome_row = rows.index_select(0, tree_ids // trees_per_group) * outcome.shape[2]
            return routing.leaf_slot_blocks(
                flat.routing_plan(trees), routing.pack_outcomes(outcome), outcome_row, queries
            )
        root, tree_row, active_trees = flat.root, rows.index_select(0, flat.tree_group), flat.active_trees
        if trees is None:
            position_of_tree = flat.tree_position
        else:  # walked in position (depth) order, returned in the order asked
            positions, asked = torch.sort(flat.tree_position.index_select(0, trees))
            root, tree_row = root.index_select(0, positions), tree_row.index_select(0, positions)
            active_trees = _deeper_than_each_step(flat.position_depth.index_select(0, positions))
            position_of_tree = torch.argsort(asked)
        # The walk goes a block of queries at a time, all trees at once: about _WALKERS_PER_BLOCK
        # walkers, whose arrays stay in cache (twice as fast at B = 30 as one pass over all).
        block = max(1, _WALKERS_PER_BLOCK // max(root.numel(), 1))
        starts = range(0, max(queries, 1), block)  # one empty block when there are no queries
        leaves = (flat.walk_block(outcome[:, start : start + block], root, tree_row, active_trees) for start in starts)
        return (leaf.index_select(0, position_of_tree) for leaf in leaves)

    def _remembered_leaves(self, flat: FlatForest, inputs: Tensor, rows: Tensor, memo: QueryMemo) -> Tensor:
        """Every tree's leaf [T, Q] (trees in id order) for inputs [R, Q, D] read by rows [G]:
        the memo's leaves of the trees not grown since it was filled with the same queries, the
        others walked. A tree's leaf for a query changes only when the tree is grown again (its
        `_tree_version` then changes); its leaf distributions are read from the current table.
        The memo then holds these leaves (4 bytes per tree and query, 8 with an int64 table: 51 MB
        at T = 2550, Q = 5000) and a copy of the inputs."""
        kept = memo.contents
        num_nodes = self.trees.num_nodes
        stale = None  # all trees
        if isinstance(kept, _RememberedLeaves) and kept.matches(inputs, rows, self._tree_version.numel()):
            leaf = kept.slots(num_nodes, flat.table.dtype)
            stale = (kept.tree_version != self._tree_version).nonzero().squeeze(1)
        if stale is None or stale.numel() > 0:
            walked = torch.cat(list(self._leaf_blocks(flat, inputs, rows, stale)), dim=1)
            leaf = walked if stale is None else leaf.index_copy_(0, stale, walked)
        memo.contents = _RememberedLeaves(inputs.clone(), rows.clone(), self._tree_version.clone(), num_nodes, leaf)
        return leaf

    def predict_pairs_with_keys(self, inputs: Tensor, query_rows: Tensor, rows: Tensor) -> tuple[Tensor, Tensor | None]:
        """Each query asked of its own row's groups only: inputs [Q, D], query_rows [Q] int64
        (nondecreasing), rows [G] int64 (nondecreasing, every row the same number of groups
        G_r) -> leaf distributions [Q, G_r, m, K] (query q, the i-th group of row query_rows[q]),
        and keys [Q, G_r] int64 that are equal exactly where the group and its m leaves are (so
        equal keys mean equal distributions), or None where such keys do not fit in int64
        (G x M^m >= 2^63).

        This is `predict` for a batch where rows ask different numbers of queries (the planner's
        cache misses), without padding every row to the longest."""
        leaf = self._pair_leaves(inputs, query_rows, rows)
        return self._leaf_distributions(leaf), self._leaf_keys(leaf, query_rows.to(self.device))

    def predict_in_groups(self, inputs: Tensor, groups: Tensor) -> Tensor:
        """Each query asked of one group's trees: inputs [Q, D], groups [Q] int64 -> leaf
        distributions [Q, m, K]. The m walkers of a query compare its inputs at every node they
        pass (no table of test outcomes: a query meets only its group's few tests), for as many
        steps as the deepest of the asked groups' trees."""
        if self.trees is None:
            raise ValueError("predict_in_groups called before fit")
        trees = self.trees
        num_groups, trees_per_group, num_nodes = trees.split_input.shape
        if inputs.dim() != 2 or groups.shape != inputs.shape[:1]:
            raise ValueError(f"inputs must be [Q, D] with groups [Q], got {tuple(inputs.shape)}, {tuple(groups.shape)}")
        inputs, groups = inputs.to(self.device).float().contiguous(), groups.to(self.device)
        records, has_equality = self._walk_records()
        # Walker (query, tree t of its group) starts at the root, slot (g * m + t) * M.
        first_slot = (groups * (trees_per_group * num_nodes)).to(records.dtype)
        slot = (first_slot[:, None] + torch.arange(0, trees_per_group * num_nodes, num_nodes, device=self.device,
                                                   dtype=records.dtype)).view(-1)
        checks = torch.stack([groups.amin(), groups.amax(), trees.tree_depth.index_select(0, groups).amax()]) \
            if groups.numel() else torch.zeros(3, dtype=torch.int64)
        lowest, highest, depth = checks.tolist()  # one host sync: the groups' range and the steps to walk
        if lowest < 0 or highest >= num_groups:
            raise ValueError(f"groups must be in [0, {num_groups})")
        for _ in range(depth):  # a leaf's children are itself, so walkers that arrived stay
            record = records.index_select(0, slot)  # [W, 4]: test input (+ D for x == v), value bits, left, right
            test_input = record[:, 0].view(-1, trees_per_group)
            limit = record[:, 1].view(torch.float32)
            if has_equality:  # an equality test's input is stored as -1 - input
                is_equality = test_input < 0
                value = inputs.gather(1, torch.where(is_equality, -1 - test_input, test_input).long()).view(-1)
                goes_right = torch.where(is_equality.view(-1), value != limit, value > limit)
            else:
                goes_right = inputs.gather(1, test_input.long()).view(-1) > limit
            slot = torch.where(goes_right, record[:, 3], record[:, 2])
        distribution = trees.distribution.reshape(-1, trees.distribution.shape[3])
        return distribution.index_select(0, slot).view(inputs.shape[0], trees_per_group, distribution.shape[1])

    def _walk_records(self) -> tuple[Tensor, bool]:
        """The trees' nodes as int32 records [G * m * M, 4] for `predict_in_groups`: the tested
        input (-1 - input for an equality test; 0 at a leaf), the threshold's float bits (+inf at a
        leaf: every query goes left, to itself), the left and right children's slots (tree *
        M + node); and whether any test is an equality."""
        if self._node_records is None:
            trees = self.trees
            groups, trees_per_group, num_nodes = trees.split_input.shape
            if groups * trees_per_group * num_nodes >= _INT32_LIMIT:
                raise ValueError("the forest is too large for predict_in_groups' int32 node records")
            test_input = trees.split_input.clamp_min(0)
            test_input = torch.where(trees.is_equality, -1 - test_input, test_input)
            tree_start = torch.arange(0, groups * trees_per_group * num_nodes, num_nodes, device=self.device)
            tree_start = tree_start.view(groups, trees_per_group, 1)
            self._node_records = torch.stack([
                test_input.to(torch.int32), trees.threshold.contiguous().view(torch.int32),
                (tree_start + trees.left).to(torch.int32), (tree_start + trees.right).to(torch.int32),
            ], dim=-1).view(-1, 4)
            self._records_have_equality = bool(trees.is_equality.any())
        return self._node_records, self._records_have_equality

    def _leaf_distributions(self, leaf: Tensor) -> Tensor:
        """leaf [...] table slots -> their distributions [..., K]."""
        distribution = self._flat.distribution
        return distribution.index_select(0, leaf.reshape(-1)).view(*leaf.shape, distribution.shape[1])

    def _pair_leaves(self, inputs: Tensor, query_rows: Tensor, rows: Tensor) -> Tensor:
        """`predict_pairs_with_keys`'s leaves [Q, G_r, m] (table slots tree * M + node)."""
        flat = self._flat_forest("predict_pairs")
        groups, trees_per_group, _ = self.trees.split_input.shape
        if inputs.dim() != 2 or query_rows.shape != inputs.shape[:1]:
            raise ValueError(
                f"inputs must be [Q, D] with query_rows [Q], got {tuple(inputs.shape)}, {tuple(query_rows.shape)}"
            )
        if rows.shape != (groups,):
            raise ValueError(f"rows must be [G={groups}], got shape {tuple(rows.shape)}")
        rows, query_rows = rows.to(self.device), query_rows.to(self.device)
        num_rows = int(rows[-1]) + 1  # the largest row, if rows are sorted (checked next)
        groups_per_row = torch.bincount(rows.clamp_min(0), minlength=num_rows)
        bad_rows = (rows[0] < 0) | (rows[1:] < rows[:-1]).any() | (groups_per_row != groups_per_row[0]).any()
        bad_queries = (query_rows[1:] < query_rows[:-1]).any() | ((query_rows < 0) | (query_rows >= num_rows)).any()
        bad_rows, bad_queries = torch.stack([bad_rows, bad_queries]).tolist()  # one host sync for both checks
        if bad_rows:
            raise ValueError("rows must be nondecreasing with the same number of groups in every row")
        if bad_queries:
            raise ValueError(f"query_rows must be nondecreasing row ids in [0, {num_rows})")
        groups_in_row = groups // num_rows
        queries = inputs.shape[0]
        num_tests = flat.test_input.numel()
        outcome = flat.test_outcomes(inputs.to(self.device)[None])[0].reshape(-1).to(flat.table.dtype)  # [Q * U]
        # Walkers in depth order, position by position: the tree at position p walks the queries
        # of its row, which are consecutive (query_rows is sorted).
        row_queries = torch.bincount(query_rows, minlength=num_rows)
        row_start = torch.cumsum(row_queries, dim=0) - row_queries
        tree_row = rows.index_select(0, flat.tree_group)
        walker_count = row_queries.index_select(0, tree_row)  # [T]
        position_end = torch.cumsum(walker_count, dim=0)
        # Walkers that step k moves (those of the trees deeper than k), and all: one host sync.
        *active_walkers, num_walkers = torch.cat([position_end.new_zeros(1), position_end])[
            flat.active_trees + [position_end.numel()]
        ].tolist()
        walker_position = torch.repeat_interleave(walker_count, output_size=num_walkers)
        walker_query = (
            torch.arange(num_walkers, device=self.device)
            - (position_end - walker_count).index_select(0, walker_position)
            + row_start.index_select(0, tree_row).index_select(0, walker_position)
        )
        base_type = torch.int32 if outcome.numel() < _INT32_LIMIT else torch.int64
        base = walker_query.to(base_type) * num_tests
        address = flat.root.index_select(0, walker_position)
        leaf = flat.walk(outcome, address, base, active_walkers)
        # Scatter walker (query, tree) to [Q, G_r * m]: tree g * m + t is the (g mod G_r)-th group of its row.
        # The leaves are put in output order first, so their distributions are gathered once, in that order.
        column = (flat.position_tree % (groups_in_row * trees_per_group)).index_select(0, walker_position)
        leaf = torch.empty_like(leaf).index_copy_(0, walker_query * (groups_in_row * trees_per_group) + column, leaf)
        return leaf.view(queries, groups_in_row, trees_per_group)

    def _leaf_keys(self, leaf: Tensor, query_rows: Tensor) -> Tensor | None:
        """leaf [Q, G_r, m] (table slots tree * M + node) -> keys [Q, G_r]: the group and its trees'
        nodes as the digits of one base-M number, or None where it does not fit in int64."""
        groups, trees_per_group, num_nodes = self.trees.split_input.shape
        if groups * num_nodes**trees_per_group >= 2**63:
            return None
        queries, groups_in_row, _ = leaf.shape
        digits = torch.tensor([num_nodes**tree for tree in range(trees_per_group)], device=leaf.device)
        nodes = (leaf.long() % num_nodes).mul_(digits).sum(dim=2)  # [Q, G_r]
        group = query_rows[:, None] * groups_in_row + torch.arange(groups_in_row, device=leaf.device)
        return nodes.add_(group * num_nodes**trees_per_group)

    # ------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """The fitted trees as plain tensors (empty before the first fit)."""
        return {} if self.trees is None else self.trees.state_dict()

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore trees saved by `state_dict`."""
        trees = None if not state else HardTrees.from_state_dict(
            {name: tensor.to(self.device, copy=True) for name, tensor in state.items()}  # refits write in place
        )
        self._new_versions(0 if trees is None else trees.split_input.shape[:2].numel())
        self.trees = trees
        self._flat = None
        self._node_records = None
        self._grown_samples = None
        self._binning = None


def node_terms(node_counts: Tensor, xlogx, class_dim: int = -1) -> tuple[Tensor, Tensor]:
    """A node's sample count n and n * H(counts / n) in nats (n log n - sum_k c_k log c_k), from
    its class counts (the classes along class_dim)."""
    size = node_counts.sum(dim=class_dim, dtype=node_counts.dtype)  # integer counts keep their type
    return size, xlogx(size) - xlogx(node_counts).sum(dim=class_dim)


def test_scores(
    left_count: Tensor, node_counts: Tensor, size: Tensor, parent: Tensor, criterion: str, xlogx, class_dim: int = -1
) -> Tensor:
    """The score in bits of tests that send `left_count` of a node's `node_counts` (broadcast;
    the classes along class_dim) left; size, parent: the node's `node_terms`. -inf for a test
    that sends every sample left."""
    left_size = left_count.sum(dim=class_dim, dtype=left_count.dtype)
    right_size = size - left_size
    children = (
        xlogx(left_size) + xlogx(right_size)
        - (xlogx(left_count) + xlogx(node_counts - left_count)).sum(dim=class_dim)
    )
    gain = (parent - children) / size / _LN2
    if criterion == "gain_ratio":
        split_information = (xlogx(size) - xlogx(left_size) - xlogx(right_size)) / size / _LN2
        gain = gain / split_information.clamp_min(1e-300)
    return gain.masked_fill(right_size == 0, -math.inf)


class _ReusedMemory:
    """One flat tensor, grown as needed and handed out zeroed: the histograms of successive levels
    and fits reuse memory that is still in cache (zeroing it is about 4x faster than a fresh
    allocation). What it hands out is valid until the next call."""

    def __init__(self) -> None:
        self._tensor: Tensor | None = None

    def zeros(self, size: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        tensor = self._tensor
        if tensor is None or tensor.numel() < size or tensor.dtype != dtype or tensor.device != device:
            tensor = self._tensor = torch.empty(size, dtype=dtype, device=device)
        return tensor[:size].zero_()


def _slot_counts(
    row_cell: Tensor, rows: Tensor, sample_slot: Tensor, weights: Tensor, total_weight: int, num_slots: int,
    memory: _ReusedMemory,
) -> Tensor:
    """How many samples fall in each (class, node, cell) slot, [num_slots]: sample p, of weight
    weights[p], has the D slots row_cell[rows[p]] + sample_slot[p] (its cells plus one offset for
    its class and node). total_weight: at least the weights' sum. memory: where the counts are
    written (they are valid until its next use).

    Counted by an integer index_add_ (about twice as fast as bincount, which also scans for the
    largest slot), int32 while the total count, total_weight * D, fits (the entries' running sums
    then fit too), a block of samples at a time so that the [block, D] slots stay in cache (a third
    faster at the root level of a full fit than one [P, D] array)."""
    num_samples, num_inputs, block = rows.numel(), row_cell.shape[1], _SLOT_BLOCK
    count_type = torch.int32 if total_weight * num_inputs < _INT32_LIMIT else torch.int64
    counts = memory.zeros(num_slots, count_type, row_cell.device)
    weights = weights.to(count_type)
    slots = torch.empty(min(num_samples, block), num_inputs, dtype=row_cell.dtype, device=row_cell.device)
    slot_weights = torch.empty(min(num_samples, block), num_inputs, dtype=count_type, device=row_cell.device)
    for start in range(0, num_samples, block):  # one block unless the level is big (a full fit's first levels)
        block_rows = rows[start : start + block]
        size = block_rows.numel()
        block_slots = torch.index_select(row_cell, 0, block_rows, out=slots[:size])
        block_slots.add_(sample_slot[start : start + block].unsqueeze(1))
        block_weights = slot_weights[:size].copy_(weights[start : start + block].unsqueeze(1).expand(-1, num_inputs))
        counts.index_add_(0, block_slots.view(-1), block_weights.view(-1))
    return counts


def _in_some_tree(tree_mask: Tensor) -> Tensor:
    """tree_mask [g, m, N] bool -> [g, N]: any over the trees, as the bytes' amax (any over a middle
    axis is 25x slower)."""
    return tree_mask.view(torch.uint8).amax(dim=1).bool()


def _merged_samples(
    grown_mask: Tensor, targets: Tensor, row_id: Tensor, num_row_ids: int, num_classes: int, new_sample: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The samples to route, one per (tree, distinct experience): tree, experience, weight [P] each,
    and (new_sample given) whether one of its experiences is new.

    A group's experiences with the same binned inputs and target take the same path down every
    tree and add the same counts, so each tree routes one of them, weighted by how many of them
    the tree has: the trees do not change, the samples to route drop (a Light World agent's 1000
    experiences hold about 330 distinct inputs). grown_mask [g, m, N]; targets [g, N]; row_id
    [g, N]: each experience's id among its row's distinct binned inputs (< num_row_ids);
    new_sample [g, m, N] bool (optional). The experience routed is the group's first one."""
    groups, trees_per_group, samples = grown_mask.shape
    device = grown_mask.device
    used = _in_some_tree(grown_mask)  # [g, N]
    # Each used experience's key: the rank of its (row id, target) among those of its group.
    spare = num_row_ids * num_classes  # the column of the unused experiences
    code = torch.where(used, row_id * num_classes + targets, spare)
    present = torch.zeros(groups, spare + 1, dtype=torch.bool, device=device).scatter_(1, code, True)
    present[:, spare] = False
    num_keys = max(int(present.sum(dim=1).max()) if groups else 0, 1)
    key = torch.where(used, (present.cumsum(dim=1) - 1).gather(1, code), num_keys)  # unused: num_keys
    sample_ids = torch.arange(samples, device=device).expand(groups, -1)
    first = torch.full((groups, num_keys + 1), samples, dtype=torch.int64, device=device)
    first = first.scatter_reduce(1, key, sample_ids, reduce="amin")[:, :num_keys]
    # Count each tree's experiences per key: slot tree * K + key, K = num_keys (an unused
    # experience is in no tree: it adds 0, at a slot past its tree's). In int32 when it fits
    # (six times faster than int64 here).
    num_slots = groups * trees_per_group * num_keys + 1
    index_type = torch.int32 if num_slots < _INT32_LIMIT else torch.int64
    tree_ids = torch.arange(groups * trees_per_group, dtype=index_type, device=device).view(groups, trees_per_group, 1)
    slot = (tree_ids * num_keys + key.to(index_type).unsqueeze(1)).view(-1)
    weight = torch.zeros(num_slots, dtype=index_type, device=device)
    weight.index_add_(0, slot, grown_mask.reshape(-1).to(index_type))
    merged = flatnonzero(weight[:-1] != 0)
    pair_tree, pair_key = merged // num_keys, merged % num_keys
    pair_sample = first.reshape(-1).index_select(0, (pair_tree // trees_per_group) * num_keys + pair_key)
    pair_new = None
    if new_sample is not None:
        is_new = (grown_mask & new_sample).reshape(-1)
        has_new = torch.zeros_like(weight, dtype=torch.bool).index_fill_(0, slot[is_new].long(), True)
        pair_new = has_new.index_select(0, merged)
    return pair_tree, pair_sample, weight.index_select(0, merged).long(), pair_new


def _columns(matrix: Tensor, index: Tensor) -> Tensor:
    """matrix [K, X] (contiguous), index [E] -> matrix[:, index], [K, E], by one flat gather with
    int32 indices (twice as fast as index_select along dim 1)."""
    rows, width = matrix.shape
    index_type = torch.int32 if matrix.numel() < _INT32_LIMIT else torch.int64
    row_starts = torch.arange(0, rows * width, width, dtype=index_type, device=matrix.device)
    flat = row_starts.unsqueeze(1) + index.to(index_type)
    return matrix.reshape(-1).index_select(0, flat.view(-1)).view(rows, index.numel())


def _table_xlogx(table: Tensor):
    """c log c of integer counts by lookup in `table` (exactly the values xlogy would give)."""
    return lambda counts: table.index_select(0, counts.reshape(-1)).view(counts.shape)


def _node_distributions(
    class_counts: Tensor, node_prior: Tensor, old_source: Tensor, old_distribution: Tensor | None
) -> Tensor:
    """Each grown node's class distribution [n, K] float64: that of its samples (class_counts
    [n, K]), its group's prior [n, K] when it has none, or, where old_source [n] >= 0 (a clean
    node of an appended refit), its old node's row of old_distribution [old slots, K_old]."""
    node_size = class_counts.sum(dim=1, keepdim=True)
    distribution = torch.where(node_size > 0, class_counts.double() / node_size.clamp_min(1).double(), node_prior)
    if old_distribution is None:
        return distribution
    old_here = old_distribution.index_select(0, old_source.clamp_min(0)).double()
    old_here = torch.nn.functional.pad(old_here, (0, class_counts.shape[1] - old_here.shape[1]))
    return torch.where((old_source >= 0).unsqueeze(1), old_here, distribution)


def compact_classes(node_counts: Tensor, pair_node: Tensor, pair_target: Tensor) -> tuple[Tensor, Tensor]:
    """Each node's classes renumbered in order among those it has samples of, so that the split
    search works on K' = the most classes any node has instead of K (deep nodes hold 2 or 3 of
    a feature's change classes). node_counts [C, K], pair_node [P] (each sample's node),
    pair_target [P] -> node counts [C, K'], the samples' new class ids [P] (C >= 1).

    Leaving out empty classes changes no score mathematically (they add c log c = 0); the float
    sums over the shorter class axis may group their terms differently, which could only break an
    exact tie between tests another way (the trees came out bit-identical in the checks of
    docs/model.md)."""
    num_classes = node_counts.shape[1]
    present = node_counts > 0
    level_classes = int(present.sum(dim=1).max())  # one host sync per level
    if level_classes == num_classes:
        return node_counts, pair_target
    local_class = present.cumsum(dim=1) - 1  # [C, K]: a present class's rank at its node
    pair_target = local_class.view(-1).to(pair_target.dtype).index_select(0, pair_node * num_classes + pair_target)
    # An absent class adds its count, 0, to some slot.
    compact = torch.zeros(node_counts.shape[0], level_classes, dtype=node_counts.dtype, device=node_counts.device)
    return compact.scatter_add_(1, local_class.clamp_min(0), node_counts), pair_target


def first_max_per_node(score: Tensor, entry_node: Tensor, entry_cell: Tensor, num_nodes: int) -> tuple[Tensor, ...]:
    """Per node, the best entry's score, cell and test, [C] each; ties go to the first (cell,
    test) in order, as `max` over a dense row would. score [E, T], entries sorted by node then
    cell. A node without entries gets score -inf."""
    num_tests = score.shape[1]
    flat_node = entry_node.repeat_interleave(num_tests)
    flat_score = score.reshape(-1)
    best = torch.full((num_nodes,), -math.inf, dtype=score.dtype, device=score.device)
    best = best.scatter_reduce(0, flat_node, flat_score, reduce="amax")
    order = torch.arange(flat_score.numel(), device=score.device)
    candidate = torch.where(flat_score == best[flat_node], order, flat_score.numel())
    first = torch.full((num_nodes,), flat_score.numel(), dtype=torch.int64, device=score.device)
    first = first.scatter_reduce(0, flat_node, candidate, reduce="amin").clamp_max(max(flat_score.numel() - 1, 0))
    if flat_score.numel() == 0:
        zeros = torch.zeros(num_nodes, dtype=torch.int64, device=score.device)
        return best, zeros, zeros
    return best, entry_cell[first // num_tests], first % num_tests
