"""The classes a forest predicts: per trial and target, the distinct values seen so far."""

from __future__ import annotations

import torch
from torch import Tensor


class ChangeVocabulary:
    """Per trial and feature, the distinct relative changes seen so far, as class ids.

    values [B, F, K_cap] float32 (class 0 is 0.0; unused slots 0), sizes [B, F] int64 (classes in
    use, >= 1). `num_classes` is the largest size, the K of every prediction.
    """

    def __init__(self, num_trials: int, num_features: int, capacity: int, device: torch.device) -> None:
        self.values = torch.zeros(num_trials, num_features, capacity, device=device)
        self.sizes = torch.ones(num_trials, num_features, dtype=torch.int64, device=device)
        self.num_classes = 1

    def class_mask(self) -> Tensor:
        """[B, F, K] bool: the classes that exist."""
        classes = torch.arange(self.num_classes, device=self.sizes.device)
        return classes < self.sizes.unsqueeze(2)

    def change_values(self) -> Tensor:
        """[B, F, K]: the change each class stands for."""
        return self.values[:, :, : self.num_classes]

    def encode(self, changes: Tensor) -> Tensor:
        """changes [B, F] (on the grid) -> class ids [B, F], adding the values not seen before."""
        matches = (self.values == changes.unsqueeze(2)) & (
            torch.arange(self.values.shape[2], device=changes.device) < self.sizes.unsqueeze(2)
        )
        known = matches.any(dim=2)
        class_ids = torch.where(known, matches.long().argmax(dim=2), self.sizes)
        unknown = ~known
        needed = int((self.sizes + unknown.long()).max())  # one host sync per experience
        if needed > self.values.shape[2]:
            grown = torch.zeros(*self.values.shape[:2], 2 * needed, device=self.values.device)
            grown[:, :, : self.values.shape[2]] = self.values
            self.values = grown
        # A known change rewrites its own (equal) value; an unknown one takes the next free slot.
        self.values.scatter_(2, class_ids.unsqueeze(2), changes.unsqueeze(2))
        self.sizes += unknown.long()
        self.num_classes = max(self.num_classes, needed)
        return class_ids

    def state_dict(self) -> dict[str, Tensor]:
        return {"change_values": self.values.clone(), "vocabulary_sizes": self.sizes.clone()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.values = state["change_values"].to(self.sizes.device).clone()
        self.sizes = state["vocabulary_sizes"].to(self.sizes.device).clone()
        self.num_classes = int(self.sizes.max())
