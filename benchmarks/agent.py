"""Wall time and peak memory of TEXPLORE-VANIR (v=1, n=3) exploring Light World, by where the time goes.

    python benchmarks/agent.py                      # B=1 and B=30, 1000 steps, 32 rollouts x depth 20
    python benchmarks/agent.py --trials 30 --steps 200 --budgets 32x20 8x8
    python benchmarks/agent.py --trials 30 --processes 1 2    # also the 30 trials as 2 batches of 15 at once
    python benchmarks/agent.py --trials 30 --steps 150 --models independent dependent
    python benchmarks/agent.py --trials 30 --steps 100 --forests hard soft     # the soft forest beside the hard
    python benchmarks/agent.py --trials 1 10 30 100 --plot cost.png   # how a step's cost grows (a figure)

Each (budget, batch size) runs in its own process (so peak memory is its own). With P processes, the
B trials run as P batches in P processes at the same time (`--set trial_batches=P` with
`--processes P` in `vanir_torch.train`): the wall time is the slowest batch's, the memory the sum of
their peaks, the other columns a batch's mean. Printed per run: the planning budget (rollouts x
depth per step), total wall time, seconds in planning (UCT + model queries), in the intrinsic
rewards (part of planning), in the model refit, simulated model steps per second of planning (all
trials together: B x steps x rollouts x depth / planning seconds), peak resident memory, and the mean step time in
three windows of the run (how a step's cost grows with the number of experiences), and a hash
of the actions taken (equal hashes: the same run, so a pure speed-up keeps it). `--plot PATH`
also draws, per batch size B, the step time against the number of experiences (planning, of it the
intrinsic rewards, and the refit, each averaged over 50 steps) and the mean step time against B
(one process per run). For
comparison: the authors' C++ needs about 100 s and 10-17 GB for ONE 1000-step trial at its default
10 Hz.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import resource
import subprocess
import sys
import time


class AgentRun:
    """One TEXPLORE-VANIR run on Light World, stepped by the caller: `step()` acts and learns once
    and returns where that step's time went (seconds of planning, of it the intrinsic rewards, and
    of the model's add + refit); `actions` hashes the actions taken so far."""

    def __init__(self, trials: int, simulations: int, depth: int, seed: int, dependent: bool = False,
                 forest: str = "hard") -> None:
        import torch

        from vanir_torch.allocator import keep_freed_memory

        keep_freed_memory()  # as a training unit runs (`runner.run_unit`)
        torch.set_num_threads(1)
        from envs.lightworld import LightWorld
        from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
        from vanir_torch.environment import EnvSpec
        from vanir_torch.model.factored import FactoredModelConfig
        from vanir_torch.planner import PlannerConfig

        self._torch = torch
        with torch.inference_mode():  # as `experiment.run_agent` runs
            self.world = LightWorld("paper")
            planner = PlannerConfig(num_simulations=simulations, parallel_rollouts=simulations, max_depth=depth)
            config = TexploreVanirConfig(planner=planner, model=FactoredModelConfig(dependent=dependent),
                                         forest=forest)
            self.agent = TexploreVanirAgent(config, EnvSpec.of(self.world), trials, seed)
            self.generator = torch.Generator().manual_seed(seed)
            self.states = self.world.initial_states(trials, self.generator)
        self._rewards_s = 0.0

        def timed(method):  # the intrinsic rewards' share of planning
            def run(*args, **kwargs):
                started = time.perf_counter()
                result = method(*args, **kwargs)
                self._rewards_s += time.perf_counter() - started
                return result
            return run

        self.agent.simulator.variance = timed(self.agent.simulator.variance)
        self.agent.simulator.novelty = timed(self.agent.simulator.novelty)
        self._actions_taken = hashlib.sha256()

    def step(self) -> dict[str, float]:
        """One action and its experience: {"planning": s, "rewards": s, "refit": s}."""
        with self._torch.inference_mode():
            rewards_before = self._rewards_s
            started = time.perf_counter()
            actions = self.agent.act(self.states, self.generator)
            acted = time.perf_counter()
            next_states, rewards = self.world.step(self.states, actions, self.generator)
            observe_start = time.perf_counter()
            self.agent.observe(self.states, actions, next_states, rewards)
            done = time.perf_counter()
            self._actions_taken.update(actions.cpu().numpy().astype("int64").tobytes())
            self.states = next_states
        return {"planning": acted - started, "rewards": self._rewards_s - rewards_before,
                "refit": done - observe_start}

    @property
    def actions(self) -> str:
        return self._actions_taken.hexdigest()[:12]


def measure(trials: int, steps: int, simulations: int, depth: int, seed: int, dependent: bool = False,
            forest: str = "hard") -> dict:
    run = AgentRun(trials, simulations, depth, seed, dependent, forest)
    step_times, per_step_ms = [], {"planning": [], "rewards": [], "refit": []}
    started = time.perf_counter()
    for _ in range(steps):
        step_start = time.perf_counter()
        seconds = run.step()
        step_times.append(time.perf_counter() - step_start)
        for part, value in seconds.items():
            per_step_ms[part].append(1000 * value)
    total = time.perf_counter() - started
    thirds = [step_times[i * steps // 3 : (i + 1) * steps // 3] for i in range(3)]
    return {
        "trials": trials,
        "steps": steps,
        "budget": f"{simulations}x{depth}",
        "model": "dependent" if dependent else "independent",
        "forest": forest,
        "wall_s": total,
        "planning_s": sum(per_step_ms["planning"]) / 1000,
        "rewards_s": sum(per_step_ms["rewards"]) / 1000,
        "refit_s": sum(per_step_ms["refit"]) / 1000,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "step_ms_by_third": [1000 * sum(part) / max(len(part), 1) for part in thirds],
        "actions": run.actions,
        "per_step_ms": per_step_ms,
    }


def run_batches(trials: int, processes: int, steps: int, budget: str, seed: int, model: str = "independent",
                forest: str = "hard") -> dict:
    """The B trials as P near-equal batches, all P child processes at once; batch k's seed is
    seed + k * 2**32, as in `vanir_torch.experiment`, so no two batches share a trial's seed."""
    sizes = [trials // processes + (batch < trials % processes) for batch in range(processes)]
    children = [
        subprocess.Popen([sys.executable, __file__, "--child", "--trials", str(size), "--steps", str(steps),
                          "--budgets", budget, "--seed", str(seed + batch * 2**32), "--models", model,
                          "--forests", forest],
                         stdout=subprocess.PIPE, text=True)
        for batch, size in enumerate(sizes)
    ]
    results = []
    for child in children:
        output, _ = child.communicate()
        if child.returncode != 0:
            for other in children:
                other.kill()
            raise SystemExit(f"a benchmark child failed with exit code {child.returncode}")
        results.append(json.loads(output.strip().splitlines()[-1]))
    mean = lambda key: sum(result[key] for result in results) / processes  # noqa: E731
    return {
        "trials": trials, "processes": processes, "steps": steps, "budget": budget, "model": model, "forest": forest,
        "wall_s": max(result["wall_s"] for result in results),
        "planning_s": mean("planning_s"), "rewards_s": mean("rewards_s"), "refit_s": mean("refit_s"),
        "peak_mb": sum(result["peak_mb"] for result in results),
        "step_ms_by_third": [
            sum(parts) / processes for parts in zip(*(r["step_ms_by_third"] for r in results), strict=True)
        ],
        "actions": "+".join(result["actions"] for result in results),
        "per_step_ms": {  # a batch's mean
            part: [sum(values) / processes for values in zip(*(r["per_step_ms"][part] for r in results), strict=True)]
            for part in ("planning", "rewards", "refit")
        },
    }


def _mean_ms(row: dict, part: str) -> float:
    """A run's mean ms per step in `part` ("planning", "rewards" or "refit")."""
    return sum(row["per_step_ms"][part]) / len(row["per_step_ms"][part])


def _window_means(values: list[float], window: int) -> list[float]:
    """The means of consecutive windows of `window` values (the last may be shorter)."""
    return [sum(values[start:start + window]) / len(values[start:start + window])
            for start in range(0, len(values), window)]


def plot_cost(rows: list[dict], path: str, window: int = 50) -> None:
    """Step time against the number of experiences, per batch size (planning, of it the intrinsic
    rewards, and the refit; means over `window` steps), and the mean step time against B."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    single = [row for row in rows if row["processes"] == 1]
    if not single:
        raise SystemExit("--plot needs runs in one process (--processes 1)")
    figure, (by_step, by_batch) = plt.subplots(1, 2, figsize=(11, 5.5), constrained_layout=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for index, row in enumerate(single):
        colour = colours[index % len(colours)]
        steps = len(row["per_step_ms"]["planning"])
        centre = [start + min(window, steps - start) / 2 for start in range(0, steps, window)]
        windowed = lambda part, row=row: _window_means(row["per_step_ms"][part], window)  # noqa: E731
        label = f"B = {row['trials']}, {row['budget']}, {row['model']}"
        by_step.plot(centre, windowed("planning"), color=colour, label=f"{label}: planning")
        by_step.plot(centre, windowed("rewards"), color=colour, linestyle=":", label="  of it, intrinsic rewards")
        by_step.plot(centre, windowed("refit"), color=colour, linestyle="--", label="  model add + refit")
    by_step.set_xlabel("experiences (steps taken)")
    by_step.set_ylabel(f"ms per step (mean over {window} steps)")
    by_step.set_title("A step's cost as the model grows")
    by_step.set_ylim(bottom=0)
    figure.legend(*by_step.get_legend_handles_labels(), loc="outside lower center", ncol=len(single), fontsize=7)
    for group in sorted({(row["budget"], row["model"]) for row in single}):
        chosen = sorted((row for row in single if (row["budget"], row["model"]) == group), key=lambda r: r["trials"])
        batch = [row["trials"] for row in chosen]
        by_batch.plot(batch, [_mean_ms(row, "planning") + _mean_ms(row, "refit") for row in chosen], marker="o",
                      label=f"{group[0]}, {group[1]}: step")
        by_batch.plot(batch, [_mean_ms(row, "refit") for row in chosen], marker="s", linestyle="--",
                      label=f"{group[0]}, {group[1]}: add + refit")
    by_batch.set_xscale("log")
    sizes = sorted({row["trials"] for row in single})
    by_batch.set_xticks(sizes, [str(size) for size in sizes])
    by_batch.minorticks_off()
    by_batch.set_ylim(bottom=0)
    by_batch.set_xlabel("trials in one batch, B")
    by_batch.set_ylabel(f"mean ms per step over {single[0]['steps']} steps")
    by_batch.set_title("A step's cost against the batch size (1 thread)")
    by_batch.legend(fontsize=7, loc="upper left")
    figure.suptitle("TEXPLORE-VANIR v=1, n=3 exploring Light World (benchmarks/agent.py)", fontsize=10)
    figure.savefig(path, dpi=150)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, nargs="+", default=[1, 30])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--budgets", nargs="+", default=["32x20"], help="planning budgets, rollouts x depth per step")
    parser.add_argument("--processes", type=int, nargs="+", default=[1],
                        help="run the B trials as P batches in P processes at once (one row per P)")
    parser.add_argument("--models", nargs="+", default=["independent"], choices=["independent", "dependent"],
                        help="the forest model's features: independent (paper) or dependent (chained)")
    parser.add_argument("--forests", nargs="+", default=["hard"], choices=["hard", "soft"],
                        help="the trees: hard (C4.5-style, the default) or soft (the same trees routed softly)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plot", metavar="PATH", help="also draw the cost figure to PATH (.png or .svg)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    budgets = []
    for budget in args.budgets:
        try:
            simulations, depth = (int(part) for part in budget.split("x"))
        except ValueError:
            parser.error(f"a budget is ROLLOUTSxDEPTH, e.g. 32x20; got {budget!r}")
        budgets.append((simulations, depth))
    if args.child:
        print(json.dumps(measure(args.trials[0], args.steps, *budgets[0], args.seed, args.models[0] == "dependent",
                                 args.forests[0])))
        return
    for trials in args.trials:
        for processes in args.processes:
            if not 1 <= processes <= trials:
                parser.error(f"--processes must be in [1, B={trials}], got {processes}")
    rows = [
        run_batches(trials, processes, args.steps, budget, args.seed, model, forest)
        for forest in args.forests for model in args.models for budget in args.budgets for trials in args.trials
        for processes in args.processes
    ]
    print("TEXPLORE-VANIR v=1 n=3, Light World (paper), 1 thread per process; budget: rollouts x depth per step; "
          "sim k/s: simulated model steps per second of planning, all trials together")
    header = (f"{'forest':>6} {'model':>11} {'budget':>7} {'B':>3} {'procs':>5} {'steps':>6} {'wall s':>8} "
              f"{'plan s':>8} {'rewards s':>10} {'refit s':>8} {'sim k/s':>8} {'peak MB':>8}  {'actions':>12}  "
              "step ms (1st/2nd/3rd third)")
    print(header)
    for row in rows:
        thirds = " / ".join(f"{value:.0f}" for value in row["step_ms_by_third"])
        simulations, depth = (int(part) for part in row["budget"].split("x"))
        simulated = row["trials"] * row["steps"] * simulations * depth / max(row["planning_s"], 1e-9) / 1000
        print(f"{row['forest']:>6} {row['model']:>11} {row['budget']:>7} {row['trials']:>3} {row['processes']:>5} "
              f"{row['steps']:>6} {row['wall_s']:>8.1f} {row['planning_s']:>8.1f} {row['rewards_s']:>10.1f} "
              f"{row['refit_s']:>8.1f} {simulated:>8.0f} {row['peak_mb']:>8.0f}  {row['actions']:>12}  {thirds}")
    print("authors' C++ (paper setting): ~100 s and 10-17 GB for one 1000-step trial")
    if args.plot:
        plot_cost(rows, args.plot)


if __name__ == "__main__":
    main()
