"""Learned transition models: tensorized forests (hard and soft trees) and the tabular baseline."""

from vanir_torch.model.base import FactoredPrediction, Forest, TransitionModel, round_to_grid

__all__ = ["FactoredPrediction", "Forest", "TransitionModel", "round_to_grid"]
