"""Growing hard trees, the fitting side of `vanir_torch.model.hard`: input binning and distinct
rows (`Binning`, `DistinctRows`), the histogram cells (`Cells`), split scores from class counts,
one level of growth (its nodes, the samples routed to them and what each node does: `LevelNodes`,
`LevelSamples`, `LevelSplits`; `child_ids`, `next_level`) and the nodes' class distributions."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from vanir_torch.model.indices import INT32_LIMIT, flatnonzero
from vanir_torch.model.random_streams import float_bits

# A level's histogram is counted this many samples at a time (`slot_counts`).
_SLOT_BLOCK = 65536
# `columns_at` gathers up to this many values (K x E) along dim 1 at once: below it one call's
# fixed cost outweighs the flat gather's speed (the two cross at 3-6 x 10^3 values).
_FEW_COLUMN_VALUES = 4096
_LN2 = math.log(2.0)
# Experiences' binned inputs are compared as one packed int64 key (mixed radix) while the number
# of possible keys stays below this, else row by row.
_PACKED_KEY_LIMIT = 2**62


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


class ReusedMemory:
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


def slot_counts(
    row_cell: Tensor, rows: Tensor, sample_slot: Tensor, weights: Tensor, total_weight: int, num_slots: int,
    memory: ReusedMemory,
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
    count_type = torch.int32 if total_weight * num_inputs < INT32_LIMIT else torch.int64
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


def in_some_tree(tree_mask: Tensor) -> Tensor:
    """tree_mask [g, m, N] bool -> [g, N]: any over the trees, as the bytes' amax (any over a middle
    axis is 25x slower)."""
    return tree_mask.view(torch.uint8).amax(dim=1).bool()


def merged_samples(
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
    used = in_some_tree(grown_mask)  # [g, N]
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
    index_type = torch.int32 if num_slots < INT32_LIMIT else torch.int64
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


def columns_at(matrix: Tensor, index: Tensor) -> Tensor:
    """matrix [K, X] (contiguous), index [E] -> matrix[:, index], [K, E]: a few columns by
    index_select along dim 1 (one call), many by one flat gather with int32 indices (twice as
    fast along dim 1 at 10^4-10^5 values, but five calls more)."""
    rows, width = matrix.shape
    if rows * index.numel() <= _FEW_COLUMN_VALUES:
        return matrix.index_select(1, index)
    index_type = torch.int32 if matrix.numel() < INT32_LIMIT else torch.int64
    row_starts = torch.arange(0, rows * width, width, dtype=index_type, device=matrix.device)
    flat = row_starts.unsqueeze(1) + index.to(index_type)
    return matrix.reshape(-1).index_select(0, flat.view(-1)).view(rows, index.numel())


def table_xlogx(table: Tensor):
    """c log c of integer counts by lookup in `table` (exactly the values xlogy would give)."""
    return lambda counts: table.index_select(0, counts.view(-1)).view(counts.shape)


def node_distributions(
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


# ---- one level of growth: the nodes, the samples at them, and what each node does -----------------
@dataclass
class LevelNodes:
    """The nodes of the level being grown, ordered by (tree, local id): tree and local id, and
    path (root 1, children 2p and 2p + 1: the split dropout's key). An appended refit's nodes also
    hold old, the id of the old tree's node each one continues (-1: none), and dirty, whether a
    sample that came after the old tree was grown reaches it."""

    tree: Tensor
    local: Tensor
    path: Tensor
    old: Tensor | None = None
    dirty: Tensor | None = None

    @classmethod
    def roots(cls, num_trees: int, device: torch.device, appended: bool) -> "LevelNodes":
        zeros = torch.zeros(num_trees, dtype=torch.int64, device=device)
        nodes = cls(torch.arange(num_trees, device=device), zeros, torch.ones_like(zeros))
        if appended:  # each root continues its old tree's root, and every root is dirty
            nodes.old, nodes.dirty = zeros.clone(), torch.ones(num_trees, dtype=torch.bool, device=device)
        return nodes

    @property
    def count(self) -> int:
        return self.tree.numel()


@dataclass
class LevelSamples:
    """The samples still routed down the trees, one per (tree, distinct experience) that reached a
    node of the level: slot, the node's index in the level; row, the experience's row of the binned
    inputs; target, its class; weight, how many of the tree's experiences it stands for; new (an
    appended refit's), whether one of them came after the tree was grown."""

    slot: Tensor
    row: Tensor
    target: Tensor
    weight: Tensor
    new: Tensor | None = None

    def select(self, kept: Tensor) -> "LevelSamples":
        """The samples at positions kept (one index for every array: boolean masks would each recount it)."""
        new = None if self.new is None else self.new.index_select(0, kept)
        return LevelSamples(*(t.index_select(0, kept) for t in (self.slot, self.row, self.target, self.weight)), new)

    def class_counts(self, num_nodes: int, num_classes: int) -> Tensor:
        """[num_nodes, num_classes]: each node's weighted class counts."""
        counts = torch.zeros(num_nodes * num_classes, dtype=self.weight.dtype, device=self.weight.device)
        return counts.index_add_(0, self.slot * num_classes + self.target, self.weight).view(num_nodes, num_classes)


@dataclass
class OldTrees:
    """An appended refit's trees as they were, flattened: node slot tree * num_nodes + local."""

    num_nodes: int
    split_input: Tensor
    threshold: Tensor
    is_equality: Tensor
    left: Tensor
    right: Tensor
    distribution: Tensor  # [num_trees * num_nodes, K]

    @classmethod
    def of(cls, trees, device: torch.device) -> "OldTrees":
        """trees: `tree_tables.HardTrees` [g, m, M]."""
        flat = lambda table: table.reshape(-1).to(device)  # noqa: E731
        num_trees = trees.split_input.shape[0] * trees.split_input.shape[1]
        return cls(trees.num_nodes, flat(trees.split_input), flat(trees.threshold), flat(trees.is_equality),
                   flat(trees.left), flat(trees.right),
                   trees.distribution.reshape(num_trees * trees.num_nodes, -1).to(device))


@dataclass
class LevelSplits:
    """What each node of a level does: split_input (-1: it is a leaf), split_bin, is_equality and
    threshold (+inf at a leaf) of its test; old_source, its old node's slot where it is a clean node
    of an appended refit (its distribution is copied from there), else -1; left_old and right_old,
    its children's old ids where it kept its old split (else -1; None outside an appended refit)."""

    split_input: Tensor
    split_bin: Tensor
    is_equality: Tensor
    threshold: Tensor
    old_source: Tensor
    left_old: Tensor | None = None
    right_old: Tensor | None = None

    @property
    def is_split(self) -> Tensor:
        return self.split_input >= 0


def child_ids(nodes: LevelNodes, is_split: Tensor, next_free_local: Tensor) -> tuple[Tensor, Tensor]:
    """The local ids of each node's children (a leaf's are its own): within a tree, the split nodes
    take consecutive id pairs in level order from next_free_local [trees], which advances."""
    splits_before = torch.cumsum(is_split.long(), dim=0) - is_split.long()
    tree_start = torch.searchsorted(nodes.tree, nodes.tree)
    rank_in_tree = splits_before - splits_before.index_select(0, tree_start)
    left = next_free_local.index_select(0, nodes.tree) + 2 * rank_in_tree
    next_free_local.index_add_(0, nodes.tree, 2 * is_split.long())
    left = torch.where(is_split, left, nodes.local)
    return left, torch.where(is_split, left + 1, nodes.local)


def next_level(
    nodes: LevelNodes, samples: LevelSamples, splits: LevelSplits, left: Tensor, right: Tensor, bins: Tensor,
) -> tuple[LevelNodes, LevelSamples]:
    """The children of the split nodes, and the samples routed to them (samples at leaves are done;
    in an appended refit, so are those at clean children: the old subtree below them is kept).
    bins [rows, D]: the binned inputs."""
    is_split = splits.is_split
    samples = samples.select(flatnonzero(is_split.index_select(0, samples.slot)))
    index_type = samples.slot.dtype
    sample_bin = bins.view(-1).index_select(
        0, samples.row * bins.shape[1] + splits.split_input.to(index_type).index_select(0, samples.slot)
    )
    split_bin = splits.split_bin.index_select(0, samples.slot)
    goes_left = torch.where(splits.is_equality.index_select(0, samples.slot), sample_bin == split_bin,
                            sample_bin <= split_bin)
    split_position = torch.cumsum(is_split, dim=0, dtype=index_type) - 1  # index among this level's splits
    samples.slot = 2 * split_position.index_select(0, samples.slot) + (~goes_left).to(index_type)

    splitting = flatnonzero(is_split)
    pairs = lambda first, second: torch.stack([first, second], dim=1).index_select(0, splitting).reshape(-1)  # noqa: E731
    children = LevelNodes(nodes.tree.index_select(0, splitting).repeat_interleave(2), pairs(left, right),
                          pairs(2 * nodes.path, 2 * nodes.path + 1))
    if nodes.old is not None:
        children.old = pairs(splits.left_old, splits.right_old)
        # A child is dirty unless it is an old node that no new sample reaches.
        new_samples = torch.bincount(samples.slot[samples.new], minlength=children.count)  # few are new
        children.dirty = (children.old < 0) | (new_samples > 0)
        samples = samples.select(flatnonzero(children.dirty.index_select(0, samples.slot)))
    return children, samples
