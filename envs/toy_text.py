"""Gymnasium's toy-text envs in factored form, and their exact transition tables as a world.

Taxi, FrozenLake and CliffWalking number their states 0..S-1 (`Discrete(S)`), which a forest
model cannot generalise over: state 328 and state 329 share nothing it could split on. A
*factored* observation names what the number encodes, one feature per variable:

- `vanir/FactoredTaxi-v0` (`Taxi-v4`): MultiDiscrete([5, 5, 5, 4]), the taxi's row and column,
  the passenger's location (4: in the taxi) and the destination;
- `vanir/FactoredFrozenLake-v0` (`FrozenLake-v1`): MultiDiscrete([rows, columns]), the agent's cell;
- `vanir/FactoredCliffWalking-v0` (`CliffWalking-v1`): MultiDiscrete([4, 12]), the agent's cell.

Each accepts the wrapped env's own keyword arguments (`map_name`, `is_slippery`, `is_rainy`, ...)
and keeps its time limit. `ToyTextWorld(env)` reads the wrapped env's transition table `P` and
gives the exact interface `vanir_torch.evaluation` scores models with (`transition_distribution`,
`reachable_states`, `sample_valid_states`), so a model learned on one of these envs gets the paper's
accuracy metric (1 - TV against the true distributions), not only the held-out one. The table
describes the env's dynamics only where they are a function of the state: Taxi's
`fickle_passenger` option changes the passenger's destination outside it, and is refused.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium.envs.toy_text import CliffWalkingEnv, FrozenLakeEnv, TaxiEnv
from torch import Tensor


class FactoredToyText(gymnasium.ObservationWrapper):
    """A toy-text env whose state number is observed as its factors (`features_of`)."""

    def __init__(self, env: gymnasium.Env, sizes: list[int]) -> None:
        super().__init__(env)
        self.observation_space = gymnasium.spaces.MultiDiscrete(sizes)

    def features_of(self, index: int) -> tuple[int, ...]:
        """The factored observation of the wrapped env's state number `index`."""
        raise NotImplementedError

    def observation(self, observation) -> np.ndarray:
        return np.array(self.features_of(int(observation)), dtype=np.int64)


class TaxiFeatures(FactoredToyText):
    """Taxi's state as (taxi row, taxi column, passenger location, destination), as `TaxiEnv.decode`."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env, [5, 5, 5, 4])

    def features_of(self, index: int) -> tuple[int, ...]:
        return tuple(int(value) for value in self.env.unwrapped.decode(index))


class GridFeatures(FactoredToyText):
    """A grid world's state number row * columns + column as (row, column)."""

    def __init__(self, env: gymnasium.Env, rows: int, columns: int) -> None:
        super().__init__(env, [rows, columns])
        self.columns = columns

    def features_of(self, index: int) -> tuple[int, ...]:
        return divmod(index, self.columns)


def factored_taxi(**kwargs) -> TaxiFeatures:
    """Taxi-v4 (its keyword arguments) with the factored observation."""
    if kwargs.get("fickle_passenger"):
        raise ValueError("fickle_passenger=True changes the destination outside Taxi's transition table; "
                         "the factored Taxi supports fickle_passenger=False only")
    return TaxiFeatures(TaxiEnv(**kwargs))


def factored_frozen_lake(**kwargs) -> GridFeatures:
    """FrozenLake-v1 (its keyword arguments: map_name, desc, is_slippery, ...) as (row, column)."""
    env = FrozenLakeEnv(**kwargs)
    return GridFeatures(env, env.nrow, env.ncol)


def factored_cliff_walking(**kwargs) -> GridFeatures:
    """CliffWalking-v1 (its keyword arguments) as (row, column)."""
    env = CliffWalkingEnv(**kwargs)
    rows, columns = env.shape
    return GridFeatures(env, rows, columns)


class ToyTextWorld:
    """The exact dynamics of a factored toy-text env, from its transition table `P`.

    env: a `FactoredToyText` wrapper, or an env made from one (`gymnasium.make` of the ids above
    adds gymnasium's own wrappers outside it). States are float32 feature rows [..., F] as the
    wrapper observes them. The *valid* states are those an episode can be in before it ends: the
    closure of the initial state distribution under the transitions that do not end the episode;
    a transition that ends it (FrozenLake's hole or goal, Taxi's drop-off) has its observation as
    an outcome but is never a state to act from (the env resets instead).
    """

    @staticmethod
    def has_table(env: gymnasium.Env) -> bool:
        """Whether `env` is one this class can read: a FactoredToyText wrapper over an env with `P`."""
        try:
            env.get_wrapper_attr("features_of")
        except AttributeError:
            return False
        return isinstance(getattr(env.unwrapped, "P", None), dict)

    episodic = True
    """its episodes end (`terminal_probability`)."""

    def __init__(self, env: gymnasium.Env, device: torch.device | str = "cpu") -> None:
        try:  # FactoredToyText's, wherever it sits among the env's wrappers
            features_of = env.get_wrapper_attr("features_of")
        except AttributeError:
            raise ValueError(f"ToyTextWorld needs an env with a FactoredToyText wrapper (e.g. "
                             f"gymnasium.make('vanir/FactoredTaxi-v0')), got {env}") from None
        unwrapped = env.unwrapped
        self.device = torch.device(device)
        table = unwrapped.P
        num_states, self.num_actions = len(table), int(unwrapped.action_space.n)
        sizes = [int(size) for size in env.observation_space.nvec]  # the wrappers above pass it on
        self.num_features = len(sizes)
        self.feature_low = torch.zeros(self.num_features, device=self.device)
        self.feature_high = torch.tensor(sizes, dtype=torch.float32, device=self.device) - 1
        # Every state number's features, and a number per feature row (mixed radix) to find it again.
        self._radix = torch.tensor(np.cumprod([1] + sizes[:-1]), dtype=torch.int64, device=self.device)
        features = torch.tensor([features_of(index) for index in range(num_states)], dtype=torch.float32)
        self._features = features.to(self.device)
        self._index_of_code = torch.full((int(np.prod(sizes)),), -1, dtype=torch.int64, device=self.device)
        self._index_of_code[self._codes(self._features)] = torch.arange(num_states, device=self.device)
        outcomes, probs, ends, rewards = self._outcome_table(table, num_states)
        self._outcomes, self._probs = outcomes.to(self.device), probs.to(self.device)  # [S, A, K]
        self._rewards, self._ends = rewards.to(self.device), ends.to(self.device)  # [S, A, K]
        self._initial = torch.as_tensor(unwrapped.initial_state_distrib, dtype=torch.float64, device=self.device)
        self._mean_rewards = (probs * rewards).sum(dim=-1).to(self.device)  # [S, A]
        self._valid_index = self._closure(np.flatnonzero(unwrapped.initial_state_distrib), outcomes, probs, ends)
        self._valid = torch.zeros(num_states, dtype=torch.bool, device=self.device)
        self._valid[self._valid_index] = True

    def _outcome_table(self, table: dict, num_states: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Each (state, action)'s distinct next states [S, A, K] (padded with the first), their
        probabilities [S, A, K] (0 in padding), whether they end the episode [S, A, K] and their
        rewards [S, A, K] (the mean over the ways of reaching them). The table is read once, here:
        P lists a next state once per way of reaching it."""
        merged = [[{} for _ in range(self.num_actions)] for _ in range(num_states)]
        for state in range(num_states):  # construction only: S * A entries of a Python dict
            for action in range(self.num_actions):
                for probability, next_state, reward, terminated in table[state][action]:
                    previous, ended, weighted = merged[state][action].get(int(next_state), (0.0, False, 0.0))
                    merged[state][action][int(next_state)] = (previous + probability, ended or bool(terminated),
                                                              weighted + probability * float(reward))
        width = max(len(entry) for row in merged for entry in row)
        outcomes = torch.zeros(num_states, self.num_actions, width, dtype=torch.int64)
        probs = torch.zeros(num_states, self.num_actions, width, dtype=torch.float64)
        ends = torch.zeros(num_states, self.num_actions, width, dtype=torch.bool)
        rewards = torch.zeros(num_states, self.num_actions, width, dtype=torch.float64)
        for state in range(num_states):
            for action in range(self.num_actions):
                entry = merged[state][action]
                nexts = list(entry)
                outcomes[state, action] = nexts[0]
                outcomes[state, action, : len(nexts)] = torch.tensor(nexts)
                probs[state, action, : len(nexts)] = torch.tensor([entry[n][0] for n in nexts], dtype=torch.float64)
                ends[state, action, : len(nexts)] = torch.tensor([entry[n][1] for n in nexts])
                rewards[state, action, : len(nexts)] = torch.tensor(
                    [entry[n][2] / entry[n][0] if entry[n][0] > 0 else 0.0 for n in nexts], dtype=torch.float64)
        return outcomes, probs, ends, rewards

    @property
    def reward_range(self) -> float:
        """max - min of the rewards the table can give (Taxi: 20 - (-10) = 30)."""
        rewards = self._rewards[self._probs > 0]
        return float(rewards.max() - rewards.min())

    def terminal_probability(self, states: Tensor, actions: Tensor) -> Tensor:
        """P(the step ends the episode) [N] of valid states [N, F] and actions [N], from the table."""
        index = self.state_index(states)
        if not bool((index >= 0).all()):
            raise ValueError(f"not a state: {states[index < 0][0].tolist()}")
        actions = actions.to(self.device, torch.int64)
        return (self._probs[index, actions] * self._ends[index, actions]).sum(dim=-1).float()

    def optimal_reward(self, horizon: int) -> float:
        """The optimal expected reward over `horizon` steps from the initial distribution, an
        episode that terminates starting afresh from it: finite-horizon value iteration on the
        table. Time limits are not modelled (an upper bound where one binds; an optimal taxi's
        episodes take under 20 of its 200 steps)."""
        if horizon < 0:
            raise ValueError(f"horizon must be >= 0, got {horizon}")
        values = torch.zeros(self._outcomes.shape[0], dtype=torch.float64, device=self.device)
        for _ in range(horizon):  # a loop over the horizon, batched over every (state, action, outcome)
            restart = (self._initial * values).sum()
            after = torch.where(self._ends, restart, values[self._outcomes])  # [S, A, K]
            values = (self._probs * (self._rewards + after)).sum(dim=-1).amax(dim=-1)
        return float((self._initial * values).sum())

    def task_reward(self, states: Tensor, actions: Tensor, next_states: Tensor) -> Tensor:
        """float32 [...]: the env's reward for (state, action, next state) from its table, for the
        task and combined phases' planner. Where the table cannot lead from the state to that next
        state (a learned model's imagined outcome), the expected reward of (state, action); 0 for
        a row that is not a state at all."""
        if states.shape != next_states.shape or actions.shape != states.shape[:-1]:
            raise ValueError(f"need states [..., F], actions [...] and next_states [..., F], got "
                             f"{tuple(states.shape)}, {tuple(actions.shape)} and {tuple(next_states.shape)}")
        index, next_index = self.state_index(states), self.state_index(next_states)
        known = index >= 0
        index, actions = index.clamp_min(0), actions.to(self.device, torch.int64).clamp(0, self.num_actions - 1)
        outcomes, probs = self._outcomes[index, actions], self._probs[index, actions]  # [..., K]
        match = (outcomes == next_index.unsqueeze(-1)) & (probs > 0)
        matched = (self._rewards[index, actions] * match).sum(dim=-1)
        reward = torch.where(match.any(dim=-1), matched, self._mean_rewards[index, actions])
        return torch.where(known, reward, torch.zeros_like(reward)).float()

    def _closure(self, starts: np.ndarray, outcomes: Tensor, probs: Tensor, ends: Tensor) -> Tensor:
        """The state numbers reachable from `starts` without ending an episode, sorted."""
        reached = torch.zeros(outcomes.shape[0], dtype=torch.bool)
        reached[torch.as_tensor(starts)] = True
        while True:  # breadth-first, one layer per pass over every reached state at once
            continuing = (probs[reached] > 0) & ~ends[reached]  # [R, A, K]
            grown = reached.clone()
            grown[outcomes[reached][continuing]] = True
            if torch.equal(grown, reached):
                return reached.nonzero().squeeze(1).to(self.device)
            reached = grown

    def _codes(self, states: Tensor) -> Tensor:
        return (states.round().long().clamp_min(0) * self._radix).sum(dim=-1)

    def state_index(self, states: Tensor) -> Tensor:
        """int64 [...]: each state's number in the wrapped env, -1 for a row that is not a state."""
        if states.shape[-1] != self.num_features:
            raise ValueError(f"states must have {self.num_features} features, got shape {tuple(states.shape)}")
        on_grid = (states == states.round()) & (states >= self.feature_low) & (states <= self.feature_high)
        index = self._index_of_code[self._codes(states).clamp(0, self._index_of_code.numel() - 1)]
        return torch.where(on_grid.all(dim=-1), index, torch.full_like(index, -1))

    def is_valid(self, states: Tensor) -> Tensor:
        """bool [...]: the row is a state an episode can act from."""
        index = self.state_index(states)
        return (index >= 0) & self._valid[index.clamp_min(0)]

    def reachable_states(self) -> Tensor:
        """[M, F] every valid state, in the order of the wrapped env's numbers."""
        return self._features[self._valid_index]

    @property
    def num_reachable_states(self) -> int:
        return int(self._valid_index.numel())

    def sample_valid_states(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """[n, F] valid states drawn uniformly, with replacement."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        pick = torch.randint(0, self.num_reachable_states, (n,), generator=generator).to(self.device)
        return self.reachable_states()[pick]

    def transition_distribution(self, states: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The exact next-state distribution of valid states [N, F] and actions [N]: outcomes
        [N, K, F], probabilities [N, K] and mask [N, K] (False in padding, whose outcome repeats the
        first), as `envs.lightworld.LightWorld.transition_distribution`."""
        if states.dim() != 2 or actions.shape != states.shape[:1]:
            raise ValueError(f"need states [N, {self.num_features}] and actions [N], got "
                             f"{tuple(states.shape)} and {tuple(actions.shape)}")
        valid = self.is_valid(states)
        if not bool(valid.all()):
            raise ValueError(f"not a valid state: {states[~valid][0].tolist()}")
        actions = actions.to(self.device, torch.int64)
        if bool(((actions < 0) | (actions >= self.num_actions)).any()):
            raise ValueError(f"actions must be in [0, {self.num_actions}), got {actions.min()}..{actions.max()}")
        index = self.state_index(states)
        outcomes = self._outcomes[index, actions]  # [N, K]
        probs = self._probs[index, actions]
        return self._features[outcomes], probs.float(), probs > 0

