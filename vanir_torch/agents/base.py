"""The interface every agent implements, so the experiment and evaluation code never know which
agent they measure (TEXPLORE-VANIR, random, least-taken, tabular, IAC)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from vanir_torch.model.base import TransitionModel
from vanir_torch.simulator import ExternalReward


class Agent(ABC):
    """A batch of B independent agents, one per trial, stepping in lockstep."""

    model: TransitionModel | None
    """The learned transition model the evaluation measures (None for agents without one)."""

    @abstractmethod
    def act(self, states: Tensor, generator: torch.Generator) -> Tensor:
        """Choose actions [B] for states [B, F]."""

    @abstractmethod
    def observe(self, states: Tensor, actions: Tensor, next_states: Tensor, rewards: Tensor) -> None:
        """Learn from one transition per trial (states [B, F], actions [B], next_states [B, F],
        rewards [B] the environment's external reward)."""

    def set_task(self, external_reward: ExternalReward | None, intrinsic: bool, learn: bool) -> None:
        """Switch phase: plan for `external_reward` (None: none), with or without the intrinsic
        rewards, and keep learning the model or freeze it. Agents that do not plan ignore it."""

    def step_log(self) -> dict[str, Tensor]:
        """Per-trial values [B] of the last decision worth logging (e.g. the intrinsic rewards)."""
        return {}
