"""The package as a user installs it (`pip install .`, not editable): built into a wheel, installed
into a folder of its own and run from another folder, with nothing of the checkout on the path.

The wheel is built from a copy of the files a release holds, without build isolation (so no
download: the test environment's setuptools builds it) and installed with --no-deps (torch and the
other dependencies are the test environment's own).
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parent.parent
RELEASE_FILES = ("pyproject.toml", "README.md", "vanir_torch", "envs", "train")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the folder the wheel was installed into, an empty working folder)."""
    root = tmp_path_factory.mktemp("installed")
    source, wheels, target, work = (root / name for name in ("source", "wheels", "target", "work"))
    source.mkdir()
    work.mkdir()
    for name in RELEASE_FILES:
        if (REPOSITORY / name).is_dir():
            shutil.copytree(REPOSITORY / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(REPOSITORY / name, source / name)
    _pip("wheel", "--no-deps", "--no-build-isolation", "--wheel-dir", str(wheels), str(source))
    (wheel,) = wheels.glob("vanir_torch-*.whl")
    _pip("install", "--no-deps", "--no-index", "--target", str(target), str(wheel))
    return target, work


def _pip(*arguments: str) -> None:
    command = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", "--quiet", *arguments]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"pip {arguments[0]} failed:\n{done.stdout}\n{done.stderr}"


def _run(installed, *args: str) -> subprocess.CompletedProcess:
    target, work = installed
    # The installed copy first on the path (before an editable install's entry for the checkout;
    # the first test checks which copy is imported), and no working folder on it (PYTHONSAFEPATH).
    environment = {**os.environ, "PYTHONPATH": str(target), "PYTHONSAFEPATH": "1"}
    return subprocess.run([sys.executable, *args], cwd=work, env=environment, capture_output=True, text=True,
                          timeout=300)


def test_the_installed_copy_is_the_one_imported_and_registers_the_env(installed):
    target, _ = installed
    done = _run(installed, "-c", (
        "import importlib.resources, gymnasium, vanir_torch, vanir_torch.train, envs;"
        "print(vanir_torch.__file__); print(vanir_torch.train.__file__); print(envs.__file__);"
        "print(importlib.resources.files('vanir_torch.configs') / 'default.toml');"
        "print(gymnasium.make('vanir/LightWorld-v0').observation_space.shape)"
    ))
    assert done.returncode == 0, done.stderr
    *paths, shape = done.stdout.splitlines()
    for path in paths:  # the configs too: an editable install maps vanir_torch.configs to the checkout's train/
        assert Path(path).is_relative_to(target) and Path(path).is_file(), path
    assert shape == "(17,)"


def test_the_installed_copy_names_a_shipped_config_and_runs_the_default_job(installed):
    _, work = installed
    printed = _run(installed, "-m", "vanir_torch.train", "figure3_accuracy", "--print-config")
    assert printed.returncode == 0, printed.stderr
    assert "num_trials = 30" in printed.stdout.splitlines()

    out = work / "runs" / "tiny"
    done = _run(installed, "-m", "vanir_torch.train", "--set", "num_trials=1", "--set", "exploration_steps=4",
                "--set", "evaluation_interval=2", "--set", "evaluation_samples=50", "--set", "task_steps=2",
                "--set", "combined_steps=2", "--set", "planner.num_simulations=2",
                "--set", "planner.parallel_rollouts=2", "--set", "planner.max_depth=2",
                "--no-record", "--quiet", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert (out / "summary.json").is_file() and (out / "vanir_v1_n3" / "model.pt").is_file()
