"""Where an exploration's steps go: per Light World room, the steps of each visit that ended through
the door, split by the room's mode, and how often the agent tried the exit move before it left
(run by hand on results folders; prints a markdown table).

    python benchmarks/exploration_phases.py runs/figure4_learning/vanir_v1_n3

A visit is a run of steps in one room; it counts if it ended in the next room (the last, cut off
at the end of the exploration, does not). Its steps are split by mode: key not held, key held with
the door closed, door open (room 2 has no key: have_key is 1 on entry). A try of the exit move is
the room's exit direction taken on its door cell with the door open (`docs/lightworld.md`); a
slip of another move can also carry the agent out, so a visit can end with no try.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import Tensor

from envs.lightworld import LightWorld

# Each room's door cell (ns, ew) and the move that leaves through it, in `LightWorld`'s action ids.
DOORS = {0: (5, 6, "east"), 1: (0, 1, "south"), 2: (3, 0, "west"), 3: (5, 2, "north")}
NS, EW, HAVE_KEY, DOOR_OPEN, ROOM = 0, 1, 2, 3, 4


def visits(states: Tensor, actions: Tensor, action_names: tuple[str, ...]) -> list[tuple[int, list[int]]]:
    """(room, [steps, key not held, key held and door closed, door open, exit tries]) of every visit
    that ended through the door: states [T + 1, B, F] and actions [T, B] of an exploration."""
    rows = []
    rooms = states[:, :, ROOM].long()
    for trial in range(states.shape[1]):  # an analysis of saved runs, not a hot path
        changes = (rooms[1:, trial] != rooms[:-1, trial]).nonzero().squeeze(1).add(1).tolist()
        starts = [0, *changes]
        for start, end in zip(starts[:-1], changes, strict=True):  # [start, end): one visit that left
            room = int(rooms[start, trial])
            visit, taken = states[start:end, trial], actions[start:end, trial]
            ns, ew, exit_move = DOORS[room]
            key, door = visit[:, HAVE_KEY] == 1, visit[:, DOOR_OPEN] == 1
            on_open_door = (visit[:, NS] == ns) & (visit[:, EW] == ew) & door
            tries = on_open_door & (taken == action_names.index(exit_move))
            rows.append((room, [end - start, int((~key).sum()), int((key & ~door).sum()), int(door.sum()),
                                int(tries.sum())]))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("agents", nargs="+", type=Path, help="agent folders of results (each with run.pt)")
    args = parser.parse_args()
    action_names = LightWorld("paper").action_names
    for folder in args.agents:
        run = torch.load(folder / "run.pt", map_location="cpu", weights_only=True)
        rows = visits(run["states"], run["actions"], action_names)
        print(f"\n{folder} ({run['states'].shape[1]} trials)\n")
        print("| room | visits left through the door | steps per visit | key not held | key held, door closed "
              "| door open | tries of the exit move |")
        print("|---|---|---|---|---|---|---|")
        for room in DOORS:
            values = torch.tensor([row for visit_room, row in rows if visit_room == room], dtype=torch.float64)
            if values.numel() == 0:
                print(f"| {room} | 0 | | | | | |")
                continue
            steps = values[:, 0]
            mean = values.mean(dim=0)
            print(f"| {room} | {values.shape[0]} | {mean[0]:.0f} ({steps.min():.0f}-{steps.max():.0f}) | {mean[1]:.0f} "
                  f"| {mean[2]:.0f} | {mean[3]:.0f} | {mean[4]:.1f} |")


if __name__ == "__main__":
    main()
