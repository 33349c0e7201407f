"""Run the units of a config, one batch of one agent each, as Ray tasks
(`python -m vanir_torch.train CONFIG --ray auto`).

The units and their bookkeeping are `vanir_torch.runner`'s: each task runs `runner.run_unit`
(building its own domain: env and accuracy probe) and hands back the `AgentRun` and the model's
checkpoint payload (plain CPU tensors); the driver saves every result with `runner.save_unit` as it
arrives, into the same results folder, and skips what was saved earlier, so a killed Ray sweep
resumes like a local one, and a sweep may be resumed either way. Ray is an optional extra:
`pip install vanir-torch[ray]`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vanir_torch.experiment import AgentRun, ExperimentConfig
from vanir_torch.runner import Unit, pending_units, run_unit, save_unit


class SweepError(RuntimeError):
    """The Ray sweep could not run (Ray missing, no cluster) or some of its units failed."""


def run_on_ray(
    config: ExperimentConfig, out: Path, address: str, threads: int = 1, quiet: bool = False
) -> list[AgentRun]:
    """Every unit of `config` as a Ray task; returns the agents' runs in config order.

    address: "auto" connects to the cluster named by RAY_ADDRESS or started by `ray start` on this
    machine, else starts a local Ray; anything else is a cluster address ("host:6379",
    "ray://host:10001"). A Ray already initialised in this process is used as it is.
    """
    try:
        import ray
    except ImportError:
        raise SweepError("--ray needs Ray: pip install vanir-torch[ray]") from None

    runs, pending = pending_units(config, out, report=not quiet)
    if pending:
        started_ray = not ray.is_initialized()
        if started_ray:
            try:
                ray.init(address=None if address == "auto" else address, include_dashboard=False,
                         logging_level="warning")
            except (ConnectionError, ValueError, RuntimeError) as error:
                raise SweepError(f"cannot reach a Ray cluster at {address!r}: {error}") from None
        try:
            failures = _run_tasks(ray, pending, config, out, threads, runs, quiet)
        finally:
            if started_ray:
                ray.shutdown()
        if failures:
            raise SweepError(f"{len(failures)} unit(s) failed on Ray, the others are saved: {'; '.join(failures)}")
    return [runs[spec.name] for spec in config.agents]


def _run_tasks(ray, pending: list[Unit], config: ExperimentConfig, out: Path, threads: int,
               runs: dict[str, AgentRun], quiet: bool) -> list[str]:
    """Submit one task per pending unit, save each result as it arrives; the failures, one line each."""
    gpus = 1 if config.device.startswith("cuda") else 0
    task = ray.remote(num_cpus=threads, num_gpus=gpus, max_retries=0)(run_unit)
    units = {task.remote(unit, config, threads): unit for unit in pending}
    failures = []
    waiting = list(units)
    while waiting:
        (done,), waiting = ray.wait(waiting, num_returns=1)
        unit = units[done]
        name = unit.label(config)
        try:
            run, payload = ray.get(done)
        except ray.exceptions.RayError as error:
            cause = getattr(error, "cause", None) or error
            failures.append(f"{name}: {type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}")
            continue
        merged = save_unit(out, config, unit, run, payload)
        if merged is not None:
            runs[unit.spec.name] = merged
        if not quiet:
            print(f"{name}: finished on Ray, saved under {out} ({len(units) - len(waiting)}/{len(units)})",
                  file=sys.stderr)
    return failures
