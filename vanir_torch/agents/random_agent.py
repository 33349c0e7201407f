"""The random baselines of the paper (section 4, agents 1 and 3): uniformly random actions, with
TEXPLORE-VANIR's factored forest model ("random") or a maximum-likelihood tabular model ("random
actions with a tabular model") learning from the experience."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

import torch
from torch import Tensor

from vanir_torch.agents.base import Agent, ForestType, check_forest_type, make_forest_model
from vanir_torch.environment import EnvSpec
from vanir_torch.model.base import TransitionModel
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.model.soft import SoftForestConfig
from vanir_torch.model.tabular import TabularModel

ModelType = Literal["forest", "tabular"]
MODEL_TYPES = get_args(ModelType)


@dataclass(frozen=True)
class RandomAgentConfig:
    """Hyperparameters of the random-action agents (paper section 4, agents 1 and 3)."""

    model_type: ModelType = "forest"
    """"forest": the factored forest model (paper agent 1); "tabular": the ML tabular model (agent 3)."""
    model: FactoredModelConfig = field(default_factory=FactoredModelConfig)
    """the forest model's hyperparameters; for "tabular" only `max_experiences` is used."""
    forest: ForestType = "hard"
    """the forest model's trees: "hard" (C4.5-style, paper) or "soft" (them, tests as sigmoids)."""
    soft_forest: SoftForestConfig = field(default_factory=SoftForestConfig)
    """the soft trees' temperature and pruning, used when forest = "soft"."""

    def __post_init__(self) -> None:
        if self.model_type not in MODEL_TYPES:
            raise ValueError(f"model_type must be one of {', '.join(MODEL_TYPES)}, got {self.model_type!r}")
        check_forest_type(self.forest)
        if self.model_type == "tabular" and self.forest != "hard":
            raise ValueError(f"the tabular model has no forest: forest={self.forest!r} does not apply")


def uniform_actions(num_trials: int, num_actions: int, generator: torch.Generator, device: torch.device) -> Tensor:
    """[B] actions drawn uniformly from range(num_actions) with `generator` (on the generator's
    device, then moved to `device`)."""
    drawn = torch.randint(0, num_actions, (num_trials,), generator=generator, device=generator.device)
    return drawn.to(device)


class RandomAgent(Agent):
    """B agents acting uniformly at random while a model learns from what they see."""

    def __init__(
        self, config: RandomAgentConfig, spec: EnvSpec, num_trials: int, seed: int, device: torch.device | str = "cpu"
    ) -> None:
        if num_trials < 1:
            raise ValueError(f"num_trials must be >= 1, got {num_trials}")
        self.config, self.spec, self.num_trials = config, spec, num_trials
        self.device = torch.device(device)
        self.model: TransitionModel
        if config.model_type == "forest":
            self.model = make_forest_model(config.model, spec, num_trials, seed, self.device, config.forest,
                                           config.soft_forest)
        else:
            self.model = TabularModel(
                num_trials, spec.num_features, spec.num_actions, config.model.max_experiences, device=self.device
            )
        self.learning = True

    def set_task(self, external_reward, intrinsic: bool, learn: bool, planner=None, reward_range: float = 1.0) -> None:
        """Random agents ignore rewards; `learn=False` freezes the model."""
        self.learning = learn

    def act(self, states: Tensor, generator: torch.Generator) -> Tensor:
        """states [B, F] -> uniformly random actions [B]."""
        if states.dim() != 2 or states.shape[0] != self.num_trials:
            raise ValueError(f"states must be [B={self.num_trials}, F], got shape {tuple(states.shape)}")
        return uniform_actions(self.num_trials, self.spec.num_actions, generator, self.device)

    def observe(self, states: Tensor, actions: Tensor, next_states: Tensor, rewards: Tensor,
                terminated: Tensor | None = None) -> None:
        """Add the experience to the model and refit it (unless frozen)."""
        if not self.learning:
            return
        self.model.add(states, actions, next_states, terminated, rewards)
        self.model.fit()
