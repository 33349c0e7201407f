"""Forest fit / predict speed on Light World data: hard trees vs soft trees vs sklearn.

Run by hand: python benchmarks/forest.py [--experiences 1000] [--queries 5000] [--trials 1 30]
Prints one table (seconds, and sklearn / ours ratios) and the per-step incremental cost.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from envs.lightworld import LightWorld
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.model.hard import HardForest

try:  # the soft forest is written in parallel; compare against it when it exists
    from vanir_torch.model.soft import SoftForest
except ImportError:
    SoftForest = None


def random_agent_model(env, trials, steps, seed, policy="always"):
    """A FactoredForestModel filled with `steps` random-agent experiences per trial (not fitted)."""
    generator = torch.Generator().manual_seed(seed)
    model = FactoredForestModel(FactoredModelConfig(refit_policy=policy, max_experiences=steps), trials,
                                env.num_features, env.num_actions, env.feature_low, env.feature_high, seeds=seed)
    states = env.initial_states(trials, generator)
    for _ in range(steps):
        actions = torch.randint(0, env.num_actions, (trials,), generator=generator)
        next_states, _ = env.step(states, actions, generator)
        model.add(states, actions, next_states)
        states = next_states
    return model


def forest_problem(model):
    """The [G, N, D] problem the factored model hands its forest."""
    count, groups = model.num_experiences, model.num_trials * model.num_features
    inputs = model.inputs().unsqueeze(1).expand(-1, model.num_features, -1, -1).reshape(groups, count, -1)
    return (inputs, model._targets[:, :, :count].reshape(groups, count),
            model._tree_mask[:, :, :, :count].reshape(groups, model.config.num_trees, count),
            model.vocabulary.class_mask().reshape(groups, -1), model.forest_seeds)


def timed(function):
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def time_torch_forest(forest, problem, queries):
    fit = timed(lambda: forest.fit(*problem))
    predict = timed(lambda: forest.predict(queries))
    return fit, predict


def time_sklearn(problem, queries, trials, features):
    from sklearn.ensemble import RandomForestClassifier

    inputs, targets = problem[0].numpy(), problem[1].numpy()
    query_inputs = queries.numpy()
    forests = []
    start = time.perf_counter()
    for group in range(trials * features):  # sklearn has no batch: loop over trials and features
        forest = RandomForestClassifier(criterion="entropy", n_estimators=5, random_state=group)
        forests.append(forest.fit(inputs[group], targets[group]))
    fit = time.perf_counter() - start
    start = time.perf_counter()
    for group, forest in enumerate(forests):
        forest.predict_proba(query_inputs[group])
    return fit, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--experiences", type=int, default=1000)
    parser.add_argument("--queries", type=int, default=5000)
    parser.add_argument("--trials", type=int, nargs="+", default=[1, 30])
    parser.add_argument("--incremental-steps", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = LightWorld()
    print(f"{args.experiences} experiences/trial, {args.queries} queries, 17 features, m=5, {args.threads} threads")
    print(f"{'B':>4} {'model':>8} {'fit s':>9} {'predict s':>10} {'sk/ours fit':>12} {'sk/ours pred':>13}")
    for trials in args.trials:
        model = random_agent_model(env, trials, args.experiences, seed=trials)
        problem = forest_problem(model)
        generator = torch.Generator().manual_seed(0)
        states = env.sample_valid_states(args.queries, generator)
        actions = torch.randint(0, env.num_actions, (args.queries,), generator=generator)
        query_inputs = model.encode_inputs(states, actions)
        queries = query_inputs.expand(trials * env.num_features, -1, -1)
        results = {"hard": time_torch_forest(HardForest(), problem, queries)}
        if SoftForest is not None:
            results["soft"] = time_torch_forest(SoftForest(), problem, queries)
        results["sklearn"] = time_sklearn(problem, queries, trials, env.num_features)
        sk_fit, sk_predict = results["sklearn"]
        for name, (fit, predict) in results.items():
            print(f"{trials:>4} {name:>8} {fit:>9.3f} {predict:>10.3f} {sk_fit / fit:>12.2f} {sk_predict / predict:>13.2f}")

    for policy in ("on_surprise", "always"):
        trials, steps = max(args.trials), args.incremental_steps
        generator = torch.Generator().manual_seed(1)
        model = FactoredForestModel(FactoredModelConfig(refit_policy=policy, max_experiences=steps), trials,
                                    env.num_features, env.num_actions, env.feature_low, env.feature_high, seeds=1)
        states = env.initial_states(trials, generator)
        per_step = []
        for _ in range(steps):
            actions = torch.randint(0, env.num_actions, (trials,), generator=generator)
            next_states, _ = env.step(states, actions, generator)
            per_step.append(timed(lambda: (model.add(states, actions, next_states), model.fit())))
            states = next_states
        per_step = np.array(per_step)
        print(f"incremental add+fit, B={trials}, {policy}: total {per_step.sum():.2f} s over {steps} steps, "
              f"mean {per_step.mean() * 1e3:.1f} ms, last 100 mean {per_step[-100:].mean() * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
