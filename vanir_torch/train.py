"""`python -m vanir_torch.train [CONFIG] [--set key=value ...]`: run an experiment and write its results.

With no arguments it runs `train/default.toml`, a short TEXPLORE-VANIR run on Light World. CONFIG
is a TOML file or the name of one of the configs in `train/`, which ship with the package
(`figure3_accuracy`, `paper`, ...), so an installed copy runs them from any folder. Every
agent of the config runs its `num_trials` trials as `trial_batches` batches (default one); the
(agent, batch) units run here one after another, in `--processes` local processes at once, or on
Ray (`vanir_torch.runner`). Each finished unit is saved at once, so running the same command again
after an interruption skips what finished. Results: see `vanir_torch.results`; the recording:
`vanir_torch.recording`.

Examples:
    python -m vanir_torch.train train/figure3_accuracy.toml
    python -m vanir_torch.train figure3_accuracy   (the same config, by name)
    python -m vanir_torch.train --set num_trials=5 --set exploration_steps=200 --out runs/quick
    python -m vanir_torch.train --set planner.max_depth=20 --no-record
    python -m vanir_torch.train train/figure3_accuracy.toml --processes 2   (two agents at a time)
    python -m vanir_torch.train --set trial_batches=2 --processes 2 --out runs/batches   (one agent on two cores)
    python -m vanir_torch.train train/figure3_accuracy.toml --ray auto   (one Ray task per unit)
"""

from __future__ import annotations

import argparse
import importlib.resources
import json
import sys
import time
from pathlib import Path

import torch

from vanir_torch.config import ConfigError, apply_overrides, field_help, from_dict, load_toml, to_dict, to_toml
from vanir_torch.experiment import (
    AgentSpec,
    ExperimentConfig,
    agent_labels,
    agent_takes,
    experiment_domain,
    references,
)
from vanir_torch.files import DiskFullError, checksum_problem, write_text_atomically
from vanir_torch.results import SavedFileError, format_summary, write_summary
from vanir_torch.runner import RunnerError, discard_saved, discard_unfinished, run_locally

DEFAULT_CONFIG = "default"


def packaged_configs() -> list[str]:
    """The names of the configs that ship with the package (the files of train/)."""
    return sorted(entry.name.removesuffix(".toml") for entry in _configs().iterdir() if entry.name.endswith(".toml"))


def _configs():
    return importlib.resources.files("vanir_torch.configs")


def config_path(name: str) -> Path:
    """The TOML file CONFIG names: an existing file as given; else a packaged config by its name,
    with or without `.toml` or `train/` (so train/paper.toml works outside the checkout too)."""
    path = Path(name)
    if path.exists() or path.parent not in (Path("."), Path("train")):
        return path
    packaged = _configs() / f"{path.name.removesuffix('.toml')}.toml"
    if not packaged.is_file():
        raise ConfigError(f"config file {name} does not exist, nor is it a packaged config "
                          f"({', '.join(packaged_configs())})")
    return Path(str(packaged))  # setuptools installs package data as plain files


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    fields = "\n".join(f"  {line}" for line in field_help(ExperimentConfig))
    agent_fields = "\n".join(f"  agents[i].{line}" for line in field_help(AgentSpec))
    parser = argparse.ArgumentParser(
        prog="python -m vanir_torch.train", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"config fields (--set key=value; defaults of the dataclasses, a config file may change them):\n"
               f"{fields}\n{agent_fields}")
    parser.add_argument("config", nargs="?", default=DEFAULT_CONFIG,
                        help="a TOML file, or a packaged config's name (default: default, train/default.toml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set num_trials=5 --set planner.max_depth=20")
    parser.add_argument("--out", help="results folder (default: runs/<config name>-seed<seed>)")
    parser.add_argument("--overwrite", action="store_true", help="discard results already in the folder")
    parser.add_argument("--no-record", action="store_true", help="do not write the rerun recording")
    parser.add_argument("--spawn", action="store_true", help="also stream the recording to a rerun viewer")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--print-config", action="store_true",
                        help="print the effective config (after --set) as TOML and exit, running nothing")
    parser.add_argument("--task-from", metavar="MODEL",
                        help="skip exploration: plan the task phase on a saved model (an <agent>/model.pt, or the "
                             "<agent> folder, which also takes the per-batch checkpoints of a run in trial batches)")
    parser.add_argument("--ray", metavar="ADDRESS",
                        help="run each (agent, trial batch) unit as a Ray task: 'auto' (this machine's cluster, "
                             "else a local one) or a cluster address (needs pip install vanir-torch[ray])")
    parser.add_argument("--processes", type=int, default=1,
                        help="run up to this many (agent, trial batch) units at once, each in its own process "
                             "(default 1: one after another in this process, with progress bars)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1: the tensors are small, one thread is fastest)")
    return parser.parse_args(argv)


def load_config(name: str, overrides: list[str]) -> ExperimentConfig:
    """The config CONFIG names (`config_path`), with the overrides applied, checked."""
    return from_dict(ExperimentConfig, apply_overrides(load_toml(config_path(name)), overrides, takes=agent_takes))


# The numbers a config gives change with some versions of this code (2: the planner's random
# tie-break and the seeds hashed from agent names; 3: the variance reward's KL floored as the
# authors' code does; 4: imagined states out of range stay put). A results folder of another
# version is not resumed: its finished units would be merged with new ones.
RESULTS_VERSION = 4


def prepare_folder(out: Path, config: ExperimentConfig, overwrite: bool) -> None:
    """Create the results folder, check it is writable and belongs to this config (before any work)."""
    stored = {"results_version": RESULTS_VERSION, **to_dict(config)}
    config_json = json.dumps(stored, indent=2, sort_keys=True, allow_nan=False) + "\n"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"results folder {out} cannot be written: {error.strerror or error}") from None
    existing = out / "config.json"
    if existing.exists() and not existing.is_file():
        raise ConfigError(f"{existing} is not a file; remove it or choose another --out")
    if existing.exists() and not overwrite:
        version = _results_version(existing)
        if version is not None and version != RESULTS_VERSION:
            raise ConfigError(
                f"results folder {out} was written by another version of vanir-torch (results version {version}, "
                f"this is {RESULTS_VERSION}), whose runs give other numbers; choose another --out (--overwrite "
                "discards its finished runs)"
            )
        if not _holds_config(existing, config):
            raise ConfigError(
                f"results folder {out} holds a run of another config; pass --overwrite or choose another --out"
            )
    if overwrite:
        discard_saved(out)
    discard_unfinished(out)
    write_text_atomically(existing, config_json)


def _lies_within(path: Path, folder: Path) -> bool:
    """Whether `path` is `folder` or inside it, links resolved."""
    return path.resolve().is_relative_to(folder.resolve())


def _stored_config(path: Path) -> dict | None:
    """The data of the config.json at `path`, None if it is not a JSON table."""
    try:
        data = json.loads(path.read_text())
    except ValueError:
        return None
    return data if isinstance(data, dict) else None


def _results_version(path: Path) -> int | None:
    """The results version of the config.json at `path` (1: written before versions were)."""
    data = _stored_config(path)
    return None if data is None else data.get("results_version", 1)


def _holds_config(path: Path, config: ExperimentConfig) -> bool:
    """Whether the config.json at `path` is `config`, its missing fields read as their defaults (a
    folder written before a field existed holds a run of the same config if the field has its
    default)."""
    data = _stored_config(path)
    if data is None:
        return False
    data.pop("results_version", None)
    # Folders written before the forests' num_trees had one home (model.num_trees) hold it in both
    # forest tables too, always at its default there.
    model = data.get("model")
    for table in (data.get("soft_forest"), model.get("forest") if isinstance(model, dict) else None):
        if isinstance(table, dict):
            table.pop("num_trees", None)
    try:
        return from_dict(ExperimentConfig, data) == config
    except ValueError:  # not a config of this version (ConfigError): another config
        return False


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume (finished agents are kept)", file=sys.stderr)
        return 130
    except DiskFullError as error:
        print(f"error: {error.strerror}", file=sys.stderr)
        return 1


def _main(argv: list[str] | None) -> int:
    args = parse_args(argv)
    try:
        if args.processes < 1:
            raise ConfigError(f"--processes must be >= 1, got {args.processes}")
        if args.threads < 1:
            raise ConfigError(f"--threads must be >= 1, got {args.threads}")
        if args.processes > 1 and args.ray:
            raise ConfigError(f"--processes {args.processes} and --ray exclude each other: Ray places the units itself")
        config = load_config(args.config, args.overrides)
        if args.print_config:
            print(to_toml(to_dict(config)), end="")
            return 0
        out = Path(args.out) if args.out else Path("runs") / f"{Path(args.config).stem}-seed{config.seed}"
        if args.task_from and args.overwrite and _lies_within(Path(args.task_from), out):
            raise ConfigError(f"--task-from {args.task_from} lies in the results folder {out}, which --overwrite "
                              "would delete before the model is read; choose another --out or drop --overwrite")
        prepare_folder(out, config, args.overwrite)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)

    if args.task_from:
        return task_from_checkpoint(args.task_from, config, out, show_progress=not args.quiet)
    started = time.perf_counter()
    domain = experiment_domain(config)
    if args.ray:
        from vanir_torch.sweep import SweepError, run_on_ray

        try:
            runs = run_on_ray(config, out, args.ray, threads=args.threads, quiet=args.quiet)
        except (SweepError, SavedFileError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    else:
        try:
            runs = run_locally(config, out, domain, args.processes, args.threads, not args.quiet)
        except RunnerError as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        except SavedFileError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    finish(args, config, out, domain, runs, started)
    return 0


def finish(args: argparse.Namespace, config: ExperimentConfig, out: Path, domain, runs: list,
           started: float) -> None:
    """What every sweep ends with, however its agents ran: summary, plots, recording, the report."""
    refs = references(config, domain)
    summary = write_summary(out, runs, refs)
    from vanir_torch.plots import write_plots

    plots = write_plots(out / "plots", runs, refs, agent_labels(config.agents))
    recording = None
    if not args.no_record:
        from vanir_torch.recording import write_recording

        recording = write_recording(out / "recording.rrd", config, domain.light_world, runs, refs, spawn=args.spawn)
    print(format_summary(summary))
    print(f"results: {out}  ({time.perf_counter() - started:.1f} s)")
    if plots:
        print(f"plots: {', '.join(str(path) for path in plots)}")
    if recording is not None:
        print(f"recording: {recording}  (play back: rerun {recording})")


def task_from_checkpoint(path: str, config: ExperimentConfig, out: Path, show_progress: bool) -> int:
    """The paper's second use of a model: plan a task on it. Writes <out>/task_from_model.json.

    `path` is a checkpoint file, or an agent's results folder: its model.pt or, for a run in trial
    batches, every batch's checkpoint, the per-trial rewards joined in batch order. A checkpoint
    named model-batch<k>.pt, in a folder or alone, is planned on with the seed config.seed + k *
    2**32 (any other, with config.seed), so a batch plans the same either way."""
    from vanir_torch.agents.texplore_vanir import planning_agent
    from vanir_torch.checkpoint import CheckpointError, batch_number, checkpoint_files, load_model
    from vanir_torch.experiment import BATCH_SEED_STRIDE, planned_reward, run_phase
    from vanir_torch.results import mean_interval

    domain = experiment_domain(config)
    try:
        files = checkpoint_files(path)
        for file in files:
            problem = checksum_problem(file, required=False)
            if problem is not None:
                raise CheckpointError(problem)
        models = [load_model(file, device=config.device, spec=domain.spec) for file in files]
        unrewarded = next((file for file, (model, _) in zip(files, models, strict=True)
                           if config.model.reward_model and not model.learns_reward), None)
        if unrewarded is not None:
            raise CheckpointError(f"{unrewarded} holds a model that learned no reward, and the config plans on a "
                                  "learned one (model.reward_model=true); drop that setting to plan on the env's own")
    except CheckpointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    planner = config.task_planner or config.planner
    rewards = []
    for file, (model, seen) in zip(files, models, strict=True):
        batch = batch_number(file) or 0
        generator = torch.Generator(device=config.device).manual_seed(config.seed + batch * BATCH_SEED_STRIDE)
        world = domain.make_world(model.num_trials, config.seed + batch * BATCH_SEED_STRIDE)
        states = world.initial_states(model.num_trials, generator)
        label = "task" if len(files) == 1 else f"task {file.name}"
        agent = planning_agent(model, domain.spec, planner, config.device, seen)
        reward, reward_range = planned_reward(config, domain, model)
        performer = agent.task_agent(reward, config.task_keep_learning, planner, reward_range)
        rewards.append(run_phase(performer, world, states, config.task_steps, generator, label, show_progress))
    rewards = torch.cat(rewards, dim=1)  # [T, trials of all batches]
    result = {
        "model": str(path),
        "checkpoints": [str(file) for file in files],
        "trials": rewards.shape[1],
        "task_steps": config.task_steps,
        "task_reward": mean_interval(rewards.sum(dim=0)),
        "task_reward_per_trial": rewards.sum(dim=0).tolist(),
        "optimal_task_reward": None if domain.optimal_reward is None else domain.optimal_reward(config.task_steps),
    }
    write_text_atomically(
        out / "task_from_model.json", json.dumps(result, indent=2, sort_keys=True, allow_nan=False) + "\n"
    )
    reward, optimum = result["task_reward"], result["optimal_task_reward"]
    optimum_text = "" if optimum is None else f" (optimal {optimum:.2f})"
    print(f"task reward on {path} ({rewards.shape[1]} trials): {reward['mean']:.2f} ± {reward['ci95']:.2f} over "
          f"{config.task_steps} steps{optimum_text}; written to {out / 'task_from_model.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
