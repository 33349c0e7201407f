"""The Ray sweep (`--ray`) writes the same metric files as the local one, and resumes the same way."""

import pytest

from tiny import TINY_BUDGET, set_args
from vanir_torch import train

TINY = TINY_BUDGET + [
    "exploration_steps=30", "evaluation_interval=10", "task_steps=5", "combined_steps=5",
    'agents=[{name = "vanir", variance_weight = 1.0}, {name = "table", kind = "tabular"}]',
]
METRIC_FILES = ["summary.json", "config.json"] + [
    f"{agent}/{name}" for agent in ("vanir", "table") for name in ("accuracy.csv", "exploration.csv", "rewards.csv")
]


def _train(out, *extra) -> int:
    return train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY), *extra])


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install -e '.[ray]' runs this test")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield
    ray.shutdown()


def test_a_ray_sweep_writes_the_local_sweeps_metric_files_and_resumes(local_ray, tmp_path):
    assert _train(tmp_path / "local") == 0
    assert _train(tmp_path / "ray", "--ray", "auto") == 0
    for name in METRIC_FILES:
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    for agent in ("vanir", "table"):  # the model checkpoints came back from the workers
        assert (tmp_path / "ray" / agent / "model.pt").exists()

    # resuming: a finished agent is loaded, not rerun; the missing one runs on Ray
    saved = (tmp_path / "ray" / "vanir" / "run.pt").stat().st_mtime_ns
    (tmp_path / "ray" / "table" / "run.pt").unlink()
    (tmp_path / "ray" / "summary.json").unlink()
    assert _train(tmp_path / "ray", "--ray", "auto") == 0
    assert (tmp_path / "ray" / "vanir" / "run.pt").stat().st_mtime_ns == saved
    for name in METRIC_FILES:
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name


def test_without_ray_installed_the_option_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # `import ray` now raises ImportError
    assert _train(tmp_path / "out", "--ray", "auto") == 2
    error = capsys.readouterr().err.strip()
    assert error == "error: --ray needs Ray: pip install vanir-torch[ray]"
