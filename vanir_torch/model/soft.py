"""Soft forests: the hard forest's trees, each test a sigmoid instead of a step.

A `SoftForest` grows its trees with a `HardForest` (the same splits, bags and seeds) and routes
queries through them softly. A threshold test "x <= v" of a node on input f becomes

    P(left | x) = sigmoid((c - x) / (T * gap)),   c = v + gap / 2,

where gap is the distance from v to the next larger value of input f among the tree's own training
experiences: the soft boundary sits halfway between the two values the split separates, and the
temperature T is measured in units of that gap, so one T suits every input (an action's one-hot,
a position, a sensor on a 0.05 grid). An equality test "x == v" (the texplore_code preset) goes
left with sigmoid((x - v + gap_below / 2) / (T * gap_below)) * sigmoid((v + gap_above / 2 - x) /
(T * gap_above)). A query reaches each leaf with the product of its path's edge probabilities, and
a tree predicts the mixture of its leaves' class distributions (the hard tree's counts).

* T = 0 is the hard forest exactly: every test is the hard one (bit-identical predictions, tested).
* T > 0 small: on the values the tree was trained on a query still goes its hard way with
  probability >= sigmoid(1 / (2T)) at a threshold test (0.9933 at T = 0.1), sigmoid(1 / (2T))^2
  at an equality test (0.9867); a value the tree never saw
  between two it did goes to the nearer side (the hard test sends the whole gap left), and values
  near a boundary get a mixture. Disagreement between trees (the variance reward) then changes
  smoothly with the state instead of jumping at leaf boundaries.

Prediction is a walk, as the hard forest's: walkers (query, tree) start at the root with weight 1;
at a test a walker goes both ways, each branch weighted by its edge probability, and a branch whose
weight falls below `min_path_probability` is dropped unless it is the walker's heavier one (so a
walker mostly follows one path, with a few light branches near boundaries, and never vanishes).
The leaves reached are renormalised by the weight kept, so rows sum to 1. Each dropped branch
carries less than min_path_probability (on Light World's trees the kept mass stayed >= 0.9994
even at T = 3; a chain of 50/50 tests longer than log2(1 / min_path_probability) would lose more).
Inputs may be infinite, not NaN.

The soft parameters (c and T * gap per test) are computed when a tree is grown, from the tree's own
bag, so a group's soft trees depend only on its experiences and seed, as the hard trees do. The
same query asked in another batch gets the same numbers up to float32 rounding (torch's sigmoid
rounds differently in its vector and scalar loops); the same run gives the same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.model.base import Forest, checked_pair_rows, fit_rows, predict_rows
from vanir_torch.model.hard import HardForest, HardForestConfig
from vanir_torch.model.tree_tables import HardTrees

# Gap computation reads (split node, experience) pairs in chunks of about this many.
_GAP_PAIRS_PER_CHUNK = 1 << 22
# `_walk` moves this many walkers at a time, so that its per-walker arrays stay in cache.
_WALKERS_PER_BLOCK = 1 << 15
# The test a node slot holds until a split is softened there (a walker stops at a leaf before
# reading its test): (lower, lower_width, upper, upper_width) of "everything goes left".
_NO_TEST = (-math.inf, 1.0, math.inf, 1.0)
# Queries are clamped to +-this, so that an infinite input meets an infinite bound without NaN.
_LARGEST = torch.finfo(torch.float32).max
# The narrowest test width: a temperature times a gap below it would divide by zero.
_MIN_WIDTH = 1e-30


@dataclass(frozen=True)
class SoftForestConfig:
    """Hyperparameters of `SoftForest` (its trees are grown by the model's hard forest config)."""

    temperature: float = 0.1
    """Routing temperature in units of each test's gap between values; 0: the hard trees exactly."""
    min_path_probability: float = 1e-4
    """A walker's branch lighter than this is dropped (the rest renormalised): prediction's cost."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.temperature) and self.temperature >= 0):
            raise ValueError(f"temperature must be a finite number >= 0, got {self.temperature}")
        if not 0 < self.min_path_probability < 0.5:
            raise ValueError(f"min_path_probability must be in (0, 0.5), got {self.min_path_probability}")


@dataclass
class SoftTests:
    """Every node's soft test, [G, m, M] float32 each: P(left | x) = sigmoid((x - lower) /
    lower_width) * sigmoid((upper - x) / upper_width) for x the node's split input (a threshold
    test has lower = -inf). Leaf slots hold `_NO_TEST` (never read)."""

    lower: Tensor
    lower_width: Tensor
    upper: Tensor
    upper_width: Tensor

    FIELDS = ("lower", "lower_width", "upper", "upper_width")

    @classmethod
    def empty(cls, shape: tuple[int, ...], device: torch.device) -> "SoftTests":
        """Node slots with no test yet."""
        return cls(*(torch.full(shape, value, device=device) for value in _NO_TEST))

    def padded(self, num_nodes: int) -> "SoftTests":
        """The same tests with M raised to num_nodes (new slots hold no test)."""
        extra = num_nodes - self.lower.shape[2]
        if extra == 0:
            return self
        filler = SoftTests.empty((*self.lower.shape[:2], extra), self.lower.device)
        return SoftTests(*(torch.cat([getattr(self, name), getattr(filler, name)], dim=2) for name in self.FIELDS))


class SoftForest(Forest):
    """G forests of m soft trees: the trees of a `HardForest` (grown with `growth`), routed softly."""

    def __init__(self, config: SoftForestConfig | None = None, num_trees: int = 5,
                 device: torch.device | str = "cpu", growth: HardForestConfig | None = None) -> None:
        self.config = config if config is not None else SoftForestConfig()
        self.hard = HardForest(growth, num_trees=num_trees, device=device)
        self.num_trees = num_trees
        self.device = torch.device(device)
        self.tests: SoftTests | None = None
        self._walk_tables: tuple[Tensor, ...] | None = None  # flat node tables for `_walk`, built on first use

    @property
    def num_groups(self) -> int:
        return self.hard.num_groups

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
        """Grow the trees with the hard forest (`Forest.fit`'s arguments), then soften the tests
        of the trees just grown."""
        self.hard.fit(inputs, targets, tree_mask, class_mask, seeds, refit=refit, rows=rows, regrow=regrow,
                      appended=appended, input_mask=input_mask)
        trees = self.hard.trees
        groups = trees.split_input.shape[0]
        grown = torch.ones(groups, self.num_trees, dtype=torch.bool, device=self.device)
        if refit is not None:
            grown &= refit.to(self.device).unsqueeze(1)
            if regrow is not None:
                grown &= regrow.to(self.device)
        if self.tests is None or refit is None:
            self.tests = SoftTests.empty(tuple(trees.split_input.shape), self.device)
        self.tests = self.tests.padded(trees.num_nodes)
        inputs, rows = fit_rows(inputs, rows, groups)
        self._walk_tables = None
        _soften(self.tests, trees, grown, inputs.to(self.device), rows.to(self.device), tree_mask.to(self.device),
                self.config.temperature)

    # ---------------------------------------------------------------- prediction
    def predict(self, inputs: Tensor, rows: Tensor | None = None, memo=None) -> Tensor:
        """inputs [G, Q, D] (or [R, Q, D] with rows [G]) -> every tree's class distribution
        [G, m, Q, K]. memo is not used."""
        groups = self._fitted("predict").split_input.shape[0]
        inputs, rows = predict_rows(inputs, rows, groups, self.device)
        num_rows, queries, num_inputs = inputs.shape
        tree = torch.arange(groups * self.num_trees, device=self.device)  # g * m + t
        query = rows.repeat_interleave(self.num_trees)[:, None] * queries + torch.arange(queries, device=self.device)
        probs = self._walk(inputs.reshape(num_rows * queries, num_inputs), query.reshape(-1),
                           tree.repeat_interleave(queries))
        return probs.view(groups, self.num_trees, queries, -1)

    def predict_in_groups(self, inputs: Tensor, groups: Tensor) -> Tensor:
        """inputs [Q, D], groups [Q] int64 -> every tree's class distribution [Q, m, K]."""
        num_groups = self._fitted("predict_in_groups").split_input.shape[0]
        if inputs.dim() != 2 or groups.shape != inputs.shape[:1]:
            raise ValueError(f"inputs must be [Q, D] with groups [Q], got {tuple(inputs.shape)}, {tuple(groups.shape)}")
        groups = groups.to(self.device)
        if groups.numel() and not bool(((groups >= 0) & (groups < num_groups)).all()):
            raise ValueError(f"groups must be in [0, {num_groups})")
        trees = torch.arange(self.num_trees, device=self.device)
        tree = (groups[:, None] * self.num_trees + trees).reshape(-1)
        query = torch.arange(inputs.shape[0], device=self.device).repeat_interleave(self.num_trees)
        return self._walk(inputs, query, tree).view(inputs.shape[0], self.num_trees, -1)

    def predict_pairs_with_keys(self, inputs: Tensor, query_rows: Tensor, rows: Tensor) -> tuple[Tensor, None]:
        """inputs [Q, D], query_rows [Q] int64, rows [G] int64 (nondecreasing, G_r groups per row)
        -> every tree's class distribution [Q, G_r, m, K] of the query's row's groups; no keys (a
        soft prediction is a function of the query, not of a leaf)."""
        trees = self._fitted("predict_pairs")
        rows, query_rows, num_rows = checked_pair_rows(inputs, query_rows, rows, trees.split_input.shape[0],
                                                       self.device)
        groups_in_row = rows.numel() // num_rows
        columns = groups_in_row * self.num_trees
        tree = (query_rows[:, None] * columns + torch.arange(columns, device=self.device)).reshape(-1)
        query = torch.arange(inputs.shape[0], device=self.device).repeat_interleave(columns)
        probs = self._walk(inputs, query, tree)
        return probs.view(inputs.shape[0], groups_in_row, self.num_trees, -1), None

    def _fitted(self, caller: str) -> HardTrees:
        if self.hard.trees is None or self.tests is None:
            raise ValueError(f"{caller} called before fit")
        return self.hard.trees

    def _walk(self, inputs: Tensor, query: Tensor, tree: Tensor) -> Tensor:
        """The class distribution [W, K] that tree[w] (ids g * m + t) gives query inputs[query[w]]
        (inputs [Q, D]), for every walker w: branching walks with light branches dropped, a block
        of walkers at a time (a walker's answer is its own; a block changes at most the last bit,
        as any batch does: see the module docstring)."""
        inputs = inputs.to(self.device, torch.float32)
        query, tree = query.to(self.device), tree.to(self.device)
        blocks = [self._walk_block(inputs, query[start : start + _WALKERS_PER_BLOCK],
                                   tree[start : start + _WALKERS_PER_BLOCK])
                  for start in range(0, max(tree.numel(), 1), _WALKERS_PER_BLOCK)]
        return blocks[0] if len(blocks) == 1 else torch.cat(blocks)

    def _walk_block(self, inputs: Tensor, query: Tensor, tree: Tensor) -> Tensor:
        """`_walk` for one block of walkers."""
        trees = self.hard.trees
        num_nodes, num_inputs = trees.num_nodes, inputs.shape[1]
        if self._walk_tables is None:
            self._walk_tables = (
                trees.split_input.reshape(-1), *trees.child_slots(),
                *(getattr(self.tests, name).reshape(-1) for name in SoftTests.FIELDS),
            )
        split_input, left, right, *tests = self._walk_tables
        distribution = trees.distribution.reshape(-1, trees.distribution.shape[3])
        inputs = inputs.reshape(-1)
        walkers = tree.numel()
        out = torch.arange(walkers, device=self.device)
        slot = tree * num_nodes
        value_at = query * num_inputs  # where the walker's query starts in `inputs`
        weight = torch.ones(walkers, device=self.device)
        probs = torch.zeros(walkers, distribution.shape[1], device=self.device)
        kept = torch.zeros(walkers, device=self.device)
        hard = self.config.temperature == 0
        for _ in range(trees.depth + 1):
            test_input = split_input.index_select(0, slot)
            at_leaf = test_input < 0
            leaf_walkers = at_leaf.nonzero().squeeze(1)
            if leaf_walkers.numel():
                leaf_weight = weight.index_select(0, leaf_walkers)
                leaf_out = out.index_select(0, leaf_walkers)
                probs.index_add_(0, leaf_out, distribution.index_select(0, slot.index_select(0, leaf_walkers))
                                 * leaf_weight[:, None])
                kept.index_add_(0, leaf_out, leaf_weight)
                moving = (~at_leaf).nonzero().squeeze(1)
                slot, value_at, weight, out, test_input = (
                    table.index_select(0, moving) for table in (slot, value_at, weight, out, test_input)
                )
            if slot.numel() == 0:
                break
            x = inputs.index_select(0, value_at + test_input).clamp(-_LARGEST, _LARGEST)  # -inf - -inf is NaN
            lower, lower_width, upper, upper_width = (table.index_select(0, slot) for table in tests)
            if hard:  # the hard tests (upper, lower hold v here)
                go_left = ((x <= upper) & (x >= lower)).float()
            else:
                go_left = torch.sigmoid((x - lower) / lower_width) * torch.sigmoid((upper - x) / upper_width)
            branch_weight = torch.cat([weight * go_left, weight * (1 - go_left)])
            # A branch is kept when heavy enough, and a walker always keeps its heavier one.
            heavier_left = go_left >= 0.5
            keep = (branch_weight >= self.config.min_path_probability) | torch.cat([heavier_left, ~heavier_left])
            branch = keep.nonzero().squeeze(1)
            child = torch.cat([left.index_select(0, slot), right.index_select(0, slot)]).index_select(0, branch)
            parent = branch % slot.numel()
            slot, weight = child, branch_weight.index_select(0, branch)
            value_at, out = value_at.index_select(0, parent), out.index_select(0, parent)
        return probs / kept[:, None]

    # ------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """The hard trees and the soft tests as plain tensors (empty before the first fit)."""
        if self.tests is None:
            return {}
        state = {f"hard.{name}": tensor for name, tensor in self.hard.state_dict().items()}
        state.update({f"soft.{name}": getattr(self.tests, name).clone() for name in SoftTests.FIELDS})
        return state

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore a forest saved by `state_dict`."""
        hard = {name.removeprefix("hard."): tensor for name, tensor in state.items() if name.startswith("hard.")}
        self.hard.load_state_dict(hard)
        self.tests = None if not state else SoftTests(
            *(state[f"soft.{name}"].to(self.device, copy=True) for name in SoftTests.FIELDS)
        )
        self._walk_tables = None


def _soften(tests: SoftTests, trees: HardTrees, grown: Tensor, inputs: Tensor, rows: Tensor, tree_mask: Tensor,
            temperature: float) -> None:
    """Write the soft tests of the grown trees' splits ([G, m] bool) into `tests`, in place: each
    split's boundaries and widths from its gaps among the tree's bag (inputs [R, N, D] read by rows
    [G], tree_mask [G, m, N]). At temperature 0 the bounds hold the hard test's v."""
    group, tree, node = ((trees.split_input >= 0) & grown.unsqueeze(2)).nonzero(as_tuple=True)
    if group.numel() == 0:
        return
    split_input = trees.split_input[group, tree, node]
    value = trees.threshold[group, tree, node]
    equality = trees.is_equality[group, tree, node]
    below, above = _gaps(inputs, rows, tree_mask, group, tree, split_input, value)
    # A split separates two of its bag's values, so a threshold test always has a value above v;
    # an equality test at the edge of the values borrows the gap of its other side.
    above = torch.where(torch.isinf(above), below, above)
    below = torch.where(torch.isinf(below), above, below)
    minus_infinity = torch.full_like(value, -math.inf)
    if temperature == 0:
        lower = torch.where(equality, value, minus_infinity)
        upper, lower_width, upper_width = value, torch.ones_like(value), torch.ones_like(value)
    else:  # the midpoints in float64: v + gap / 2 must not round back to v
        lower = torch.where(equality, (value.double() - below.double() / 2).float(), minus_infinity)
        lower_width = torch.where(equality, (temperature * below).clamp_min(_MIN_WIDTH), torch.ones_like(value))
        upper = (value.double() + above.double() / 2).float()
        upper_width = (temperature * above).clamp_min(_MIN_WIDTH)
    for name, column in zip(SoftTests.FIELDS, (lower, lower_width, upper, upper_width), strict=True):
        getattr(tests, name)[group, tree, node] = column


def _gaps(inputs: Tensor, rows: Tensor, tree_mask: Tensor, group: Tensor, tree: Tensor, split_input: Tensor,
          value: Tensor) -> tuple[Tensor, Tensor]:
    """For split nodes [S] (of tree `tree` in group `group`, testing `split_input` at `value`): the
    distance from v to the nearest smaller and the nearest larger value of the input among the
    tree's bag (tree_mask [G, m, N]; inputs [R, N, D] read by rows [G]), +inf where there is none;
    [S] each, a chunk of nodes at a time."""
    samples = inputs.shape[1]
    below, above = torch.empty_like(value), torch.empty_like(value)
    chunk = max(1, _GAP_PAIRS_PER_CHUNK // max(samples, 1))
    for start in range(0, value.numel(), chunk):
        part = slice(start, start + chunk)
        column = inputs[rows[group[part]], :, split_input[part]]  # [s, N]: each node's input over its row
        distance = column - value[part, None]
        bag = tree_mask[group[part], tree[part]]  # [s, N]
        above[part] = torch.where(bag & (distance > 0), distance, math.inf).amin(dim=1)
        below[part] = torch.where(bag & (distance < 0), -distance, math.inf).amin(dim=1)
    return below, above
