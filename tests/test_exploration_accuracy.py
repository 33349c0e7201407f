"""TEXPLORE-VANIR's exploration pays off in model accuracy (paper Fig. 3): after 1000 steps of
Light World without external reward, v=1, n=3 with hard forests has a more accurate model than a
random agent learning the same kind of model.

The planning budget is smaller than the figure configs' (8 rollouts of depth 8 per step instead of
32 of depth 20) so that the test stays about two minutes; the paper's claim is about exploration,
and this budget explores at least as well (docs/reproduction.md has both, at 30 trials).
"""

from vanir_torch.config import from_dict
from vanir_torch.experiment import ExperimentConfig, experiment_domain, run_agent


def test_vanir_v1_n3_ends_with_a_more_accurate_model_than_random_after_1000_steps():
    config = from_dict(ExperimentConfig, {
        "preset": "paper", "num_trials": 10, "seed": 0,
        "exploration_steps": 1000, "task_steps": 0, "combined_steps": 0,
        "evaluation_interval": 1000, "evaluation_samples": 2000,
        "planner": {"num_simulations": 8, "parallel_rollouts": 8, "max_depth": 8},
        "agents": [
            {"name": "vanir_v1_n3", "kind": "texplore_vanir", "variance_weight": 1.0, "novelty_weight": 3.0},
            {"name": "random", "kind": "random"},
        ],
    })
    domain = experiment_domain(config)
    final = {}
    for spec in config.agents:
        run, _ = run_agent(spec, config, domain, show_progress=False)
        assert run.accuracy_steps[-1] == 1000
        final[spec.name] = run.accuracy_per_feature[-1]  # [B] one model per trial
    vanir, random = final["vanir_v1_n3"].mean().item(), final["random"].mean().item()
    assert vanir > random, (vanir, random)
