"""Trial batches and local worker processes: the numbers depend on the config, not on where units ran."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tiny import TINY_BUDGET, set_args
from vanir_torch import experiment, runner, train
from vanir_torch.checkpoint import load_model
from vanir_torch.experiment import (
    BATCH_SEED_STRIDE,
    COMBINED_PHASE,
    EXPLORATION_PHASE,
    AgentRun,
    AgentSpec,
    ExperimentConfig,
    agent_seed,
    batch_sizes,
    merge_runs,
)
from vanir_torch.results import load_agent_run

TINY = TINY_BUDGET + [
    "num_trials=3", "trial_batches=2", "exploration_steps=20", "evaluation_interval=10", "task_steps=4",
    "combined_steps=4", 'agents=[{name = "vanir"}, {name = "table", kind = "tabular"}]',
]
METRIC_FILES = ["summary.json"] + [
    f"{agent}/{name}" for agent in ("vanir", "table") for name in ("accuracy.csv", "exploration.csv", "rewards.csv")
]


def _train(out, *extra) -> int:
    return train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY), *extra])


def test_trials_split_into_near_equal_batches_larger_first():
    assert batch_sizes(ExperimentConfig(num_trials=5, trial_batches=2)) == [3, 2]
    assert batch_sizes(ExperimentConfig(num_trials=30, trial_batches=4)) == [8, 8, 7, 7]
    assert batch_sizes(ExperimentConfig(num_trials=3, trial_batches=3)) == [1, 1, 1]
    with pytest.raises(ValueError, match="trial_batches=4 is more than num_trials=3"):
        ExperimentConfig(num_trials=3, trial_batches=4)


def test_every_agent_phase_and_batch_has_its_own_streams():
    """Names with equal character sums (v1_n3 / v3_n1, v1_n0 / v0_n1) and the two phases get seeds
    whose trials (seed + b, b < 1000) never overlap; batch k is k strides on; the derivation is
    pinned, so a config and seed give the same numbers in every version."""
    names = ["vanir_v1_n3", "vanir_v3_n1", "vanir_v1_n0", "vanir_v0_n1", "vanir_v1_n1", "random"]
    seeds = sorted(agent_seed(0, name, phase, batch) for name in names
                   for phase in (EXPLORATION_PHASE, COMBINED_PHASE) for batch in range(3))
    assert all(later - earlier >= 1000 for earlier, later in zip(seeds, seeds[1:], strict=False))
    third_batch = agent_seed(0, "random", EXPLORATION_PHASE, 2)
    assert third_batch == agent_seed(0, "random", EXPLORATION_PHASE) + 2 * BATCH_SEED_STRIDE
    assert agent_seed(1, "random", EXPLORATION_PHASE) != agent_seed(0, "random", EXPLORATION_PHASE)
    assert agent_seed(0, "random", EXPLORATION_PHASE) == 3124577646586564285


def test_merging_joins_every_table_along_the_trial_axis():
    def run(first_trial, trials):
        values = torch.arange(first_trial, first_trial + trials, dtype=torch.float32)
        table = values.expand(4, trials).clone()  # [T, B]: each column is its trial's index
        return AgentRun(
            "agent", accuracy_steps=[0, 2], accuracy_joint=[values, values + 10], accuracy_per_feature=[values, values],
            states=values.view(1, -1, 1).expand(5, trials, 2).clone(), actions=table.long(),
            press_category=table.long(),
            variance_reward=table, novelty_reward=table, task_rewards=table, combined_rewards=None,
            map_cells=torch.zeros(3, 3, dtype=torch.long), map_steps=[0, 4],
            curiosity_maps=values.view(1, -1, 1).expand(2, trials, 3).clone(), error_maps=None,
            seconds={"exploration": 1.5, "task": 0.25},
        )

    merged = merge_runs([run(0, 2), run(2, 1)])
    assert merged.accuracy_steps == [0, 2]
    assert torch.equal(merged.accuracy_joint[1], torch.tensor([10.0, 11.0, 12.0]))
    assert torch.equal(merged.states[:, :, 0], torch.arange(3.0).expand(5, 3))
    for name in ("actions", "press_category", "variance_reward", "novelty_reward", "task_rewards"):
        assert torch.equal(getattr(merged, name)[3].double(), torch.arange(3.0, dtype=torch.float64)), name
    assert merged.combined_rewards is None and merged.error_maps is None
    assert merged.map_steps == [0, 4] and merged.map_cells.shape == (3, 3)
    assert torch.equal(merged.curiosity_maps[1, :, 0], torch.arange(3.0))
    assert merged.seconds == {"exploration": 3.0, "task": 0.5}


def test_worker_processes_give_the_same_numbers_as_one_process(tmp_path, monkeypatch):
    pool_settings = {}

    class RecordedPool(runner.ProcessPoolExecutor):
        def __init__(self, *args, **kwargs):
            pool_settings.update(kwargs)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(runner, "ProcessPoolExecutor", RecordedPool)
    assert _train(tmp_path / "here") == 0
    assert _train(tmp_path / "pool", "--processes", "2") == 0
    # its workers end with it (test_a_local_worker_ends_when_its_driver_is_killed)
    # and take Ctrl-C as the driver does (a driver ignoring it, as a background job, has workers ignoring it)
    interruptible = signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
    assert pool_settings["initializer"] is runner.exit_with_parent
    assert pool_settings["initargs"] == (os.getpid(), 1.0, interruptible)
    for name in METRIC_FILES:
        assert (tmp_path / "pool" / name).read_bytes() == (tmp_path / "here" / name).read_bytes(), name
    run = load_agent_run(tmp_path / "pool" / "vanir")
    assert run.actions.shape == (20, 3) and run.task_rewards.shape == (4, 3)
    for batch, trials in enumerate([2, 1]):  # one checkpoint per batch, with that batch's trials
        model, seen = load_model(tmp_path / "pool" / "vanir" / f"model-batch{batch}.pt")
        assert model.num_trials == trials and seen is not None
    assert not list((tmp_path / "pool").glob("*.batches"))


# A driver with one pool worker set up as `run_locally` sets its workers up: the worker reports
# its pid, then runs a long unit; the driver waits.
_DRIVER = """
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from vanir_torch.runner import exit_with_parent

if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(1, context, initializer=exit_with_parent, initargs=(os.getpid(), 0.05))
    worker = pool.submit(os.getpid).result()
    pool.submit(time.sleep, 120)
    open(sys.argv[1], "w").write(str(worker))
    time.sleep(120)
"""


def _running(pid: int) -> bool:
    """Whether process pid exists and has not exited (a zombie has; its reaper may be slow)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process table in /proc")
def test_a_local_worker_ends_when_its_driver_is_killed(tmp_path):
    """A driver killed outright (SIGKILL; SIGTERM is not caught either) leaves no worker running
    its unit for nobody."""
    pid_file = tmp_path / "worker.pid"
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER, str(pid_file)], cwd=Path(__file__).parents[1])
    worker = None
    try:
        deadline = time.monotonic() + 60
        while not pid_file.exists() and driver.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        assert _running(worker)
        driver.kill()
        driver.wait()
        deadline = time.monotonic() + 10
        while _running(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _running(worker)
    finally:
        driver.kill()
        if worker is not None and _running(worker):
            subprocess.run(["kill", "-9", str(worker)])


def test_the_batches_are_independent_runs_with_their_own_streams(tmp_path):
    # two batches of one trial each: without their own seeds they would be copies of each other
    assert _train(tmp_path / "run", "--set", "num_trials=2") == 0
    exploration = load_agent_run(tmp_path / "run" / "vanir")
    assert exploration.actions.shape == (20, 2)
    assert not torch.equal(exploration.actions[:, 0], exploration.actions[:, 1])


def test_merging_refuses_batches_of_different_runs():
    with pytest.raises(ValueError, match="cannot merge the batches of different runs: 'b'"):
        merge_runs([AgentRun("a"), AgentRun("b")])
    with pytest.raises(ValueError, match=r"accuracy steps \[0, 5\]"):
        merge_runs([AgentRun("a", accuracy_steps=[0, 10]), AgentRun("a", accuracy_steps=[0, 5])])
    with pytest.raises(ValueError, match=r"map steps \[\]"):  # e.g. a batch saved before the maps existed
        merge_runs([AgentRun("a", map_steps=[0, 100]), AgentRun("a")])


def test_an_interrupted_run_keeps_its_finished_batches(tmp_path, monkeypatch):
    real_run_agent = experiment.run_agent
    calls = []

    def failing_second_batch(spec, config, domain, show_progress=True, batch=0):
        calls.append((spec.name, batch))
        if spec.name == "table" and batch == 1:
            raise KeyboardInterrupt  # as if the run were stopped here
        return real_run_agent(spec, config, domain, show_progress, batch)

    monkeypatch.setattr("vanir_torch.runner.run_agent", failing_second_batch)
    assert _train(tmp_path / "run") == 130  # interrupted: said in one line, the exit code of SIGINT
    assert (tmp_path / "run" / "vanir" / "run.pt").exists()
    assert (tmp_path / "run" / "table.batches" / "batch0.pt").exists()
    assert not (tmp_path / "run" / "table").exists()

    def counted(spec, config, domain, show_progress=True, batch=0):
        calls.append((spec.name, batch))
        return real_run_agent(spec, config, domain, show_progress, batch)

    calls.clear()
    monkeypatch.setattr("vanir_torch.runner.run_agent", counted)
    assert _train(tmp_path / "run") == 0
    assert calls == [("table", 1)]  # only the unfinished batch ran again
    assert _train(tmp_path / "clean") == 0
    for name in METRIC_FILES:
        assert (tmp_path / "run" / name).read_bytes() == (tmp_path / "clean" / name).read_bytes(), name
    assert not (tmp_path / "run" / "table.batches").exists()


def test_a_run_stopped_after_its_last_batch_but_before_the_merge_is_merged_on_the_rerun(tmp_path, monkeypatch):
    assert _train(tmp_path / "clean") == 0

    def stop(*args):
        raise KeyboardInterrupt  # the run stops right before merging the first agent's batches

    monkeypatch.setattr(runner, "_merge_batches", stop)
    assert _train(tmp_path / "run") == 130  # interrupted: said in one line, the exit code of SIGINT
    monkeypatch.undo()
    assert sorted(path.name for path in (tmp_path / "run" / "vanir.batches").iterdir()) == ["batch0.pt", "batch1.pt"]
    assert _train(tmp_path / "run") == 0
    for name in METRIC_FILES:
        assert (tmp_path / "run" / name).read_bytes() == (tmp_path / "clean" / name).read_bytes(), name
    assert not list((tmp_path / "run").glob("*.batches"))


def test_bad_process_counts_are_refused(tmp_path, capsys):
    assert _train(tmp_path / "run", "--processes", "0") == 2
    assert "--processes must be >= 1, got 0" in capsys.readouterr().err
    assert _train(tmp_path / "run", "--processes", "2", "--ray", "auto") == 2
    assert "--processes 2 and --ray exclude each other" in capsys.readouterr().err


def _worker_ends_as_on_ctrl_c(*args):
    os._exit(130)  # what a worker's SIGINT handler does (`exit_with_parent`)


def _worker_crashes(*args):
    os._exit(3)


@pytest.mark.parametrize("unit, raised", [(_worker_ends_as_on_ctrl_c, KeyboardInterrupt),
                                          (_worker_crashes, runner.RunnerError)])
def test_workers_ended_by_a_ctrl_c_the_driver_missed_mean_an_interrupted_run(tmp_path, monkeypatch, unit, raised):
    """A Ctrl-C that ends the workers but not the driver (sent to the workers alone): the driver
    reports an interrupt, not broken units, and a worker that crashed otherwise is still a failure."""
    config = ExperimentConfig(agents=(AgentSpec("a", kind="random"), AgentSpec("b", kind="random")), num_trials=2,
                              exploration_steps=2, task_steps=0, combined_steps=0, evaluation_samples=10)
    monkeypatch.setattr(runner, "run_unit", unit)  # the workers import it from this module by name
    with pytest.raises(raised):
        runner.run_locally(config, tmp_path, domain=None, processes=2, show_progress=False)
