"""The env of an experiment config, as the experiment uses it: where the trials act, how models
are scored, which reward the task and combined phases plan for.

`env` is Light World (`vanir/LightWorld-v0`, the paper's domain) or any registered gymnasium id
with `Discrete` actions and a flat `Box` or `MultiDiscrete` observation space, made with
`env_kwargs` and wrapped by `wrapper` ("module:callable", called on the made env). The three
kinds differ in what is known about the env beyond its steps:

- **Light World**: the trials act in `LightWorld` (tensor dynamics); accuracy is exact (1 - TV
  against the true distributions); the task reward is 1 per room change; references: the task's
  optimum and the exact marginals' accuracy.
- **a factored toy-text env** (`envs.toy_text`): B gymnasium envs; exact accuracy from the env's
  table `P`; the table's rewards; the optimum (value iteration on the table, episodes restarting)
  and the exact marginals' accuracy.
- **any other env**: B gymnasium envs; held-out accuracy (the probability of what the env did, on
  a fixed set of its own transitions); no reward function, so the task and combined phases plan
  for a learned reward (`model.reward_model`) or do not run; no references.

Only Light World has the paper's own measures besides (presses by category, the cell maps, the
recording's rooms): `light_world` is None for the others.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium
from torch import Tensor

import envs  # noqa: F401  (registers the vanir/ ids)
from envs import LIGHT_WORLD_ID
from envs.lightworld import LightWorld
from envs.toy_text import ToyTextWorld
from vanir_torch.environment import EnvSpec, GymBatchEnv

TaskReward = Callable[[Tensor, Tensor, Tensor], Tensor]
"""reward(states [..., F], actions [...], next_states [..., F]) -> [...], as the planner calls it."""

HELD_OUT_SEED_OFFSET = 1_000_003
"""The held-out transitions are collected with seed + this, apart from the accuracy sample's seed."""


@dataclass(frozen=True)
class EnvSource:
    """How to make one env of a config: a gymnasium id, its keyword arguments, an optional wrapper."""

    env_id: str
    env_kwargs: tuple[tuple[str, object], ...] = ()
    wrapper: str = ""

    def make(self) -> gymnasium.Env:
        """One env (ValueError naming the id, the kwargs or the wrapper that does not work)."""
        if self.env_id not in gymnasium.registry:
            raise ValueError(f"unknown env id {self.env_id!r} (not registered with gymnasium; vanir's own: "
                             f"{', '.join(sorted(key for key in gymnasium.registry if key.startswith('vanir/')))})")
        try:
            env = gymnasium.make(self.env_id, **dict(self.env_kwargs))
        except TypeError as error:
            raise ValueError(f"env_kwargs {dict(self.env_kwargs)} do not fit {self.env_id!r}: {error}") from None
        if self.wrapper:
            wrap = load_callable(self.wrapper, "wrapper")
            try:
                env = wrap(env)
            except Exception as error:  # a user's callable: say which one failed, and how
                raise ValueError(f"wrapper {self.wrapper!r} failed on the made env: "
                                 f"{type(error).__name__}: {error}") from None
            if not isinstance(env, gymnasium.Env):
                raise ValueError(f"wrapper {self.wrapper!r} must return a gymnasium.Env, got {type(env).__name__}")
        return env

    def spec(self) -> EnvSpec:
        """The spec of the env's spaces (ValueError for spaces the agents cannot take)."""
        env = self.make()
        try:
            return EnvSpec.from_spaces(env.observation_space, env.action_space)
        finally:
            env.close()

    def has_table(self) -> bool:
        """Whether the env exposes its exact transition table (`envs.toy_text.ToyTextWorld`)."""
        env = self.make()
        try:
            return ToyTextWorld.has_table(env)
        finally:
            env.close()


def load_callable(reference: str, what: str) -> Callable:
    """The callable a "module:name" string names (ValueError naming it if there is none)."""
    module_name, _, name = reference.partition(":")
    if not module_name or not name:
        raise ValueError(f"{what} must be 'module:callable', got {reference!r}")
    try:
        target = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f"{what} {reference!r} cannot be imported: {error}") from None
    if not callable(target):
        raise ValueError(f"{what} {reference!r} is not callable")
    return target


@dataclass
class Domain:
    """Everything the experiment needs of its env (see the module docstring)."""

    spec: EnvSpec
    """the features, their ranges and the actions."""
    make_world: Callable[[int, int], object]
    """(trials, seed) -> the batched env (`vanir_torch.environment`) a batch of trials acts in."""
    probe: object
    """scores a model: `probe.accuracy(model) -> {"joint": [B], "per_feature": [B]}`."""
    exact_accuracy: bool
    """whether `probe` is the paper's exact 1 - TV (else the held-out probability of what happened)."""
    task_reward: TaskReward | None
    """the reward the task and combined phases plan for; None: the env has none to give."""
    task_reward_range: float = 1.0
    """max - min of task_reward's one-step values (the planner's exploration bonus follows it)."""
    optimal_reward: Callable[[int], float] | None = None
    """steps -> the optimal expected task reward over that many steps from the start (None: unknown)."""
    exact_world: object | None = None
    """the env's exact dynamics (`transition_distribution`, `reachable_states`, ...), if known."""
    light_world: LightWorld | None = None
    """Light World itself, for the paper's own measures; None for any other env."""


def make_domain(source: EnvSource, preset: str, evaluation_samples: int, seed: int, device: str = "cpu") -> Domain:
    """The domain of an env (the same for the same arguments: every random draw is from `seed`)."""
    if source.env_id == LIGHT_WORLD_ID:
        world = LightWorld(preset, device=device)
        from vanir_torch.evaluation import AccuracyProbe

        probe = AccuracyProbe(world, evaluation_samples, seed=seed)
        from envs.optimal import optimal_task_reward

        return Domain(EnvSpec.of(world), lambda trials, trial_seed: world, probe, True, world.task_reward, 1.0,
                      lambda steps: optimal_task_reward(world, steps), exact_world=world, light_world=world)

    def make_world(trials: int, trial_seed: int) -> GymBatchEnv:
        return GymBatchEnv(source.make, trials, trial_seed, device=device)

    one = source.make()
    spec = EnvSpec.from_spaces(one.observation_space, one.action_space)
    if ToyTextWorld.has_table(one):
        world = ToyTextWorld(one, device=device)
        one.close()
        from vanir_torch.evaluation import AccuracyProbe

        probe = AccuracyProbe(world, evaluation_samples, seed=seed)
        return Domain(spec, make_world, probe, True, world.task_reward, world.reward_range, world.optimal_reward,
                      exact_world=world)
    one.close()
    from vanir_torch.evaluation import HeldOutTransitions

    held_out = HeldOutTransitions.collect(make_world(1, seed + HELD_OUT_SEED_OFFSET), evaluation_samples,
                                          seed + HELD_OUT_SEED_OFFSET)
    return Domain(spec, make_world, held_out, False, None)

