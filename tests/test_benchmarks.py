"""benchmarks/ab.py: its interval on hand-made timings, and the real script on a tiny budget."""

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
AB = ROOT / "benchmarks" / "ab.py"


def _ab_module():
    spec = importlib.util.spec_from_file_location("ab", AB)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_ratio_interval_of_hand_made_timings():
    ab = _ab_module()
    # B twice as slow in every step: the ratio 2 and no spread.
    assert ab.log_ratio_interval([1.0] * 100, [2.0] * 100) == pytest.approx((2.0, 2.0, 2.0))
    # Two windows with log ratios log 2 and log 0.5: mean 0, stdev sqrt(2) log 2, t(1) = 12.71.
    # (The total times' ratio would be 1.25; the windows' geometric mean is 1.)
    ratio, low, high = ab.log_ratio_interval([1.0] * 100, [2.0] * 50 + [0.5] * 50)
    half = 12.706 * math.sqrt(2.0) * math.log(2.0) / math.sqrt(2.0)
    assert ratio == pytest.approx(1.0)
    assert (low, high) == pytest.approx((math.exp(-half), math.exp(half)))
    # Student's t beyond the table (df = 10, 30: 2.228, 2.042).
    assert ab._t_quantile(10) == pytest.approx(2.228, abs=0.003)
    assert ab._t_quantile(30) == pytest.approx(2.042, abs=0.003)


def test_ab_runs_the_working_tree_against_itself_and_reports_the_runs_actions():
    result = subprocess.run(
        [sys.executable, str(AB), ".", ".", "--trials", "1", "--steps", "100", "--budget", "2x2"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "the same actions: yes" in result.stdout
    # Each version's hash is that of the same run stepped in one process of its own (AgentRun sets
    # the process's allocator and threads, so not in this one).
    stepped_alone = subprocess.run(
        [sys.executable, "-c", "import sys; sys.path.insert(0, 'benchmarks'); from agent import AgentRun; "
         "run = AgentRun(1, 2, 2, 0); [run.step() for _ in range(100)]; print(run.actions)"],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=True,
    ).stdout.strip()
    rows = [line.split() for line in result.stdout.splitlines() if line.split()[:2] in (["A", "."], ["B", "."])]
    assert [row[-1] for row in rows] == [stepped_alone, stepped_alone]


def test_ab_names_a_version_that_is_neither_a_folder_nor_a_revision():
    result = subprocess.run([sys.executable, str(AB), ".", "no-such-revision-xyz"], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode != 0
    assert "'no-such-revision-xyz' is neither a folder nor a git revision" in result.stderr
