"""Agents: TEXPLORE-VANIR and the paper's baselines, behind one interface."""
