"""Figure 4's task planned on exact models: the oracle rows of the task ablation (docs/reproduction.md).

    python benchmarks/task_oracles.py                                  # B=10, 1000 task steps, 32 x 20
    python benchmarks/task_oracles.py --trials 30 --models joint conditionals_position_first
    python benchmarks/task_oracles.py --models conditionals_corrupted --corrupt 0.02 0.05 0.2

Each row plans Light World's task (a reward of 1 per room change) from the start distribution on
one exact model, with the project's UCT planner at the figures' budget:
- joint: the world's exact next-state distribution (`EnumeratedSimulator`), planned by the bare
  planner: the ceiling of every row;
- marginals: the exact per-feature marginals, a next state sampled feature by feature as the
  paper's independent forests sample it (`ExactMarginalModel`);
- conditionals_*: each feature's exact conditional given the changes of the features before it,
  chained as the dependent forests chain them (`ExactConditionalModel`), in the state order (the
  authors') or with the position first. The chain rule makes them the joint again;
- conditionals_corrupted: the state-order conditionals, but each imagined next state has, with
  probability `--corrupt`, one light sensor moved one step (0.05) up or down: a perfect model
  whose rollouts leave the real states now and then, as a learned model's do (a tree-chain
  model of TEXPLORE-VANIR (1, 3) samples a state that does not exist for 18% of moves).
The three model rows plan through the same agent a learned model is planned with
(`planning_agent`, model frozen). Same seeds in every row. Prints mean and 95% interval of the
task reward, the trials with any reward, and the wall time.
"""

from __future__ import annotations

import argparse
import time

import torch

from envs.lightworld import LightWorld
from vanir_torch.agents.texplore_vanir import planning_agent
from vanir_torch.environment import EnvSpec
from vanir_torch.evaluation import ExactConditionalModel, ExactMarginalModel
from vanir_torch.experiment import run_phase
from vanir_torch.model.base import round_to_grid
from vanir_torch.oracle_simulators import EnumeratedSimulator
from vanir_torch.planner import PlannerConfig, UCTPlanner
from vanir_torch.results import mean_interval

POSITION_FIRST = (0, 1, 4, 2, 3) + tuple(range(5, 17))  # ns, ew, room, then the state order
MODELS = ("joint", "marginals", "conditionals_state_order", "conditionals_position_first", "conditionals_corrupted")
SENSORS = range(5, 17)  # key_n .. door_s
SENSOR_STEP = 0.05  # one step of distance in the paper preset


class CorruptedSensors:
    """A simulator's step whose sampled next states have, with probability `rate` each, one light
    sensor (chosen uniformly) moved one step up or down, clamped to [0, 1]."""

    def __init__(self, step, rate: float) -> None:
        self.inner_step, self.rate = step, rate

    def __call__(self, states, actions, generator):
        next_states, rewards, ended = self.inner_step(states, actions, generator)
        shape = next_states.shape[:-1]
        hit = torch.rand(shape, generator=generator) < self.rate
        feature = torch.randint(SENSORS.start, SENSORS.stop, shape, generator=generator)
        sign = torch.randint(0, 2, shape, generator=generator) * 2 - 1
        delta = torch.zeros_like(next_states).scatter_(-1, feature[..., None], (SENSOR_STEP * sign)[..., None].float())
        corrupted = round_to_grid((next_states + delta).clamp(0.0, 1.0))
        return torch.where(hit[..., None], corrupted, next_states), rewards, ended


class _BarePlanner:
    """The planner on the exact joint, as an agent of `run_phase` (it learns nothing)."""

    def __init__(self, planner: UCTPlanner, simulator: EnumeratedSimulator) -> None:
        self.planner, self.simulator = planner, simulator

    def act(self, states, generator):
        return self.planner.act(self.simulator, states, generator)

    def observe(self, states, actions, next_states, rewards, terminated=None) -> None:
        pass


def print_header(first: str) -> None:
    print(f"{first:<28} {'task reward':>15} {'trials with reward':>19} {'seconds':>8}")


def print_row(label: str, total, seconds: float) -> None:
    """One row of a task table: the per-trial task rewards total [B] as mean, 95% interval and
    the trials with any reward."""
    interval = mean_interval(total)
    print(f"{label:<28} {interval['mean']:>7.2f} ± {interval['ci95']:<5.2f} {int((total > 0).sum()):>12d} / "
          f"{total.numel():<4d} {seconds:>8.0f}")


def task_row(label: str, agent, world: LightWorld, trials: int, steps: int, seed: int, started: float) -> None:
    """Run the task for `steps` steps from the start distribution (seeded with `seed`) and print
    its row; `started`: when the row's work began (its model load or agent build included)."""
    generator = torch.Generator().manual_seed(seed)
    states = world.initial_states(trials, generator)
    total = run_phase(agent, world, states, steps, generator, label).sum(dim=0)
    print_row(label, total, time.perf_counter() - started)


def make_performer(name: str, world: LightWorld, trials: int, planner: PlannerConfig, corrupt: float = 0.0):
    if name == "joint":
        return _BarePlanner(
            UCTPlanner(planner, trials, world.num_actions), EnumeratedSimulator(world, world.task_reward)
        )
    if name == "marginals":
        model = ExactMarginalModel(world, trials)
    else:
        order = POSITION_FIRST if name == "conditionals_position_first" else ()
        model = ExactConditionalModel(world, trials, feature_order=order)
    agent = planning_agent(model, EnvSpec.of(world), planner).task_agent(
        world.task_reward, learn=False, planner=planner
    )
    if name == "conditionals_corrupted":
        agent.simulator.step = CorruptedSensors(agent.simulator.step, corrupt)  # the planner's model step only
    return agent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--simulations", type=int, default=32)
    parser.add_argument("--depth", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--models", nargs="+", default=list(MODELS[:4]), choices=MODELS)
    parser.add_argument("--corrupt", nargs="+", type=float, default=[0.05],
                        help="the rates of conditionals_corrupted (one row each)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    world = LightWorld("paper")
    planner = PlannerConfig(num_simulations=args.simulations, parallel_rollouts=args.simulations, max_depth=args.depth)
    print(f"Light World (paper): the task on exact models, B={args.trials}, {args.steps} steps from the start, "
          f"planner {args.simulations} x depth {args.depth}, seed {args.seed}")
    print_header("model")
    rows = [
        (name, rate) for name in args.models for rate in (args.corrupt if name == "conditionals_corrupted" else [0.0])
    ]
    for name, rate in rows:
        started = time.perf_counter()
        performer = make_performer(name, world, args.trials, planner, rate)
        label = f"{name} {rate:g}" if name == "conditionals_corrupted" else name
        task_row(label, performer, world, args.trials, args.steps, args.seed, started)


if __name__ == "__main__":
    main()
