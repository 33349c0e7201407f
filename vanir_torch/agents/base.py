"""The interface every agent implements, so the experiment and evaluation code never know which
agent they measure (TEXPLORE-VANIR, random, least-taken, tabular, IAC)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Literal, get_args

import torch
from torch import Tensor

from vanir_torch.environment import EnvSpec
from vanir_torch.model.base import TransitionModel
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.model.soft import SoftForest, SoftForestConfig
from vanir_torch.planner import PlannerConfig
from vanir_torch.seen import SeenStateActions
from vanir_torch.simulator import ExternalReward

ForestType = Literal["hard", "soft"]
FOREST_TYPES = get_args(ForestType)


def check_forest_type(forest: str) -> None:
    if forest not in FOREST_TYPES:
        raise ValueError(f"forest must be one of {', '.join(FOREST_TYPES)}, got {forest!r}")


def make_forest_model(
    config: FactoredModelConfig, spec: EnvSpec, num_trials: int, seed: int, device: torch.device,
    forest: ForestType = "hard", soft_forest: SoftForestConfig | None = None,
) -> FactoredForestModel:
    """The factored forest model of B trials over the spec's features, trial b with seed `seed + b`:
    hard trees (config.forest's), or those trees routed softly with `soft_forest`'s temperature;
    config.num_trees trees per forest either way."""
    check_forest_type(forest)
    trees = None
    if forest == "soft":
        trees = SoftForest(soft_forest, num_trees=config.num_trees, device=device, growth=config.forest)
    return FactoredForestModel(
        config, num_trials, spec.num_features, spec.num_actions, spec.feature_low.to(device),
        spec.feature_high.to(device), seeds=seed, forest=trees, device=device,
    )


class Agent(ABC):
    """A batch of B independent agents, one per trial, stepping in lockstep."""

    model: TransitionModel | None
    """The learned transition model the evaluation measures (None for agents without one)."""
    seen: SeenStateActions | None = None
    """The state-actions the novelty reward measures against, saved with the model (None: none)."""
    spec: EnvSpec
    """The environment's features and actions."""
    device: torch.device

    @abstractmethod
    def act(self, states: Tensor, generator: torch.Generator) -> Tensor:
        """Choose actions [B] for states [B, F]."""

    @abstractmethod
    def observe(self, states: Tensor, actions: Tensor, next_states: Tensor, rewards: Tensor,
                terminated: Tensor | None = None) -> None:
        """Learn from one transition per trial (states [B, F], actions [B], next_states [B, F],
        rewards [B] the environment's external reward: 0 in a reward-free phase; an agent that
        plans a task from its reward function, as TEXPLORE-VANIR does, may ignore it; terminated
        [B] bool where the step ended its episode, None where the env never ends)."""

    @abstractmethod
    def set_task(self, external_reward: ExternalReward | None, intrinsic: bool, learn: bool,
                 planner: PlannerConfig | None = None, reward_range: float = 1.0) -> None:
        """Switch phase: plan for `external_reward` (None: none), whose one-step values span
        `reward_range` (max - min: the planner's exploration bonus follows it), with or without the
        intrinsic rewards, with `planner`'s budget (None: the agent's own), and keep learning the
        model or freeze it. Agents that do not plan ignore all but `learn`."""

    def task_agent(self, external_reward: ExternalReward, learn: bool, planner: PlannerConfig,
                   reward_range: float = 1.0) -> Agent:
        """The agent that performs a task with what this one learned (paper section 4: every
        agent is tested "using their learned transition models"): UCT with `planner`'s budget on
        this agent's model for `external_reward` alone (spanning `reward_range`), the model
        learning on if `learn`. By default a planning agent on this agent's model (TEXPLORE-VANIR
        switches itself)."""
        from vanir_torch.agents.texplore_vanir import planning_agent

        if self.model is None:
            raise ValueError(f"{type(self).__name__} has no model to plan a task on")
        return planning_agent(self.model, self.spec, planner, self.device).task_agent(external_reward, learn, planner,
                                                                                 reward_range)

    def intrinsic_reward(self, states: Tensor, actions: Tensor) -> Tensor | None:
        """The intrinsic reward the agent's planner gives state-actions (states [B, S, F], actions
        [B, S]) on its current model, [B, S]; None for an agent without one."""
        return None

    def step_log(self) -> dict[str, Tensor]:
        """Per-trial values [B] of the last decision worth logging (e.g. the intrinsic rewards)."""
        return {}
