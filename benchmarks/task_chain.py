"""Where a learned model is wrong about Figure 4's task: its accuracy on each link of the chain
key -> lock -> door, per agent (run by hand on results folders; prints a table).

    python benchmarks/task_chain.py runs/figure4                    # every agent folder in it
    python benchmarks/task_chain.py runs/a/vanir_v1_n3 runs/b/random

Every reachable Light World state-action is put in one part of the task by its exact outcomes:
- exit: the room can change (a move through the open door);
- lock: the door can open (press on the lock with the key);
- key: the key can be picked up;
- move: any other move (north, east, west, south);
- no-op: any other pickup or press (nothing happens).
For each part and each checkpoint's trials: the joint accuracy (1 - TV of the predicted next-state
distribution, as Figure 3's), the probability the model gives the part's event where it happens
(room change, door opening, key pickup; the world's is 0.8 for an exit, 1 for the others in the
paper preset), and the phantoms: state-actions where the room cannot change (the door cannot
open) but the model says it does with probability > 0.2. A frozen model's phantom is where a task
agent stays for good, pressing or walking into a wall. Means over trials with 95% intervals.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import Tensor

from envs.lightworld import LightWorld
from vanir_torch.checkpoint import checkpoint_files, load_model
from vanir_torch.evaluation import AccuracyProbe
from vanir_torch.results import mean_interval

HAVE_KEY, DOOR_OPEN, ROOM = 2, 3, 4
PARTS = ("exit", "lock", "key", "move", "no-op")
EVENT_FEATURE = {"exit": ROOM, "lock": DOOR_OPEN, "key": HAVE_KEY}


def task_parts(world: LightWorld) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """Every reachable state-action (states [N, F], actions [N]) and each part's mask [N]."""
    reachable = world.reachable_states()
    states = reachable.repeat_interleave(world.num_actions, dim=0)
    actions = torch.arange(world.num_actions).repeat(reachable.shape[0])
    outcomes, probs, mask = world.transition_distribution(states, actions)
    can_change = lambda feature: ((outcomes[..., feature] != states[:, None, feature]) & mask & (probs > 0)).any(1)  # noqa: E731
    exit_, lock = can_change(ROOM), can_change(DOOR_OPEN) & ~can_change(ROOM)
    key = can_change(HAVE_KEY) & ~exit_ & ~lock
    is_move = actions < 4
    parts = {"exit": exit_, "lock": lock, "key": key, "move": is_move & ~exit_ & ~lock & ~key,
             "no-op": ~is_move & ~exit_ & ~lock & ~key}
    return states, actions, parts


def event_probability(model, states: Tensor, actions: Tensor, feature: int) -> Tensor:
    """[B, N]: the probability the model gives feature's changing (class 0 is the change 0)."""
    batch = model.num_trials
    prediction = model.predict_mean(states.expand(batch, -1, -1), actions.expand(batch, -1))
    return (1.0 - prediction.mean()[:, :, feature, 0]).clamp_min(0.0)


def agent_folders(paths: list[str]) -> list[Path]:
    folders = []
    for path in map(Path, paths):
        folders += [path] if (path / "model.pt").exists() else sorted(p.parent for p in path.glob("*/model.pt"))
    return folders


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", help="results folders or agent folders (with model.pt)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    world = LightWorld("paper")
    states, actions, parts = task_parts(world)
    print("parts (state-actions): " + ", ".join(f"{part} {int(mask.sum())}" for part, mask in parts.items()))
    header = " ".join(f"{part + ' acc':>13}" for part in PARTS) + " " + " ".join(
        f"{'P(' + part + ')':>13}" for part in EVENT_FEATURE) + f" {'phantom exits':>14} {'phantom doors':>14}"
    print(f"{'model':<34} {header}")
    probes = {part: AccuracyProbe.at(world, states[mask], actions[mask]) for part, mask in parts.items()}
    for folder in agent_folders(args.paths):
        model, _ = load_model(checkpoint_files(str(folder))[0])
        cells = []
        with torch.inference_mode():
            for part in PARTS:
                cells.append(mean_interval(probes[part].accuracy(model)["joint"]))
            for part, feature in EVENT_FEATURE.items():
                mask = parts[part]
                cells.append(mean_interval(event_probability(model, states[mask], actions[mask], feature).mean(dim=1)))
            for feature, possible in ((ROOM, parts["exit"]), (DOOR_OPEN, parts["lock"] | parts["exit"])):
                phantom = event_probability(model, states[~possible], actions[~possible], feature) > 0.2
                cells.append(mean_interval(phantom.sum(dim=1).float()))
        text = " ".join(f"{c['mean']:>6.3f} ± {c['ci95']:<4.3f}" for c in cells[:-2])
        counts = " ".join(f"{c['mean']:>7.1f} ± {c['ci95']:<4.1f}" for c in cells[-2:])
        print(f"{str(folder)[-34:]:<34} {text} {counts}")


if __name__ == "__main__":
    main()
