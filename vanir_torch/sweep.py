"""Run the agents of a config as one Ray task each (`python -m vanir_torch.train CONFIG --ray auto`).

An agent (one batch of `num_trials` trials) is the unit of work, as in the local loop of
`vanir_torch.train`: each task builds its own Light World and accuracy probe, runs
`experiment.run_agent` and hands back the `AgentRun` and the model's checkpoint
(`checkpoint.model_payload`, plain CPU tensors). The driver saves every result with
`results.save_agent_run` as it arrives, into the same results folder, and skips agents saved
earlier, so a killed Ray sweep resumes like a local one, and a sweep may be resumed either way.
Ray is an optional extra: `pip install vanir-torch[ray]`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from vanir_torch.checkpoint import CheckpointError, model_from_payload, model_payload
from vanir_torch.experiment import AgentRun, AgentSpec, ExperimentConfig, run_agent
from vanir_torch.results import to_cpu, load_agent_run, save_agent_run


class SweepError(RuntimeError):
    """The Ray sweep could not run (Ray missing, no cluster) or some of its agents failed."""


def run_agent_task(spec: AgentSpec, config: ExperimentConfig, threads: int) -> tuple[AgentRun, dict | None]:
    """One agent's batch of trials, as a Ray worker runs it: the run (CPU tensors) and the model's
    checkpoint payload (None for a model checkpoints do not hold)."""
    from envs.lightworld import LightWorld
    from vanir_torch.evaluation import AccuracyProbe

    torch.set_num_threads(threads)
    world = LightWorld(config.preset, device=config.device)
    probe = AccuracyProbe(world, config.evaluation_samples, seed=config.seed)
    run, agent = run_agent(spec, config, world, probe, show_progress=False)
    try:
        payload = None if agent.model is None else model_payload(agent.model, getattr(agent, "seen", None))
    except CheckpointError:
        payload = None  # IAC's regions
    return AgentRun(**to_cpu(vars(run))), payload


def run_on_ray(config: ExperimentConfig, out: Path, address: str, threads: int = 1, quiet: bool = False) -> list[AgentRun]:
    """Every agent of `config` as a Ray task; returns the runs in config order.

    address: "auto" connects to the cluster named by RAY_ADDRESS or started by `ray start` on this
    machine, else starts a local Ray; anything else is a cluster address ("host:6379",
    "ray://host:10001"). A Ray already initialised in this process is used as it is.
    """
    try:
        import ray
    except ImportError:
        raise SweepError("--ray needs Ray: pip install vanir-torch[ray]") from None

    runs = {spec.name: load_agent_run(out / spec.name) for spec in config.agents}
    pending = [spec for spec in config.agents if runs[spec.name] is None]
    if not quiet:
        for spec in config.agents:
            if runs[spec.name] is not None:
                print(f"{spec.name}: finished earlier, loaded from {out / spec.name}", file=sys.stderr)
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
            raise SweepError(f"{len(failures)} agent(s) failed on Ray, the others are saved: {'; '.join(failures)}")
    return [runs[spec.name] for spec in config.agents]


def _run_tasks(ray, pending: list[AgentSpec], config: ExperimentConfig, out: Path, threads: int,
               runs: dict, quiet: bool) -> list[str]:
    """Submit one task per pending agent, save each result as it arrives; the failures, one line each."""
    gpus = 1 if config.device.startswith("cuda") else 0
    task = ray.remote(num_cpus=threads, num_gpus=gpus, max_retries=0)(run_agent_task)
    names = {task.remote(spec, config, threads): spec.name for spec in pending}
    failures = []
    waiting = list(names)
    while waiting:
        (done,), waiting = ray.wait(waiting, num_returns=1)
        name = names[done]
        try:
            run, payload = ray.get(done)
        except ray.exceptions.RayError as error:
            cause = getattr(error, "cause", None) or error
            failures.append(f"{name}: {type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}")
            continue
        model, seen = model_from_payload(payload) if payload is not None else (None, None)
        save_agent_run(run, out / name, model=model, seen=seen)
        runs[name] = run
        if not quiet:
            print(f"{name}: finished on Ray, saved to {out / name} ({len(names) - len(waiting)}/{len(names)})",
                  file=sys.stderr)
    return failures
