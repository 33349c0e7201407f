"""The task on a toy-text env's exact model: what the planner earns when its model is perfect.

    python benchmarks/toy_text_task.py                              # Taxi, 10 trials, 1000 steps, 32 x 20
    python benchmarks/toy_text_task.py --env vanir/FactoredFrozenLake-v0 --steps 500

The reference row beside `python -m vanir_torch.train taxi`'s learned models: the same UCT planner
(`--rollouts` x `--depth`, the task's reward range as its bonus scale) plans for the env's own
reward on `ExactMarginalModel` of its table (the exact next-state marginals and terminal
probability; Taxi is deterministic, so the marginals are its joint), acting in `--trials`
gymnasium envs from the env's initial states. Prints the task reward (mean and 95% Student-t
interval), the deliveries / successes (steps that paid the env's largest reward), the steps that
paid its smallest, and the optimum (value iteration on the table).
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import torch

import envs
from envs.toy_text import ToyTextWorld
from vanir_torch.agents.texplore_vanir import planning_agent
from vanir_torch.environment import EnvSpec, GymBatchEnv
from vanir_torch.evaluation import ExactMarginalModel
from vanir_torch.experiment import run_phase
from vanir_torch.planner import PlannerConfig
from vanir_torch.report import format_interval


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default=envs.FACTORED_TAXI_ID)
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--rollouts", type=int, default=32)
    parser.add_argument("--depth", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    world = ToyTextWorld(gymnasium.make(args.env))
    env = GymBatchEnv(args.env, args.trials, args.seed)
    planner = PlannerConfig(num_simulations=args.rollouts, parallel_rollouts=args.rollouts, max_depth=args.depth)
    agent = planning_agent(ExactMarginalModel(world, args.trials), EnvSpec.of(env), planner)
    performer = agent.task_agent(world.task_reward, learn=False, planner=planner, reward_range=world.reward_range)
    generator = torch.Generator().manual_seed(args.seed)
    started = time.perf_counter()
    with torch.inference_mode():
        rewards = run_phase(performer, env, env.initial_states(args.trials, generator), args.steps, generator,
                            "exact model")
    seconds = time.perf_counter() - started
    best, worst = rewards.max(), rewards.min()
    print(f"| model | task reward in {args.steps} steps | steps paying {best:g} | steps paying {worst:g} | optimum |")
    print("|---|---|---|---|---|")
    print(f"| exact ({args.rollouts} x {args.depth}) | {format_interval(rewards.sum(dim=0), 1)} "
          f"| {(rewards == best).sum(dim=0).double().mean():.1f} | {(rewards == worst).sum(dim=0).double().mean():.1f} "
          f"| {world.optimal_reward(args.steps):.2f} |")
    print(f"({args.trials} trials, seed {args.seed}, {seconds:.0f} s)")


if __name__ == "__main__":
    main()
