"""The planner's simulators: the learned model with the intrinsic rewards, and an exact model.

Both implement `planner.Simulator`: `step(states [B, R, F], actions [B, R], generator) ->
(next_states [B, R, F], rewards [B, R])` and `reward_range`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from vanir_torch.model.base import TransitionModel
from vanir_torch.rewards import RewardScale, RewardWeights, novelty_reward, planning_reward, variance_reward

ExternalReward = Callable[[Tensor, Tensor, Tensor], Tensor]
"""external(states [..., F], actions [...], next_states [..., F]) -> rewards [...]."""


class SeenStateActions:
    """The state-actions a model was trained on, per trial, for the novelty reward.

    states [B, capacity, F] and actions [B, capacity], preallocated; the first `count` are used.
    """

    def __init__(self, num_trials: int, num_features: int, capacity: int, device: torch.device | str = "cpu"):
        self.states = torch.zeros(num_trials, capacity, num_features, device=device)
        self.actions = torch.zeros(num_trials, capacity, dtype=torch.int64, device=device)
        self.count = 0

    def add(self, states: Tensor, actions: Tensor) -> None:
        """Record one state-action per trial: states [B, F], actions [B]."""
        if self.count >= self.states.shape[1]:
            raise ValueError(f"the seen set is full ({self.states.shape[1]} state-actions per trial)")
        self.states[:, self.count] = states
        self.actions[:, self.count] = actions
        self.count += 1

    def counts(self) -> Tensor:
        """[B] the number of seen state-actions of each trial."""
        return torch.full((self.states.shape[0],), self.count, dtype=torch.int64, device=self.states.device)


@dataclass
class IntrinsicRewards:
    """The reward terms of a batch of state-actions, each [B, S]."""

    variance: Tensor
    novelty: Tensor


class LearnedModelSimulator:
    """Plans on the learned model: next states sampled from the product of the per-feature forest
    predictions (clamped to the feature ranges), rewards v * D + n * delta + external."""

    def __init__(
        self,
        model: TransitionModel,
        seen: SeenStateActions,
        weights: RewardWeights,
        feature_low: Tensor,
        feature_high: Tensor,
        reward_scale: RewardScale = "texplore_code",
        external_reward: ExternalReward | None = None,
        external_reward_range: float = 1.0,
    ) -> None:
        self.model, self.seen, self.weights = model, seen, weights
        self.feature_low, self.feature_high = feature_low, feature_high
        self.reward_scale = reward_scale
        self.external_reward = external_reward
        self.external_reward_range = external_reward_range

    @property
    def reward_range(self) -> float:
        """The largest one-step reward: each intrinsic term is at most 1 under the default scale."""
        if self.reward_scale == "literal":
            features = self.model.num_features
            trees = getattr(getattr(self.model, "config", None), "num_trees", 1)
            variance_max = features * trees * (trees - 1) * math.log(100.0)
            novelty_max = float(self.feature_high.sum() - self.feature_low.sum()) + 2.0
        else:
            variance_max = novelty_max = 1.0
        external = self.external_reward_range if self.external_reward is not None else 0.0
        weights = self.weights
        return weights.variance * variance_max + weights.novelty * novelty_max + weights.external * external

    def intrinsic_rewards(self, states: Tensor, actions: Tensor, prediction=None) -> IntrinsicRewards:
        """D(s, a) and delta(s, a) for states [B, S, F], actions [B, S] (zeros for a zero weight)."""
        zeros = torch.zeros(actions.shape, device=states.device)
        variance = novelty = zeros
        if self.weights.variance > 0:
            prediction = prediction if prediction is not None else self.model.predict(states, actions)
            variance = variance_reward(prediction.tree_probs, prediction.class_mask, scale=self.reward_scale)
        if self.weights.novelty > 0:
            novelty = novelty_reward(
                states,
                actions,
                self.seen.states[:, : self.seen.count],
                self.seen.actions[:, : self.seen.count],
                self.seen.counts(),
                self.feature_high - self.feature_low,
                self.model.num_actions,
                scale=self.reward_scale,
            )
        return IntrinsicRewards(variance, novelty)

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        prediction = self.model.predict(states, actions)
        next_states = prediction.sample(states, generator)
        next_states = torch.maximum(torch.minimum(next_states, self.feature_high), self.feature_low)
        intrinsic = self.intrinsic_rewards(states, actions, prediction)
        external = torch.zeros_like(intrinsic.variance)
        if self.external_reward is not None and self.weights.external > 0:
            external = self.external_reward(states, actions, next_states)
        return next_states, planning_reward(self.weights, intrinsic.variance, intrinsic.novelty, external)


class ExactSimulator:
    """Plans on a batched environment's true dynamics (e.g. LightWorld) with a reward function."""

    def __init__(self, world, reward: ExternalReward, reward_range: float = 1.0) -> None:
        self.world, self.reward, self.reward_range = world, reward, reward_range

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        batch, rollouts, features = states.shape
        next_states, _ = self.world.step(states.reshape(-1, features), actions.reshape(-1), generator)
        next_states = next_states.reshape(batch, rollouts, features)
        return next_states, self.reward(states, actions, next_states)
