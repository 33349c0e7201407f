"""A tensor hash table from exact states to slots, one table per trial, for the planner.

The planner keeps values per exact state (as the authors' TEXPLORE code does), so it needs to find
"the row of this state" for a whole batch of states at once, and to add the new ones. States are
packed into one int64 code by `state_codes` (a 64-bit mix of the float bits; two different states
share a code with probability about 2^-63 per pair, which we treat as never). Each trial has its own
open-addressing table with linear probing: `keys [B, C]`, C a power of two, `EMPTY` where free.
Users keep their own value arrays `[B, C, ...]` and index them with the slots this table returns,
or, for arrays whose memory should follow the states held, by rows (`rows`: a state's place in
the order its trial's states came, so that the first `size` rows are the ones in use).

Lookups and inserts are vectorised over the whole batch; the only loop is over probe steps, which
ends as soon as every query is resolved (a handful of steps at the load factors used here).
"""

from __future__ import annotations

import torch
from torch import Tensor

EMPTY = -1
_NOBODY = torch.iinfo(torch.int64).max  # no query claims the slot
_MASK63 = (1 << 63) - 1


def _mix64(values: Tensor) -> Tensor:
    """A bit mixer on int64 tensors (wrapping arithmetic) in the style of splitmix64's finaliser
    (xor-shift, multiply, twice, xor-shift), with its own shifts and multipliers: not
    `random_streams.splitmix64`, whose numbers the random streams must keep. `values` is not
    changed; the steps work in place on one new tensor (three times as fast on wide batches)."""
    shifted = torch.bitwise_right_shift(values, 31).bitwise_and_(0x1FFFFFFFF)
    mixed = shifted.bitwise_xor_(values)  # a new tensor from here on
    mixed.mul_(-7046029254386353131)  # 0x9E3779B97F4A7C15 as a signed int64
    shifted = torch.bitwise_right_shift(mixed, 29).bitwise_and_(0x7FFFFFFFF)
    mixed.bitwise_xor_(shifted)
    mixed.mul_(-4658895280553007687)  # 0xBF58476D1CE4E5B9 as a signed int64
    torch.bitwise_right_shift(mixed, 32, out=shifted).bitwise_and_(0xFFFFFFFF)
    return mixed.bitwise_xor_(shifted)


def state_codes(states: Tensor) -> Tensor:
    """Pack exact states [..., F] (float32) into non-negative int64 codes [...]: the one key of an
    exact state in this package (the planner's values, the seen set, the prediction cache, the
    tabular model; `random_streams` hashes the integers that name a random number, another job).

    Each feature's float bits are mixed with its position, the mixed words are summed (wrapping)
    and mixed again: one vectorised pass over all features. -0.0 and 0.0 are one value.
    """
    bits = (states.to(torch.float32) + 0.0).view(torch.int32).to(torch.int64).bitwise_and_(0xFFFFFFFF)
    position = torch.arange(states.shape[-1], device=states.device, dtype=torch.int64)
    words = _mix64(bits.add_((position + 1) * 0x100000001))
    return _mix64(words.sum(dim=-1)).bitwise_and_(_MASK63)


def state_action_codes(states: Tensor, actions: Tensor) -> Tensor:
    """int64 codes [...] of exact (state, action) pairs: states [..., F], actions [...]."""
    return state_codes(torch.cat([states, actions[..., None].to(states.dtype)], dim=-1))


def transition_codes(states: Tensor, actions: Tensor, next_states: Tensor) -> Tensor:
    """int64 codes [...] of exact (state, action, next state) transitions: states and
    next_states [..., F], actions [...]."""
    return state_codes(torch.cat([states, actions[..., None].to(states.dtype), next_states], dim=-1))


class StateTable:
    """One open-addressing hash table of state codes per trial: keys [B, C]. The codes are those
    of `state_codes` (or the two functions beside it): non-negative, their bits mixed."""

    def __init__(self, num_trials: int, capacity: int, device: torch.device | str = "cpu") -> None:
        if capacity < 2 or capacity & (capacity - 1):
            raise ValueError(f"capacity must be a power of two >= 2, got {capacity}")
        self.capacity = capacity
        self.keys = torch.full((num_trials, capacity), EMPTY, dtype=torch.int64, device=device)
        self.size = torch.zeros(num_trials, dtype=torch.int64, device=device)
        # The slots each trial filled, in order ([B, C/2]: a table takes codes only while under
        # half full), so that `forget` empties those instead of the whole row.
        self._filled_slots = torch.zeros(num_trials, capacity // 2, dtype=torch.int64, device=device)
        # Its inverse: the row of each occupied slot (`rows`).
        self._row_of_slot = torch.zeros(num_trials, capacity, dtype=torch.int64, device=device)
        # insert's claims on empty slots, [B, C], `_NOBODY` between inserts: each probe step resets
        # the entries it touched, so a call costs its queries, not a fill of the whole table.
        self._claim = torch.full_like(self.keys, _NOBODY)

    def _home(self, codes: Tensor) -> Tensor:
        # The codes are `state_codes` (a full 64-bit mix), so their low bits are already uniform.
        return codes & (self.capacity - 1)

    def lookup(self, codes: Tensor) -> Tensor:
        """codes [B, Q] (>= 0) -> slots [B, Q], -1 where the state is not in its trial's table."""
        index = self._home(codes)
        slots = torch.full_like(codes, -1)
        pending = torch.ones_like(codes, dtype=torch.bool)
        for _ in range(self.capacity):
            stored = self.keys.gather(1, index)
            found = pending & (stored == codes)
            slots = torch.where(found, index, slots)
            pending &= (stored != codes) & (stored != EMPTY)
            if not bool(pending.any()):  # most queries end at their first or second probe
                break
            index = (index + 1) & (self.capacity - 1)
        return slots

    def insert(self, codes: Tensor, valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Add the codes [B, Q] (>= 0, where valid [B, Q]) that are absent.

        Returns (slots [B, Q], added [B, Q]): every query's slot, and which queries added their code.

        Duplicates within the batch get the same slot. When a trial's table would pass half full,
        its new states are not added (slot -1): the planner then treats them as unvisited, and the
        load factor, which bounds the probe count, stays low.
        """
        batch, num_queries = codes.shape
        pending = torch.ones_like(codes, dtype=torch.bool) if valid is None else valid.clone()
        index = self._home(codes)
        slots = torch.full_like(codes, -1)
        added = torch.zeros_like(pending)
        query_id = torch.arange(num_queries, device=codes.device).expand(batch, num_queries)
        room = (self.capacity // 2 - self.size).clamp_min(0)  # [B] new states each trial may take
        may_run_out = bool((room < num_queries).any())  # else no trial can fill up in this call
        claim = self._claim
        for _ in range(2 * self.capacity):
            stored = self.keys.gather(1, index)
            found = pending & (stored == codes)
            # An empty slot goes to the lowest query id that wants it (deterministic). A query
            # that loses stays put and sees the winner's code next round: its own (found) or
            # another one (probe on).
            wants = pending & (stored == EMPTY)
            claim.scatter_reduce_(1, index, torch.where(wants, query_id, _NOBODY), "amin")
            first = wants & (claim.gather(1, index) == query_id)
            claim.scatter_(1, index, _NOBODY)
            won = first
            if may_run_out:  # each trial takes new states only while it has room (by query id order)
                won = first & (torch.cumsum(first, dim=1) <= room[:, None])
                room = room - won.sum(dim=1)
            # Codes are >= 0 and a won slot is EMPTY (-1), so the max writes each winner's code
            # and leaves every other slot as it is.
            self.keys.scatter_reduce_(1, index, torch.where(won, codes, EMPTY), "amax")
            slots = torch.where(found | won, index, slots)
            added |= won
            pending &= ~(found | first)  # a query that won no room ends with slot -1
            index = (index + (pending & (stored != EMPTY))) & (self.capacity - 1)
            if not bool(pending.any()):
                break
        # Note the filled slots, for `forget`.
        trial = torch.arange(batch, device=codes.device)[:, None].expand(batch, num_queries)[added]
        fill_position = (self.size[:, None] + torch.cumsum(added, dim=1) - 1)[added]
        self._filled_slots[trial, fill_position] = slots[added]
        self._row_of_slot[trial, slots[added]] = fill_position
        self.size += added.sum(dim=1)
        return slots, added

    def rows(self, slots: Tensor) -> Tensor:
        """slots [B, Q] (of `lookup` or `insert`, -1 for none) -> rows [B, Q]: each state's place
        among its trial's states in the order they were added (0 .. size - 1), -1 where the slot
        is -1. A row stays its state's until the trial's table is emptied (`forget`)."""
        return torch.where(slots >= 0, self._row_of_slot.gather(1, slots.clamp_min(0)), -1)

    def rows_in_use(self, trials: Tensor) -> tuple[Tensor, Tensor]:
        """The rows in use of the trials [b] int64: rows [b, S] (0 .. S - 1, S the most any of them
        holds; past a trial's size, row 0) and which are real [b, S] bool."""
        sizes = self.size.index_select(0, trials)
        most = int(sizes.max()) if trials.numel() else 0
        rows = torch.arange(most, device=sizes.device).expand(trials.numel(), most)
        real = rows < sizes[:, None]
        return torch.where(real, rows, 0), real

    def filled(self, trials: Tensor) -> tuple[Tensor, Tensor]:
        """The occupied slots of the trials [b] int64: slots [b, S] (those of `rows_in_use`, in
        row order) and which are real [b, S] bool (the rest pad with slot 0)."""
        rows, real = self.rows_in_use(trials)
        slots = self._filled_slots[:, : rows.shape[1]].index_select(0, trials)
        return torch.where(real, slots, 0), real

    def forget(self, trials: Tensor) -> None:
        """Empty the tables of the trials [B] bool."""
        trials = trials.to(self.size.device)
        rows = trials.nonzero().squeeze(1)
        if rows.numel() > 0:
            slots, real = self.filled(rows)
            self.keys[rows[:, None].expand_as(slots)[real], slots[real]] = EMPTY
        self.size[trials] = 0
