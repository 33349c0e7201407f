"""Markdown tables of results folders, the tables of docs/reproduction.md:
`python -m vanir_torch.report RESULTS [RESULTS ...]`.

For the finished agents of each folder (a `python -m vanir_torch.train` output), one table per
kind of data the agents have, best first (by per-feature accuracy in the first two, by reward in
the others):
* model accuracy at the last evaluation (per feature and joint), with what the exploration
  reached: distinct states and room changes per trial, the trials that left every room (Figure 4's
  task reward follows them), and the exploration (+ task) seconds;
* presses per trial by category during exploration (paper Figure 5);
* task reward and combined reward (Figures 4 and 6): the sum over the phase's steps, and how
  many trials earned any.
Means over trials with 95% Student-t intervals (`results.mean_interval`); agents by their names.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch import Tensor

from envs.lightworld import NUM_ROOMS, ROOM_ID_FEATURE
from vanir_torch.experiment import PRESS_CATEGORY_NAMES, AgentRun
from vanir_torch.results import load_agent_run, mean_interval
from vanir_torch.state_table import state_codes


def agent_names(folder: Path) -> list[str]:
    """The agents of a results folder's config, in its order."""
    config_path = folder / "config.json"
    if not config_path.exists():
        raise FileNotFoundError(f"{folder} is not a results folder: it has no config.json")
    return [agent["name"] for agent in json.loads(config_path.read_text())["agents"]]


def finished_runs(folder: Path) -> list[AgentRun]:
    """The finished agents of a results folder, in the order of its config."""
    runs = (load_agent_run(folder / name) for name in agent_names(folder))
    return [run for run in runs if run is not None]


def distinct_states(states: Tensor) -> Tensor:
    """How many different states each trial visited: states [T + 1, B, F] -> [B]."""
    codes = torch.sort(state_codes(states), dim=0).values
    return 1 + (codes[1:] != codes[:-1]).sum(dim=0)


def room_changes(states: Tensor) -> Tensor:
    """How many times each trial changed rooms: states [T + 1, B, F] -> [B]."""
    room = states[..., ROOM_ID_FEATURE]
    return (room[1:] != room[:-1]).sum(dim=0)


def rooms_left(states: Tensor) -> Tensor:
    """How many of the rooms each trial left at least once: states [T + 1, B, F] -> [B]. A trial
    that left all four went through every door of the task's chain, room 3's exit (a change of
    room_id no tree can predict before seeing it) among them."""
    room = states[..., ROOM_ID_FEATURE].long()
    step, trial = (room[1:] != room[:-1]).nonzero(as_tuple=True)
    left = torch.zeros(room.shape[1], NUM_ROOMS, dtype=torch.bool, device=room.device)
    left[trial, room[step, trial]] = True
    return left.sum(dim=1)


def presses_per_trial(press_category: Tensor) -> Tensor:
    """Mean presses per trial of each category: press_category [T, B] -> [categories]."""
    categories = torch.arange(len(PRESS_CATEGORY_NAMES), device=press_category.device)
    return (press_category.unsqueeze(-1) == categories).sum(dim=(0, 1)).double() / press_category.shape[1]


def format_interval(values: Tensor, digits: int) -> str:
    """'mean ± half-width' of values over trials, to `digits` decimals."""
    interval = mean_interval(values)
    return f"{interval['mean']:.{digits}f} ± {interval['ci95']:.{digits}f}"


def _table(header: list[str], rows: list[tuple[float, list[str]]]) -> str:
    """A markdown table; rows (sort key, cells), largest key first (ties keep their order)."""
    ordered = [cells for _, cells in sorted(rows, key=lambda row: -row[0])]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in ordered])


def _reward_rows(runs: list[AgentRun], phase: str) -> list[tuple[float, list[str]]]:
    rows = []
    for run in runs:
        rewards = getattr(run, f"{phase}_rewards")
        if rewards is not None:
            total = rewards.sum(dim=0)
            cells = [run.name, format_interval(total, 2), f"{int((total > 0).sum())} / {total.numel()}",
                     f"{run.seconds.get(phase, 0.0):.0f}"]
            rows.append((total.double().mean().item(), cells))
    return rows


def tables(runs: list[AgentRun]) -> str:
    """The tables of these runs, as markdown, blank-line separated."""
    parts = []
    explored = [run for run in runs if run.accuracy_steps and run.states is not None and run.states.shape[0] > 1]
    if explored:
        rows = []
        for run in explored:
            per_feature = run.accuracy_per_feature[-1]
            seconds = " + ".join(
                f"{run.seconds[phase]:.0f}" for phase in ("exploration", "task") if phase in run.seconds
            )
            cells = [run.name, format_interval(per_feature, 3), format_interval(run.accuracy_joint[-1], 3),
                     f"{distinct_states(run.states).double().mean():.0f}",
                     f"{room_changes(run.states).double().mean():.2f}",
                     f"{int((rooms_left(run.states) == NUM_ROOMS).sum())} / {run.states.shape[1]}", seconds]
            rows.append((per_feature.double().mean().item(), cells))
        step = explored[0].accuracy_steps[-1]
        parts.append(_table(["agent", f"accuracy per feature (step {step})", "joint accuracy",
                             "distinct states per trial", "room changes per trial",
                             "trials that left every room", "seconds (exploration + task)"], rows))
        pressing = [run for run in explored if run.press_category is not None]
        rows = []
        for run in pressing:
            presses = presses_per_trial(run.press_category)
            rows.append((run.accuracy_per_feature[-1].double().mean().item(),
                         [run.name] + [f"{count:.1f}" for count in presses.tolist()] + [f"{presses.sum():.1f}"]))
        if rows:
            names = [name.replace("_", " ") for name in PRESS_CATEGORY_NAMES]
            parts.append(_table(["presses per trial"] + names + ["in all"], rows))
    for phase in ("task", "combined"):
        rows = _reward_rows(runs, phase)
        if rows:
            parts.append(_table(["agent", f"{phase} reward", "trials with any reward", "seconds"], rows))
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vanir_torch.report", description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="results folders of python -m vanir_torch.train")
    args = parser.parse_args(argv)
    for folder in args.folders:
        try:
            names, runs = agent_names(folder), finished_runs(folder)
        except FileNotFoundError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        print(f"## {folder}\n")
        print((tables(runs) or "no finished agent") + "\n")
        unfinished = [name for name in names if name not in {run.name for run in runs}]
        if unfinished:
            print(f"not finished: {', '.join(unfinished)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
