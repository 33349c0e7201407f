"""How well each agent explores Light World: distinct states visited, rooms reached, and the
per-feature accuracy of its model, side by side (run by hand; prints a table).

    python benchmarks/exploration.py                          # B=5, 1000 steps
    python benchmarks/exploration.py --trials 3 --steps 300 --agents vanir_v1_n3 random
    python benchmarks/exploration.py --trials 10 --agents vanir_v1_n3 --dependent   # the chained model

This tracks the paper's claim that TEXPLORE-VANIR learns a more accurate model than a random
agent (Figure 3); docs/reproduction.md reports where we stand.
"""

from __future__ import annotations

import argparse
import time

import torch

from envs.lightworld import LightWorld
from vanir_torch.allocator import keep_freed_memory
from vanir_torch.environment import EnvSpec
from vanir_torch.evaluation import AccuracyProbe
from vanir_torch.experiment import AgentSpec, ExperimentConfig, make_agent
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig
from vanir_torch.state_table import state_codes

AGENTS = {
    "vanir_v1_n3": AgentSpec("vanir_v1_n3", variance_weight=1.0, novelty_weight=3.0),
    "vanir_v0_n1": AgentSpec("vanir_v0_n1", variance_weight=0.0, novelty_weight=1.0),
    "vanir_v1_n0": AgentSpec("vanir_v1_n0", variance_weight=1.0, novelty_weight=0.0),
    "random": AgentSpec("random", kind="random"),
    "least_taken": AgentSpec("least_taken", kind="least_taken"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--samples", type=int, default=2000, help="accuracy sample size")
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=list(AGENTS))
    parser.add_argument("--simulations", type=int, default=32)
    parser.add_argument("--depth", type=int, default=20)
    parser.add_argument("--dependent", action="store_true", help="the dependent (chained) forest model")
    args = parser.parse_args()
    keep_freed_memory()  # as a training unit runs (`runner.run_unit`)
    torch.set_num_threads(1)
    world = LightWorld("paper")
    probe = AccuracyProbe(world, args.samples, seed=0)
    planner = PlannerConfig(num_simulations=args.simulations, parallel_rollouts=args.simulations, max_depth=args.depth)
    model = FactoredModelConfig(dependent=args.dependent)
    print(f"Light World (paper), B={args.trials}, {args.steps} steps, planner {args.simulations} x depth {args.depth}, "
          f"{'dependent' if args.dependent else 'independent'} features")
    print(f"{'agent':<14} {'distinct states':>16} {'room changes':>13} {'accuracy/feature':>17} {'joint':>15} "
          f"{'seconds':>8}")
    for name in args.agents:
        spec = AGENTS[name]
        config = ExperimentConfig(agents=(spec,), num_trials=args.trials, planner=planner, model=model)
        agent = make_agent(spec, config, EnvSpec.of(world), trials=args.trials, seed=0)
        generator = torch.Generator().manual_seed(1)
        states = world.initial_states(args.trials, generator)
        visited = [states]
        started = time.perf_counter()
        for _ in range(args.steps):
            actions = agent.act(states, generator)
            next_states, rewards = world.step(states, actions, generator)
            agent.observe(states, actions, next_states, rewards)
            states = next_states
            visited.append(states)
        seconds = time.perf_counter() - started
        trajectory = torch.stack(visited, dim=1)  # [B, T + 1, F]
        distinct = sum(len(set(state_codes(trajectory[b]).tolist())) for b in range(args.trials)) / args.trials
        room_changes = (trajectory[:, 1:, 4] != trajectory[:, :-1, 4]).sum().item() / args.trials
        accuracy = probe.accuracy(agent.model)
        per_feature, joint = accuracy["per_feature"], accuracy["joint"]
        print(f"{name:<14} {distinct:>16.1f} {room_changes:>13.2f} "
              f"{per_feature.mean():>11.4f} ± {per_feature.std():.3f} "
              f"{joint.mean():>7.3f} ± {joint.std():.3f} {seconds:>8.0f}")


if __name__ == "__main__":
    main()
