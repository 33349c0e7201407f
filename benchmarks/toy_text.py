"""Curiosity on gymnasium's toy-text envs: how accurate a model each agent learns, reward-free.

    python benchmarks/toy_text.py                                   # Taxi, 10 trials, 1000 steps
    python benchmarks/toy_text.py --env vanir/FactoredFrozenLake-v0 --trials 5 --steps 300

Every agent explores the factored env (`envs.toy_text`) for `--steps` steps with no reward, its
trials side by side in one `GymBatchEnv`; then its model is scored with the paper's metric on
the env's exact table (`ToyTextWorld`: 1 - TV on 5000 uniform valid state-actions, per feature
and joint) and on 5000 held-out transitions of random play (the mean probability the model gives
what happened, joint). Prints one table: means over the trials with 95% Student-t intervals, the
distinct states each trial visited, and "no change" and the exact marginals as references.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import torch

import envs
from envs.toy_text import ToyTextWorld
from vanir_torch.agents.least_taken import LeastTakenAgent, LeastTakenConfig
from vanir_torch.agents.random_agent import RandomAgent, RandomAgentConfig
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.environment import EnvSpec, GymBatchEnv
from vanir_torch.evaluation import AccuracyProbe, ExactMarginalModel, HeldOutTransitions, NoChangeModel
from vanir_torch.experiment import run_phase
from vanir_torch.planner import PlannerConfig
from vanir_torch.report import distinct_states, format_interval

AGENTS = {
    "TEXPLORE-VANIR v=1, n=3": lambda spec, trials, seed, planner: TexploreVanirAgent(
        TexploreVanirConfig(planner=planner), spec, trials, seed),
    "least-taken": lambda spec, trials, seed, planner: LeastTakenAgent(LeastTakenConfig(), spec, trials, seed),
    "random": lambda spec, trials, seed, planner: RandomAgent(RandomAgentConfig(), spec, trials, seed),
    "random actions, tabular model": lambda spec, trials, seed, planner: RandomAgent(
        RandomAgentConfig(model_type="tabular"), spec, trials, seed),
}


@torch.inference_mode()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default=envs.FACTORED_TAXI_ID, choices=[envs.FACTORED_TAXI_ID,
                        envs.FACTORED_FROZEN_LAKE_ID, envs.FACTORED_CLIFF_WALKING_ID])
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rollouts", type=int, default=32, help="the planner's rollouts per step (and depth: --depth)")
    parser.add_argument("--depth", type=int, default=20)
    args = parser.parse_args()
    if args.trials < 2 or args.steps < 1:
        parser.error("--trials must be >= 2 (for an interval) and --steps >= 1")
    torch.set_num_threads(1)
    world = ToyTextWorld(gymnasium.make(args.env))
    probe = AccuracyProbe(world, num_samples=5000, seed=args.seed)
    held_out = HeldOutTransitions.collect(GymBatchEnv(args.env, 1, seed=args.seed + 10_000), 5000, seed=args.seed)
    planner = PlannerConfig(num_simulations=args.rollouts, parallel_rollouts=args.rollouts, max_depth=args.depth)
    print(f"{args.env}: {args.trials} trials, {args.steps} reward-free steps, planner {args.rollouts} x {args.depth}; "
          f"{world.num_reachable_states} valid states")
    print("| agent | accuracy per feature (1 - TV) | joint | held-out P(what happened) | distinct states | seconds |")
    print("|---|---|---|---|---|---|")
    for name, make in AGENTS.items():
        started = time.perf_counter()
        env = GymBatchEnv(args.env, num_trials=args.trials, seed=args.seed)
        agent = make(EnvSpec.of(env), args.trials, args.seed, planner)
        generator = torch.Generator().manual_seed(args.seed)
        visited = [env.initial_states(args.trials, generator)]
        keep = visited.append
        run_phase(agent, env, visited[0], args.steps, generator, name, show_progress=False, rewarded=False,
                  on_step=lambda step, states, actions, next_states, keep=keep: keep(next_states.clone()))
        exact, sampled = probe.accuracy(agent.model), held_out.accuracy(agent.model)
        distinct = distinct_states(torch.stack(visited)).double().mean()
        print(f"| {name} | {format_interval(exact['per_feature'], 3)} | {format_interval(exact['joint'], 3)} | "
              f"{format_interval(sampled['joint'], 3)} | {float(distinct):.0f} | {time.perf_counter() - started:.0f} |")
    for name, model in (("no change", NoChangeModel(1, world.num_features, world.num_actions)),
                        ("exact marginals", ExactMarginalModel(world))):
        exact, sampled = probe.accuracy(model), held_out.accuracy(model)
        print(f"| {name} | {float(exact['per_feature'][0]):.3f} | {float(exact['joint'][0]):.3f} | "
              f"{float(sampled['joint'][0]):.3f} | | |")


if __name__ == "__main__":
    main()
