"""The inference half of a hard forest: its fitted trees and every way of querying them.

`HardForest` grows trees (binning, split search, the level loop); what it grew is a
`FittedForest`: the trees' tables (`HardTrees`), each tree's version number (new whenever the
tree is regrown: what a `QueryMemo` checks), and the tables prediction builds from the trees on
first use, the flat node table (`FlatForest`, walked, or routed as bit sets by `routing`) and the
node records of `predict_in_groups`. A refit that keeps the layout rewrites the regrown trees'
rows of those tables (`regrow`); one that changes it (more nodes or classes) makes a new one.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor

from vanir_torch.model import routing
from vanir_torch.model.base import QueryMemo, checked_pair_rows, predict_rows
from vanir_torch.model.indices import INT32_LIMIT
from vanir_torch.model.tree_tables import FlatForest, HardTrees, RememberedLeaves, deeper_than_each_step

# `predict` walks this many (tree, query) walkers at a time (their int32 arrays: 4 MB each).
_WALKERS_PER_BLOCK = 2**20
# From this many queries per row, `predict` routes the queries as bit sets (`routing`) instead of
# walking them: from here routing wins even when its plan is rebuilt after every refit
# (docs/model.md, "Speed").
_MIN_ROUTED_QUERIES = 256
# `predict_mean` sums about this many floats (bags x classes) per `embedding_bag` call: 1 MB,
# which stays in cache until divided into the output (18 groups of 2048 queries at K = 7).
_SUMMED_FLOATS_PER_CALL = 2**18
# The tree tables a regrown tree's rows are copied into.
_TREE_FIELDS = ("split_input", "threshold", "is_equality", "left", "right", "distribution", "tree_depth")


class FittedForest:
    """G forests of m fitted hard trees, queried as tensors (what a `HardForest` grew)."""

    def __init__(self, trees: HardTrees, tree_version: Tensor) -> None:
        self.trees = trees
        # [G * m] int64: each tree's number, new whenever the tree is grown, so that a QueryMemo's
        # leaves of a tree are valid while its number is the same.
        self.tree_version = tree_version
        self.device = trees.split_input.device
        self._flat: FlatForest | None = None  # built on first use
        self._node_records: Tensor | None = None  # `predict_in_groups`' node table, built on first use
        self._records_have_equality = False

    def regrow(self, groups: Tensor, trees: Tensor, grown: HardTrees, grown_groups: Tensor, version: int) -> None:
        """Replace tree trees[i] of group groups[i] by tree trees[i] of grown's group grown_groups[i]
        (grown in this forest's layout: as many nodes and classes), numbering them `version`."""
        tree_ids = groups * self.trees.split_input.shape[1] + trees
        self.tree_version[tree_ids] = version  # first: a memo never trusts trees grown after
        for name in _TREE_FIELDS:
            getattr(self.trees, name)[groups, trees] = getattr(grown, name)[grown_groups, trees]
        self.trees.depth = int(self.trees.tree_depth.max())
        if self._flat is not None:
            self._flat.update(self.trees, tree_ids)
        self._node_records = None

    def predict(self, inputs: Tensor, rows: Tensor | None = None, memo: QueryMemo | None = None) -> Tensor:
        """inputs [G, Q, D] (may be an expanded view) -> leaf distributions [G, m, Q, K].

        rows [G] int64 (optional): group g reads its queries from inputs[rows[g]], so inputs is
        [R, Q, D] for any R; groups that share queries (a trial's features) then share one copy.
        memo (optional): for queries that will be asked again; only the trees regrown since the
        memo last saw these queries are walked (see `_remembered_leaves`).
        """
        flat = self.flat()
        groups, trees_per_group, _ = self.trees.split_input.shape
        leaf = torch.cat(list(self._leaves(flat, inputs, rows, memo)), dim=1)  # [T, Q], trees in id order g * m + t
        return self._leaf_distributions(leaf.view(groups, trees_per_group, -1))

    def predict_mean(self, inputs: Tensor, rows: Tensor | None = None, memo: QueryMemo | None = None) -> Tensor:
        """The forests' mean distributions [G, Q, K] (`predict`'s arguments), without the m
        times larger tensor of every tree's distribution: each (group, query) averages its m
        leaves' distributions in one `embedding_bag` sum, then divides by m. Equal to
        `predict(inputs, rows).mean(dim=1)` up to float32 rounding (a sum in tree order, whatever
        the batch)."""
        flat = self.flat()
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

    def flat(self) -> FlatForest:
        """The prediction table of the trees (built on first use)."""
        if self._flat is None:
            self._flat = FlatForest.of(self.trees)
        return self._flat

    def _leaves(
        self, flat: FlatForest, inputs: Tensor, rows: Tensor | None, memo: QueryMemo | None
    ) -> Iterator[Tensor]:
        """Every tree's leaf for `predict`'s arguments: leaves [T, q] (trees in id order g * m + t)
        for consecutive blocks of the queries, each found when asked for."""
        inputs, rows = predict_rows(inputs, rows, self.trees.split_input.shape[0], self.device)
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
            active_trees = deeper_than_each_step(flat.position_depth.index_select(0, positions))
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
        `tree_version` then changes); its leaf distributions are read from the current table.
        The memo then holds these leaves (4 bytes per tree and query, 8 with an int64 table: 51 MB
        at T = 2550, Q = 5000) and a copy of the inputs."""
        kept = memo.contents
        num_nodes = self.trees.num_nodes
        stale = None  # all trees
        if isinstance(kept, RememberedLeaves) and kept.matches(inputs, rows, self.tree_version.numel()):
            leaf = kept.slots(num_nodes, flat.table.dtype)
            stale = (kept.tree_version != self.tree_version).nonzero().squeeze(1)
        if stale is None or stale.numel() > 0:
            walked = torch.cat(list(self._leaf_blocks(flat, inputs, rows, stale)), dim=1)
            leaf = walked if stale is None else leaf.index_copy_(0, stale, walked)
        memo.contents = RememberedLeaves(inputs.clone(), rows.clone(), self.tree_version.clone(), num_nodes, leaf)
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
            if groups * trees_per_group * num_nodes >= INT32_LIMIT:
                raise ValueError("the forest is too large for predict_in_groups' int32 node records")
            test_input = trees.split_input.clamp_min(0)
            test_input = torch.where(trees.is_equality, -1 - test_input, test_input)
            left, right = trees.child_slots()
            self._node_records = torch.stack([
                test_input.reshape(-1).to(torch.int32), trees.threshold.contiguous().view(torch.int32).reshape(-1),
                left.to(torch.int32), right.to(torch.int32),
            ], dim=-1)
            self._records_have_equality = bool(trees.is_equality.any())
        return self._node_records, self._records_have_equality

    def _leaf_distributions(self, leaf: Tensor) -> Tensor:
        """leaf [...] table slots -> their distributions [..., K]."""
        distribution = self.flat().distribution
        return distribution.index_select(0, leaf.reshape(-1)).view(*leaf.shape, distribution.shape[1])

    def _pair_leaves(self, inputs: Tensor, query_rows: Tensor, rows: Tensor) -> Tensor:
        """`predict_pairs_with_keys`'s leaves [Q, G_r, m] (table slots tree * M + node)."""
        flat = self.flat()
        groups, trees_per_group, _ = self.trees.split_input.shape
        rows, query_rows, num_rows = checked_pair_rows(inputs, query_rows, rows, groups, self.device)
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
        base_type = torch.int32 if outcome.numel() < INT32_LIMIT else torch.int64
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
