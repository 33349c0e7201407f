"""vanir-torch: TEXPLORE-VANIR (Hester & Stone 2012) in PyTorch."""

__version__ = "0.1.0"
