"""The planner plans well with the true model: on Light World's exact dynamics and the task reward,
UCT earns most of the value-iteration optimum over the paper's 1000 steps."""

import torch

from envs.lightworld import LightWorld
from envs.optimal import optimal_task_reward
from vanir_torch.oracle_simulators import EnumeratedSimulator
from vanir_torch.planner import PlannerConfig, UCTPlanner

# The budget of the experiment configs under train/ (32 rollouts of depth 20 per step).
BUDGET = PlannerConfig(num_simulations=32, parallel_rollouts=32, max_depth=20)


def test_uct_on_the_exact_model_earns_70_percent_of_the_optimum():
    """Measured: 80.6% (this seed), 83.0, 82.4 and 78.7% (seeds 1-3); a planner that cannot plan
    the task's chain earns next to nothing."""
    world = LightWorld("paper")
    steps, trials = 1000, 10
    optimum = optimal_task_reward(world, steps)  # 48.90 for the paper preset
    simulator = EnumeratedSimulator(world, world.task_reward)
    planner = UCTPlanner(BUDGET, trials, world.num_actions)
    generator = torch.Generator().manual_seed(0)
    states = world.initial_states(trials, generator)
    total = torch.zeros(trials)
    for _ in range(steps):
        actions = planner.act(simulator, states, generator)
        states, rewards = world.step(states, actions, generator)
        total += rewards
    assert total.mean().item() >= 0.7 * optimum, (total.mean().item(), optimum)
