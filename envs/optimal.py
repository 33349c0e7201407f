"""The exact optimum of the Light World task: finite-horizon value iteration on the true model.

The task (paper section 4) pays 1 for each room transition, undiscounted, over a fixed number of
steps (1000 in the paper, which quotes 60.2 as the optimal expected reward). The reachable state
space is small (1,807 states), so the exact transition matrix [M * A, M] is built once from
`LightWorld.transition_distribution` as a sparse tensor and the Bellman backup is a sparse
matrix-vector product per step to go.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from envs.lightworld import LightWorld


@dataclass(frozen=True)
class OptimalTaskValues:
    """Finite-horizon optimal values and greedy policy on `LightWorld.reachable_states()`."""

    values: Tensor
    """[H + 1, M] float64: values[h, s] is the optimal expected reward with h steps to go."""
    policy: Tensor
    """[H, M] int64: policy[h - 1, s] is an optimal action with h steps to go (lowest id on ties)."""
    expected_rewards: Tensor
    """[M, A] float64: the expected one-step task reward r(s, a) = P(room changes | s, a)."""

    @property
    def horizon(self) -> int:
        """H, the largest number of steps to go."""
        return self.policy.shape[0]

    def action(self, state_indices: Tensor, steps_to_go: Tensor | int) -> Tensor:
        """The optimal action [...] for state indices [...] with steps_to_go in 1..H steps left."""
        steps = torch.as_tensor(steps_to_go, device=self.policy.device)
        if bool(((steps < 1) | (steps > self.horizon)).any()):
            raise ValueError(f"steps_to_go must be in 1..{self.horizon}, got {steps_to_go}")
        if bool((state_indices < 0).any()):
            raise ValueError("state_indices contains -1 (an invalid state)")
        return self.policy[steps - 1, state_indices]


def transition_matrix(world: LightWorld) -> tuple[Tensor, Tensor]:
    """The exact model on the reachable states: (P sparse CSR [M * A, M] float64, r [M * A] float64).

    Row s * A + a of P is P(. | s, a); r[s * A + a] is the probability that (s, a) changes room.
    """
    states = world.reachable_states()
    num_states, num_actions = len(states), world.num_actions
    rows = torch.arange(num_states * num_actions, device=world.device)
    sources = states.repeat_interleave(num_actions, dim=0)  # [M * A, 17], row s * A + a
    outcomes, probs, mask = world.transition_distribution(sources, rows % num_actions)
    source_rows = rows.unsqueeze(1).expand_as(mask)[mask]
    target_columns = world.state_index(outcomes[mask])
    matrix = torch.sparse_coo_tensor(
        torch.stack([source_rows, target_columns]),
        probs[mask],
        (num_states * num_actions, num_states),
        check_invariants=False,  # built from valid indices; the check only costs time
    ).coalesce()
    with warnings.catch_warnings():  # CSR is "beta" in torch, and ~15x faster than COO here
        warnings.simplefilter("ignore", UserWarning)
        matrix = matrix.to_sparse_csr()
    room_changes = world.task_reward(
        sources.unsqueeze(1).expand_as(outcomes), (rows % num_actions).unsqueeze(1).expand_as(mask), outcomes
    )
    expected_rewards = (probs * room_changes.double() * mask).sum(dim=1)
    return matrix, expected_rewards


def optimal_task_values(world: LightWorld, horizon: int) -> OptimalTaskValues:
    """Undiscounted finite-horizon value iteration for the task reward (1 per room transition)."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    matrix, expected_rewards = transition_matrix(world)
    num_states, num_actions = world.num_reachable_states, world.num_actions
    values = torch.zeros(horizon + 1, num_states, dtype=torch.float64, device=world.device)
    policy = torch.zeros(horizon, num_states, dtype=torch.int64, device=world.device)
    for steps_to_go in range(1, horizon + 1):  # loop over the horizon, batched over all (s, a)
        q_values = (expected_rewards + matrix @ values[steps_to_go - 1]).view(num_states, num_actions)
        values[steps_to_go], policy[steps_to_go - 1] = q_values.max(dim=1)
    return OptimalTaskValues(values, policy, expected_rewards.view(num_states, num_actions))


def optimal_task_reward(world: LightWorld, horizon: int = 1000) -> float:
    """The optimal expected task reward over `horizon` steps from the start distribution."""
    solution = optimal_task_values(world, horizon)
    return float(solution.values[horizon, world.initial_state_indices()].mean())
