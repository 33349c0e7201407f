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

The grown trees are flat tensors [G, m, M] (`HardTrees`, M >= the most nodes of any tree): the
split input, the threshold value, the test kind, the child ids and the leaf class distribution
[G, m, M, K]. Prediction is the `FittedForest` they make (`fitted_forest`). A refit rewrites the
regrown trees in place; M grows with room to spare, so a new layout is rare.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from vanir_torch.model.base import Forest, QueryMemo, fit_rows
from vanir_torch.model.fitted_forest import FittedForest
from vanir_torch.model.indices import INT32_LIMIT, flatnonzero
from vanir_torch.model.random_streams import shift_right_logical, splitmix64
from vanir_torch.model.tree_growth import (
    Binning,
    Cells,
    LevelNodes,
    LevelSamples,
    LevelSplits,
    OldTrees,
    ReusedMemory,
    child_ids,
    columns_at,
    compact_classes,
    first_max_per_node,
    in_some_tree,
    merged_samples,
    next_level,
    node_distributions,
    node_terms,
    slot_counts,
    table_xlogx,
    test_scores,
)
from vanir_torch.model.tree_tables import HardTrees

CRITERIA = ("information_gain", "gain_ratio")
CANDIDATE_TESTS = ("threshold", "threshold_and_equality")

# A best score must beat min_gain by this much: a split whose true gain is 0 can come out as
# 1e-16 in floating point, and "nothing gains" must still stop the tree.
_GAIN_TOLERANCE = 1e-9
# Numbers for grown trees, unique across forests: a tree keeps its number until it is regrown.
_TREE_VERSIONS = itertools.count(1)


def _new_versions(num_trees: int, device: torch.device) -> Tensor:
    """One new number for all num_trees trees (they are all being grown, or loaded), [T] int64."""
    return torch.full((num_trees,), next(_TREE_VERSIONS), dtype=torch.int64, device=device)


@dataclass(frozen=True)
class HardForestConfig:
    """Hyperparameters of the hard (C4.5-style) random forest."""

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
class _Growth:
    """What every level of one `HardForest._grow` call reads: the histogram cells, the total sample
    weight, each tree's split-dropout key, c log c of every count, the bins' values, the inputs each
    group may split on, and (an appended refit) the old trees."""

    cells: Cells
    total_weight: int
    tree_key: Tensor
    xlogx: Tensor
    bin_values: Tensor
    input_mask: Tensor | None
    old: OldTrees | None


class HardForest(Forest):
    """G independent C4.5-style random forests of m = num_trees trees, fitted and queried as tensors."""

    def __init__(self, config: HardForestConfig | None = None, num_trees: int = 5,
                 device: torch.device | str = "cpu") -> None:
        if num_trees < 1:
            raise ValueError(f"num_trees must be >= 1, got {num_trees}")
        self.config = config if config is not None else HardForestConfig()
        self.num_trees = num_trees
        self.device = torch.device(device)
        self.fitted: FittedForest | None = None  # the grown trees, for prediction (None before a fit)
        # What appended refits carry over from fit to fit: [G, m] int64, N of the fit that last
        # grew each tree (None: unknown, e.g. after a load), and the last fit's binned inputs.
        self._grown_samples: Tensor | None = None
        self._binning: Binning | None = None
        self._histogram_memory = ReusedMemory()  # every level's histogram, in turn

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
        inputs, rows = fit_rows(inputs, rows, groups)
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
        used = in_some_tree(tree_mask)  # [g, N]: the experiences in some tree
        self._check_fit_values(targets, used, class_mask)
        prior = self._prior_distribution(targets, used, class_mask)
        samples = targets.shape[1]
        if selected is None:
            versions = _new_versions(groups * self.num_trees, self.device)  # before growing: see FittedForest.regrow
            trees = self._grow(*self._binned(inputs, rows, appended), targets, tree_mask, prior, seeds,
                               input_mask=input_mask)
            self.fitted = FittedForest(trees, versions)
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
        if kept is not self.trees:  # a new layout (more nodes or classes): its tables are built anew
            self.fitted = FittedForest(kept, self.fitted.tree_version)
        if selected.numel() > 0:
            group, tree = regrow.nonzero(as_tuple=True)
            kept_group = selected.to(self.device)[group]
            self.fitted.regrow(kept_group, tree, grown.padded(num_nodes, num_classes), group, next(_TREE_VERSIONS))
            if self._grown_samples is not None:
                self._grown_samples[kept_group, tree] = samples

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
        pair_tree, pair_sample, pair_weight, pair_new = merged_samples(
            grown_mask, targets, row_id.index_select(0, sample_row.view(-1)).view(groups, samples), num_row_ids,
            num_classes, new_sample,
        )
        total_weight = int(pair_weight.sum())  # an upper bound of every level's total count
        pair_group = pair_tree // trees_per_group
        # The pair arrays in int32 when they fit: rows of `bins`, and (node, class) slots, a level
        # having fewer nodes than num_trees + 2 * total_weight (a split node's children each get
        # some of its weight; an appended refit's clean nodes are old ones, grown on fewer).
        largest = max(bins.numel(), (num_trees + 2 * total_weight) * num_classes)
        pair_type = torch.int32 if largest < INT32_LIMIT else torch.int64
        pair_row = (pair_sample * binning.num_rows + group_row[pair_group]).to(pair_type)  # row of `bins`
        pair_target = targets.reshape(-1)[pair_group * samples + pair_sample].to(pair_type)
        pair_weight = pair_weight.to(pair_type)
        samples_at = LevelSamples(pair_tree.to(pair_type), pair_row, pair_target, pair_weight, pair_new)
        # The split dropout's hash chain starts with (seed, tree): hashed once per tree, not per node.
        tree_ids = torch.arange(num_trees, device=device)
        tree_seeds = seeds.index_select(0, tree_ids // trees_per_group)
        tree_key = splitmix64(splitmix64(tree_seeds) ^ (tree_ids % trees_per_group))
        old = None if previous is None else OldTrees.of(previous[0], device)
        growth = _Growth(cells, total_weight, tree_key, xlogx, bin_values, input_mask, old)

        nodes = LevelNodes.roots(num_trees, device, appended=old is not None)
        next_free_local = torch.ones(num_trees, dtype=torch.int64, device=device)
        tree_depth = torch.zeros(num_trees, dtype=torch.int64, device=device)
        records: list[tuple[Tensor, ...]] = []
        depth = 0
        while nodes.count > 0:  # one iteration per tree level
            class_counts = samples_at.class_counts(nodes.count, num_classes)
            splits = self._level_splits(nodes, samples_at, class_counts, depth, growth)
            tree_depth[nodes.tree[splits.is_split]] = depth + 1  # levels only grow: the last write is the max
            left, right = child_ids(nodes, splits.is_split, next_free_local)
            records.append((nodes.tree, nodes.local, splits.split_input, splits.threshold, splits.is_equality, left,
                            right, class_counts, splits.old_source))
            nodes, samples_at = next_level(nodes, samples_at, splits, left, right, bins)
            if nodes.count > 0:
                depth += 1
        tree, local, split_input, threshold, is_equality, left, right, class_counts, old_source = (
            torch.cat(parts) for parts in zip(*records, strict=True)
        )
        distribution = node_distributions(
            class_counts, prior.index_select(0, tree // trees_per_group), old_source,
            None if old is None else old.distribution,
        )
        grown = (tree, local, split_input, threshold, is_equality, left, right, distribution)
        return self._assemble(grown, groups, num_classes, tree_depth, depth)

    def _level_splits(
        self, nodes: LevelNodes, samples: LevelSamples, class_counts: Tensor, depth: int, growth: "_Growth"
    ) -> LevelSplits:
        """Each node's test at this level: the best split of a node with more than one class (and
        under max_depth) where it gains enough, else none; in an appended refit a clean node keeps
        its old test and distribution, and a node that keeps its old split keeps its old children."""
        config, device, count, old = self.config, class_counts.device, nodes.count, growth.old
        splittable = ((class_counts > 0).sum(dim=1) > 1) & (depth < config.max_depth)
        old_source = torch.full_like(nodes.tree, -1)
        if old is not None:  # elementwise, no masks
            splittable &= nodes.dirty
            clean = ~nodes.dirty
            old_slot = nodes.tree * old.num_nodes + nodes.old.clamp_min(0)
            old_source = torch.where(clean, old_slot, -1)
            old_split = old.split_input.index_select(0, old_slot)
            old_equality = old.is_equality.index_select(0, old_slot)
            old_threshold = old.threshold.index_select(0, old_slot).double()

        split_input = torch.full((count,), -1, dtype=torch.int64, device=device)
        split_bin = torch.zeros(count, dtype=torch.int64, device=device)
        is_equality = torch.zeros(count, dtype=torch.bool, device=device)
        candidates = flatnonzero(splittable)
        if candidates.numel() > 0:
            input_mask = growth.input_mask
            best_score, best_input, best_bin, best_equality = self._best_splits(
                candidates, samples.slot, samples.row, samples.target, samples.weight, growth.total_weight,
                growth.cells, class_counts, growth.tree_key.index_select(0, nodes.tree), nodes.path, growth.xlogx,
                None if input_mask is None else input_mask.index_select(0, nodes.tree // self.num_trees),
            )
            does_split = best_score > config.min_gain + _GAIN_TOLERANCE
            split_input[candidates] = torch.where(does_split, best_input, -1)
            split_bin[candidates] = torch.where(does_split, best_bin, 0)
            is_equality[candidates] = best_equality & does_split
        if old is not None:
            split_input = torch.where(clean, old_split, split_input)
            is_equality = torch.where(clean, old_equality, is_equality)
        threshold = torch.where(
            split_input >= 0, growth.bin_values[split_input.clamp_min(0), split_bin],
            torch.full((count,), math.inf, dtype=torch.float64, device=device),
        )
        if old is None:
            return LevelSplits(split_input, split_bin, is_equality, threshold, old_source)
        threshold = torch.where(clean, old_threshold, threshold)
        # Children keep their old ids when the node is clean or picked its old split.
        same_split = (nodes.old >= 0) & (
            clean | ((split_input == old_split) & (threshold == old_threshold) & (is_equality == old_equality))
        )
        return LevelSplits(split_input, split_bin, is_equality, threshold, old_source,
                           torch.where(same_split, old.left.index_select(0, old_slot), -1),
                           torch.where(same_split, old.right.index_select(0, old_slot), -1))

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
            histogram = slot_counts(
                cells.row_cell, rows, sample_slot, weights, total_weight, level_classes * level_cells,
                self._histogram_memory,
            ).view(level_classes, level_cells)
            occupied = flatnonzero(histogram.amax(dim=0) > 0)
            entry_node = occupied // num_cells
            entry_cell = occupied - entry_node * num_cells
            counts = columns_at(histogram, occupied)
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
        left_counts = [columns_at(cumulative, kept + 1) - columns_at(cumulative, segment_start.index_select(0, kept))]
        if with_equality:
            left_counts.append(columns_at(counts, kept))  # x == v_b
        entry_node, entry_cell = entry_node.index_select(0, kept), entry_cell.index_select(0, kept)
        xlogx = table_xlogx(xlogx)
        # In the entries' count type (int32 unless the level is huge): the table lookups below
        # then all take int32 indices, which index_select gathers about 3x faster than int64.
        node_counts = node_counts.to(counts.dtype)
        # The node's own terms once per node, then per entry.
        size, parent = (term.index_select(0, entry_node) for term in node_terms(node_counts, xlogx, class_dim=0))
        node_counts = columns_at(node_counts, entry_node)  # [K, E']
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
    @property
    def trees(self) -> HardTrees | None:
        """The fitted trees' tables (None before the first fit)."""
        return None if self.fitted is None else self.fitted.trees

    def _fitted(self, caller: str) -> FittedForest:
        if self.fitted is None:
            raise ValueError(f"{caller} called before fit")
        return self.fitted

    def predict(self, inputs: Tensor, rows: Tensor | None = None, memo: QueryMemo | None = None) -> Tensor:
        return self._fitted("predict").predict(inputs, rows, memo)

    def predict_mean(self, inputs: Tensor, rows: Tensor | None = None, memo: QueryMemo | None = None) -> Tensor:
        return self._fitted("predict_mean").predict_mean(inputs, rows, memo)

    def predict_pairs_with_keys(self, inputs: Tensor, query_rows: Tensor, rows: Tensor) -> tuple[Tensor, Tensor | None]:
        return self._fitted("predict_pairs").predict_pairs_with_keys(inputs, query_rows, rows)

    def predict_in_groups(self, inputs: Tensor, groups: Tensor) -> Tensor:
        return self._fitted("predict_in_groups").predict_in_groups(inputs, groups)

    # ------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """The fitted trees as plain tensors (empty before the first fit)."""
        return {} if self.trees is None else self.trees.state_dict()

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore trees saved by `state_dict`."""
        trees = None if not state else HardTrees.from_state_dict(
            {name: tensor.to(self.device, copy=True) for name, tensor in state.items()}  # refits write in place
        )
        self.fitted = None if trees is None else FittedForest(
            trees, _new_versions(trees.split_input.shape[:2].numel(), self.device))
        self._grown_samples = None
        self._binning = None
