"""The state-actions a model was trained on, per trial: the novelty reward's seen set."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from vanir_torch.state_table import StateTable, state_action_codes


def pairs_by_action(states: Tensor, actions: Tensor, num_actions: int) -> tuple[Tensor, list[int]]:
    """One state-action per trial (states [B, F], actions [B] in [0, num_actions)) in the layout
    of `SeenStateActions.by_action`: ([B, num_actions, 1, F], +inf but at each trial's action;
    rows_per_action [num_actions], all 1)."""
    grouped = states.new_full((states.shape[0], num_actions, 1, states.shape[1]), math.inf)
    grouped[torch.arange(states.shape[0], device=states.device), actions.long(), 0] = states
    return grouped, [1] * num_actions


class SeenStateActions:
    """The distinct state-actions a model was trained on, per trial, for the novelty reward.

    states [B, capacity, F] and actions [B, capacity], preallocated; trial b uses its first
    `counts()[b]` rows. A repeated (state, action) is stored once: the distance to the nearest
    seen pair does not depend on repeats, and an agent revisits its few hundred distinct pairs
    over and over, so the novelty search stays small as the experiences pile up.

    The same states are also kept grouped by action, for the novelty search of the default scale,
    which compares a query with its own action's pairs only (`rewards.novelty_reward`):
    by_action [B, A', C, F], trial b's states of action a in by_action[b, a] in the order they came,
    +inf in the unused rows; rows_per_action [A'] the most any trial has of each action. A' (one
    past the largest action seen) and C grow as needed; `num_actions`, when given, bounds the
    actions a pair may have.
    """

    def __init__(
        self, num_trials: int, num_features: int, capacity: int, device: torch.device | str = "cpu",
        num_actions: int | None = None,
    ):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if num_actions is not None and num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}")
        self.capacity = capacity
        self.num_actions = num_actions
        """the number of actions, when known: a pair with another action is refused."""
        self.states = torch.zeros(num_trials, capacity, num_features, device=device)
        self.actions = torch.zeros(num_trials, capacity, dtype=torch.int64, device=device)
        self._counts = torch.zeros(num_trials, dtype=torch.int64, device=device)
        # The table takes new codes only while under half full: more than twice the capacity.
        self._table = StateTable(num_trials, 1 << (2 * capacity).bit_length(), device)
        self.rows_used = 0
        """the most distinct pairs any trial has: the rows worth reading, states[:, :rows_used]."""
        self.by_action = torch.full((num_trials, 0, 0, num_features), math.inf, device=device)
        self._by_action_counts = torch.zeros(num_trials, 0, dtype=torch.int64, device=device)  # [B, A']
        self.rows_per_action: list[int] = []  # the counts' max per action, kept on the host: no sync per search

    def add(self, states: Tensor, actions: Tensor) -> Tensor:
        """Record one state-action per trial (states [B, F], actions [B]); returns [B] bool, True
        where the pair was new to its trial."""
        return self.add_many(states[:, None], actions[:, None])[:, 0]

    def add_many(self, states: Tensor, actions: Tensor, valid: Tensor | None = None) -> Tensor:
        """Record state-actions states [B, S, F], actions [B, S] (where valid [B, S]) in order;
        returns [B, S] bool, True for the pairs that were new (the first of any repeats).

        ValueError, with nothing recorded, if a trial would pass `capacity` distinct pairs."""
        codes = state_action_codes(states, actions)
        valid = torch.ones_like(codes, dtype=torch.bool) if valid is None else valid
        unknown = valid & (self._table.lookup(codes) < 0)
        if int((self._counts + unknown.sum(dim=1)).max()) > self.capacity:  # at most: repeats count once
            # Only on the way to a likely error: the exact number of new distinct pairs per trial.
            new = torch.tensor([torch.unique(row[mask]).numel() for row, mask in zip(codes, unknown, strict=True)])
            too_many = (self._counts + new.to(self._counts.device) > self.capacity).nonzero()
            if too_many.numel():
                trial = int(too_many[0])
                raise ValueError(f"the seen set of trial {trial} is full ({self.capacity} distinct state-actions)")
        unknown_actions = actions[unknown].to(torch.int64)
        if unknown_actions.numel():
            lowest, highest = torch.stack([unknown_actions.min(), unknown_actions.max()]).tolist()
            if lowest < 0 or (self.num_actions is not None and highest >= self.num_actions):
                bad = lowest if lowest < 0 else highest
                allowed = "be >= 0" if self.num_actions is None else f"lie in [0, {self.num_actions})"
                raise ValueError(f"actions must {allowed}, got {bad}")
        _, added = self._table.insert(codes, unknown)
        trial = torch.arange(states.shape[0], device=states.device)[:, None].expand_as(added)[added]
        row = (self._counts[:, None] + added.cumsum(dim=1) - 1)[added]
        new_states, new_actions = states[added].to(self.states.dtype), actions[added].to(torch.int64)
        self.states[trial, row] = new_states
        self.actions[trial, row] = new_actions
        self._counts = self._counts + added.sum(dim=1)
        self.rows_used = int(self._counts.max())
        if new_actions.numel():
            self._add_by_action(trial, new_states, new_actions)
        return added

    def _add_by_action(self, trial: Tensor, states: Tensor, actions: Tensor) -> None:
        """Append new pairs (trial [P], states [P, F], actions [P], in the order they came) to
        `by_action`, growing it to fit."""
        num_actions = max(len(self.rows_per_action), int(actions.max()) + 1)
        if num_actions > self._by_action_counts.shape[1]:
            self._by_action_counts = torch.nn.functional.pad(
                self._by_action_counts, (0, num_actions - self._by_action_counts.shape[1])
            )
        # A pair's row: its (trial, action)'s count so far plus its rank among this call's pairs of
        # the same (trial, action).
        key = trial * num_actions + actions
        order = torch.argsort(key, stable=True)
        sorted_key = key.index_select(0, order)
        rank = torch.empty_like(key)
        rank[order] = torch.arange(key.numel(), device=key.device) - torch.searchsorted(sorted_key, sorted_key)
        row = self._by_action_counts[trial, actions] + rank
        self._grow_by_action(num_actions, int(row.max()) + 1)
        self.by_action[trial, actions, row] = states
        self._by_action_counts.index_put_((trial, actions), torch.ones_like(row), accumulate=True)
        self.rows_per_action = self._by_action_counts.amax(dim=0).tolist()

    def _grow_by_action(self, num_actions: int, rows: int) -> None:
        """Make `by_action` at least [B, num_actions, rows, F] (rows doubling, up to capacity)."""
        trials, old_actions, old_rows, features = self.by_action.shape
        if num_actions <= old_actions and rows <= old_rows:
            return
        new_rows = old_rows if rows <= old_rows else min(max(rows, 2 * old_rows, 16), self.capacity)
        grown = torch.full((trials, max(num_actions, old_actions), new_rows, features), math.inf,
                           device=self.by_action.device)
        grown[:, :old_actions, :old_rows] = self.by_action
        self.by_action = grown

    def counts(self) -> Tensor:
        """[B] the number of distinct seen state-actions of each trial."""
        return self._counts
