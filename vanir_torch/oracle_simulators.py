"""The planner on a world's true dynamics: references for the tests and benchmarks (what a perfect
model earns), beside the learned model's `simulator.LearnedModelSimulator`. Their worlds' episodes
do not end (Light World's): no step is marked as ending one."""

from __future__ import annotations

import torch
from torch import Tensor

from vanir_torch.simulator import ExternalReward


class ExactSimulator:
    """Plans on a batched environment's true dynamics (e.g. LightWorld) with a reward function."""

    def __init__(self, world, reward: ExternalReward, reward_range: float = 1.0) -> None:
        self.world, self.reward, self.reward_range = world, reward, reward_range

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor, None]:
        batch, rollouts, features = states.shape
        next_states, _ = self.world.step(states.reshape(-1, features), actions.reshape(-1), generator)
        next_states = next_states.reshape(batch, rollouts, features)
        return next_states, self.reward(states, actions, next_states), None


class EnumeratedSimulator:
    """The exact dynamics of a world with an enumerable state space, as a lookup table.

    Built once from `world.transition_distribution` over every reachable state-action, a step is a
    handful of gathers (state index -> outcome row -> sampled successor), far cheaper than running
    the world's own step in every rollout. world: `reachable_states() [M, F]`,
    `state_index(states) -> [...]`, `transition_distribution`, `num_actions`.
    """

    def __init__(self, world, reward: ExternalReward, reward_range: float = 1.0) -> None:
        self.world, self.reward, self.reward_range = world, reward, reward_range
        states = world.reachable_states()
        num_states, num_actions = states.shape[0], world.num_actions
        outcomes, probs, mask = world.transition_distribution(
            states.repeat_interleave(num_actions, dim=0), torch.arange(num_actions).repeat(num_states)
        )
        self.successor = world.state_index(outcomes)  # [M * A, K]
        cumulative = torch.where(mask, probs, torch.zeros_like(probs)).cumsum(dim=1)
        # The last real outcome absorbs rounding, so a uniform draw always lands on one.
        last = mask.sum(dim=1, keepdim=True) - 1
        self.cumulative = cumulative.scatter(1, last, 1.0).where(mask, torch.full_like(cumulative, 2.0)).float()
        self.states, self.num_actions = states, num_actions

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor, None]:
        row = self.world.state_index(states) * self.num_actions + actions  # [B, R]
        draw = torch.rand(row.shape, generator=generator, device=states.device)
        outcome = (draw[..., None] >= self.cumulative[row]).sum(dim=-1)  # [B, R]
        next_states = self.states[self.successor[row, outcome]]
        return next_states, self.reward(states, actions, next_states), None
