"""A run killed with SIGKILL and started again with the same command ends with the same results."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tiny import TINY_BUDGET, set_args

TINY = TINY_BUDGET + [
    "exploration_steps=40", "evaluation_interval=20", "task_steps=5", "combined_steps=0",
    'agents=[{name = "first", kind = "random"}, {name = "second", variance_weight = 1.0}, '
    '{name = "third", kind = "tabular"}]',
]
RESULT_FILES = ["summary.json", "config.json"] + [
    f"{agent}/{name}"
    for agent in ("first", "second", "third")
    for name in ("accuracy.csv", "exploration.csv", "rewards.csv")
]


def _as_in_a_terminal() -> None:
    """A child's Ctrl-C as a terminal's foreground job has it: the default action. The tests may
    run as a background job, which is started ignoring SIGINT, and a child inherits that."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _command(out: Path) -> list[str]:
    return [sys.executable, "-m", "vanir_torch.train", "--quiet", "--no-record", "--out", str(out), *set_args(TINY)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The tiny sweep run once, uninterrupted: what every interrupted run must end with."""
    folder = tmp_path_factory.mktemp("resume") / "reference"
    subprocess.run(_command(folder), check=True, capture_output=True, timeout=600)
    return folder


def test_a_sweep_killed_mid_way_resumes_to_the_same_results(tmp_path, reference):

    interrupted = tmp_path / "interrupted"
    process = subprocess.Popen(_command(interrupted), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    # kill it soon after the first agent is saved (the second may be saved too; the third is not)
    while not (interrupted / "first" / "run.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert (interrupted / "first" / "run.pt").exists()
    assert not (interrupted / "third" / "run.pt").exists()

    saved_first = (interrupted / "first" / "run.pt").stat().st_mtime_ns
    subprocess.run(_command(interrupted), check=True, capture_output=True, timeout=600)
    assert (interrupted / "first" / "run.pt").stat().st_mtime_ns == saved_first  # skipped, not redone
    for name in RESULT_FILES:
        assert (interrupted / name).read_bytes() == (reference / name).read_bytes(), name
    assert not list(interrupted.glob("*.partial"))


def _flip_a_bit(out):
    damaged = out / "second" / "run.pt"
    content = bytearray(damaged.read_bytes())
    content[len(content) // 2] ^= 0x10  # torch's zip reader checks no CRC: this loaded silently once
    damaged.write_bytes(bytes(content))


def _copy_another_agent(out):
    shutil.rmtree(out / "second")
    shutil.copytree(out / "first", out / "second")  # consistent checksums, the wrong agent


# (a truncated run.pt fails the same checksum as a flipped bit; a truncated file without a
# checksum, a batch file, is test_atomic_writes' case)
@pytest.mark.parametrize(
    "damage", [_flip_a_bit, _copy_another_agent], ids=["one bit flipped", "another agent's folder"]
)
def test_a_damaged_saved_run_stops_the_rerun_in_one_line_naming_it_and_deleting_it_reruns_that_agent(
        tmp_path, reference, damage):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    finished = {name: (out / name).read_bytes() for name in RESULT_FILES}
    damage(out)
    rerun = subprocess.run(_command(out), capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 2
    assert "Traceback" not in rerun.stderr
    errors = [line for line in rerun.stderr.splitlines() if line.startswith("error")]
    assert len(errors) == 1 and str(out / "second") in errors[0] and "delete" in errors[0], rerun.stderr
    assert (out / "first" / "run.pt").exists()  # nothing finished was touched
    shutil.rmtree(out / "second")
    subprocess.run(_command(out), check=True, capture_output=True, timeout=600)
    for name, content in finished.items():
        assert (out / name).read_bytes() == content, name


def test_ctrl_c_says_so_in_one_line_exits_130_and_the_rerun_finishes_the_same(tmp_path):
    """SIGINT to the terminal's whole process group, driver and workers, as Ctrl-C sends it. The
    sweep explores 400 steps, so that it is still running 3 s after it starts on a fast machine
    (the 40 steps of the other tests end in about 3 s on two idle cores)."""
    longer = ["--processes", "2", "--set", "exploration_steps=400", "--set", "evaluation_interval=100"]
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"
    subprocess.run(_command(reference) + longer, check=True, capture_output=True, timeout=600)
    command = _command(interrupted) + longer
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, preexec_fn=_as_in_a_terminal)
    deadline = time.monotonic() + 600
    while not (interrupted / "config.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(3.0)  # the workers are running their units
    os.killpg(process.pid, signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert [line for line in stderr.splitlines() if line.strip()] == [
        "interrupted; rerun the same command to resume (finished agents are kept)"]
    subprocess.run(command, check=True, capture_output=True, timeout=600)
    for name in RESULT_FILES:
        assert (interrupted / name).read_bytes() == (reference / name).read_bytes(), name


# A Ctrl-C that lands in the driver while it starts its workers: inside the start of one (while
# it spawns the process) or between two. An earlier runner ignored SIGINT there, so a loaded
# machine lost it and the run finished with exit code 0.
_CTRL_C_WHILE_THE_POOL_STARTS = """
import os, signal, sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import popen_spawn_posix
from vanir_torch import train

def ctrl_c_before(method):
    def patched(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return method(*args, **kwargs)
    return patched

def ctrl_c_after(method):
    def patched(*args, **kwargs):
        result = method(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)
        return result
    return patched

if sys.argv[1] == "inside a worker's start":
    popen_spawn_posix.Popen._launch = ctrl_c_before(popen_spawn_posix.Popen._launch)
else:
    ProcessPoolExecutor.submit = ctrl_c_after(ProcessPoolExecutor.submit)
sys.exit(train.main(sys.argv[2:]))
"""


@pytest.mark.parametrize("when", ["inside a worker's start", "after the first worker started"])
def test_a_ctrl_c_while_the_workers_start_is_not_lost_and_leaves_no_worker_behind(tmp_path, when):
    out = tmp_path / "interrupted"
    arguments = _command(out)[3:] + ["--processes", "2"]  # train's arguments, after "python -m vanir_torch.train"
    driver = subprocess.Popen([sys.executable, "-c", _CTRL_C_WHILE_THE_POOL_STARTS, when, *arguments],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                              preexec_fn=_as_in_a_terminal)
    _, stderr = driver.communicate(timeout=600)
    assert driver.returncode == 130, stderr
    assert [line for line in stderr.splitlines() if line.strip()] == [
        "interrupted; rerun the same command to resume (finished agents are kept)"]
    # The driver's session holds its workers: none outlives it (a dead one not yet reaped, state Z, has ended).
    session = subprocess.run(["ps", "-o", "stat=,args=", "-s", str(driver.pid)], capture_output=True, text=True)
    assert [process for process in session.stdout.splitlines() if not process.lstrip().startswith("Z")] == []
    assert not list(out.glob("*/run.pt"))  # stopped before any unit was saved (the rerun: the test above)


def test_a_run_started_ignoring_ctrl_c_as_a_background_job_ignores_it_in_every_process(tmp_path, reference):
    """A background job of a shell is started with SIGINT ignored, so that a Ctrl-C in the
    terminal does not stop it: the driver and its workers keep ignoring it, and the run finishes."""
    out = tmp_path / "background"
    ignoring = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731
    process = subprocess.Popen(_command(out) + ["--processes", "2"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=ignoring)
    deadline = time.monotonic() + 600
    while not (out / "config.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    for _ in range(10):  # Ctrl-C to the whole group, as the pool starts and while its workers run
        time.sleep(0.3)
        if process.poll() is not None:
            break
        os.killpg(process.pid, signal.SIGINT)
    _, stderr = process.communicate(timeout=600)
    assert process.returncode == 0, stderr
    for name in RESULT_FILES:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
