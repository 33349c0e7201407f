"""Forest fit / predict speed on Light World data: hard trees vs soft trees vs sklearn.

Run by hand (1 thread, as the agent runs):
    python benchmarks/forest.py [--experiences 1000] [--queries 5000] [--trials 1 30]
Prints one table per trial count B (seconds, the best of --repeats runs each, taken in turns so
that both libraries see the same machine; sklearn / ours ratios). "predict" is every tree's
distribution (`predict`, what the planner's variance reward needs), "mean" the forest mean only
(`predict_mean`, what the accuracy metric needs). Their sklearn baselines give the same outputs:
each tree's `predict_proba` (inputs checked once per forest; every result kept, as `predict`
returns them all) for "predict", the forest's
`predict_proba` (the forest mean) for "mean"; before `3381d48` both columns were measured
against the forest's `predict_proba`. Then the accuracy metric's cost (one call of a new `AccuracyProbe` on --queries
state-actions, which asks `predict_mean`; and a call every 25 steps of a learning random agent,
by the same probe, whose memos keep the leaves of the trees not regrown since, against a new
probe's), the planner's predict cost
(S queries per trial through `FactoredForestModel.predict`) and the per-step add + fit cost of
both refit policies.

Freed memory is kept in the process (`vanir_torch.allocator.keep_freed_memory`, as the training
entry point does; for both libraries, which run in this one process); `--system-allocator` leaves
glibc's default, which hands large freed blocks back to the system.

The hard forest is fitted and queried the way `FactoredForestModel` calls it: one copy of a
trial's inputs serves its F forests (`rows`). sklearn fits one RandomForestClassifier(entropy,
5 trees) per trial and feature, in a loop (it has no batch). The soft forest grows the same
trees as the hard one and routes the queries softly (its default temperature).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from envs.lightworld import LightWorld
from vanir_torch.allocator import keep_freed_memory
from vanir_torch.evaluation import AccuracyProbe
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.model.hard import HardForest
from vanir_torch.model.soft import SoftForest


class RandomWalk:
    """A random agent in each of `trials` trials of `env`; `step()` -> one experience per trial."""

    def __init__(self, env, trials, seed):
        self.env, self.generator = env, torch.Generator().manual_seed(seed)
        self.states = env.initial_states(trials, self.generator)

    def step(self):
        """(states [B, F], actions [B], next states [B, F]), and the walk moves on."""
        actions = torch.randint(0, self.env.num_actions, (self.states.shape[0],), generator=self.generator)
        next_states, _ = self.env.step(self.states, actions, self.generator)
        experience, self.states = (self.states, actions, next_states), next_states
        return experience


def random_agent_model(env, trials, steps, seed, policy="on_surprise", room=0):
    """A FactoredForestModel filled with `steps` random-agent experiences per trial (not fitted),
    with room for `room` more, and the walk that made them (to go on with)."""
    model = FactoredForestModel(FactoredModelConfig(refit_policy=policy, max_experiences=steps + room), trials,
                                env.num_features, env.num_actions, env.feature_low, env.feature_high, seeds=seed)
    walk = RandomWalk(env, trials, seed)
    for _ in range(steps):
        model.add(*walk.step())
    return model, walk


def forest_problem(model, experiences=None):
    """The problem the factored model hands its forest: (inputs [B, N, D], targets [G, N],
    tree_mask [G, m, N], class_mask [G, K], seeds [G]) and rows [G] (group -> trial)."""
    count, groups = experiences or model.num_experiences, model.num_trials * model.num_features
    problem = (model.inputs()[:, :count], model._targets[:, :, :count].reshape(groups, count),
               model._tree_mask[:, :, :, :count].reshape(groups, model.config.num_trees, count),
               model.vocabulary.class_mask().reshape(groups, -1), model.forest_seeds)
    return problem, torch.arange(model.num_trials).repeat_interleave(model.num_features)


def timed(function):
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def time_hard(problem, rows, queries):
    forest = HardForest()
    fit = timed(lambda: forest.fit(*problem, rows=rows))
    predict = timed(lambda: forest.predict(queries, rows=rows))  # includes building the node table
    mean = timed(lambda: forest.predict_mean(queries, rows=rows))
    return fit, predict, mean


def time_soft(problem, rows, queries):
    forest = SoftForest()
    fit = timed(lambda: forest.fit(*problem, rows=rows))
    predict = timed(lambda: forest.predict(queries, rows=rows))
    mean = timed(lambda: forest.predict_mean(queries, rows=rows))
    return fit, predict, mean


def time_sklearn(problem, rows, queries):
    from sklearn.ensemble import RandomForestClassifier

    inputs, targets, rows = problem[0].numpy(), problem[1].numpy(), rows.numpy()
    query_inputs = queries.numpy()
    forests = []
    start = time.perf_counter()
    for group, row in enumerate(rows):  # sklearn has no batch: loop over trials and features
        forest = RandomForestClassifier(criterion="entropy", n_estimators=5, random_state=group)
        forests.append(forest.fit(inputs[row], targets[group]))
    fit = time.perf_counter() - start
    # Every tree's distribution, kept, as `predict` gives them: sklearn's fastest way, each tree's
    # predict_proba on inputs checked and converted once (not once per tree).
    start = time.perf_counter()
    every_tree = []
    for forest, row in zip(forests, rows, strict=True):
        checked = np.ascontiguousarray(query_inputs[row], dtype=np.float32)
        every_tree.extend(tree.predict_proba(checked, check_input=False) for tree in forest.estimators_)
    predict = time.perf_counter() - start
    del every_tree
    start = time.perf_counter()
    for forest, row in zip(forests, rows, strict=True):
        forest.predict_proba(query_inputs[row])
    mean = time.perf_counter() - start
    return fit, predict, mean  # predict_proba is the forest mean


def time_probe_while_learning(env, trials, experiences, queries, probes=4, every=25):
    """Seconds per probe call as the metric runs: every `every` steps of a learning random agent
    (add + fit per step), after `experiences` experiences; (the same probe, whose memos keep the
    leaves of the trees not regrown since its last call; a new probe, which walks every tree)."""
    model, walk = random_agent_model(env, trials, experiences, seed=trials, room=probes * every)
    model.fit()
    probe = AccuracyProbe(env, queries, seed=0)
    probe.accuracy(model)
    again, fresh = [], []
    for call in range(probes):
        for _ in range(every):
            model.add(*walk.step())
            model.fit()
        new_probe = AccuracyProbe(env, queries, seed=0)
        timings = [(again, probe), (fresh, new_probe)]
        for seconds, scorer in timings[:: 1 if call % 2 == 0 else -1]:  # in turns: the first pays any table rebuild
            seconds.append(timed(lambda scorer=scorer: scorer.accuracy(model)))
    return float(np.mean(again)), float(np.mean(fresh))


def time_planner_predict(model, env, planner_queries, repeats=200):
    """Seconds per `model.predict(states [B, S, F], actions [B, S])` on a fitted model."""
    generator = torch.Generator().manual_seed(2)
    trials = model.num_trials
    states = env.sample_valid_states(trials * planner_queries, generator).view(trials, planner_queries, -1)
    actions = torch.randint(0, env.num_actions, (trials, planner_queries), generator=generator)
    for _ in range(10):
        model.predict(states, actions)
    return timed(lambda: [model.predict(states, actions) for _ in range(repeats)]) / repeats


def time_incremental(env, trials, steps, policy):
    """Seconds of add + fit at each of `steps` random-agent steps."""
    model = FactoredForestModel(FactoredModelConfig(refit_policy=policy, max_experiences=steps), trials,
                                env.num_features, env.num_actions, env.feature_low, env.feature_high, seeds=1)
    walk = RandomWalk(env, trials, seed=1)
    per_step = []
    for _ in range(steps):
        experience = walk.step()
        per_step.append(timed(lambda experience=experience: (model.add(*experience), model.fit())))
    return np.array(per_step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiences", type=int, default=1000)
    parser.add_argument("--queries", type=int, default=5000)
    parser.add_argument("--trials", type=int, nargs="+", default=[1, 30])
    parser.add_argument("--planner-queries", type=int, default=16)
    parser.add_argument("--incremental-steps", type=int, default=1000, help="steps of the on_surprise run")
    parser.add_argument("--always-steps", type=int, default=200, help="steps of the always run (a full fit each)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="fits and predicts timed per model (the best is shown)")
    parser.add_argument("--system-allocator", action="store_true",
                        help="leave malloc's default (freed memory handed back to the system)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    kept = not args.system_allocator and keep_freed_memory()
    torch.set_num_threads(args.threads)
    env = LightWorld()
    print(f"{args.queries} queries/trial, 17 features, m=5, {args.threads} thread(s), "
          f"freed memory {f'kept (blocks below {kept >> 20} MB)' if kept else 'returned (the system default)'}")
    print(f"{'B':>3} {'N':>5} {'model':>8} {'fit s':>8} {'predict s':>10} {'mean s':>8} "
          f"{'sk/ours fit':>12} {'sk/ours pred':>13} {'sk/ours mean':>13}")
    planner, probe_seconds, probe_learning = {}, {}, {}
    for trials in args.trials:
        model, _ = random_agent_model(env, trials, args.experiences, seed=trials)
        generator = torch.Generator().manual_seed(0)
        states = env.sample_valid_states(args.queries, generator)
        actions = torch.randint(0, env.num_actions, (args.queries,), generator=generator)
        queries = model.encode_inputs(states, actions).expand(trials, -1, -1)
        sizes = [(args.experiences, "hard"), (args.experiences, "soft"), (args.experiences, "sklearn")]
        # Each model in turn, `repeats` rounds; the best time of each.
        best: dict[tuple[int, str], tuple[float, ...]] = {}
        for _ in range(args.repeats):
            for experiences, name in sizes:
                problem, rows = forest_problem(model, experiences)
                timer = {"hard": time_hard, "soft": time_soft, "sklearn": time_sklearn}[name]
                seconds = timer(problem, rows, queries)  # fit, predict, mean
                previous = best.get((experiences, name), (math.inf,) * 3)
                best[experiences, name] = tuple(map(min, seconds, previous))
        for experiences, name in sizes:
            fit, predict, mean = best[experiences, name]
            sk_fit, sk_predict, sk_mean = best[experiences, "sklearn"]
            print(f"{trials:>3} {experiences:>5} {name:>8} {fit:>8.3f} {predict:>10.3f} {mean:>8.3f} "
                  f"{sk_fit / fit:>12.2f} {sk_predict / predict:>13.2f} {sk_mean / mean:>13.2f}", flush=True)
        model.fit()
        planner[trials] = time_planner_predict(model, env, args.planner_queries)
        # Empty memos: every tree walked.
        new_probes = [AccuracyProbe(env, args.queries, seed=0) for _ in range(args.repeats)]
        probe_seconds[trials] = min(
            timed(lambda new_probe=new_probe, model=model: new_probe.accuracy(model)) for new_probe in new_probes
        )
        probe_learning[trials] = time_probe_while_learning(env, trials, args.experiences, args.queries)
    for trials, seconds in probe_seconds.items():
        print(f"accuracy probe (a new one), B={trials}, {args.queries} state-actions, N={args.experiences}: "
              f"{seconds:.3f} s/call")
    for trials, (again, fresh) in probe_learning.items():
        print(f"accuracy probe every 25 steps of a learning random agent, B={trials}, N={args.experiences}+: "
              f"{again:.3f} s/call (its memos), {fresh:.3f} s/call (a new probe)")
    for trials, seconds in planner.items():
        print(f"planner predict, B={trials}, S={args.planner_queries}, N={args.experiences}: "
              f"{seconds * 1e3:.2f} ms/call")

    trials = max(args.trials)
    for policy, steps in (("on_surprise", args.incremental_steps), ("always", args.always_steps)):
        per_step = time_incremental(env, trials, steps, policy)
        print(f"add+fit per step, B={trials}, {policy}, {steps} steps: mean {per_step.mean() * 1e3:.1f} ms, "
              f"last 100 mean {per_step[-100:].mean() * 1e3:.1f} ms, total {per_step.sum():.1f} s", flush=True)


if __name__ == "__main__":
    main()
