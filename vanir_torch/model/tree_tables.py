"""The fitted hard forest as tables: the trees [G, m, M] (`HardTrees`), their flat node table
and its branch-free walk (`FlatForest`), and the leaves a `QueryMemo` remembers (the inference
side of `vanir_torch.model.hard`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from vanir_torch.model import routing
from vanir_torch.model.indices import INT32_LIMIT
from vanir_torch.model.random_streams import float_bits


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

    def child_slots(self) -> tuple[Tensor, Tensor]:
        """The left and right children of every node as flat slots tree * M + node, [G * m * M]
        int64 each (trees in id order g * m + t)."""
        groups, trees_per_group, num_nodes = self.left.shape
        start = torch.arange(0, groups * trees_per_group * num_nodes, num_nodes, device=self.left.device)
        start = start.view(groups, trees_per_group, 1)
        return (start + self.left).reshape(-1), (start + self.right).reshape(-1)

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
        index_type = torch.int32 if 4 * num_slots < INT32_LIMIT else torch.int64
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
        self.active_trees = deeper_than_each_step(self.position_depth)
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
        base_type = torch.int32 if outcome.numel() < INT32_LIMIT else torch.int64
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


def deeper_than_each_step(depth: Tensor) -> list[int]:
    """How many of the trees of depths [P] (nonincreasing) are deeper than k, for each step k of
    the deepest's walk: the prefix of walkers that step k moves."""
    shallower = torch.cumsum(torch.bincount(depth), dim=0)  # [deepest + 1]: trees of depth <= k
    return (depth.numel() - shallower[:-1]).tolist()


def _test_keys(split_input: Tensor, threshold: Tensor, is_equality: Tensor) -> Tensor:
    """One int64 key per test (input, value, kind): (input << 34) | (value bits << 1) | is_equality."""
    return (split_input << 34) | ((float_bits(threshold) & 0xFFFFFFFF) << 1) | is_equality.long()


@dataclass
class RememberedLeaves:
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
