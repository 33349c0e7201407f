"""The paper's figures for one run, as PNG files (needs matplotlib: `pip install vanir-torch[plots]`).

* `accuracy.png` (Fig. 3): model accuracy vs steps, per-feature and joint (with the joint accuracy
  of the exact marginals for reference), mean and 95% interval over trials.
* `task.png` (Fig. 4): cumulative task reward on the learned model, with the exact optimum.
* `press.png` (Fig. 5): cumulative press actions by category during exploration, one panel per agent.
* `combined.png` (Fig. 6): cumulative external reward with intrinsic + external rewards.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from vanir_torch.experiment import PRESS_CATEGORY_NAMES, AgentRun, ExperimentReferences
from vanir_torch.files import write_atomically
from vanir_torch.results import interval_half_width


def _band(axis, steps, table: Tensor, label: str, floor: float | None = None) -> None:
    """Plot the mean over trials of table [T, B] with its 95% Student-t interval, the band cut at
    `floor` (0 for a count or a cumulative reward, which cannot go below it)."""
    table = table.double()
    mean, half = table.mean(dim=1), interval_half_width(table, dim=1)
    low = mean - half if floor is None else (mean - half).clamp_min(floor)
    axis.plot(steps, mean.numpy(), label=label)
    axis.fill_between(steps, low.numpy(), (mean + half).numpy(), alpha=0.2)


def _band_note(tables: list[Tensor]) -> str:
    """What the bands are, for a figure's title: tables [T, B], one per curve."""
    trials = sorted({table.shape[1] for table in tables})
    count = " or ".join(str(n) for n in trials)
    return f"mean and 95% Student-t interval over {count} trials"


def write_plots(folder: Path, runs: list[AgentRun], refs: ExperimentReferences) -> list[Path]:
    """Draw every figure the runs have data for; returns the files written ([] without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    written = []

    def save(figure, name: str) -> None:
        figure.tight_layout()
        write_atomically(folder / name, lambda partial: figure.savefig(partial, dpi=110, format="png"))
        plt.close(figure)
        written.append(folder / name)

    with_accuracy = [run for run in runs if run.accuracy_steps]
    if with_accuracy:
        figure, (per_feature, joint) = plt.subplots(1, 2, figsize=(12, 4.5))
        for run in with_accuracy:
            _band(per_feature, run.accuracy_steps, torch.stack(run.accuracy_per_feature), run.name)
            _band(joint, run.accuracy_steps, torch.stack(run.accuracy_joint), run.name)
        joint.axhline(refs.exact_marginals_joint_accuracy, color="black", linestyle="--", label="exact marginals")
        note = _band_note([torch.stack(run.accuracy_joint) for run in with_accuracy])
        per_feature.set(title=f"Model accuracy (per feature)\n{note}", xlabel="steps", ylabel="1 - mean TV error")
        joint.set(title=f"Model accuracy (joint next state)\n{note}", xlabel="steps", ylabel="1 - mean TV error")
        per_feature.legend(fontsize=8)
        joint.legend(fontsize=8)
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
            _band(axis, range(1, table.shape[0] + 1), table, run.name, floor=0.0)
            best_final = max(best_final, table[-1].double().mean().item())
        # The optimum is drawn only where it leaves the agents' curves readable.
        if optimum <= 5 * max(best_final, 1.0):
            axis.plot([0, table.shape[0]], [0, optimum], color="black", linestyle="--", label=f"optimal ({optimum:.1f})")
        else:
            title = f"{title} (optimum {optimum:.1f}, off this scale)"
        note = _band_note([getattr(run, attribute) for run in with_rewards])
        axis.set(title=f"{title}\n{note}", xlabel="steps", ylabel="cumulative external reward")
        axis.legend(fontsize=8)
        save(figure, name)

    with_presses = [run for run in runs if run.press_category is not None]
    if with_presses:
        columns = min(len(with_presses), 3)
        rows = -(-len(with_presses) // columns)
        figure, axes = plt.subplots(rows, columns, figsize=(5 * columns, 3.8 * rows), squeeze=False)
        for axis, run in zip(axes.flat, with_presses):
            steps = range(1, run.press_category.shape[0] + 1)
            for index, category in enumerate(PRESS_CATEGORY_NAMES):
                counts = (run.press_category == index).double().cumsum(dim=0).mean(dim=1)
                axis.plot(steps, counts.numpy(), label=category)
            axis.set(title=f"Presses: {run.name}", xlabel="steps", ylabel="mean count")
            axis.legend(fontsize=7)
        for axis in list(axes.flat)[len(with_presses):]:
            axis.set_visible(False)
        save(figure, "press.png")
    return written
