"""The results folder of a run: per-agent metrics (CSV), the raw run (for resuming), a summary.

Layout of `<out>/`:
```
config.json                  the full config of the run, and the results version of the code that wrote it
summary.json                 per agent: final accuracies, task and combined rewards (mean, 95% CI), presses
timings.json                 seconds per agent and phase, summed over its trial batches
                             (kept apart so metrics stay byte-identical)
<agent>/accuracy.csv         step, trial, joint, per_feature
<agent>/exploration.csv      step, trial, action, press_category (Light World only), variance_reward, novelty_reward
<agent>/rewards.csv          phase, step, trial, reward, cumulative   (task and combined phases)
<agent>/run.pt               the whole AgentRun, so a resumed sweep skips this agent
<agent>/model.pt             the learned model and seen set (`vanir_torch.checkpoint`; not for IAC);
                             with trial_batches > 1, one per batch: model-batch0.pt, model-batch1.pt, ...
<agent>/checksums.json       the SHA-256 of each file of the agent folder, checked when run.pt or a model is read
plots/*.png, *.svg           the paper's figures for this run, and the cell maps (with matplotlib installed)
recording.rrd                the rerun recording
```
Each agent folder is written to a temporary name and renamed when complete, and every other file
is written beside its place and renamed over it (`files.write_atomically`), so an interrupted run never
leaves a half-written agent or file behind.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict
from pathlib import Path

import torch
from torch import Tensor

from vanir_torch.checkpoint import model_file_name, save_payload
from vanir_torch.experiment import PRESS_CATEGORY_NAMES, AgentRun, ExperimentReferences
from vanir_torch.files import checksum_problem, reporting_full_disk, write_checksums, write_text_atomically

# Student-t 97.5% quantiles by degrees of freedom (a mean over n trials has n - 1): a normal
# interval at 4 trials would be 1.6x too narrow. Between the listed df the quantile is
# interpolated linearly in 1 / df (error < 1e-4); past 120 it tends to the normal 1.959964.
_T_975 = {
    1: 12.7062, 2: 4.3027, 3: 3.1824, 4: 2.7764, 5: 2.5706, 6: 2.4469, 7: 2.3646, 8: 2.3060,
    9: 2.2622, 10: 2.2281, 11: 2.2010, 12: 2.1788, 13: 2.1604, 14: 2.1448, 15: 2.1314, 16: 2.1199,
    17: 2.1098, 18: 2.1009, 19: 2.0930, 20: 2.0860, 21: 2.0796, 22: 2.0739, 23: 2.0687, 24: 2.0639,
    25: 2.0595, 26: 2.0555, 27: 2.0518, 28: 2.0484, 29: 2.0452, 30: 2.0423, 40: 2.0211, 60: 2.0003,
    120: 1.9799, math.inf: 1.959964,
}  # fmt: skip


def t_quantile_975(df: int) -> float:
    """The 97.5% quantile of Student's t with `df` >= 1 degrees of freedom."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df in _T_975:
        return _T_975[df]
    upper = min(known for known in _T_975 if known > df)
    lower = max(known for known in _T_975 if known < df)
    fraction = (1 / lower - 1 / df) / (1 / lower - 1 / upper)
    return _T_975[lower] + fraction * (_T_975[upper] - _T_975[lower])


def interval_half_width(values: Tensor, dim: int = -1) -> Tensor:
    """Half-width of the 95% Student-t interval of the mean of values along `dim` (0 for one value)."""
    values = values.double()
    count = values.shape[dim]
    if count < 2:
        return torch.zeros_like(values.mean(dim=dim))
    return t_quantile_975(count - 1) * values.std(dim=dim, unbiased=True) / math.sqrt(count)


def mean_interval(values: Tensor) -> dict[str, float]:
    """Mean and 95% Student-t interval half-width of per-trial values [B]."""
    values = values.double().flatten()
    return {"mean": values.mean().item(), "ci95": interval_half_width(values).item()}


def _format(value) -> str:
    return repr(round(float(value), 8)) if isinstance(value, float) else str(value)


def _write_csv(path: Path, header: list[str], columns: list[Tensor | list]) -> None:
    rows = zip(*[column.tolist() if isinstance(column, Tensor) else column for column in columns], strict=True)
    with path.open("w") as handle:
        handle.write(",".join(header) + "\n")
        for row in rows:
            handle.write(",".join(_format(value) for value in row) + "\n")


def _long_format(table: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """[T, B] -> (step, trial, value) columns, step-major."""
    steps, trials = table.shape
    step = torch.arange(steps).repeat_interleave(trials)
    trial = torch.arange(trials).repeat(steps)
    return step, trial, table.reshape(-1)


def save_agent_run(run: AgentRun, folder: Path, models: list[dict | None] = ()) -> None:
    """Write one agent's results atomically into `folder`. models: each trial batch's model as a
    `checkpoint.model_payload` (None where there is no checkpoint), written as model.pt for one
    batch, model-batch<k>.pt for several. A full disk is a DiskFullError naming the folder."""
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        with reporting_full_disk(folder):
            partial.mkdir(parents=True)
            _write_agent_files(run, partial, models)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    shutil.rmtree(folder, ignore_errors=True)
    partial.rename(folder)


def _write_agent_files(run: AgentRun, partial: Path, models: list[dict | None]) -> None:
    if run.accuracy_steps:
        joint, per_feature = torch.stack(run.accuracy_joint).cpu(), torch.stack(run.accuracy_per_feature).cpu()
        _, trial, joint_values = _long_format(joint)
        step = torch.tensor(run.accuracy_steps).repeat_interleave(joint.shape[1])
        _write_csv(partial / "accuracy.csv", ["step", "trial", "joint", "per_feature"],
                   [step, trial, joint_values.double(), per_feature.reshape(-1).double()])
    if run.actions is not None:
        step, trial, actions = _long_format(run.actions.cpu())
        names, columns = ["step", "trial", "action"], [step, trial, actions]
        if run.press_category is not None:  # Light World's
            names, columns = names + ["press_category"], columns + [run.press_category.cpu().reshape(-1)]
        _write_csv(
            partial / "exploration.csv",
            names + ["variance_reward", "novelty_reward"],
            columns + [run.variance_reward.cpu().reshape(-1).double(), run.novelty_reward.cpu().reshape(-1).double()],
        )
    reward_columns: list[list] = [[], [], [], [], []]
    for phase, table in (("task", run.task_rewards), ("combined", run.combined_rewards)):
        if table is None:
            continue
        step, trial, reward = _long_format(table.cpu())
        cumulative = table.cpu().cumsum(dim=0).reshape(-1)
        values_of_columns = ([phase] * len(step), step.tolist(), trial.tolist(),
                             reward.double().tolist(), cumulative.double().tolist())
        for column, values in zip(reward_columns, values_of_columns, strict=True):
            column.extend(values)
    if reward_columns[0]:
        _write_csv(partial / "rewards.csv", ["phase", "step", "trial", "reward", "cumulative"], reward_columns)
    torch.save(to_cpu(asdict(run)), partial / "run.pt")
    for batch, payload in enumerate(models):
        if payload is not None:
            save_payload(partial / model_file_name(batch, len(models)), payload)
    write_checksums(partial)


def to_cpu(value):
    """Tensors (also inside dicts and lists) moved to the CPU, for saving."""
    if isinstance(value, Tensor):
        return value.cpu()
    if isinstance(value, dict):
        return {key: to_cpu(item) for key, item in value.items()}
    if isinstance(value, list):
        return [to_cpu(item) for item in value]
    return value


class SavedFileError(ValueError):
    """A file of a results folder that cannot be read back (truncated, damaged, not this code's)."""


def load_saved(path: Path) -> dict:
    """The tensors and values saved in `path` (`torch.load`, weights only), or a SavedFileError
    naming the file and what to do about it."""
    try:
        saved = torch.load(path, weights_only=True)
    except Exception as error:  # a damaged file fails in torch's zip or unpickling layers, variously
        raise SavedFileError(f"{path} cannot be read ({type(error).__name__}: {str(error)[:120]}); delete it to "
                             "rerun what it held, or pass --overwrite") from None
    if not isinstance(saved, dict):
        raise SavedFileError(f"{path} holds a {type(saved).__name__}, not saved results; delete it to rerun what it "
                             "held, or pass --overwrite")
    return saved


def load_agent_run(folder: Path) -> AgentRun | None:
    """The AgentRun saved in `folder`, or None when that agent has not finished."""
    path = folder / "run.pt"
    if not path.exists():
        return None
    problem = checksum_problem(path)
    if problem is not None:
        raise SavedFileError(f"{problem}; delete {folder} to rerun that agent, or pass --overwrite")
    saved = load_saved(path)
    try:
        return AgentRun(**saved)
    except TypeError:
        raise SavedFileError(f"{path} does not hold an agent's run (fields {sorted(saved)[:6]}...); delete it to "
                             "rerun that agent, or pass --overwrite") from None


def summarise(run: AgentRun) -> dict:
    """The numbers of one agent a reader looks for first."""
    summary: dict = {}
    if run.accuracy_steps:
        summary["final_step"] = run.accuracy_steps[-1]
        summary["final_accuracy_per_feature"] = mean_interval(run.accuracy_per_feature[-1])
        summary["final_accuracy_joint"] = mean_interval(run.accuracy_joint[-1])
    if run.task_rewards is not None:
        summary["task_reward"] = mean_interval(run.task_rewards.sum(dim=0))
    if run.combined_rewards is not None:
        summary["combined_reward"] = mean_interval(run.combined_rewards.sum(dim=0))
    if run.press_category is not None:
        trials = run.press_category.shape[1]
        summary["presses_per_trial"] = {
            name: (run.press_category == index).sum().item() / trials for index, name in enumerate(PRESS_CATEGORY_NAMES)
        }
    return summary


def write_summary(out: Path, runs: list[AgentRun], refs: ExperimentReferences) -> dict:
    summary = {"references": asdict(refs), "agents": {run.name: summarise(run) for run in runs}}
    write_text_atomically(out / "summary.json", json.dumps(summary, indent=2, sort_keys=True, allow_nan=False) + "\n")
    timings = {run.name: run.seconds for run in runs}
    write_text_atomically(out / "timings.json", json.dumps(timings, indent=2, sort_keys=True, allow_nan=False) + "\n")
    return summary


def format_summary(summary: dict) -> str:
    """A plain-text table of the summary for the terminal."""
    refs = summary["references"]
    lines = [
        f"{'agent':<20} {'accuracy/feature':>18} {'accuracy/joint':>16} {'task reward':>14} {'combined':>14}",
    ]
    cell = lambda entry: f"{entry['mean']:.3f} ± {entry['ci95']:.3f}" if entry else "-"  # noqa: E731
    for name, agent in summary["agents"].items():
        lines.append(
            f"{name:<20} {cell(agent.get('final_accuracy_per_feature')):>18}"
            f" {cell(agent.get('final_accuracy_joint')):>16}"
            f" {cell(agent.get('task_reward')):>14} {cell(agent.get('combined_reward')):>14}"
        )
    references = []
    if refs["optimal_task_reward"] is not None:
        references.append(f"optimal reward: task {refs['optimal_task_reward']:.2f}, "
                          f"combined {refs['optimal_combined_reward']:.2f}")
    if refs["exact_marginals_joint_accuracy"] is not None:
        references.append(f"joint accuracy of the exact marginals {refs['exact_marginals_joint_accuracy']:.3f}")
    if references:
        lines.append("; ".join(references))
    return "\n".join(lines)
