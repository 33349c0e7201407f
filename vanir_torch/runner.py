"""Run an experiment's agents as units of work, one batch of one agent's trials each, and save them.

An agent's `num_trials` trials run as `trial_batches` batches (`experiment.run_agent(..., batch=k)`;
one batch by default, so a unit is usually a whole agent). Units run one after another in this
process (`processes = 1`, with progress bars), at once in a pool of local processes, or as Ray
tasks (`vanir_torch.sweep`). A batch's random streams depend only on the config and its index, so
the numbers do not depend on where or in which order the units ran.

Nothing finished is lost to an interruption: a finished batch of an unfinished agent is kept as
`<out>/<agent>.batches/batch<k>.pt`; when an agent's last batch is in, the batches are merged
(`experiment.merge_runs`) and saved as the agent's folder (`results.save_agent_run`, one model
checkpoint per batch), and the batch files are removed. A rerun skips saved agents and batches
(and merges an agent whose batches are all in, if the run stopped before merging them).
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from vanir_torch.allocator import keep_freed_memory
from vanir_torch.checkpoint import checkpointable_payload
from vanir_torch.domain import Domain
from vanir_torch.experiment import (
    AgentRun,
    AgentSpec,
    ExperimentConfig,
    batch_label,
    experiment_domain,
    merge_runs,
    run_agent,
)
from vanir_torch.files import write_atomically
from vanir_torch.progress import progress
from vanir_torch.results import SavedFileError, load_agent_run, load_saved, save_agent_run, to_cpu


class RunnerError(RuntimeError):
    """Some units failed; the ones that finished are saved."""


@dataclass(frozen=True)
class Unit:
    """One batch of one agent's trials."""

    spec: AgentSpec
    batch: int

    def label(self, config: ExperimentConfig) -> str:
        """The unit's name in messages (`experiment.batch_label`)."""
        return batch_label(self.spec.name, self.batch, config)


def run_unit(unit: Unit, config: ExperimentConfig, threads: int = 1, domain: Domain | None = None,
             show_progress: bool = False) -> tuple[AgentRun, dict | None]:
    """Run one unit: its AgentRun (CPU tensors) and its model's checkpoint payload (None for none).
    A worker process builds its own domain (env and accuracy probe: the same one, as it follows
    from the config). The process keeps its freed memory from here on (`vanir_torch.allocator`:
    fewer page faults, the same numbers), wherever the unit runs."""
    keep_freed_memory()
    torch.set_num_threads(threads)
    domain = domain if domain is not None else experiment_domain(config)
    run, agent = run_agent(unit.spec, config, domain, show_progress=show_progress, batch=unit.batch)
    payload = checkpointable_payload(agent.model, agent.seen)
    return AgentRun(**to_cpu(vars(run))), payload


BATCHES_SUFFIX = ".batches"  # <out>/<agent>.batches/ holds an unfinished agent's finished batches


def _batch_folder(out: Path, spec: AgentSpec) -> Path:
    return out / f"{spec.name}{BATCHES_SUFFIX}"


def _batch_file(out: Path, unit: Unit) -> Path:
    return _batch_folder(out, unit.spec) / f"batch{unit.batch}.pt"


def pending_units(config: ExperimentConfig, out: Path, report: bool = False) -> tuple[dict[str, AgentRun], list[Unit]]:
    """The agents saved earlier (name -> run; each named on stderr with `report`) and the units
    still to run, in config order. An agent whose batches are all saved but not yet merged (a run
    stopped between the two) is merged here."""
    saved, pending = {}, []
    for spec in config.agents:
        run = load_agent_run(out / spec.name)
        if run is None:
            units = [Unit(spec, batch) for batch in range(config.trial_batches)]
            # (a single batch is saved as the agent itself, never as a batch file)
            missing = [unit for unit in units if config.trial_batches == 1 or not _batch_file(out, unit).exists()]
            if missing:
                pending += missing
                continue
            run = _merge_batches(out, config, spec)
        shutil.rmtree(_batch_folder(out, spec), ignore_errors=True)  # left over if a run stopped after saving
        check_claims(run, spec, config, out / spec.name)
        saved[spec.name] = run
        if report:
            print(f"{spec.name}: finished earlier, loaded from {out / spec.name}", file=sys.stderr)
    return saved, pending


def save_unit(out: Path, config: ExperimentConfig, unit: Unit, run: AgentRun, payload: dict | None) -> AgentRun | None:
    """Keep a finished unit; once all batches of its agent are in, save the agent (merged) and
    return its run, else None."""
    if config.trial_batches == 1:
        save_agent_run(run, out / unit.spec.name, [payload])
        return run
    path = _batch_file(out, unit)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, lambda partial: torch.save({"run": to_cpu(asdict(run)), "model": payload}, partial))
    batches = [_batch_file(out, Unit(unit.spec, batch)) for batch in range(config.trial_batches)]
    return _merge_batches(out, config, unit.spec) if all(file.exists() for file in batches) else None


def _merge_batches(out: Path, config: ExperimentConfig, spec: AgentSpec) -> AgentRun:
    """Save an agent whose batch files are all in as one agent folder; then drop the batch files."""
    batches = [load_saved(_batch_file(out, Unit(spec, batch))) for batch in range(config.trial_batches)]
    merged = merge_runs([AgentRun(**batch["run"]) for batch in batches])
    save_agent_run(merged, out / spec.name, [batch["model"] for batch in batches])
    shutil.rmtree(_batch_folder(out, spec))
    return merged


def check_claims(run: AgentRun, spec: AgentSpec, config: ExperimentConfig, folder: Path) -> None:
    """Refuse a saved run that is not this config's agent: another agent's folder copied over it,
    or a run of another trial count or phase length (SavedFileError naming the folder)."""
    trials = next(table.shape[1] for table in (run.states, run.task_rewards, run.combined_rewards) if table is not None)
    claims = {"agent": (run.name, spec.name), "trials": (trials, config.num_trials)}
    for phase, table, steps, offset in (("exploration steps", run.states, config.exploration_steps, 1),
                                        ("task steps", run.task_rewards, config.task_steps, 0),
                                        ("combined steps", run.combined_rewards, config.combined_steps, 0)):
        claims[phase] = (0 if table is None else table.shape[0] - offset, steps)
    for what, (held, expected) in claims.items():
        if held != expected:
            raise SavedFileError(f"{folder} holds a run of {what} {held!r}, but the config's is {expected!r}; delete "
                                 "that folder to rerun the agent, or pass --overwrite")


def discard_saved(out: Path) -> None:
    """Delete every agent's saved results in the results folder `out` (for --overwrite): the
    folders of the agents of whatever config wrote it and their batch files (unfinished writes:
    `discard_unfinished`)."""
    for path in out.iterdir():
        agent_folder = (path / "run.pt").exists() or any(path.glob("model*.pt"))
        if path.is_dir() and (agent_folder or path.name.endswith(BATCHES_SUFFIX)):
            shutil.rmtree(path)


def discard_unfinished(out: Path) -> None:
    """Delete the `.partial` writes an interrupted run left in `out` (never finished work; a save
    of the same name would replace them, but an agent no longer in the config never saves again)."""
    for path in [*out.glob("*.partial"), *out.glob("*/*.partial")]:
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def exit_with_parent(parent: int, interval: float = 1.0, interruptible: bool = True) -> None:
    """A local worker's initializer: end this process once its parent `parent` (the pid) is gone,
    and quietly on Ctrl-C (unless `interruptible` is False: the driver ignores Ctrl-C, as a
    background job does, and so does the worker).

    A driver killed by a signal it does not handle (SIGTERM from `kill` or `timeout`) or cannot
    (SIGKILL) does not stop its pool, and the workers would run their units to the end for nobody: the driver
    saves what they return. A daemon thread checks every `interval` seconds that this process
    still has that parent (so the workers must be the driver's own children: spawn or fork, not
    forkserver)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os._exit(1)  # no cleanup to wait for: nothing of this unit is saved by the worker

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
    # Ctrl-C reaches every process of the terminal's group: the driver says it in one line, a
    # worker ends without a traceback of its own (its unit was not saved, and reruns). A worker is
    # born with it blocked (`_WorkerProcess`): one that came while it started ends it here.
    signal.signal(signal.SIGINT, (lambda number, frame: os._exit(130)) if interruptible else signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


class _WorkerProcess(multiprocessing.context.SpawnProcess):
    """A spawned worker born with Ctrl-C blocked (a thread's signal mask survives fork and exec),
    so that one still starting prints no traceback: `exit_with_parent` sets its handler, then
    unblocks it, and a Ctrl-C held meanwhile ends the worker then.

    While it starts the worker, the driver blocks Ctrl-C in the starting thread and, in the main
    thread, notes one that another of its threads takes instead of raising it inside the start;
    it raises KeyboardInterrupt once the worker is started (and known to `active_children`). A
    Ctrl-C is held, never lost (ignoring it there lost it on a loaded machine)."""

    def start(self) -> None:
        noted: list[int] = []
        # Handlers are set in the main thread only; a driver that ignores Ctrl-C keeps ignoring it.
        handler = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
        noting = handler is not None and handler is not signal.SIG_IGN
        if noting:
            signal.signal(signal.SIGINT, lambda number, frame: noted.append(number))
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a held Ctrl-C arrives here, and is noted
            if noting:
                signal.signal(signal.SIGINT, handler)
        if noted:
            raise KeyboardInterrupt


class _WorkerContext(multiprocessing.context.SpawnContext):
    """spawn, not fork (a forked child would inherit this process's torch thread pools), with
    workers born with Ctrl-C blocked (`_WorkerProcess`)."""

    Process = _WorkerProcess


def run_locally(config: ExperimentConfig, out: Path, domain: Domain, processes: int = 1, threads: int = 1,
                show_progress: bool = True) -> list[AgentRun]:
    """Every unit not saved earlier, here (processes = 1) or in up to `processes` local worker
    processes; each saved as it finishes. Returns the agents' runs in config order."""
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    runs, pending = pending_units(config, out, report=show_progress)
    if processes == 1 or len(pending) <= 1:
        for unit in pending:
            run, payload = run_unit(unit, config, threads, domain, show_progress=show_progress)
            merged = save_unit(out, config, unit, run, payload)
            if merged is not None:
                runs[unit.spec.name] = merged
    else:
        failures = []
        workers = min(processes, len(pending))
        interruptible = signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
        pool = ProcessPoolExecutor(workers, _WorkerContext(), initializer=exit_with_parent,
                                   initargs=(os.getpid(), 1.0, interruptible))
        with pool:
            try:
                futures = {pool.submit(run_unit, unit, config, threads): unit for unit in pending}
                started = list(pool._processes.values())  # the worker processes, whose exit codes tell a Ctrl-C
                for future in progress(as_completed(futures), "units", total=len(futures), enabled=show_progress):
                    unit = futures[future]
                    try:
                        run, payload = future.result()
                    except Exception as error:  # report every failed unit, keep the others
                        failures.append(f"{unit.label(config)}: {type(error).__name__}: {error}")
                        continue
                    merged = save_unit(out, config, unit, run, payload)
                    if merged is not None:
                        runs[unit.spec.name] = merged
            except BaseException:  # the driver failed (or was interrupted): stop the workers, run nothing queued
                pool.shutdown(wait=False, cancel_futures=True)
                for worker in multiprocessing.active_children():
                    worker.terminate()
                raise
        if failures:
            # Workers ended by a Ctrl-C (exit code 130) that the driver did not take (sent to the
            # workers alone): the run was interrupted, not broken.
            if any(worker.exitcode == 130 for worker in started):
                raise KeyboardInterrupt
            raise RunnerError(f"{len(failures)} unit(s) failed, the others are saved: {'; '.join(failures)}")
    return [runs[spec.name] for spec in config.agents]
