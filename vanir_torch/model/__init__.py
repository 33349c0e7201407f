"""Learned transition models: tensorized forests (hard and soft trees) and the tabular baseline."""

from vanir_torch.model.base import FactoredPrediction, Forest, TransitionModel, round_to_grid

__all__ = ["FactoredPrediction", "Forest", "TransitionModel", "round_to_grid"]
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig  # noqa: E402
from vanir_torch.model.hard import HardForest, HardForestConfig  # noqa: E402
from vanir_torch.model.tabular import TabularModel  # noqa: E402

__all__ += ["FactoredForestModel", "FactoredModelConfig", "HardForest", "HardForestConfig", "TabularModel"]
