"""How novel the planner's imagined states are, against the novelty the agent then finds (run by
hand; prints a table): the useful-model issue's check of whether independent sampling makes
imagined states novel by construction.

    python benchmarks/imagined_novelty.py                              # 5 trials, 300 steps, 32 x 20
    python benchmarks/imagined_novelty.py --trials 10 --steps 1000 --budget 8x8

For each model form, TEXPLORE-VANIR (1, 3) explores Light World; every state-action whose novelty
the planner asks for (the rollouts' imagined states, each distinct pair once per model version
when the prediction cache is on) is recorded with its novelty delta and whether the state exists
(`LightWorld.is_valid`). Beside it, the novelty of the actions the agent took at the states it
really reached.
"""

from __future__ import annotations

import argparse

import torch

from envs.lightworld import LightWorld
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.allocator import keep_freed_memory
from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig

MODELS = {
    "independent": FactoredModelConfig(),
    "dependent + tree chains": FactoredModelConfig(dependent=True, tree_chains=True),
}


def explore(model: FactoredModelConfig, trials: int, steps: int, simulations: int, depth: int, seed: int) -> dict:
    world = LightWorld("paper")
    planner = PlannerConfig(num_simulations=simulations, parallel_rollouts=simulations, max_depth=depth)
    agent = TexploreVanirAgent(TexploreVanirConfig(planner=planner, model=model), EnvSpec.of(world), trials, seed)
    imagined = {"novelty": [], "valid": []}
    novelty = agent.simulator.novelty

    def recorded(states, actions):
        delta = novelty(states, actions)
        imagined["novelty"].append(delta.reshape(-1))
        imagined["valid"].append(world.is_valid(states.reshape(-1, states.shape[-1])))
        return delta

    agent.simulator.novelty = recorded
    generator = torch.Generator().manual_seed(seed)
    states = world.initial_states(trials, generator)
    real = []
    for _ in range(steps):
        actions = agent.act(states, generator)
        real.append(agent.step_log()["novelty_reward"])
        next_states, rewards = world.step(states, actions, generator)
        agent.observe(states, actions, next_states, rewards)
        states = next_states
    delta, valid = torch.cat(imagined["novelty"]), torch.cat(imagined["valid"])
    return {
        "queries": delta.numel(),
        "valid share": valid.float().mean().item(),
        "imagined": delta.mean().item(),
        "imagined, valid": delta[valid].mean().item() if valid.any() else float("nan"),
        "imagined, invalid": delta[~valid].mean().item() if (~valid).any() else float("nan"),
        "real": torch.stack(real).mean().item(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--budget", default="32x20", help="rollouts x depth per step")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    simulations, depth = (int(part) for part in args.budget.split("x"))
    keep_freed_memory()
    torch.set_num_threads(1)
    print(f"TEXPLORE-VANIR v=1, n=3, Light World (paper), B={args.trials}, {args.steps} steps, {args.budget}; "
          "novelty delta in [0, 1] (authors' scale), mean over the queries")
    print(f"{'model':<24} {'queries':>9} {'valid share':>12} {'imagined':>9} {'valid':>7} {'invalid':>8} {'real':>7}")
    with torch.inference_mode():
        for name, model in MODELS.items():
            row = explore(model, args.trials, args.steps, simulations, depth, args.seed)
            print(f"{name:<24} {row['queries']:>9} {row['valid share']:>12.3f} {row['imagined']:>9.4f} "
                  f"{row['imagined, valid']:>7.4f} {row['imagined, invalid']:>8.4f} {row['real']:>7.4f}")


if __name__ == "__main__":
    main()
