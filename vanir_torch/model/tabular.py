"""The tabular baseline: maximum-likelihood counts per exact (state, action) -> next state.

Each grid-rounded state-action is keyed by the package's one exact-state code
(`state_table.state_action_codes`, 63 bits; two of the ~1e4 pairs of a run share one with
probability ~1e-11). At `fit` the experiences of each trial are sorted by code; a query is
looked up by `searchsorted`.

The model is joint, but `FactoredPrediction` is factored: `predict` gives m = 1 "tree" holding
each feature's marginal of the empirical joint over the relative change, so
`FactoredPrediction.probability` is the product of those marginals. That equals the ML joint
probability for a deterministic transition, not in general; `joint_probability` gives the exact
ML estimate count(s, a, s') / count(s, a). An unseen pair predicts "no change" (class 0).
"""

from __future__ import annotations

import torch
from torch import Tensor

from vanir_torch.model.base import FactoredPrediction, TransitionModel, round_to_grid
from vanir_torch.model.factored import check_transition_args
from vanir_torch.model.vocabulary import ChangeVocabulary
from vanir_torch.state_table import state_action_codes, transition_codes

_UNUSED_CODE = torch.iinfo(torch.int64).max  # sorts after every real code


class TabularModel(TransitionModel):
    """Maximum-likelihood tabular transition model for B trials."""

    def __init__(
        self, num_trials: int, num_features: int, num_actions: int, max_experiences: int = 4096,
        device: torch.device | str = "cpu",
    ) -> None:
        if min(num_trials, num_features, num_actions, max_experiences) < 1:
            raise ValueError(
                f"num_trials, num_features, num_actions, max_experiences must be >= 1, got "
                f"{num_trials}, {num_features}, {num_actions}, {max_experiences}"
            )
        self.num_trials, self.num_features, self.num_actions = num_trials, num_features, num_actions
        self.max_experiences = max_experiences
        self.device = torch.device(device)
        self._pair_codes = torch.zeros(num_trials, max_experiences, dtype=torch.int64, device=self.device)
        self._outcome_codes = torch.zeros_like(self._pair_codes)  # code of (state, action, next state)
        self._targets = torch.zeros(num_trials, max_experiences, num_features, dtype=torch.int64, device=self.device)
        self.vocabulary = ChangeVocabulary(num_trials, num_features, 8, self.device)
        self.num_experiences = 0
        self._fitted_experiences = 0
        self._table_codes = torch.full((num_trials, 1), _UNUSED_CODE, dtype=torch.int64, device=self.device)
        self._table_counts = torch.zeros(num_trials, 1, num_features, 1, device=self.device)
        self._sorted_outcomes = torch.full((num_trials, 1), _UNUSED_CODE, dtype=torch.int64, device=self.device)

    @staticmethod
    def pair_codes(states: Tensor, actions: Tensor) -> Tensor:
        """states [..., F], actions [...] -> int64 codes [...] of the grid-rounded state-action."""
        return state_action_codes(round_to_grid(states.float()), actions)

    @staticmethod
    def outcome_codes(states: Tensor, actions: Tensor, next_states: Tensor) -> Tensor:
        """int64 codes [...] of the grid-rounded transitions (state, action, next state)."""
        return transition_codes(round_to_grid(states.float()), actions, round_to_grid(next_states.float()))

    def add(self, states: Tensor, actions: Tensor, next_states: Tensor, terminated: Tensor | None = None,
            rewards: Tensor | None = None) -> None:
        """Record one experience per trial: states [B, F], actions [B], next_states [B, F]. The
        tabular baseline has no terminal or reward model (`terminated` and `rewards` are ignored)."""
        check_transition_args(self, states, actions, next_states)
        if states.dim() != 2:
            raise ValueError(f"add takes one experience per trial, states [B, F], got {tuple(states.shape)}")
        if self.num_experiences >= self.max_experiences:
            raise ValueError(f"model is full: max_experiences={self.max_experiences} reached")
        states, actions, next_states = (t.to(self.device) for t in (states, actions, next_states))
        index = self.num_experiences
        codes = self.pair_codes(states, actions)
        self._pair_codes[:, index] = codes
        self._outcome_codes[:, index] = self.outcome_codes(states, actions, next_states)
        self._targets[:, index] = self.vocabulary.encode(round_to_grid(next_states.float() - states.float()))
        self.num_experiences += 1

    def fit(self) -> Tensor:
        """Rebuild the count tables [B, U, F, K] over the distinct pairs; changed [B] bool."""
        changed = self.num_experiences > self._fitted_experiences
        if changed:
            self._build_tables()
            self._fitted_experiences = self.num_experiences
        return torch.full((self.num_trials,), changed, dtype=torch.bool, device=self.device)

    def _build_tables(self) -> None:
        count = self.num_experiences
        batch, features, num_classes = self.num_trials, self.num_features, self.vocabulary.num_classes
        codes, order = self._pair_codes[:, :count].sort(dim=1)  # [B, N]
        is_new = torch.ones_like(codes, dtype=torch.bool)
        is_new[:, 1:] = codes[:, 1:] != codes[:, :-1]
        rank = torch.cumsum(is_new, dim=1) - 1  # index of the distinct pair, [B, N]
        num_pairs = int(rank[:, -1].max()) + 1
        self._table_codes = torch.full((batch, num_pairs), _UNUSED_CODE, dtype=torch.int64, device=self.device)
        self._table_codes.scatter_(1, rank, codes)
        targets = self._targets[:, :count].gather(1, order.unsqueeze(2).expand(-1, -1, features))  # [B, N, F]
        trial = torch.arange(batch, device=self.device).view(-1, 1, 1)
        feature = torch.arange(features, device=self.device).view(1, 1, -1)
        cell = ((trial * num_pairs + rank.unsqueeze(2)) * features + feature) * num_classes + targets
        self._table_counts = torch.bincount(cell.reshape(-1), minlength=batch * num_pairs * features * num_classes)
        self._table_counts = self._table_counts.view(batch, num_pairs, features, num_classes).float()
        self._sorted_outcomes = self._outcome_codes[:, :count].sort(dim=1).values

    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        """states [B, S, F], actions [B, S] -> per-feature ML marginals, tree_probs [B, S, F, 1, K]."""
        check_transition_args(self, states, actions)
        if states.dim() != 3:
            raise ValueError(f"predict takes states [B, S, F], got {tuple(states.shape)}")
        states, actions = states.to(self.device), actions.to(self.device)
        num_classes = self.vocabulary.num_classes
        codes = self.pair_codes(states, actions)  # [B, S]
        position = torch.searchsorted(self._table_codes, codes).clamp_max(self._table_codes.shape[1] - 1)
        seen = self._table_codes.gather(1, position) == codes
        counts = self._table_counts[torch.arange(self.num_trials, device=self.device).unsqueeze(1), position]
        counts = torch.nn.functional.pad(counts, (0, num_classes - counts.shape[-1]))  # [B, S, F, K]
        marginals = counts / counts.sum(dim=3, keepdim=True).clamp_min(1)
        no_change = torch.nn.functional.one_hot(torch.zeros_like(codes), num_classes).float()
        marginals = torch.where(seen.view(*seen.shape, 1, 1), marginals, no_change.unsqueeze(2))
        return FactoredPrediction(
            marginals.unsqueeze(3), self.vocabulary.change_values(), self.vocabulary.class_mask()
        )

    def joint_probability(self, states: Tensor, actions: Tensor, next_states: Tensor) -> Tensor:
        """The ML joint count(s, a, s') / count(s, a), [B, S]; an unseen pair gives 1 to s' = s."""
        check_transition_args(self, states, actions, next_states)
        states, actions, next_states = (t.to(self.device) for t in (states, actions, next_states))
        codes = self.pair_codes(states, actions)
        outcome = self.outcome_codes(states, actions, next_states)

        def occurrences(sorted_codes: Tensor, queries: Tensor) -> Tensor:
            left = torch.searchsorted(sorted_codes, queries)
            return (torch.searchsorted(sorted_codes, queries, right=True) - left).float()

        pair_count = occurrences(self._pair_codes[:, : self._fitted_experiences].sort(dim=1).values, codes)
        outcome_count = occurrences(self._sorted_outcomes, outcome)
        unchanged = (round_to_grid(next_states.float()) == round_to_grid(states.float())).all(dim=-1).float()
        return torch.where(pair_count > 0, outcome_count / pair_count.clamp_min(1), unchanged)

    # ----------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """Experiences and fitted tables as plain tensors (the hash keys follow from the sizes)."""
        count = self.num_experiences
        return {
            "pair_codes": self._pair_codes[:, :count].clone(),
            "outcome_codes": self._outcome_codes[:, :count].clone(),
            "targets": self._targets[:, :count].clone(),
            "num_experiences": torch.tensor(count),
            "fitted_experiences": torch.tensor(self._fitted_experiences),
            "table_codes": self._table_codes.clone(),
            "table_counts": self._table_counts.clone(),
            "sorted_outcomes": self._sorted_outcomes.clone(),
            **self.vocabulary.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore a `state_dict` of a model with the same sizes."""
        count = int(state["num_experiences"])
        if count > self.max_experiences:
            raise ValueError(f"state has {count} experiences, more than max_experiences={self.max_experiences}")
        for name in ("pair_codes", "outcome_codes", "targets"):
            stored = getattr(self, f"_{name}")
            stored.zero_()
            stored[:, :count] = state[name].to(self.device)
        self.num_experiences = count
        self._fitted_experiences = int(state["fitted_experiences"])
        self._table_codes = state["table_codes"].to(self.device).clone()
        self._table_counts = state["table_counts"].to(self.device).clone()
        self._sorted_outcomes = state["sorted_outcomes"].to(self.device).clone()
        self.vocabulary.load_state_dict(state)
