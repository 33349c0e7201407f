"""The smallest budget that still runs every phase of the real entry point, shared by the CLI tests."""

TINY_BUDGET = [
    "num_trials=2",
    "evaluation_samples=100",
    "planner.num_simulations=4",
    "planner.parallel_rollouts=4",
    "planner.max_depth=4",
]


def set_args(overrides: list[str]) -> list[str]:
    """["a=1", "b=2"] -> ["--set", "a=1", "--set", "b=2"] for vanir_torch.train.main."""
    return [argument for override in overrides for argument in ("--set", override)]
