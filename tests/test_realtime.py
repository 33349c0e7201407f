"""RTMBA: the agent acts at a fixed rate while planning and learning run in their own threads."""

import torch

from envs.lightworld import LightWorld
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig
from vanir_torch.realtime import RealTimeRunner


def test_real_time_mode_acts_at_10_hz_and_every_experience_reaches_the_model():
    world = LightWorld("paper")
    config = TexploreVanirConfig(
        model=FactoredModelConfig(max_experiences=200),
        planner=PlannerConfig(num_simulations=8, parallel_rollouts=8, max_depth=10),
    )
    agent = TexploreVanirAgent(config, EnvSpec.of(world), num_trials=1, seed=0)
    result = RealTimeRunner(agent, world, hz=10.0, seed=0).run(steps=100)
    # the one timed assertion of the suite, with the generous tolerance the issue allows; and no
    # action late by 3 ticks or more (a stall caught up later leaves the mean interval at 0.1 s;
    # measured with both cores busy: at most 0.15 s late)
    assert abs(result.mean_action_interval - 0.1) <= 0.01, result.mean_action_interval
    lateness = result.action_times - 0.1 * torch.arange(100, dtype=torch.float64)
    assert lateness.max() < 0.3, lateness.max()
    assert result.experiences_learned == 100 and agent.model.num_experiences == 100
    assert result.planner_waves > 0
    # the model learned exactly the transitions the actor saw
    inputs = agent.model.inputs()[0]
    assert torch.equal(inputs[:, :17], result.states[:-1, 0])
    assert torch.equal(inputs[:, 17:].argmax(dim=1), result.actions[:, 0])
