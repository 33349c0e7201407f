"""Tensorized C4.5-style random forests: every tree of every group grown at once, level by level.

A group is one independent forest problem (one trial's model of one state feature); G groups of
m trees each are grown together. The inputs of a Light World model take few distinct values, so
split finding works on histograms of binned inputs:

1. Bin: each input column is ranked by its sorted distinct values (over all groups being fitted),
   so an input value becomes a small integer bin and "x <= v" becomes "bin <= b".
2. Samples: every (tree, experience) pair with `tree_mask` set is one routed sample.
3. Level loop (the only Python loop, over depth): count classes per node; a node is a leaf when
   it is pure or at `max_depth`; otherwise scatter its samples into a histogram
   [nodes, inputs, bins, classes], whose cumulative sum over bins gives the left/right class
   counts of every threshold test at once. Entropies give the information gain (or gain ratio) of
   every candidate; candidates are dropped at random (`split_dropout`, redrawn per node); the
   argmax is the split unless it gains nothing (`min_gain`). Samples move to the children.

Candidates at a node are only the values observed among the node's samples (a bin with no sample
at the node is no test), so a group's trees do not depend on the values other groups bring into
the binning. Dropout is counter-based: a candidate is dropped when
`uniform(seed[g], tree, node path, input, value bits, test kind) < split_dropout`, a function of
the group's own seed and the candidate's identity. Fitting B trials together therefore gives the
same trees as fitting each alone.

The fitted forest is flat tensors [G, m, M] (M = the most nodes of any tree): the split input, the
threshold value, the test kind, the child ids and the leaf class distribution [G, m, M, K]. A leaf
is stored as a node whose children are itself, so prediction is a fixed number of branch-free
gather steps (the depth of the deepest tree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from vanir_torch.model.base import Forest
from vanir_torch.model.random_streams import float_bits, uniform

CRITERIA = ("information_gain", "gain_ratio")
CANDIDATE_TESTS = ("threshold", "threshold_and_equality")

# A best score must beat min_gain by this much: a split whose true gain is 0 can come out as
# 1e-16 in floating point, and "nothing gains" must still stop the tree.
_GAIN_TOLERANCE = 1e-9
_LN2 = math.log(2.0)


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
    """Most histogram cells built at once; nodes of a level are processed in chunks to respect it."""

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
        if self.histogram_budget < 1:
            raise ValueError(f"histogram_budget must be >= 1, got {self.histogram_budget}")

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
    the node's training samples. depth: the depth of the deepest tree (prediction steps).
    """

    split_input: Tensor
    threshold: Tensor
    is_equality: Tensor
    left: Tensor
    right: Tensor
    distribution: Tensor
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
            depth=self.depth,
        )

    def state_dict(self) -> dict[str, Tensor]:
        """The tables as plain tensors (depth as a 0-d int64 tensor)."""
        state = {field.name: getattr(self, field.name) for field in fields(self) if field.name != "depth"}
        state["depth"] = torch.tensor(self.depth, dtype=torch.int64)
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> "HardTrees":
        """Inverse of `state_dict`."""
        tables = {name: tensor for name, tensor in state.items() if name != "depth"}
        return cls(**tables, depth=int(state["depth"]))


class HardForest(Forest):
    """G independent C4.5-style random forests of m trees, fitted and queried as tensors."""

    def __init__(self, config: HardForestConfig | None = None, device: torch.device | str = "cpu") -> None:
        self.config = config if config is not None else HardForestConfig()
        self.num_trees = self.config.num_trees
        self.device = torch.device(device)
        self.trees: HardTrees | None = None

    # ------------------------------------------------------------------ fitting
    def fit(
        self,
        inputs: Tensor,
        targets: Tensor,
        tree_mask: Tensor,
        class_mask: Tensor,
        seeds: Tensor,
        refit: Tensor | None = None,
    ) -> None:
        """Grow every tree of the selected groups (see `Forest.fit` for the shapes).

        A tree with no samples is a single leaf holding the class distribution of all of its
        group's experiences (those in any tree), or the uniform distribution over the existing
        classes when the group has none.
        """
        groups, num_classes = self._check_fit_args(inputs, targets, tree_mask, class_mask, seeds, refit)
        if refit is None:
            self.trees = self._grow(inputs, targets, tree_mask, class_mask, seeds)
            return
        assert self.trees is not None  # _check_fit_args guarantees it
        selected = refit.nonzero().squeeze(1)
        num_nodes = self.trees.num_nodes
        if selected.numel() > 0:
            grown = self._grow(
                inputs[selected], targets[selected], tree_mask[selected], class_mask[selected], seeds[selected]
            )
            num_nodes = max(num_nodes, grown.num_nodes)
        kept = self.trees.padded(num_nodes, num_classes)
        if selected.numel() > 0:
            grown = grown.padded(num_nodes, num_classes)
            for name in ("split_input", "threshold", "is_equality", "left", "right", "distribution"):
                getattr(kept, name)[selected] = getattr(grown, name)
            kept.depth = max(kept.depth, grown.depth)
        self.trees = kept

    def _check_fit_args(self, inputs, targets, tree_mask, class_mask, seeds, refit) -> tuple[int, int]:
        if inputs.dim() != 3:
            raise ValueError(f"inputs must be [G, N, D], got shape {tuple(inputs.shape)}")
        groups, samples, _ = inputs.shape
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
        if not torch.isfinite(inputs).all():
            raise ValueError("inputs must be finite, got NaN or inf")
        num_classes = class_mask.shape[1]
        if samples > 0:
            used = tree_mask.any(dim=1)
            bad = used & ((targets < 0) | (targets >= num_classes))
            if bad.any():
                raise ValueError(f"targets must be class ids in [0, {num_classes}), got {targets[bad][0]}")
            target_exists = class_mask.gather(1, targets.clamp(0, num_classes - 1))
            if (used & ~target_exists).any():
                raise ValueError("targets use a class that class_mask marks as absent")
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

    def _grow(self, inputs: Tensor, targets: Tensor, tree_mask: Tensor, class_mask: Tensor, seeds: Tensor) -> HardTrees:
        """Grow all m trees of the g given groups. inputs [g, N, D], targets [g, N],
        tree_mask [g, m, N], class_mask [g, K], seeds [g] -> HardTrees [g, m, M]."""
        config = self.config
        device = self.device
        inputs = inputs.to(device)
        targets = targets.to(device)
        tree_mask = tree_mask.to(device)
        class_mask = class_mask.to(device)
        seeds = seeds.to(device)
        groups, samples, num_inputs = inputs.shape
        trees_per_group = self.num_trees
        num_classes = class_mask.shape[1]
        num_trees = groups * trees_per_group

        bins, bin_values = self._bin_inputs(inputs)  # [g * N, D], [D, bins]
        num_bins = bin_values.shape[1]
        prior = self._prior_distribution(targets, tree_mask, class_mask)  # [g, K]

        # Routed samples: one per (tree, experience) with the tree's mask set.
        pair_tree, pair_sample = tree_mask.reshape(num_trees, samples).nonzero(as_tuple=True)
        pair_row = (pair_tree // trees_per_group) * samples + pair_sample  # row of `bins`
        pair_target = targets.reshape(-1)[pair_row]
        pair_slot = pair_tree  # index of the sample's node in the current level

        # The current level's nodes, ordered by (tree, local id).
        node_tree = torch.arange(num_trees, device=device)
        node_local = torch.zeros(num_trees, dtype=torch.int64, device=device)
        node_path = torch.ones(num_trees, dtype=torch.int64, device=device)  # root 1, children 2p, 2p+1
        next_free_local = torch.ones(num_trees, dtype=torch.int64, device=device)

        records: list[tuple[Tensor, ...]] = []
        depth = 0
        while node_tree.numel() > 0:  # one iteration per tree level
            num_level_nodes = node_tree.numel()
            class_counts = torch.bincount(
                pair_slot * num_classes + pair_target, minlength=num_level_nodes * num_classes
            ).view(num_level_nodes, num_classes).double()
            node_size = class_counts.sum(dim=1)
            node_prior = prior[node_tree // trees_per_group]
            distribution = torch.where(
                node_size.unsqueeze(1) > 0, class_counts / node_size.clamp_min(1).unsqueeze(1), node_prior
            )
            splittable = ((class_counts > 0).sum(dim=1) > 1) & (depth < config.max_depth)

            split_input = torch.full((num_level_nodes,), -1, dtype=torch.int64, device=device)
            split_bin = torch.zeros(num_level_nodes, dtype=torch.int64, device=device)
            split_is_equality = torch.zeros(num_level_nodes, dtype=torch.bool, device=device)
            candidates = splittable.nonzero().squeeze(1)
            if candidates.numel() > 0:
                best_score, best_input, best_bin, best_equality = self._best_splits(
                    candidates, pair_slot, pair_row, pair_target, bins, bin_values, class_counts,
                    seeds[node_tree // trees_per_group], node_tree % trees_per_group, node_path,
                )
                does_split = best_score > config.min_gain + _GAIN_TOLERANCE
                splitting = candidates[does_split]
                split_input[splitting] = best_input[does_split]
                split_bin[splitting] = best_bin[does_split]
                split_is_equality[splitting] = best_equality[does_split]
            is_split = split_input >= 0

            # Child ids: within a tree, split nodes (in level order) take consecutive id pairs.
            splits_before = torch.cumsum(is_split.long(), dim=0) - is_split.long()
            tree_start = torch.searchsorted(node_tree, node_tree)
            rank_in_tree = splits_before - splits_before[tree_start]
            left_local = next_free_local[node_tree] + 2 * rank_in_tree
            next_free_local.index_add_(0, node_tree, 2 * is_split.long())
            left_local = torch.where(is_split, left_local, node_local)
            right_local = torch.where(is_split, left_local + 1, node_local)
            threshold = torch.where(
                is_split, bin_values[split_input.clamp_min(0), split_bin], torch.full_like(distribution[:, 0], math.inf)
            )
            records.append(
                (node_tree, node_local, split_input, threshold, split_is_equality, left_local, right_local, distribution)
            )

            # Route the samples of split nodes to their children; samples at leaves are done.
            in_split = is_split[pair_slot]
            pair_slot, pair_row, pair_target = pair_slot[in_split], pair_row[in_split], pair_target[in_split]
            sample_bin = bins[pair_row, split_input[pair_slot]]
            goes_left = torch.where(
                split_is_equality[pair_slot], sample_bin == split_bin[pair_slot], sample_bin <= split_bin[pair_slot]
            )
            split_position = torch.cumsum(is_split.long(), dim=0) - 1  # index among this level's splits
            pair_slot = 2 * split_position[pair_slot] + (~goes_left).long()
            splitting = is_split.nonzero().squeeze(1)
            node_tree = node_tree[splitting].repeat_interleave(2)
            node_local = torch.stack([left_local[splitting], right_local[splitting]], dim=1).reshape(-1)
            node_path = torch.stack([2 * node_path[splitting], 2 * node_path[splitting] + 1], dim=1).reshape(-1)
            if node_tree.numel() > 0:
                depth += 1
        return self._assemble(records, groups, num_classes, depth)

    def _bin_inputs(self, inputs: Tensor) -> tuple[Tensor, Tensor]:
        """inputs [g, N, D] -> bin ids [g * N, D] (rank of the value among the column's distinct
        values) and bin values [D, bins] (+inf past a column's last distinct value)."""
        groups, samples, num_inputs = inputs.shape
        columns = inputs.reshape(groups * samples, num_inputs).float().T.contiguous()  # [D, g * N]
        if columns.shape[1] == 0:
            return columns.T.long(), torch.full((num_inputs, 1), math.inf, device=columns.device)
        sorted_values, order = columns.sort(dim=1)  # rows are contiguous: a fast sort per input
        is_new = torch.ones_like(sorted_values, dtype=torch.bool)
        is_new[:, 1:] = sorted_values[:, 1:] != sorted_values[:, :-1]
        rank_sorted = torch.cumsum(is_new, dim=1) - 1
        num_bins = int(rank_sorted[:, -1].max()) + 1
        if num_bins > self.config.max_bins:
            raise ValueError(f"an input takes {num_bins} distinct values, more than max_bins={self.config.max_bins}")
        bins = torch.empty_like(rank_sorted).scatter_(1, order, rank_sorted)
        bin_values = torch.full((num_inputs, num_bins), math.inf, device=columns.device)
        bin_values.scatter_(1, rank_sorted, sorted_values)
        return bins.T.contiguous(), bin_values

    def _prior_distribution(self, targets: Tensor, tree_mask: Tensor, class_mask: Tensor) -> Tensor:
        """The class distribution of each group's experiences in any tree, [g, K] (empty trees
        predict it); uniform over the existing classes for a group with no experience."""
        groups, num_classes = class_mask.shape
        used = tree_mask.any(dim=1)  # [g, N]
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
        bins: Tensor,
        bin_values: Tensor,
        class_counts: Tensor,
        node_seed: Tensor,
        node_tree_in_group: Tensor,
        node_path: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The best test of each candidate node (the level's impure nodes), [C] each:
        score (-inf when no test is possible), input, bin, is_equality."""
        num_inputs, num_bins = bin_values.shape
        num_classes = class_counts.shape[1]
        num_tests = 2 if self.config.candidate_tests == "threshold_and_equality" else 1
        cells_per_node = num_inputs * num_bins * num_classes * (num_tests + 1)
        chunk = max(1, self.config.histogram_budget // cells_per_node)

        position = torch.full((class_counts.shape[0],), -1, dtype=torch.int64, device=candidates.device)
        position[candidates] = torch.arange(candidates.numel(), device=candidates.device)
        pair_position = position[pair_slot]
        input_ids = torch.arange(num_inputs, device=bins.device)
        value_keys = float_bits(bin_values)  # [D, bins]

        results = []
        for start in range(0, candidates.numel(), chunk):  # chunks bound memory, usually one
            nodes = candidates[start : start + chunk]
            in_chunk = (pair_position >= start) & (pair_position < start + nodes.numel())
            local = pair_position[in_chunk] - start
            cell = ((local.unsqueeze(1) * num_inputs + input_ids) * num_bins + bins[pair_row[in_chunk]]) * num_classes
            cell = cell + pair_target[in_chunk].unsqueeze(1)
            histogram = torch.bincount(
                cell.reshape(-1), minlength=nodes.numel() * num_inputs * num_bins * num_classes
            ).view(nodes.numel(), num_inputs, num_bins, num_classes).double()
            score = split_scores(histogram, self.config.criterion, self.config.candidate_tests)  # [C, D, bins, T]
            if self.config.split_dropout > 0:
                draw = uniform(
                    node_seed[nodes].view(-1, 1, 1, 1),
                    node_tree_in_group[nodes].view(-1, 1, 1, 1),
                    node_path[nodes].view(-1, 1, 1, 1),
                    input_ids.view(1, -1, 1, 1),
                    value_keys.view(1, num_inputs, num_bins, 1),
                    torch.arange(num_tests, device=bins.device).view(1, 1, 1, -1),
                )
                score = score.masked_fill(draw < self.config.split_dropout, -math.inf)
            best_score, best_flat = score.reshape(nodes.numel(), -1).max(dim=1)
            results.append((best_score, best_flat))
        best_score = torch.cat([score for score, _ in results])
        best_flat = torch.cat([flat for _, flat in results])
        best_equality = (best_flat % num_tests) == 1
        best_bin = (best_flat // num_tests) % num_bins
        best_input = best_flat // (num_tests * num_bins)
        return best_score, best_input, best_bin, best_equality

    def _assemble(self, records: list[tuple[Tensor, ...]], groups: int, num_classes: int, depth: int) -> HardTrees:
        """Scatter the per-level node records into the flat [g, m, M] tables."""
        tree, local, split_input, threshold, is_equality, left, right, distribution = (
            torch.cat(parts) for parts in zip(*records)
        )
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
            depth=depth,
        )

    # ---------------------------------------------------------------- prediction
    def predict(self, inputs: Tensor) -> Tensor:
        """inputs [G, Q, D] (may be an expanded view) -> leaf distributions [G, m, Q, K]."""
        if self.trees is None:
            raise ValueError("predict called before fit")
        trees = self.trees
        groups, trees_per_group, num_nodes = trees.split_input.shape
        if inputs.dim() != 3 or inputs.shape[0] != groups:
            raise ValueError(f"inputs must be [G={groups}, Q, D], got shape {tuple(inputs.shape)}")
        inputs = inputs.to(self.device)
        queries = inputs.shape[1]
        # Flat node index of each (group, query, tree) walker: tree_base + local node id.
        tree_base = (torch.arange(groups * trees_per_group, device=self.device) * num_nodes).view(
            groups, 1, trees_per_group
        )
        split_input = trees.split_input.reshape(-1).clamp_min(0)  # leaves test input 0 against +inf
        threshold = trees.threshold.reshape(-1)
        is_equality = trees.is_equality.reshape(-1)
        children = torch.stack([trees.left, trees.right], dim=3).reshape(-1)  # [2 * G * m * M]: left, right
        node = tree_base.expand(groups, queries, trees_per_group).contiguous()  # [G, Q, m]
        for _ in range(trees.depth):  # one gather step per level; leaves map to themselves
            value = inputs.gather(2, split_input[node]).float()
            test_value = threshold[node]
            goes_right = torch.where(is_equality[node], value != test_value, value > test_value)
            node = tree_base + children[2 * node + goes_right]
        num_classes = trees.distribution.shape[3]
        leaf = trees.distribution.reshape(-1, num_classes)[node]  # [G, Q, m, K]
        return leaf.permute(0, 2, 1, 3)

    # ------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """The fitted trees as plain tensors (empty before the first fit)."""
        return {} if self.trees is None else self.trees.state_dict()

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore trees saved by `state_dict`."""
        self.trees = None if not state else HardTrees.from_state_dict(
            {name: tensor.to(self.device) for name, tensor in state.items()}
        )


def split_scores(histogram: Tensor, criterion: str = "information_gain", candidate_tests: str = "threshold") -> Tensor:
    """The score of every candidate test of C nodes, from their histograms.

    histogram [C, D, bins, K]: class counts of each node's samples per input and value bin (bins
    sorted by value). Returns [C, D, bins, T] in bits, where T = 1 ("threshold": test x <= v_b)
    or T = 2 ("threshold_and_equality": also x == v_b), -inf for impossible tests (a value bin
    with no sample at the node, or a test that sends every sample left). criterion
    "information_gain": H(node) - n_L/n H(left) - n_R/n H(right); "gain_ratio": that gain divided
    by the split information H(n_L/n, n_R/n).
    """
    bin_sizes = histogram.sum(dim=3)  # [C, D, bins]
    left_counts, left_sizes = [histogram.cumsum(dim=2)], [bin_sizes.cumsum(dim=2)]
    if candidate_tests == "threshold_and_equality":
        left_counts.append(histogram)
        left_sizes.append(bin_sizes)
    left_count = torch.stack(left_counts, dim=3)  # [C, D, bins, T, K]
    left_size = torch.stack(left_sizes, dim=3)  # [C, D, bins, T]
    node_counts = histogram[:, :1].sum(dim=2, keepdim=True).unsqueeze(3)  # [C, 1, 1, 1, K]
    size = node_counts.sum(dim=4)
    right_size = size - left_size
    possible = (bin_sizes > 0).unsqueeze(3) & (right_size > 0)

    def xlogx(values: Tensor) -> Tensor:
        return torch.special.xlogy(values, values)

    # n * H(counts / n) = n log n - sum_k c_k log c_k, in nats.
    parent = xlogx(size) - xlogx(node_counts).sum(dim=4)
    children = xlogx(left_size) + xlogx(right_size) - (xlogx(left_count) + xlogx(node_counts - left_count)).sum(dim=4)
    gain = (parent - children) / size / _LN2
    if criterion == "gain_ratio":
        split_information = (xlogx(size) - xlogx(left_size) - xlogx(right_size)) / size / _LN2
        gain = gain / split_information.clamp_min(1e-300)
    return gain.masked_fill(~possible, -math.inf)
