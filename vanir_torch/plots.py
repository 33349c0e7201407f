"""The paper's figures for one run, as 300 dpi PNG and SVG files (needs matplotlib:
`pip install vanir-torch[plots]`).

* `accuracy.png` (Fig. 3): model accuracy vs steps, per-feature and joint (with the joint accuracy
  of the exact marginals for reference), mean and 95% interval over trials.
* `task.png` (Fig. 4): cumulative task reward on the learned model, with the exact optimum.
* `press.png` (Fig. 5): press actions per trial by category over the exploration, one group of
  bars per category, one bar per agent, on one scale.
* `combined.png` (Fig. 6): cumulative external reward with intrinsic + external rewards.
* `curiosity.png`, `model_error.png` (not in the paper): the cell maps of `vanir_torch.cell_maps`
  at up to six exploration steps, one row per agent, the four rooms side by side in each panel.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from envs.lightworld import NUM_ROOMS, ROOM_HEIGHTS, ROOM_WIDTHS
from vanir_torch.cell_maps import share_of_largest
from vanir_torch.experiment import PRESS_CATEGORY_NAMES, AgentRun, ExperimentReferences
from vanir_torch.files import write_atomically
from vanir_torch.results import interval_half_width


def _band(axis, steps, table: Tensor, label: str, floor: float | None = None) -> None:
    """Plot the mean over trials of table [T, B] with its 95% Student-t interval, the band cut at
    `floor` (0 for a cumulative reward of rewards >= 0, which cannot go below it)."""
    table = table.double()
    mean, half = table.mean(dim=1), interval_half_width(table, dim=1)
    low = mean - half if floor is None else (mean - half).clamp_min(floor)
    axis.plot(steps, mean.numpy(), label=label)
    axis.fill_between(steps, low.numpy(), (mean + half).numpy(), alpha=0.2)


def _trials(tables: list[Tensor]) -> str:
    """How many trials the curves or bars of a figure average, tables [T, B] one per agent: "10", "4 or 10"."""
    return " or ".join(str(count) for count in sorted({table.shape[1] for table in tables}))


def _band_note(tables: list[Tensor]) -> str:
    """What the bands are, for a figure's title."""
    return f"mean and 95% Student-t interval over {_trials(tables)} trials"


def write_plots(folder: Path, runs: list[AgentRun], refs: ExperimentReferences,
                labels: dict[str, str] | None = None) -> list[Path]:
    """Draw every figure the runs have data for, each agent named by labels[run name] (default the
    name), as a 300 dpi PNG and an SVG; returns the files written ([] without matplotlib)."""
    labels = labels or {}

    def label(run: AgentRun) -> str:
        return labels.get(run.name, run.name)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    written = []

    def save(figure, name: str) -> None:
        if figure.get_layout_engine() is None:  # a figure with a colorbar lays itself out (constrained)
            figure.tight_layout()
        for path, form in ((folder / name, "png"), ((folder / name).with_suffix(".svg"), "svg")):
            with matplotlib.rc_context({"svg.fonttype": "none"}):  # SVG text stays text, editable
                write_atomically(path, lambda partial, form=form: figure.savefig(partial, dpi=300, format=form))
            written.append(path)
        plt.close(figure)

    with_accuracy = [run for run in runs if run.accuracy_steps]
    if with_accuracy:
        figure, (per_feature, joint) = plt.subplots(1, 2, figsize=(12, 4.5))
        for run in with_accuracy:
            _band(per_feature, run.accuracy_steps, torch.stack(run.accuracy_per_feature), label(run))
            _band(joint, run.accuracy_steps, torch.stack(run.accuracy_joint), label(run))
        if refs.exact_marginals_joint_accuracy is not None:
            joint.axhline(refs.exact_marginals_joint_accuracy, color="black", linestyle="--", label="exact marginals")
        note = _band_note([torch.stack(run.accuracy_joint) for run in with_accuracy])
        measure = "1 - mean TV error" if refs.exact_accuracy else "mean probability of the held-out next state"
        per_feature.set(title=f"Model accuracy (per feature)\n{note}", xlabel="steps", ylabel=measure)
        joint.set(title=f"Model accuracy (joint next state)\n{note}", xlabel="steps", ylabel=measure)
        per_feature.legend(fontsize=8, framealpha=0.7)
        joint.legend(fontsize=8, framealpha=0.7)
        save(figure, "accuracy.png")

    for attribute, name, title, optimum in (
        ("task_rewards", "task.png", "Task on the learned model", refs.optimal_task_reward),
        ("combined_rewards", "combined.png", "Intrinsic + external reward", refs.optimal_combined_reward),
    ):
        with_rewards = [run for run in runs if getattr(run, attribute) is not None]
        if not with_rewards:
            continue
        figure, axis = plt.subplots(figsize=(7, 4.5))
        best_final = 0.0
        for run in with_rewards:
            table = getattr(run, attribute).cumsum(dim=0)
            floor = 0.0 if bool((getattr(run, attribute) >= 0).all()) else None
            _band(axis, range(1, table.shape[0] + 1), table, label(run), floor=floor)
            best_final = max(best_final, table[-1].double().mean().item())
        # The optimum (where known) is drawn only where it leaves the agents' curves readable.
        readable = optimum is not None and optimum <= 5 * max(best_final, 1.0)
        if readable:
            axis.plot([0, table.shape[0]], [0, optimum], color="black", linestyle="--",
                      label=f"optimal ({optimum:.1f})")
        elif optimum is not None:
            title = f"{title} (optimum {optimum:.1f}, off this scale)"
        note = _band_note([getattr(run, attribute) for run in with_rewards])
        axis.set(title=f"{title}\n{note}", xlabel="steps", ylabel="cumulative external reward")
        axis.legend(fontsize=8, framealpha=0.7)
        save(figure, name)

    with_presses = [run for run in runs if run.press_category is not None]
    if with_presses:
        figure, axis = plt.subplots(figsize=(min(max(7.0, 1.2 * len(with_presses) + 2.0), 12.0), 4.5))
        width = 0.8 / len(with_presses)
        for position, run in enumerate(with_presses):
            categories = torch.arange(len(PRESS_CATEGORY_NAMES)).view(-1, 1, 1)
            per_trial = (run.press_category == categories).sum(dim=1)  # [categories, B]
            mean, half = per_trial.double().mean(dim=1), interval_half_width(per_trial, dim=1)
            low = torch.minimum(half, mean)  # a count's interval stops at 0
            offsets = torch.arange(len(PRESS_CATEGORY_NAMES)) + (position - (len(with_presses) - 1) / 2) * width
            axis.bar(offsets.numpy(), mean.numpy(), width, yerr=[low.numpy(), half.numpy()], capsize=3,
                     label=label(run))
        axis.set_xticks(range(len(PRESS_CATEGORY_NAMES)), [name.replace("_", " ") for name in PRESS_CATEGORY_NAMES])
        steps = with_presses[0].press_category.shape[0]
        trials = _trials([run.press_category for run in with_presses])
        # Presses elsewhere outnumber those on the objects 50 to 1: a log scale shows both.
        axis.set_yscale("log")
        axis.set_ylim(bottom=0.1)
        axis.set(title=f"Press actions by where they happen, {steps} exploration steps\n"
                       f"bars: mean, whiskers: 95% Student-t interval over {trials} trials",
                 ylabel="presses per trial (log scale)")
        axis.legend(fontsize=8, framealpha=0.7)
        save(figure, "press.png")
    for attribute, name, what in (
        ("curiosity_maps", "curiosity.png", "Curiosity per cell: the best action's intrinsic reward, as a share of "
                                            "the trial's largest at that step"),
        ("error_maps", "model_error.png", "Model error per cell: TV distance of the predicted next state"),
    ):
        with_maps = [run for run in runs if getattr(run, attribute) is not None]
        if with_maps:
            figure = _map_figure(plt, with_maps, attribute, label, what)
            save(figure, name)
    return written


MAP_COLUMNS = 6  # the map steps a figure shows, spread over the run


def rooms_image(cells: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The four rooms side by side, a column apart, as one [max height, widths + 3] image of the
    cells' values (cells [C, 3] (room, ns, ew), values [C]); NaN where no cell is. Row 0 is north."""
    height = max(ROOM_HEIGHTS)
    starts = np.cumsum([0] + [width + 1 for width in ROOM_WIDTHS[:-1]])
    image = np.full((height, starts[-1] + ROOM_WIDTHS[-1]), np.nan)
    room, ns, ew = cells.T
    image[height - 1 - ns, starts[room] + ew] = values
    return image


def _map_figure(plt, runs: list[AgentRun], attribute: str, label, what: str):
    steps = runs[0].map_steps
    shown = sorted({round(i * (len(steps) - 1) / (MAP_COLUMNS - 1)) for i in range(MAP_COLUMNS)}) if len(steps) > 1 \
        else [0]
    tables = []
    for run in runs:
        maps = getattr(run, attribute).cpu().double()  # [E, B, C]
        maps = (share_of_largest(maps) if attribute == "curiosity_maps" else maps).numpy()
        tables.append(maps[shown].mean(axis=1))  # [shown, C], mean over trials
    top = 1.0  # curiosity as a share of the largest, the error as a TV distance: both in [0, 1]
    trials = _trials([getattr(run, attribute)[:, :, 0] for run in runs])  # [E, B] each
    figure, axes = plt.subplots(len(runs), len(shown), figsize=(2.6 * len(shown), 1.1 + 0.9 * len(runs)),
                                squeeze=False, layout="constrained")
    colormap = plt.get_cmap("viridis").with_extremes(bad="#dddddd")
    for row, (run, table) in enumerate(zip(runs, tables, strict=True)):
        for column, index in enumerate(shown):
            axis = axes[row, column]
            picture = axis.imshow(rooms_image(run.map_cells.numpy(), table[column]), cmap=colormap, vmin=0.0, vmax=top)
            axis.set_xticks([])
            axis.set_yticks([])
            if row == 0:
                axis.set_title(f"step {steps[index]}", fontsize=9)
            if column == 0:
                axis.set_ylabel(textwrap.fill(label(run), 16), fontsize=7)
    rooms = ", ".join(f"room {room}" for room in range(NUM_ROOMS))
    figure.suptitle(f"{what}\nmean over {trials} trials; in each panel {rooms} from left to right, north up",
                    fontsize=10)
    figure.colorbar(picture, ax=axes, shrink=0.8, label="share of the largest" if attribute == "curiosity_maps"
                    else "TV distance")
    return figure
