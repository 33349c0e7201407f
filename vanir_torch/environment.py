"""What an agent needs to know about an environment, and batched access to any gymnasium env.

Agents and the experiment loop talk to a *batched environment*: an object with
`initial_states(B, generator) -> [B, F]`, `step(states [B, F], actions [B], generator) ->
(next_states [B, F], rewards [B])`, `terminated(next_states) -> [B] bool or None` and
`continue_from(next_states) -> [B, F]`. `step` returns the true next states, the ones an agent
learns from; `terminated` says which of those steps ended their episode by termination (a goal,
a hole: the terminal model learns it), not by a time limit (None: the env never ends);
`continue_from` gives the states the next step starts from: the same, except where an episode
ended (terminated or truncated), which starts afresh there (a reset is never a transition to
learn). `envs.lightworld.LightWorld` is one natively (tensor dynamics, no episodes);
`GymBatchEnv` makes one of any gymnasium env with a `Discrete` action space and a flat `Box` or
`MultiDiscrete` observation space, by running B copies of it side by side.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import numpy as np
import torch
from torch import Tensor

from vanir_torch.model.base import round_to_grid


@dataclass(frozen=True)
class EnvSpec:
    """The shape of a factored domain: its features, their ranges, and its actions."""

    num_features: int
    """F, the number of state features."""
    num_actions: int
    """A, the number of discrete actions."""
    feature_low: Tensor
    """[F] the smallest value of each feature."""
    feature_high: Tensor
    """[F] the largest value of each feature."""

    @classmethod
    def of(cls, env) -> "EnvSpec":
        """The spec of a batched environment (LightWorld, GymBatchEnv)."""
        return cls(env.num_features, env.num_actions, env.feature_low, env.feature_high)

    @classmethod
    def from_spaces(cls, observation_space: gymnasium.Space, action_space: gymnasium.Space) -> "EnvSpec":
        """Read the spec off gymnasium spaces; anything but Discrete actions and a flat Box or
        MultiDiscrete observation raises ValueError."""
        if not isinstance(action_space, gymnasium.spaces.Discrete):
            raise ValueError(f"the action space must be gymnasium.spaces.Discrete, got {action_space}")
        if isinstance(observation_space, gymnasium.spaces.Box) and len(observation_space.shape) == 1:
            low = np.asarray(observation_space.low, dtype=np.float64)
            high = np.asarray(observation_space.high, dtype=np.float64)
            if not (np.isfinite(low).all() and np.isfinite(high).all()):
                raise ValueError(f"the Box observation space needs finite bounds, got low={low}, high={high}")
        elif isinstance(observation_space, gymnasium.spaces.MultiDiscrete) and len(observation_space.shape) == 1:
            low = np.zeros(observation_space.shape, dtype=np.float64)
            high = np.asarray(observation_space.nvec, dtype=np.float64) - 1
        else:
            raise ValueError(
                f"the observation space must be a flat Box or MultiDiscrete, got {observation_space}"
            )
        to_tensor = lambda values: round_to_grid(torch.tensor(values, dtype=torch.float32))  # noqa: E731
        return cls(int(low.shape[0]), int(action_space.n), to_tensor(low), to_tensor(high))


class GymBatchEnv:
    """B copies of a gymnasium env behind the batched interface (states as float32 tensors).

    Trial b's env is reset with seed + b the first time `initial_states` is called, without a seed
    after that. Gymnasium envs hold their own state, so `step` checks that it is handed the states it
    handed out last (by `initial_states` or `continue_from`): the batched interface is for
    simulation from arbitrary states only with tensor dynamics such as LightWorld's. `step`
    returns the observation an episode ended on (terminated or truncated) as its next state, and
    `continue_from` resets the envs whose episode ended.
    """

    def __init__(self, env, num_trials: int, seed: int, device: torch.device | str = "cpu", **make_kwargs):
        """env: a registered id (made num_trials times with make_kwargs), a callable that makes one
        env (called num_trials times), or the num_trials env instances themselves (wrapped or not;
        one instance where num_trials is 1)."""
        self.envs = _make_envs(env, num_trials, make_kwargs)
        first = self.envs[0]
        if any((one.observation_space, one.action_space) != (first.observation_space, first.action_space)
               for one in self.envs):
            raise ValueError("the envs of the trials must have the same observation and action spaces")
        spec = EnvSpec.from_spaces(first.observation_space, first.action_space)
        self.num_features, self.num_actions = spec.num_features, spec.num_actions
        self.feature_low, self.feature_high = spec.feature_low.to(device), spec.feature_high.to(device)
        self.seed = seed
        self.device = torch.device(device)
        self._current: Tensor | None = None
        self._seeded = False
        self._ended = torch.zeros(num_trials, dtype=torch.bool)
        self._terminated = torch.zeros(num_trials, dtype=torch.bool)

    def _to_tensor(self, observations: list) -> Tensor:
        stacked = torch.tensor(np.stack([np.asarray(o, dtype=np.float32) for o in observations]), device=self.device)
        return round_to_grid(stacked)

    def initial_states(self, batch_size: int, generator: torch.Generator | None = None) -> Tensor:
        if batch_size != len(self.envs):
            raise ValueError(f"GymBatchEnv holds {len(self.envs)} envs, asked for {batch_size} initial states")
        # Seeded on the first reset only, as gymnasium intends: a later phase's reset goes on with
        # each env's own random stream instead of replaying the first phase's.
        seeds = [None if self._seeded else self.seed + index for index in range(len(self.envs))]
        observations = [env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds, strict=True)]
        self._seeded = True
        self._current = self._to_tensor(observations)
        self._ended = torch.zeros_like(self._ended)
        self._terminated = torch.zeros_like(self._terminated)
        return self._current

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        if self._ended.any():
            raise ValueError(f"episodes of trials {self._ended.nonzero().squeeze(1).tolist()} ended on the last step: "
                             "go on from continue_from(next_states)")
        if self._current is None or not torch.equal(states, self._current):
            raise ValueError("GymBatchEnv.step must be given the states it handed out last")
        observations, rewards, ended, terminal = [], [], [], []
        for env, action in zip(self.envs, actions.tolist(), strict=True):
            observation, reward, terminated, truncated, _ = env.step(int(action))
            observations.append(observation)
            rewards.append(float(reward))
            ended.append(terminated or truncated)
            terminal.append(bool(terminated))
        self._ended, self._terminated = torch.tensor(ended), torch.tensor(terminal)
        self._current = self._to_tensor(observations)
        return self._current, torch.tensor(rewards, device=self.device)

    def terminated(self, next_states: Tensor) -> Tensor:
        """[B] bool: which envs' last step, the one that gave next_states, terminated its episode
        (a truncation by a time limit does not count)."""
        if self._current is None or not torch.equal(next_states, self._current):
            raise ValueError("GymBatchEnv.terminated must be given the next states of the last step")
        return self._terminated.to(self.device)

    def continue_from(self, next_states: Tensor) -> Tensor:
        """The states the next step starts from: next_states [B, F] (the last step's), with every env
        whose episode ended reset."""
        if self._current is None or not torch.equal(next_states, self._current):
            raise ValueError("GymBatchEnv.continue_from must be given the next states of the last step")
        if self._ended.any():
            observations = [
                env.reset()[0] if ended else state
                for env, ended, state in zip(self.envs, self._ended.tolist(), next_states.cpu().numpy(), strict=True)
            ]
            self._current = self._to_tensor(observations)
            self._ended = torch.zeros_like(self._ended)
            self._terminated = torch.zeros_like(self._terminated)
        return self._current


def _make_envs(env, num_trials: int, make_kwargs: dict) -> list[gymnasium.Env]:
    if isinstance(env, (str, gymnasium.envs.registration.EnvSpec)):
        return [gymnasium.make(env, **make_kwargs) for _ in range(num_trials)]
    if make_kwargs:
        raise ValueError(f"make_kwargs {sorted(make_kwargs)} apply only to an env id, not to {type(env).__name__}")
    if isinstance(env, gymnasium.Env):
        env = [env]
    if isinstance(env, (list, tuple)):
        if len(env) != num_trials or not all(isinstance(one, gymnasium.Env) for one in env):
            raise ValueError(f"give {num_trials} gymnasium.Env instances, one per trial, got "
                             f"{[type(one).__name__ for one in env]}")
        if len({id(one) for one in env}) != len(env):
            raise ValueError("each trial needs its own env instance; the same one appears twice")
        return list(env)
    if callable(env):
        envs = [env() for _ in range(num_trials)]
        if not all(isinstance(one, gymnasium.Env) for one in envs):
            raise ValueError(f"the env factory must return gymnasium.Env instances, got {type(envs[0]).__name__}")
        if len({id(one) for one in envs}) != len(envs):
            raise ValueError("the env factory returned the same instance twice; each trial needs its own env")
        return envs
    raise ValueError(f"env must be a gymnasium id, an env factory or gymnasium.Env instances, got {type(env).__name__}")
