"""Every results file is written whole or not at all: a kill during a write leaves the old file."""

import gc
import os
import signal
import subprocess
import sys
import time

import pytest

from vanir_torch.experiment import ExperimentConfig
from vanir_torch.files import write_text_atomically
from vanir_torch.train import prepare_folder


def test_a_process_killed_while_writing_leaves_the_old_file_whole(tmp_path):
    """A real process, slowed at the disk flush so the kill lands mid-write, then SIGKILLed."""
    target = tmp_path / "config.json"
    target.write_text("old\n")
    child = subprocess.Popen([sys.executable, "-c", (
        "import os, sys, time\n"
        "from pathlib import Path\n"
        "from vanir_torch.files import write_text_atomically\n"
        "os.fsync = lambda fd: time.sleep(60)\n"
        "write_text_atomically(Path(sys.argv[1]), 'new ' * 100000)\n"
    ), str(target)])
    partial = tmp_path / "config.json.partial"
    deadline = time.monotonic() + 60
    while not (partial.exists() and partial.stat().st_size > 0) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert partial.exists(), "the child never started writing"
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    assert target.read_text() == "old\n"
    write_text_atomically(target, "new\n")  # the next write replaces it and the leftover partial
    assert target.read_text() == "new\n" and not partial.exists()


def test_a_results_folder_whose_config_write_failed_resumes_without_overwrite(tmp_path, monkeypatch):
    config = ExperimentConfig(num_trials=2)
    prepare_folder(tmp_path, config, overwrite=False)
    written = (tmp_path / "config.json").read_text()

    def crash(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError):
        prepare_folder(tmp_path, config, overwrite=False)  # the rerun's rewrite dies mid-way
    monkeypatch.undo()
    assert (tmp_path / "config.json").read_text() == written
    prepare_folder(tmp_path, config, overwrite=False)  # and the folder still belongs to its config


def test_a_truncated_saved_file_is_one_line_naming_it(tmp_path):
    """What a batch file (which has no checksum) gives when a kill or a bad copy cut it short."""
    import torch

    from vanir_torch.results import SavedFileError, load_saved

    path = tmp_path / "batch0.pt"
    torch.save({"run": {"name": "a"}, "model": None}, path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(SavedFileError) as caught:
        load_saved(path)
    text = str(caught.value)
    assert text.startswith(f"{path} cannot be read (") and "delete it" in text and "\n" not in text


@pytest.fixture
def tiny_disk(tmp_path):
    """A 256 KiB tmpfs (needs the right to mount: root on Linux; skipped elsewhere)."""
    import shutil as shell

    disk = tmp_path / "disk"
    disk.mkdir()
    if sys.platform != "linux" or os.geteuid() != 0 or shell.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root on Linux")
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("this machine does not let us mount a tmpfs")
    yield disk
    gc.collect()  # a failed torch.save's writer holds its deleted file open until it is collected
    subprocess.run(["umount", str(disk)], check=True)


def test_a_full_disk_is_one_line_naming_the_file_and_leaves_no_part(tiny_disk):
    """torch's zip writer says only 'unexpected pos' when the disk fills; we say which file."""
    import torch

    from vanir_torch.files import DiskFullError, write_atomically

    target = tiny_disk / "model.pt"
    with pytest.raises(DiskFullError) as caught:
        write_atomically(target, lambda partial: torch.save({"x": torch.zeros(200_000)}, partial))
    assert caught.value.strerror.startswith(f"the disk is full: {target} could not be written")
    assert not list(tiny_disk.iterdir())  # no .partial left behind


def test_a_run_whose_disk_fills_says_so_in_one_line(tiny_disk, capsys):
    from vanir_torch import train

    code = train.main(["--quiet", "--no-record", "--out", str(tiny_disk / "run"), "--set", "num_trials=2",
                       "--set", "exploration_steps=30", "--set", "evaluation_interval=30", "--set", "task_steps=0",
                       "--set", "combined_steps=0", "--set", "planner.num_simulations=4",
                       "--set", "planner.parallel_rollouts=4", "--set", "planner.max_depth=4"])
    error = capsys.readouterr().err
    assert code == 1 and error.startswith("error: the disk is full: ") and error.count("\n") == 1, error
    assert "vanir_v1_n3" in error and not list((tiny_disk / "run").glob("*.partial"))
