"""Which part of a learned model keeps Figure 4's task from being planned: the moves or the presses?

    python benchmarks/task_blame.py runs/figure4/vanir_v1_n3                  # learning, 32 x 20
    python benchmarks/task_blame.py runs/figure4/vanir_v1_n3 --rows exact_moves --depth 40

The task (a reward of 1 per room change, 1000 steps from the start distribution) is planned on a
saved model, learning as it goes (`--task-from ... --set task_keep_learning=true`: the same seeds,
so the `learned` row is that run's number), and again with the world's exact step standing in for
the model for one kind of action inside the planner's rollouts:
- learned: the model alone;
- exact_moves: north, east, west and south (the exits among them) from the world, from the
  nearest real state of the imagined one (`evaluation.nearest_reachable`): navigation perfect and
  every imagined move back on a real state; pickup and press still the model's;
- exact_presses: pickup and press from the world, moves the model's.
Prints mean and 95% interval of the task reward per row.
"""

from __future__ import annotations

import argparse
import time

import torch

from envs.lightworld import PICKUP, LightWorld
from task_oracles import print_header, task_row  # this folder's table format (run as a script)
from vanir_torch.agents.texplore_vanir import planning_agent
from vanir_torch.checkpoint import checkpoint_files, load_model
from vanir_torch.environment import EnvSpec
from vanir_torch.evaluation import nearest_reachable
from vanir_torch.planner import PlannerConfig

ROWS = ("learned", "exact_moves", "exact_presses")


class WorldForSomeActions:
    """A simulator step that answers the actions `exact(actions)` [B, R] bool selects with the
    world's step (from the nearest real state) and the rest with the model's."""

    def __init__(self, model_step, world: LightWorld, exact) -> None:
        self.model_step, self.world, self.exact = model_step, world, exact

    def __call__(self, states, actions, generator):
        next_states, _, ended = self.model_step(states, actions, generator)
        shape = states.shape
        real = nearest_reachable(self.world, states.reshape(-1, shape[-1]))
        world_next, _ = self.world.step(real, actions.reshape(-1), generator)
        next_states = torch.where(self.exact(actions)[..., None], world_next.reshape(shape), next_states)
        return next_states, self.world.task_reward(states, actions, next_states), ended


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="an agent's results folder or model.pt (a dependent or independent forest model)")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--simulations", type=int, default=32)
    parser.add_argument("--depth", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frozen", action="store_true", help="the model does not learn during the task")
    args = parser.parse_args()
    torch.set_num_threads(1)
    world = LightWorld("paper")
    planner = PlannerConfig(num_simulations=args.simulations, parallel_rollouts=args.simulations, max_depth=args.depth)
    [path] = checkpoint_files(args.model)
    print(f"the task on {path}, {'frozen' if args.frozen else 'learning'}, {args.steps} steps, planner "
          f"{args.simulations} x depth {args.depth}, seed {args.seed}")
    print_header("row")
    for row in args.rows:
        started = time.perf_counter()
        model, seen = load_model(path)  # afresh per row: a learning task changes it
        agent = planning_agent(model, EnvSpec.of(world), planner, "cpu", seen)
        agent.task_agent(world.task_reward, not args.frozen, planner)
        if row != "learned":
            exact = (lambda actions: actions < PICKUP) if row == "exact_moves" else (lambda actions: actions >= PICKUP)
            agent.simulator.step = WorldForSomeActions(agent.simulator.step, world, exact)  # the rollouts' step only
        task_row(row, agent, world, model.num_trials, args.steps, args.seed, started)


if __name__ == "__main__":
    main()
