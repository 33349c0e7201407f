"""The package as a user installs it (`pip install .`, not editable): built into a wheel, installed
into a fresh virtual environment and run from another folder, with nothing of the checkout on the
path.

The wheel is built from a copy of the files a release holds, without build isolation (so no
download: the test environment's setuptools builds it). The fresh environment gets the wheel by
pip, console scripts included, and borrows torch and the other dependencies from the test
environment through a path file: that folder is appended to its path, not made a site folder, so
an editable install of the checkout there is not seen.
"""

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parent.parent
RELEASE_FILES = ("pyproject.toml", "README.md", "vanir_torch", "envs", "train")


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the fresh environment's folder, an empty working folder)."""
    root = tmp_path_factory.mktemp("installed")
    source, wheels, venv, work = (root / name for name in ("source", "wheels", "venv", "work"))
    source.mkdir()
    work.mkdir()
    for name in RELEASE_FILES:
        if (REPOSITORY / name).is_dir():
            shutil.copytree(REPOSITORY / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(REPOSITORY / name, source / name)
    _pip("wheel", "--no-deps", "--no-build-isolation", "--wheel-dir", str(wheels), str(source))
    (wheel,) = wheels.glob("vanir_torch-*.whl")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = _python(venv)
    site_packages = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                   capture_output=True, text=True, check=True).stdout.strip()
    Path(site_packages, "test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _pip("--python", str(python), "install", "--no-deps", "--no-index", str(wheel))
    return venv, work


def _python(venv: Path) -> Path:
    return venv / ("Scripts" if os.name == "nt" else "bin") / "python"


def _pip(*arguments: str) -> None:
    command = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", "--quiet", *arguments]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"pip {' '.join(arguments[:3])} failed:\n{done.stdout}\n{done.stderr}"


def _run(installed, program: str, *args: str) -> subprocess.CompletedProcess:
    """Run the fresh environment's `program` (its python, or a console script) in the working folder."""
    venv, work = installed
    environment = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "PYTHONHOME")}
    executable = _python(venv) if program == "python" else _python(venv).parent / program
    return subprocess.run([str(executable), *args], cwd=work, env=environment, capture_output=True, text=True,
                          timeout=300)


def test_the_installed_copy_is_the_one_imported_and_registers_the_env(installed):
    venv, _ = installed
    done = _run(installed, "python", "-c", (
        "import importlib.resources, gymnasium, vanir_torch, vanir_torch.train, envs;"
        "print(vanir_torch.__file__); print(vanir_torch.train.__file__); print(envs.__file__);"
        "print(importlib.resources.files('vanir_torch.configs') / 'default.toml');"
        "print(gymnasium.make('vanir/LightWorld-v0').observation_space.shape)"
    ))
    assert done.returncode == 0, done.stderr
    *paths, shape = done.stdout.splitlines()
    for path in paths:  # the configs too: an editable install maps vanir_torch.configs to the checkout's train/
        assert Path(path).is_relative_to(venv) and Path(path).is_file(), path
    assert shape == "(17,)"


def test_the_installed_copy_names_a_shipped_config_and_runs_the_default_job(installed):
    _, work = installed
    printed = _run(installed, "python", "-m", "vanir_torch.train", "figure3_accuracy", "--print-config")
    assert printed.returncode == 0, printed.stderr
    assert "num_trials = 30" in printed.stdout.splitlines()

    out = work / "runs" / "tiny"
    tiny = ["--set", "num_trials=1", "--set", "exploration_steps=4", "--set", "evaluation_interval=2",
            "--set", "evaluation_samples=50", "--set", "task_steps=2", "--set", "combined_steps=2",
            "--set", "planner.num_simulations=2", "--set", "planner.parallel_rollouts=2",
            "--set", "planner.max_depth=2", "--no-record", "--quiet"]
    done = _run(installed, "python", "-m", "vanir_torch.train", *tiny, "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert (out / "summary.json").is_file() and (out / "vanir_v1_n3" / "model.pt").is_file()
    # the console scripts of the install: the same job, and the report of its folder
    scripted = _run(installed, "vanir-train", *tiny, "--out", str(work / "runs" / "scripted"))
    assert scripted.returncode == 0, scripted.stderr
    report = _run(installed, "vanir-report", str(out))
    assert report.returncode == 0 and "| vanir_v1_n3 |" in report.stdout, report.stderr
