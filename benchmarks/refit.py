"""Refit a saved exploration's experiences as other forms of the forest model: the same data, another
model, for the task ablation (docs/reproduction.md). Writes one agent folder per form, each with a
model.pt that `--task-from` and `benchmarks/task_chain.py` read.

    python benchmarks/refit.py runs/figure4/vanir_v1_n3 runs/refit independent dependent tree_chains

The experiences are the agent's exploration trajectory (its run.pt), added step by step with a refit
after each, as the agent learned them; every trial's model is seeded with 0.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from envs.lightworld import LightWorld
from vanir_torch.agents.base import make_forest_model
from vanir_torch.checkpoint import save_model
from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.results import load_agent_run
from vanir_torch.seen import SeenStateActions

FORMS = {
    "independent": FactoredModelConfig(),
    "dependent": FactoredModelConfig(dependent=True),
    "tree_chains": FactoredModelConfig(dependent=True, tree_chains=True),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agent", help="an agent folder of a results folder (with run.pt)")
    parser.add_argument("out", help="where the refit agent folders go")
    parser.add_argument("forms", nargs="+", choices=list(FORMS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = load_agent_run(Path(args.agent))
    if run is None or run.states is None or run.actions is None:
        raise SystemExit(f"error: {args.agent} holds no finished exploration (run.pt)")
    states, actions = run.states, run.actions  # [T + 1, B, F], [T, B]
    world = LightWorld("paper")
    trials = states.shape[1]
    for form in args.forms:
        config = FORMS[form]
        model = make_forest_model(config, EnvSpec.of(world), trials, 0, torch.device("cpu"))
        seen = SeenStateActions(trials, world.num_features, config.max_experiences, torch.device("cpu"),
                                num_actions=world.num_actions)
        with torch.inference_mode():
            for step in range(actions.shape[0]):
                model.add(states[step], actions[step], states[step + 1])
                seen.add(states[step], actions[step])
                model.fit()
        folder = Path(args.out) / form
        folder.mkdir(parents=True, exist_ok=True)
        print(f"{form}: {save_model(folder / 'model.pt', model, seen)}")


if __name__ == "__main__":
    main()
