"""Many queries through many trees at once, as bit sets: the hard forest's leaves for a large batch.

The walk of `FlatForest.walk` moves each (tree, query) walker one node per gather step. Here the
queries at a node are a bit set, 64 queries to an int64 word, and each level of every tree is
routed by a few word-wise operations: a split's right child gets `queries & outcome(test)`, its
left child the rest. A node costs W = ceil(Q / 64) words however many queries reach it, so one
word operation does the work of up to 64 walker steps.

Every leaf has a code, and the queries reaching it are added into the bit planes of its tree's
code (one W-word addition per set bit; a tree's leaves share no query, so the additions never
carry). Each tree's planes are then turned into one code per query by an 8 x 8 bit-matrix
transpose per 64-bit word, and the codes into leaf slots. The additions are the largest cost,
so codes are chosen to need few:
- A tree's first k code bits (k <= 3, chosen per tree) are the sides taken at its splits of
  depth < k: such a split adds its right child's queries once, for every leaf below it.
- The other bits number the leaves of each depth-k subtree, fewest set bits first.
- Codes have 8 bits at least: the transpose works on whole bytes, so bits up to 8 cost it
  nothing.
That makes 1.84 additions per leaf, against 2.25 with no path bits, 2.55 with the 7 bits that
would number the leaves, and ~3.5 for the node ids (Light World, B = 30; 177 k rows for 96 k
leaves). Each level's additions go in plane order (5% faster than in leaf order).

The node table is `FlatForest`'s: node a = 4 * slot holds `[test, left, right, 0]`, the children
as addresses; a leaf's children are itself. Query bits are packed in memory order (query q is bit
q % 8 of byte q // 8), so the word-wise ANDs and additions do not depend on byte order; the
transpose reads a word's bytes as its value's bytes in little-endian order (`LITTLE_ENDIAN`).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.model.indices import flatnonzero

# The transpose in `codes_of_planes` reads memory byte j of an int64 as its bits 8j .. 8j + 7.
LITTLE_ENDIAN = sys.byteorder == "little"
# Queries are routed 64 * WORDS_PER_BLOCK at a time, so that a block's working rows stay in the
# last-level cache (docs/model.md, "Speed", has the sizes that were measured).
WORDS_PER_BLOCK = 32
# Code indices p * 2**bits + code are int32 below this, int64 from it.
_INT32_LIMIT = 2**31
# The most code bits a tree gives to its leaves' paths (`_path_bits`): 18% fewer additions than
# none at Light World sizes (B = 30), within 2% of what up to 7 would give.
_MAX_PATH_BITS = 3
# Path bits read from depth 0 down: the bit of depth d of a path p < 2**_MAX_PATH_BITS moved to
# bit _MAX_PATH_BITS - 1 - d (`_subtree_order`).
_REVERSED_PATH_BITS = [int(f"{path:0{_MAX_PATH_BITS}b}"[::-1], 2) for path in range(1 << _MAX_PATH_BITS)]


@dataclass
class Level:
    """One depth of a `RoutingPlan`: its split nodes (the frontier) and what their children do.

    tree [n]: each split's tree (an index into the plan's trees); test [n]: its test number.
    The children are numbered left children first, then right: child i < n is split i's left.
    added_child [a], added_plane [a]: the children whose queries are added to a plane (tree *
    bits + bit), in plane order: the leaves, once per set bit of their code's local part, and
    the right children of the splits whose side is a bit of their tree's codes. next_split [n']:
    the children that are splits, in the next level's order.
    """

    tree: Tensor
    test: Tensor
    added_child: Tensor
    added_plane: Tensor
    next_split: Tensor


@dataclass
class RoutingPlan:
    """How P trees' queries are routed level by level, and how codes map back to leaf slots.

    levels: one per depth that has splits. bits: code bits (planes per tree). code_slot
    [P * 2**bits]: the leaf slot (table slot) of code c of tree p at p * 2**bits + c (0 where no
    leaf has the code).
    """

    levels: list[Level]
    bits: int
    code_slot: Tensor

    @classmethod
    def of(cls, table: Tensor, roots: Tensor) -> "RoutingPlan":
        """The plan for the trees whose roots are at addresses roots [P] of the node table."""
        device = roots.device
        num_trees = roots.numel()
        address, tree = roots.long(), torch.arange(num_trees, device=device)
        path = torch.zeros(num_trees, dtype=torch.int64, device=device)  # bit d < _MAX_PATH_BITS: right at depth d
        is_split = _is_split(table, address)
        # Per level: (tree, test, children's trees, index of the leaves among the children, next splits).
        splits: list[tuple[Tensor, ...]] = []
        leaf_tree, leaf_address, leaf_path = [tree[~is_split]], [address[~is_split]], [path[~is_split]]
        address, tree, path = address[is_split], tree[is_split], path[is_split]
        while address.numel() > 0:
            test = table.index_select(0, address).long()
            child = torch.cat([table.index_select(0, address + 1), table.index_select(0, address + 2)]).long()
            child_tree = torch.cat([tree, tree])
            right_bit = 1 << len(splits) if len(splits) < _MAX_PATH_BITS else 0  # only these bits can be code bits
            child_path = torch.cat([path, path | right_bit])
            child_is_split = _is_split(table, child)
            leaves, next_split = flatnonzero(~child_is_split), flatnonzero(child_is_split)
            splits.append((tree, test, child_tree, leaves, next_split))
            leaf_tree.append(child_tree.index_select(0, leaves))
            leaf_address.append(child.index_select(0, leaves))
            leaf_path.append(child_path.index_select(0, leaves))
            address, tree, path = (t.index_select(0, next_split) for t in (child, child_tree, child_path))

        leaf_tree, leaf_address, leaf_path = torch.cat(leaf_tree), torch.cat(leaf_address), torch.cat(leaf_path)
        leaves_per_tree = torch.bincount(leaf_tree, minlength=num_trees)
        bits = max(8, (int(leaves_per_tree.max()) - 1).bit_length())  # a whole byte at least: see above
        local_codes = _local_code_tables(bits, device)
        order, sorted_key = _subtree_order(leaf_tree, leaf_path)
        path_bits = _path_bits(sorted_key, [level[0] for level in splits], local_codes, num_trees)
        code, local_code = _leaf_codes(leaf_tree, leaf_path, order, sorted_key, path_bits, local_codes)
        code_slot = torch.zeros(num_trees << bits, dtype=table.dtype, device=device)
        code_slot[(leaf_tree << bits) + code] = (leaf_address >> 2).to(table.dtype)

        # The leaves were found roots first, then level by level: each level's codes follow. A
        # level adds the queries of its leaves to the planes of their local codes' set bits, and
        # those of the right children of its splits to plane d (depth d) of trees with d < k.
        levels, bit = [], 1 << torch.arange(bits, device=device)
        done = leaf_tree.numel() - sum(leaves.numel() for *_, leaves, _ in splits)
        for depth, (tree, test, child_tree, leaves, next_split) in enumerate(splits):
            level_code = local_code[done : done + leaves.numel()]
            done += leaves.numel()
            leaf, set_bit = ((level_code.unsqueeze(1) & bit) != 0).nonzero(as_tuple=True)
            child = leaves.index_select(0, leaf)
            plane = child_tree.index_select(0, child) * bits + set_bit
            if depth < _MAX_PATH_BITS:
                right = flatnonzero(path_bits.index_select(0, tree) > depth)  # the splits whose side is a code bit
                child = torch.cat([child, tree.numel() + right])
                plane = torch.cat([plane, tree.index_select(0, right) * bits + depth])
            plane, by_plane = torch.sort(plane, stable=True)
            levels.append(Level(tree, test, child.index_select(0, by_plane), plane, next_split))
        return cls(levels, bits, code_slot)

    @property
    def num_trees(self) -> int:
        return self.code_slot.numel() >> self.bits

    @property
    def widest(self) -> int:
        """The most children of any level (the routing's working rows)."""
        return max((2 * level.tree.numel() for level in self.levels), default=0)

    @property
    def most_added_rows(self) -> int:
        """The most rows any level adds to the planes."""
        return max((level.added_child.numel() for level in self.levels), default=0)


def _is_split(table: Tensor, address: Tensor) -> Tensor:
    """Whether the nodes at `address` are splits (a leaf's left child is itself)."""
    return table.index_select(0, address + 1).long() != address


def _subtree_order(leaf_tree: Tensor, leaf_path: Tensor) -> tuple[Tensor, Tensor]:
    """The leaves [L] in an order where, for every k, the leaves of a tree that share their first
    k path bits (its depth-k subtree) are consecutive: by tree, then by path read from depth 0
    down, then as found. Returns that order and the leaves' key in it, (tree, first path bits,
    depth 0 the most significant) packed as tree * 2**_MAX_PATH_BITS + reversed path bits."""
    reversed_bits = torch.tensor(_REVERSED_PATH_BITS, device=leaf_tree.device)
    key = (leaf_tree << _MAX_PATH_BITS) | reversed_bits.index_select(0, leaf_path)
    order = torch.sort(key, stable=True).indices
    return order, key.index_select(0, order)


def _ranks_in_runs(group: Tensor) -> Tensor:
    """Each element's position within its run of equal values of group [n]."""
    is_first = torch.ones_like(group, dtype=torch.bool)
    is_first[1:] = group[1:] != group[:-1]
    position = torch.arange(group.numel(), device=group.device)
    return position - torch.cummax(torch.where(is_first, position, 0), dim=0).values


def _subtree_ranks(sorted_key: Tensor, leaf_path_bits: Tensor) -> Tensor:
    """In `_subtree_order`'s order (sorted_key), each leaf's rank among the leaves of its tree's
    depth-k subtree (k = leaf_path_bits, in the same order; a leaf shallower than k is alone)."""
    tree_part = sorted_key >> _MAX_PATH_BITS << _MAX_PATH_BITS
    return _ranks_in_runs(tree_part | ((sorted_key - tree_part) >> (_MAX_PATH_BITS - leaf_path_bits)))


def _local_code_tables(bits: int, device: torch.device) -> Tensor:
    """[_MAX_PATH_BITS + 1, 2**bits]: row k holds the codes of bits - k bits, fewest set bits
    first (then 0 past the 2**(bits - k) of them)."""
    tables = torch.zeros(_MAX_PATH_BITS + 1, 1 << bits, dtype=torch.int64, device=device)
    for k in range(_MAX_PATH_BITS + 1):  # (bits >= 8)
        tables[k, : 1 << (bits - k)] = _codes_by_set_bits(bits - k, device)
    return tables


def _path_bits(sorted_key: Tensor, level_split_tree: list[Tensor], local_codes: Tensor,
               num_trees: int) -> Tensor:
    """How many, k [P], of each tree's code bits are the first bits of a leaf's path: the side
    taken at each split of depth < k, added once per such split (its right child), while the
    other bits - k number the leaves of each depth-k subtree, fewest set bits first. Each tree
    takes the k in 0 .. _MAX_PATH_BITS that makes the fewest additions and gives no subtree more
    leaves than codes. sorted_key: `_subtree_order`'s; level_split_tree: each depth's splits'
    trees; local_codes: `_local_code_tables`."""
    device = sorted_key.device
    bits = local_codes.shape[1].bit_length() - 1
    set_bits = _set_bits(local_codes, bits)
    tree = sorted_key >> _MAX_PATH_BITS
    splits_above = torch.zeros(num_trees, dtype=torch.int64, device=device)  # of depth < k
    best_rows = torch.full((num_trees,), torch.iinfo(torch.int64).max, device=device)
    best_k = torch.zeros(num_trees, dtype=torch.int64, device=device)
    for k in range(min(_MAX_PATH_BITS, len(level_split_tree)) + 1):
        if k > 0:
            splits_above += torch.bincount(level_split_tree[k - 1], minlength=num_trees)
        rank = _subtree_ranks(sorted_key, torch.full_like(sorted_key, k))
        most = torch.zeros(num_trees, dtype=torch.int64, device=device).scatter_reduce_(0, tree, rank, "amax")
        leaf_rows = set_bits[k].index_select(0, rank.clamp_max((1 << bits) - 1))
        rows = torch.zeros(num_trees, dtype=torch.int64, device=device).index_add_(0, tree, leaf_rows) + splits_above
        better = (most < 1 << (bits - k)) & (rows < best_rows)  # k = 0 always fits
        best_rows, best_k = torch.where(better, rows, best_rows), torch.where(better, k, best_k)
    return best_k


def _leaf_codes(leaf_tree: Tensor, leaf_path: Tensor, order: Tensor, sorted_key: Tensor, path_bits: Tensor,
                local_codes: Tensor) -> tuple[Tensor, Tensor]:
    """Each leaf's code [L]: its first k path bits, then its local code (k = path_bits [P] of its
    tree), and the local part alone, in place (the code's bits from k on). order, sorted_key:
    `_subtree_order`; local_codes: `_local_code_tables`."""
    sorted_rank = _subtree_ranks(sorted_key, path_bits.index_select(0, sorted_key >> _MAX_PATH_BITS))
    rank = torch.empty_like(sorted_rank).index_copy_(0, order, sorted_rank)  # below 2**(bits - k): `_path_bits`
    k = path_bits.index_select(0, leaf_tree)
    local = local_codes.view(-1).index_select(0, k * local_codes.shape[1] + rank) << k
    return (leaf_path & ((1 << k) - 1)) | local, local


def _set_bits(codes: Tensor, bits: int) -> Tensor:
    """The number of set bits of each of codes [...] (below 2**bits)."""
    return ((codes.unsqueeze(-1) >> torch.arange(bits, device=codes.device)) & 1).sum(dim=-1)


def _codes_by_set_bits(bits: int, device: torch.device) -> Tensor:
    """All codes of `bits` bits, fewest set bits first (ties in value order)."""
    code = torch.arange(1 << bits, device=device)
    return code.index_select(0, torch.sort(_set_bits(code, bits), stable=True).indices)


def pack_bits(mask: Tensor) -> Tensor:
    """mask [..., n] bool -> [..., ceil(n / 64)] int64 words, element i at bit i % 8 of byte i // 8."""
    words = -(-mask.shape[-1] // 64)
    if words == 0:  # (a byte view of nothing has no strides to check)
        return torch.zeros(*mask.shape[:-1], 0, dtype=torch.int64, device=mask.device)
    padded = torch.nn.functional.pad(mask, (0, 64 * words - mask.shape[-1]))
    bit = torch.arange(8, dtype=torch.uint8, device=mask.device)
    bytes_ = padded.view(*mask.shape[:-1], 8 * words, 8).to(torch.uint8).bitwise_left_shift_(bit)
    return bytes_.sum(dim=-1, dtype=torch.uint8).contiguous().view(torch.int64)


def route(plan: RoutingPlan, outcome: Tensor, outcome_row: Tensor, num_queries: int,
          workspace: Tensor | None = None) -> Tensor:
    """Every tree's leaf code for every query: outcome [R * U, W] int64 (the packed outcomes of
    the U tests, row r * U + u: test u on the queries of row r), outcome_row [P] (the r * U each
    tree reads) -> planes [P, bits, W] int64 (bit q of tree p's plane j: bit j of q's code).
    workspace (optional): `route_workspace(plan, W', device)` for some W' >= W (flat int64), for
    the planes and the working rows, so that successive blocks reuse them. The planes returned
    are a view of it, valid until its next use (`codes_of_planes` copies them)."""
    words, device = outcome.shape[1], outcome.device
    if workspace is None:
        workspace = route_workspace(plan, words, device)
    # Fresh tensors this size cost more than the operations that fill them (the allocator maps new
    # pages each time), so every block's rows are views of one workspace.
    sizes = _workspace_rows(plan)
    rows = workspace[: sum(sizes) * words].view(sum(sizes), words)
    planes, children, frontier, added_rows = rows.split(sizes)
    planes.zero_()
    if plan.levels:
        every_query = pack_bits(torch.ones(num_queries, dtype=torch.bool, device=device))
        queries = every_query.expand(plan.levels[0].tree.numel(), words)
        for level in plan.levels:
            splits = level.tree.numel()
            left, right = children[:splits], children[splits : 2 * splits]
            torch.index_select(outcome, 0, outcome_row.index_select(0, level.tree).add_(level.test), out=right)
            right.bitwise_and_(queries)
            torch.bitwise_xor(queries, right, out=left)
            level_children = children[: 2 * splits]
            added = added_rows[: level.added_child.numel()]
            torch.index_select(level_children, 0, level.added_child, out=added)
            planes.index_put_((level.added_plane,), added, accumulate=True)
            queries = torch.index_select(level_children, 0, level.next_split, out=frontier[: level.next_split.numel()])
    return planes.view(plan.num_trees, plan.bits, words)


def route_workspace(plan: RoutingPlan, words: int, device: torch.device) -> Tensor:
    """The flat int64 memory `route` works in for blocks of up to `words` words."""
    return torch.empty(sum(_workspace_rows(plan)) * words, dtype=torch.int64, device=device)


def _workspace_rows(plan: RoutingPlan) -> list[int]:
    """The rows of `route`'s workspace: the planes, the children, the frontier, the added rows."""
    return [plan.num_trees * plan.bits, plan.widest, plan.widest // 2, plan.most_added_rows]


# An 8 x 8 bit matrix in an int64 (row j = byte j, column i = bit i) transposed by three
# delta swaps (Warren, "Hacker's Delight", 7-3): each swaps the off-diagonal 2x2, 4x4 blocks.
_TRANSPOSE_STEPS = ((7, 0x00AA00AA00AA00AA), (14, 0x0000CCCC0000CCCC), (28, 0x00000000F0F0F0F0))


def codes_of_planes(planes: Tensor) -> Tensor:
    """planes [P, bits, W] int64 -> codes [P, 64 * W] (uint8 for bits <= 8, else int32): bit j of
    codes[p, q] is bit q of planes[p, j]."""
    trees, bits, words = planes.shape
    lanes = -(-bits // 8)  # 8 planes per transposed byte
    if words == 0:
        return torch.zeros(trees, 0, dtype=torch.uint8 if lanes == 1 else torch.int32, device=planes.device)
    if bits < 8 * lanes:  # (a pad of nothing would still copy)
        planes = torch.nn.functional.pad(planes, (0, 0, 0, 8 * lanes - bits))
    # bytes [P, lanes, 8 planes, 8W] -> [P, lanes, 8W, 8 planes]: the 8 planes' bytes of 8 queries as one word.
    words_of_bytes = planes.view(torch.uint8).view(trees, lanes, 8, 8 * words).transpose(2, 3).contiguous()
    matrix = words_of_bytes.view(torch.int64)  # [P, lanes, 8W, 1]
    swap = torch.empty_like(matrix)
    for shift, mask in _TRANSPOSE_STEPS:  # in place: see `route`
        torch.bitwise_right_shift(matrix, shift, out=swap)
        swap.bitwise_xor_(matrix).bitwise_and_(mask)
        matrix.bitwise_xor_(swap)
        matrix.bitwise_xor_(swap.bitwise_left_shift_(shift))
    codes = matrix.view(torch.uint8).view(trees, lanes, 64 * words)
    if lanes == 1:
        return codes[:, 0]
    lane_shift = 8 * torch.arange(lanes, dtype=torch.int32, device=planes.device)
    return (codes.int() << lane_shift.view(1, lanes, 1)).sum(dim=1, dtype=torch.int32)


def pack_outcomes(outcome: Tensor) -> Tensor:
    """Test outcomes [R, Q, U] bool -> the packed rows [R * U, W] int64 `route` reads."""
    rows, _, num_tests = outcome.shape
    return pack_bits(outcome.transpose(1, 2)).view(rows * num_tests, -1)


def leaf_slot_blocks(plan: RoutingPlan, outcome: Tensor, outcome_row: Tensor, num_queries: int) -> Iterator[Tensor]:
    """Every tree's leaf slot for every query, `route`'s arguments: slots [P, q] (the table's
    dtype) for consecutive blocks of WORDS_PER_BLOCK * 64 queries, each routed when asked for (so
    that a caller can use a block while it is in cache)."""
    index_type = torch.int32 if plan.code_slot.numel() < _INT32_LIMIT else torch.int64
    tree_offset = torch.arange(plan.num_trees, dtype=index_type, device=outcome.device).unsqueeze(1) << plan.bits
    workspace = route_workspace(plan, min(outcome.shape[1], WORDS_PER_BLOCK), outcome.device)
    for word in range(0, max(outcome.shape[1], 1), WORDS_PER_BLOCK):  # one empty block when there are no queries
        queries = min(64 * WORDS_PER_BLOCK, num_queries - 64 * word)
        block = outcome[:, word : word + WORDS_PER_BLOCK].contiguous()
        codes = codes_of_planes(route(plan, block, outcome_row, queries, workspace))[:, :queries]
        index = torch.add(codes, tree_offset)  # p * 2**bits + code
        yield plan.code_slot.index_select(0, index.view(-1)).view(plan.num_trees, queries)
