"""Two versions of the package side by side, step by step: which is faster, with an interval.

    python benchmarks/ab.py HEAD~3 HEAD                       # two commits (git revisions)
    python benchmarks/ab.py main . --steps 300 --budget 8x8   # main against the working tree
    python benchmarks/ab.py HEAD . --trials 30 --steps 1000 --budget 32x20

This machine's speed drifts by tens of percent within minutes, so two runs one after the other,
or even at once on its two cores, can disagree about a 20% change. Here each version runs
TEXPLORE-VANIR on Light World (`agent.AgentRun`, one thread) in its own process, and the two take
turns: one step of A, one step of B (B first on odd steps), the other idle meanwhile, so both meet
the same machine. Printed: each version's planning and refit seconds, the ratio B / A of each (the
geometric mean of its 50-step windows' ratios) with a 95% t interval, and whether the two took
the same actions (a pure speed-up keeps them). A version is a
git revision (exported with `git archive` to a temporary folder) or a folder, `.` for the working
tree as it is; each process imports `vanir_torch` and `envs` from its version, this script and
`agent.py` from the working tree, so very old revisions may not fit its `AgentRun`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
WINDOW = 50  # steps per window of the planning ratio's interval


def source_tree(version: str, folder: Path) -> Path:
    """A folder holding `version`'s package: the folder itself, or the git revision exported to
    `folder`."""
    if Path(version).is_dir():
        return Path(version).resolve()
    folder.mkdir()
    try:
        archive = subprocess.run(["git", "archive", version], cwd=HERE.parent, capture_output=True)
        why = archive.stderr.decode().strip() if archive.returncode != 0 else ""
    except FileNotFoundError:
        why = "git not found"
    if why:
        raise SystemExit(f"ab.py: {version!r} is neither a folder nor a git revision ({why})")
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder.resolve()  # as the workers' module paths are: the temporary folder may be a link


def worker(args: argparse.Namespace) -> None:
    """Step on every line read from stdin; answer each with the step's seconds as JSON."""
    sys.path.insert(0, str(HERE))
    import envs
    import vanir_torch
    from agent import AgentRun

    simulations, depth = (int(part) for part in args.budget.split("x"))
    run = AgentRun(args.trials, simulations, depth, args.seed)
    for _ in sys.stdin:
        seconds = run.step()
        print(json.dumps({**seconds, "actions": run.actions, "packages": [vanir_torch.__file__, envs.__file__]}),
              flush=True)


def start(tree: Path, args: argparse.Namespace) -> subprocess.Popen:
    search_path = os.pathsep.join(filter(None, [str(tree), os.environ.get("PYTHONPATH")]))  # the version first
    environment = {**os.environ, "PYTHONPATH": search_path}
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--worker", "--trials", str(args.trials), "--budget",
         args.budget, "--seed", str(args.seed)],
        cwd=tree, env=environment, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )


def one_step(process: subprocess.Popen, name: str) -> dict:
    try:
        process.stdin.write("step\n")
        process.stdin.flush()
        line = process.stdout.readline()
    except OSError:  # the worker ended: its pipe is closed
        line = ""
    if not line:
        raise SystemExit(f"ab.py: version {name}'s process ended (exit code {process.wait()})")
    return json.loads(line)


def _t_quantile(df: int) -> float:
    """Student's t at 97.5% with df degrees of freedom: a table to 9, then the Cornish-Fisher
    expansion around the normal's 1.96 (within 0.003 from df = 10)."""
    table = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
    if df in table:
        return table[df]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def log_ratio_interval(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """The ratio of b's times to a's, as the geometric mean of its full windows' ratios, and its
    95% t interval (a window's time ratio is a product of the machine's drift and the versions'
    difference, so the windows' log ratios are averaged)."""
    ratios = [math.log(sum(b[i:i + WINDOW]) / sum(a[i:i + WINDOW])) for i in range(0, len(a) - WINDOW + 1, WINDOW)]
    centre = statistics.mean(ratios)
    if len(ratios) < 2:
        return math.exp(centre), math.nan, math.nan
    half = _t_quantile(len(ratios) - 1) * statistics.stdev(ratios) / math.sqrt(len(ratios))
    return math.exp(centre), math.exp(centre - half), math.exp(centre + half)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("versions", nargs="*", metavar="VERSION", help="A and B: git revisions or folders")
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--budget", default="32x20", help="rollouts x depth per step")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    try:
        simulations, depth = (int(part) for part in args.budget.split("x"))
    except ValueError:
        parser.error(f"a budget is ROLLOUTSxDEPTH, e.g. 32x20; got {args.budget!r}")
    if args.worker:
        worker(args)
        return
    if len(args.versions) != 2:
        parser.error("give two versions, A and B")
    if args.steps < 2 * WINDOW:
        parser.error(f"--steps must be at least {2 * WINDOW} (two {WINDOW}-step windows for the interval)")
    with tempfile.TemporaryDirectory(prefix="vanir-ab-") as scratch:
        trees = [source_tree(version, Path(scratch) / name) for name, version in zip("AB", args.versions, strict=True)]
        processes = [start(tree, args) for tree in trees]
        seconds = [{"planning": [], "refit": []}, {"planning": [], "refit": []}]
        actions = ["", ""]
        try:
            for step in range(args.steps):
                for index in ((0, 1) if step % 2 == 0 else (1, 0)):
                    answer = one_step(processes[index], "AB"[index])
                    for package in answer["packages"] if step == 0 else []:
                        if trees[index] not in Path(package).resolve().parents:
                            raise SystemExit(f"ab.py: version {'AB'[index]} imported {package}, "
                                             f"not from {trees[index]}")
                    for part in ("planning", "refit"):
                        seconds[index][part].append(answer[part])
                    actions[index] = answer["actions"]
                if (step + 1) % 50 == 0:
                    print(f"  step {step + 1} of {args.steps}", file=sys.stderr, flush=True)
        finally:
            for process in processes:
                try:
                    process.stdin.close()
                except OSError:  # a worker that ended
                    pass
                process.wait()
    print(f"TEXPLORE-VANIR v=1 n=3, Light World, B = {args.trials}, {args.budget}, {args.steps} steps, "
          "one thread each, A and B taking turns step by step")
    print(f"{'':>2} {'version':>20} {'planning s':>11} {'refit s':>8}  actions")
    for name, version, part, hashed in zip("AB", args.versions, seconds, actions, strict=True):
        print(f"{name:>2} {version:>20} {sum(part['planning']):>11.1f} {sum(part['refit']):>8.1f}  {hashed}")
    ratios = []
    for part in ("planning", "refit"):
        ratio, low, high = log_ratio_interval(seconds[0][part], seconds[1][part])
        ratios.append(f"{part} {ratio:.3f} ({low:.3f}-{high:.3f})")
    print(f"B / A, the windows' geometric mean and its 95% interval ({args.steps // WINDOW} windows of {WINDOW} "
          f"steps): {', '.join(ratios)}; the same actions: {'yes' if actions[0] == actions[1] else 'NO'}")


if __name__ == "__main__":
    main()
