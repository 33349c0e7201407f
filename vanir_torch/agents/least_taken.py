"""The least-taken baseline of the paper (section 4, agent 2): in the exact current state, take the
action taken least often so far in that state (ties broken uniformly at random), while
TEXPLORE-VANIR's factored forest model learns from the experience.

Counts are kept per exact (state, action): a `StateTable` maps each trial's states to slots and
`counts [B, C, A]` holds the visits. The table has room for every state a trial can add
(capacity >= 2 * max_experiences, since the table accepts states up to half full), so no state is
ever dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from vanir_torch.agents.base import Agent, ForestType, check_forest_type, make_forest_model
from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.model.soft import SoftForestConfig
from vanir_torch.state_table import StateTable, state_codes


@dataclass(frozen=True)
class LeastTakenConfig:
    """Hyperparameters of the least-taken agent (paper section 4, agent 2)."""

    model: FactoredModelConfig = field(default_factory=FactoredModelConfig)
    """the factored forest model that learns from the experience (as TEXPLORE-VANIR's)."""
    forest: ForestType = "hard"
    """the forest model's trees: "hard" (C4.5-style, paper) or "soft" (them, tests as sigmoids)."""
    soft_forest: SoftForestConfig = field(default_factory=SoftForestConfig)
    """the soft trees' temperature and pruning, used when forest = "soft"."""

    def __post_init__(self) -> None:
        check_forest_type(self.forest)


def least_taken_actions(counts: Tensor, generator: torch.Generator) -> Tensor:
    """counts [B, A] -> actions [B]: an action of minimal count, uniform among the minima.

    Each action gets a uniform random key from `generator`; non-minimal actions are masked out and
    the largest key wins, so every minimal action is equally likely.
    """
    if counts.dim() != 2 or counts.shape[1] < 1:
        raise ValueError(f"counts must be [B, A] with A >= 1, got shape {tuple(counts.shape)}")
    keys = torch.rand(counts.shape, generator=generator, device=generator.device).to(counts.device)
    is_minimum = counts == counts.min(dim=1, keepdim=True).values
    return torch.where(is_minimum, keys, torch.full_like(keys, -1.0)).argmax(dim=1)


class LeastTakenAgent(Agent):
    """B agents, each taking the least-tried action of its exact current state."""

    def __init__(
        self, config: LeastTakenConfig, spec: EnvSpec, num_trials: int, seed: int, device: torch.device | str = "cpu"
    ) -> None:
        if num_trials < 1:
            raise ValueError(f"num_trials must be >= 1, got {num_trials}")
        self.config, self.spec, self.num_trials = config, spec, num_trials
        self.device = torch.device(device)
        self.model = make_forest_model(config.model, spec, num_trials, seed, self.device, config.forest,
                                       config.soft_forest)
        capacity = 2
        while capacity < 2 * config.model.max_experiences:
            capacity *= 2
        self.table = StateTable(num_trials, capacity, device=self.device)
        self.counts = torch.zeros(num_trials, capacity, spec.num_actions, dtype=torch.int64, device=self.device)
        """[B, C, A] how often each action was taken in the state of each table slot."""
        self.learning = True
        self._last_log: dict[str, Tensor] = {}

    def set_task(self, external_reward, intrinsic: bool, learn: bool, planner=None, reward_range: float = 1.0) -> None:
        """The agent ignores rewards; `learn=False` freezes the model (the counts keep counting)."""
        self.learning = learn

    def state_counts(self, states: Tensor) -> Tensor:
        """states [B, F] -> the action counts [B, A] of each trial's exact state (0 if unseen)."""
        if states.dim() != 2 or states.shape != (self.num_trials, self.spec.num_features):
            raise ValueError(
                f"states must be [B={self.num_trials}, F={self.spec.num_features}], got shape {tuple(states.shape)}"
            )
        slots = self.table.lookup(state_codes(states.to(self.device)).unsqueeze(1))[:, 0]  # [B]
        rows = torch.arange(self.num_trials, device=self.device)
        counts = self.counts[rows, slots.clamp_min(0)]
        return torch.where((slots >= 0).unsqueeze(1), counts, torch.zeros_like(counts))

    def act(self, states: Tensor, generator: torch.Generator) -> Tensor:
        """states [B, F] -> the least-taken action of each state [B]."""
        counts = self.state_counts(states)
        actions = least_taken_actions(counts, generator)
        self._last_log = {"action_count": counts.gather(1, actions.unsqueeze(1))[:, 0].float()}
        return actions

    def observe(self, states: Tensor, actions: Tensor, next_states: Tensor, rewards: Tensor,
                terminated: Tensor | None = None) -> None:
        """Count the (state, action), then add the experience to the model and refit it."""
        states, actions = states.to(self.device), actions.to(self.device)
        slots, _ = self.table.insert(state_codes(states).unsqueeze(1))
        slots = slots[:, 0]
        counted = slots >= 0  # a full table (only past max_experiences steps) drops new states
        rows = torch.arange(self.num_trials, device=self.device)
        self.counts[rows[counted], slots[counted], actions[counted]] += 1
        if self.learning:
            self.model.add(states, actions, next_states, terminated, rewards)
            self.model.fit()

    def step_log(self) -> dict[str, Tensor]:
        """action_count [B]: how often the chosen action had been taken in the state before."""
        return self._last_log
