"""Batched UCT on a model, with values that persist across steps (TEXPLORE's planner).

Design (defended here because it is what makes long horizons affordable): like the authors' code,
the planner keeps one value table per trial keyed by the exact state, `Q [B, C, A]` with visit
counts `N(s) [B, C]` and `N(s, a) [B, C, A]`, found through a tensor hash table (`StateTable`).
The table persists from step to step, so a rollout only has to reach states whose values earlier
rollouts already learned, and a short rollout depth plans a long horizon.

Each planning call runs `num_simulations` rollouts per trial, `parallel_rollouts` at a time: a
*wave* is a `[B, R]` batch of rollouts that step through the model in lockstep.

* `select`: UCB1, `Q + c * bonus_scale * sqrt(ln N(s) / N(s, a))`, untried actions first (in the
  order of their Q), with the bonus scaled to the reward range and the horizon,
  `bonus_scale = max(reward range, 1) / (1 - gamma)`. Rollouts of one wave that stand in the same
  state take the best, second best, ... action, so a wave spreads over the actions instead of
  repeating one.
* `simulate`: the model samples the next states and gives the rewards for the whole wave at once.
* `expand`: at the end of the wave every state it visited enters the table (counts 0), in one
  batched insert. A new state's Q is uniform in [0, initial_value_spread), the random tie-break
  of its untried actions: a hash of (the trial's salt for this plan call, state, action), so a
  state the wave reaches before it is in the table is ordered by the same Q it then gets.
* `backward`: from the leaf up, `q = r + gamma * value_below`; Q moves toward q with the rate
  `10 / (N(s, a) + 10)`, and the value passed up is the lambda-return
  `lambda * q + (1 - lambda) * max_a Q(s)`. A rollout whose imagined step ended its episode (the
  model's terminal prediction) stops there: that step's q is its reward alone, and the levels
  after it neither earn nor update anything.

When the model changes, `on_model_change` caps the counts (N(s) <= 60, N(s, a) <= 10) so UCB
explores again, keeping Q, as the authors do. The acting policy is greedy in Q at the current state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import torch
from torch import Tensor

from vanir_torch.model.random_streams import uniform
from vanir_torch.state_table import StateTable, state_codes


class Simulator(Protocol):
    """What the planner plans on: a batched model step with rewards (learned or exact)."""

    reward_range: float
    """The spread of one-step rewards (max - min), used to scale the UCB bonus."""

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor | None]:
        """states [B, R, F], actions [B, R] -> next_states [B, R, F], rewards [B, R], and ended
        [B, R] bool: the imagined step terminated its episode (None: no rollout's did)."""
        ...


# One trial's value table at this capacity takes over 1 GB (6 actions); it also bounds a decision's states
# (num_simulations x max_depth must fit in half of it).
MAX_TABLE_CAPACITY = 1 << 24
# What a simulator does with an imagined next state outside the feature ranges (`PlannerConfig.out_of_range`).
OutOfRangeRule = Literal["stay", "clamp"]
OUT_OF_RANGE_RULES = get_args(OutOfRangeRule)


@dataclass(frozen=True)
class PlannerConfig:
    """UCT hyperparameters; the defaults marked 'authors' are TEXPLORE's."""

    num_simulations: int = 32
    """rollouts per trial per decision (the lockstep planning budget)."""
    parallel_rollouts: int = 16
    """rollouts per trial run side by side in one wave (the last wave of a plan runs the rest)."""
    max_depth: int = 40
    """model steps per rollout; the persistent table carries values beyond it (authors: 200)."""
    discount: float = 0.99
    """gamma (authors)."""
    lambda_return: float = 0.1
    """lambda of the lambda-return backed up along a rollout (authors)."""
    exploration_constant: float = 2.0
    """c in Q + c * bonus_scale * sqrt(ln N(s) / N(s, a)) (authors: 2)."""
    learning_rate_offset: float = 10.0
    """Q moves toward the target with rate offset / (N(s, a) + offset) (authors: 10)."""
    initial_value_spread: float = 0.01
    """a new state's Q is uniform in [0, spread): random tie-breaking (authors: 0.01)."""
    state_visit_cap: int = 60
    """N(s) is capped to this when the model changes, so UCB explores again (authors: 60)."""
    action_visit_cap: int = 10
    """N(s, a) is capped to this when the model changes (authors: 10)."""
    table_capacity: int = 1 << 16
    """slots per trial in the value table (a power of two; at most half are used; a trial's table
    that could not take a decision's states is emptied before it)."""
    out_of_range: OutOfRangeRule = "stay"
    """an imagined next state with a feature outside its range: "stay" in the current state (authors)
    or "clamp" each feature."""

    def __post_init__(self) -> None:
        positive = ("num_simulations", "parallel_rollouts", "max_depth", "table_capacity")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"planner {name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.discount < 1.0:
            raise ValueError(f"planner discount must be in (0, 1), got {self.discount}")
        if not 0.0 <= self.lambda_return <= 1.0:
            raise ValueError(f"planner lambda_return must be in [0, 1], got {self.lambda_return}")
        if self.table_capacity > MAX_TABLE_CAPACITY:
            raise ValueError(f"planner table_capacity must be <= 2**24 (a trial's table of that size takes "
                             f"over 1 GB), got {self.table_capacity}")
        if self.table_capacity & (self.table_capacity - 1):
            raise ValueError(f"planner table_capacity must be a power of two, got {self.table_capacity}")
        if self.table_capacity // 2 < self.states_per_plan:
            raise ValueError(f"planner table_capacity={self.table_capacity} cannot hold one decision's "
                             f"{self.states_per_plan} states in the half of it a table fills; raise it")
        if not self.exploration_constant >= 0.0:
            raise ValueError(f"planner exploration_constant must be >= 0, got {self.exploration_constant}")
        if not self.learning_rate_offset > 0.0:
            raise ValueError(f"planner learning_rate_offset must be > 0, got {self.learning_rate_offset}")
        if not self.initial_value_spread >= 0.0:
            raise ValueError(f"planner initial_value_spread must be >= 0, got {self.initial_value_spread}")
        for name in ("state_visit_cap", "action_visit_cap"):
            if getattr(self, name) < 1:
                raise ValueError(f"planner {name} must be >= 1, got {getattr(self, name)}")
        if self.out_of_range not in OUT_OF_RANGE_RULES:
            raise ValueError(f"planner out_of_range must be one of {', '.join(OUT_OF_RANGE_RULES)}, "
                             f"got {self.out_of_range!r}")

    @property
    def wave_sizes(self) -> list[int]:
        """The rollouts of each wave of one `plan` call: parallel_rollouts each, the rest last."""
        full, rest = divmod(self.num_simulations, self.parallel_rollouts)
        return [self.parallel_rollouts] * full + ([rest] if rest else [])

    @property
    def states_per_plan(self) -> int:
        """The most states one `plan` call adds to a trial's value table (its root and every
        rollout's path)."""
        return self.num_simulations * (self.max_depth + 1) + 1

    @property
    def queries_per_plan(self) -> int:
        """The most state-actions one `plan` call asks the simulator about, per trial."""
        return self.num_simulations * self.max_depth


class UCTPlanner:
    """Batched UCT over B trials with a persistent per-trial value table."""

    def __init__(self, config: PlannerConfig, num_trials: int, num_actions: int, device: torch.device | str = "cpu"):
        self.config = config
        self.num_trials = num_trials
        self.num_actions = num_actions
        self.device = torch.device(device)
        capacity = config.table_capacity
        self.table = StateTable(num_trials, capacity, device=self.device)
        self.q_values = torch.zeros(num_trials, capacity, num_actions, device=self.device)
        self.state_visits = torch.zeros(num_trials, capacity, device=self.device)
        self.action_visits = torch.zeros(num_trials, capacity, num_actions, device=self.device)
        # Each trial's salt for the initial Q of new states, drawn by every `plan` call.
        self._salt = torch.zeros(num_trials, dtype=torch.int64, device=self.device)

    # ---- public API -------------------------------------------------------------------------

    def plan(self, simulator: Simulator, root_states: Tensor, generator: torch.Generator) -> None:
        """Run the simulation budget from root_states [B, F], updating the value table."""
        self._salt = torch.randint(-(2**63), 2**63 - 1, (self.num_trials,), generator=generator,
                                   device=generator.device, dtype=torch.int64).to(self.device)
        self._insert(state_codes(root_states)[:, None])
        for rollouts in self.config.wave_sizes:
            self._wave(simulator, root_states, generator, rollouts)

    def greedy_actions(self, root_states: Tensor) -> Tensor:
        """argmax_a Q(s, a) at root_states [B, F] -> actions [B] (random-initialised ties)."""
        slots = self.table.lookup(state_codes(root_states)[:, None])[:, 0]
        q = self._gather_q(slots[:, None])[:, 0]  # [B, A]
        return q.argmax(dim=1)

    def act(self, simulator: Simulator, root_states: Tensor, generator: torch.Generator) -> Tensor:
        """Plan from root_states [B, F] and return the greedy actions [B]."""
        self.plan(simulator, root_states, generator)
        return self.greedy_actions(root_states)

    def on_model_change(self, changed: Tensor) -> None:
        """Cap the visit counts of the trials whose model changed (changed [B] bool)."""
        cap_state = torch.where(changed[:, None], self.config.state_visit_cap, math.inf)
        cap_action = torch.where(changed[:, None, None], self.config.action_visit_cap, math.inf)
        self.state_visits = torch.minimum(self.state_visits, cap_state)
        self.action_visits = torch.minimum(self.action_visits, cap_action)

    def reset(self, trials: Tensor) -> None:
        """Forget the values and counts of the trials [B] bool (their reward function changed)."""
        self.table.forget(trials)

    def make_room(self) -> None:
        """Forget the values of the trials whose table could not take one more decision's states,
        so that a long run never fills a table (a full table takes no new states, and the values
        of the states it cannot take are never learned); those trials plan afresh."""
        self.table.forget(self.table.size > self.table.capacity // 2 - self.config.states_per_plan)

    # ---- one wave: select / simulate, expand, backward --------------------------------------

    def _wave(self, simulator: Simulator, root_states: Tensor, generator: torch.Generator, rollouts: int) -> None:
        config = self.config
        batch, depth = self.num_trials, config.max_depth
        states = root_states[:, None, :].expand(batch, rollouts, root_states.shape[-1]).contiguous()
        bonus_scale = max(float(simulator.reward_range), 1.0) / (1.0 - config.discount)
        path_codes = torch.empty(depth + 1, batch, rollouts, dtype=torch.int64, device=self.device)
        path_actions = torch.empty(depth, batch, rollouts, dtype=torch.int64, device=self.device)
        path_rewards = torch.empty(depth, batch, rollouts, device=self.device)
        path_ended = None  # [H, B, R] bool: the step of the level ended its rollout's episode (None: none did)
        for level in range(depth):
            codes = state_codes(states)
            path_codes[level] = codes
            actions = self._select(codes, bonus_scale)
            states, rewards, ended = simulator.step(states, actions, generator)
            path_actions[level] = actions
            path_rewards[level] = rewards
            if ended is not None and path_ended is None:
                path_ended = torch.zeros(depth, batch, rollouts, dtype=torch.bool, device=self.device)
            if ended is not None:
                path_ended[level] = ended
        path_codes[depth] = state_codes(states)
        slots = self._insert(path_codes.permute(1, 0, 2).reshape(batch, -1))
        slots = slots.reshape(batch, depth + 1, rollouts).permute(1, 0, 2)
        self._backward(slots, path_actions, path_rewards, path_ended)

    def _select(self, codes: Tensor, bonus_scale: float) -> Tensor:
        """UCB1 actions [B, R] for the states with codes [B, R]."""
        slots = self.table.lookup(codes)
        known = slots >= 0
        index = slots.clamp_min(0)
        action_index = index[..., None].expand(*index.shape, self.num_actions)
        # A state not yet in the table (reached earlier in this wave) has its initial Q already
        # and no visits.
        q = torch.where(known[..., None], self.q_values.gather(1, action_index),
                        self._initial_q(self._salt[:, None], codes))
        state_visits = torch.where(known, self.state_visits.gather(1, index), 0.0)
        action_visits = torch.where(known[..., None], self.action_visits.gather(1, action_index), 0.0)
        bonus = self.config.exploration_constant * bonus_scale * torch.sqrt(
            torch.log(state_visits.clamp_min(1.0))[..., None] / action_visits.clamp_min(1e-9)
        )
        untried = action_visits == 0
        # Untried actions first, in the order of their Q (its random start breaks the ties), then
        # the tried ones by UCB: an untried action's key is its Q lifted above the best tried
        # UCB, in float64 so that the lift keeps Q's digits (in float32, 1e30 + Q is 1e30).
        value = torch.where(untried, q, q + bonus).double()
        best_tried = torch.where(untried, -math.inf, value).amax(dim=-1, keepdim=True).clamp_min(0.0)
        order = torch.argsort(torch.where(untried, best_tried + 1.0 + value, value), dim=-1, descending=True)
        # Rollouts of the wave that share a state take its 1st, 2nd, ... action in that order, so
        # one wave spreads over the actions.
        rank = _rank_among_equal(codes) % self.num_actions
        return order.gather(2, rank[..., None]).squeeze(2)

    def _backward(self, slots: Tensor, actions: Tensor, rewards: Tensor, ended: Tensor | None = None) -> None:
        """Back up lambda-returns along the wave's paths: slots [H+1, B, R], actions/rewards [H, B, R],
        ended [H, B, R] bool (None: no rollout's episode ended)."""
        config = self.config
        depth, batch, rollouts = actions.shape
        capacity, num_actions = self.table.capacity, self.num_actions
        value_below = self._gather_q(slots[depth]).amax(dim=2)  # [B, R]
        trial = torch.arange(batch, device=self.device)[:, None].expand(batch, rollouts)
        # live[level]: the rollout's episode had not ended before the level's step.
        live = None if ended is None else ~(ended.cumsum(dim=0) - ended.long()).bool()
        for level in reversed(range(depth)):
            if ended is not None:  # nothing follows the end of an episode
                value_below = torch.where(ended[level], torch.zeros_like(value_below), value_below)
            target = rewards[level] + config.discount * value_below
            slot, action = slots[level], actions[level]
            known = slot >= 0 if live is None else (slot >= 0) & live[level]
            # Group the rollouts that update the same (trial, state, action) at this level.
            flat = ((trial * capacity + slot.clamp_min(0)) * num_actions + action)[known]
            groups, member = torch.unique(flat, return_inverse=True)
            count = torch.zeros(groups.shape[0], device=self.device).index_add_(
                0, member, torch.ones_like(member, dtype=torch.float32)
            )
            mean_target = torch.zeros_like(count).index_add_(0, member, target[known]) / count
            q_flat, visits_flat = self.q_values.view(-1), self.action_visits.view(-1)
            rate = config.learning_rate_offset / (visits_flat.index_select(0, groups) + config.learning_rate_offset)
            # c updates with the same target at rate alpha move Q by 1 - (1 - alpha)^c of the gap.
            step = 1.0 - (1.0 - rate) ** count
            q_flat.index_add_(0, groups, step * (mean_target - q_flat.index_select(0, groups)))  # groups are distinct
            visits_flat.index_add_(0, groups, count)
            self.state_visits.view(-1).index_add_(0, groups // num_actions, count)
            updated_max = self._gather_q(slot).amax(dim=2)
            value_below = torch.where(
                known,
                config.lambda_return * target + (1.0 - config.lambda_return) * updated_max,
                target,
            )

    # ---- table helpers ----------------------------------------------------------------------

    def _insert(self, codes: Tensor) -> Tensor:
        """Insert codes [B, Q]; new states get their initial Q and zero counts. Returns slots [B, Q]."""
        slots, added = self.table.insert(codes)
        trials = torch.arange(self.num_trials, device=self.device)[:, None].expand_as(slots)[added]
        new_slots = slots[added]
        self.q_values[trials, new_slots] = self._initial_q(self._salt.index_select(0, trials), codes[added])
        self.state_visits[trials, new_slots] = 0.0
        self.action_visits[trials, new_slots] = 0.0
        return slots

    def _initial_q(self, salt: Tensor, codes: Tensor) -> Tensor:
        """The initial Q [..., A] of the states with codes [...] in the trials whose salts are
        `salt` (broadcast with codes): uniform in [0, spread), a hash of (salt ^ state, action)."""
        actions = torch.arange(self.num_actions, device=self.device)
        uniforms = uniform(salt[..., None] ^ codes[..., None], actions)
        return (uniforms * self.config.initial_value_spread).to(self.q_values.dtype)

    def _gather_q(self, slots: Tensor) -> Tensor:
        """Q [B, S, A] at slots [B, S]; zeros where the slot is -1."""
        index = slots.clamp_min(0)[..., None].expand(*slots.shape, self.num_actions)
        return torch.where((slots >= 0)[..., None], self.q_values.gather(1, index), 0.0)


def _rank_among_equal(codes: Tensor) -> Tensor:
    """For codes [B, R], how many earlier entries of each row hold the same code, [B, R]: a stable
    sort puts equal codes together in their order, and an entry's rank is its distance to the
    start of its run (O(R log R), where comparing every pair is O(R^2) and dominates wide waves)."""
    batch, width = codes.shape
    ordered, order = torch.sort(codes, dim=1, stable=True)
    position = torch.arange(width, device=codes.device).expand(batch, width)
    starts_run = torch.ones_like(ordered, dtype=torch.bool)
    starts_run[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    run_start = torch.where(starts_run, position, 0).cummax(dim=1).values
    return torch.empty_like(order).scatter_(1, order, position - run_start)
