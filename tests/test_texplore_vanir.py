"""The TEXPLORE-VANIR agent's learning step: which trials' planner values are cleared."""

import torch

from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.environment import EnvSpec
from vanir_torch.planner import PlannerConfig
from vanir_torch.rewards import planning_reward


def test_planner_values_are_cleared_only_where_the_model_or_the_novelty_reward_changed(world):
    config = TexploreVanirConfig(planner=PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=3))
    agent = TexploreVanirAgent(config, EnvSpec.of(world), num_trials=2, seed=0)
    cleared = []
    agent.planner.reset = lambda trials: cleared.append(trials.clone())
    model_changed = torch.tensor([False, False])
    agent.model.fit = lambda: model_changed.clone()  # the model answers "no tree changed"
    generator = torch.Generator().manual_seed(0)
    states = world.initial_states(2, generator)
    actions = torch.tensor([0, 1])
    next_states, rewards = world.step(states, actions, generator)

    agent.observe(states, actions, next_states, rewards)  # new pairs in both trials: novelty changed
    assert cleared[-1].tolist() == [True, True]
    agent.observe(states, actions, next_states, rewards)  # the same pairs again, model unchanged
    assert cleared[-1].tolist() == [False, False]
    other = actions.clone()
    other[1] = 2  # trial 1 tries another action: only its novelty reward changes
    agent.observe(states, other, next_states, rewards)
    assert cleared[-1].tolist() == [False, True]
    model_changed[0] = True  # trial 0's model changes on a repeated pair
    agent.observe(states, other, next_states, rewards)
    assert cleared[-1].tolist() == [True, False]


def test_without_the_novelty_reward_only_model_changes_clear_values(world):
    config = TexploreVanirConfig(novelty_weight=0.0,
                                 planner=PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=3))
    agent = TexploreVanirAgent(config, EnvSpec.of(world), num_trials=2, seed=0)
    cleared = []
    agent.planner.reset = lambda trials: cleared.append(trials.clone())
    agent.model.fit = lambda: torch.tensor([True, False])
    generator = torch.Generator().manual_seed(1)
    states = world.initial_states(2, generator)
    actions = torch.tensor([3, 4])
    next_states, rewards = world.step(states, actions, generator)
    agent.observe(states, actions, next_states, rewards)
    assert cleared[-1].tolist() == [True, False]


def test_every_decision_fits_in_the_prediction_cache(world):
    """make_room empties each table that could not take a whole decision's queries, so no miss of
    a decision finds its table full (it would not be kept, and be asked of the model again)."""
    planner = PlannerConfig(num_simulations=6, parallel_rollouts=4, max_depth=4)
    assert planner.queries_per_plan == (4 + 2) * 4  # waves of 4 and 2 rollouts, 4 steps each
    config = TexploreVanirConfig(planner=planner, prediction_cache=2 * planner.queries_per_plan)
    agent = TexploreVanirAgent(config, EnvSpec.of(world), num_trials=2, seed=0)
    fit = agent.model.fit
    agent.model.fit = lambda: fit() & False  # refit, but keep the caches from step to step
    table = agent.simulator.cache.table
    insert, refused = table.insert, []

    def recording_insert(codes):  # the cache inserts every query of a step at once
        slots, added = insert(codes)
        refused.append(int((slots < 0).sum()))
        return slots, added

    table.insert = recording_insert
    generator = torch.Generator().manual_seed(0)
    states = world.initial_states(2, generator)
    for _ in range(6):
        actions = agent.act(states, generator)
        next_states, rewards = world.step(states, actions, generator)
        agent.observe(states, actions, next_states, rewards)
        states = next_states
    assert len(refused) > 0 and sum(refused) == 0
    assert int(table.size.max()) > 0


def test_the_prediction_cache_grows_to_fit_a_decision(world):
    planner = PlannerConfig(num_simulations=32, parallel_rollouts=32, max_depth=200)  # 6400 queries a decision
    agent = TexploreVanirAgent(TexploreVanirConfig(planner=planner), EnvSpec.of(world), num_trials=1, seed=0)
    assert agent.simulator.cache.table.capacity == 16384  # the first power of two >= 2 * 6400
    small = TexploreVanirAgent(TexploreVanirConfig(planner=PlannerConfig(num_simulations=4, parallel_rollouts=4,
                                                                         max_depth=4)), EnvSpec.of(world), 1, 0)
    assert small.simulator.cache.table.capacity == 4096  # the configured size already fits
    odd = TexploreVanirConfig(prediction_cache=5000, planner=small.planner_config)
    assert TexploreVanirAgent(odd, EnvSpec.of(world), 1, 0).simulator.cache.table.capacity == 8192  # a power of two


def test_the_task_phase_runs_through_the_agent_and_updates_its_seen_set_when_learning(world):
    explore = PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=3)
    task = PlannerConfig(num_simulations=6, parallel_rollouts=3, max_depth=2)
    agent = TexploreVanirAgent(TexploreVanirConfig(planner=explore), EnvSpec.of(world), num_trials=2, seed=0)
    generator = torch.Generator().manual_seed(3)
    states = world.initial_states(2, generator)
    for learn in (False, True):
        performer = agent.task_agent(world.task_reward, learn=learn, planner=task)
        assert performer is agent and agent.planner.config == task
        assert agent.simulator.weights.variance == agent.simulator.weights.novelty == 0.0
        seen_before, experiences_before = agent.seen.counts().clone(), agent.model.num_experiences
        actions = performer.act(states, generator)
        next_states, rewards = world.step(states, actions, generator)
        performer.observe(states, actions, next_states, rewards)
        assert agent.model.num_experiences == experiences_before + learn
        assert agent.seen.counts().tolist() == (seen_before + learn).tolist()  # each pair was new
        states = next_states


def test_the_task_reward_enters_the_plan_with_the_agents_external_weight(world):
    task = PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=3)
    config = TexploreVanirConfig(external_weight=10.0, planner=task)
    agent = TexploreVanirAgent(config, EnvSpec.of(world), num_trials=2, seed=0)
    generator = torch.Generator().manual_seed(5)
    states = world.initial_states(2, generator)
    next_rooms = torch.tensor([1.0, 0.0])  # trial 0 leaves room 0 for room 1, trial 1 stays
    for intrinsic in (False, True):
        agent.set_task(world.task_reward, intrinsic=intrinsic, learn=False, planner=task)
        simulator = agent.simulator
        assert simulator.reward_range == 10.0 + intrinsic * (1.0 + 3.0)  # v D + n delta, each term at most v, n
        next_states = states.clone()
        next_states[:, 4] = next_rooms
        external = simulator.external_reward(states, torch.zeros(2, dtype=torch.int64), next_states)
        assert external.tolist() == [1.0, 0.0]
        reward = planning_reward(simulator.weights, torch.zeros(2), torch.zeros(2), external)
        assert reward.tolist() == [10.0, 0.0]


def test_a_task_on_another_agents_model_is_planned_without_touching_that_agents_planner(world):
    from vanir_torch.agents.random_agent import RandomAgent, RandomAgentConfig

    explorer = RandomAgent(RandomAgentConfig(), EnvSpec.of(world), num_trials=2, seed=0)
    task = PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=3)
    performer = explorer.task_agent(world.task_reward, learn=True, planner=task)
    assert performer.model is explorer.model and performer.planner.config == task
    generator = torch.Generator().manual_seed(4)
    states = world.initial_states(2, generator)
    actions = performer.act(states, generator)
    performer.observe(states, actions, *world.step(states, actions, generator))
    assert explorer.model.num_experiences == 1  # the explorer's own model learned on
