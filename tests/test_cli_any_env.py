"""`python -m vanir_torch.train` on envs other than Light World: one defined here (held-out accuracy,
no reward), and gymnasium's Taxi in factored form (exact accuracy and reward from its table)."""

import json

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.registration import register, registry

import envs
from envs.toy_text import ToyTextWorld
from test_recording import read_csv, read_entities
from tiny import TINY_BUDGET, set_args
from vanir_torch import train

POSITIONS = 6


class NumberedCorridor(gymnasium.Env):
    """A corridor of 6 cells with a switch at the far end (left / right / toggle at the end),
    observed as one number, position * 2 + switch: a forest needs it factored (`factored`)."""

    observation_space = gymnasium.spaces.Discrete(2 * POSITIONS)
    action_space = gymnasium.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.switch = 0, 0
        return 0, {}

    def step(self, action):
        if action == 0:
            self.position = max(self.position - 1, 0)
        elif action == 1:
            self.position = min(self.position + 1, POSITIONS - 1)
        elif self.position == POSITIONS - 1:
            self.switch = 1 - self.switch
        return 2 * self.position + self.switch, 0.0, False, False, {}


class CorridorFeatures(gymnasium.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gymnasium.spaces.MultiDiscrete([POSITIONS, 2])

    def observation(self, observation):
        return np.array(divmod(int(observation), 2))


def factored(env):
    """The config's wrapper: "test_cli_any_env:factored"."""
    return CorridorFeatures(env)


class PayingCorridor(NumberedCorridor):
    """The corridor that pays 1 for each toggle of its switch (at the far end)."""

    def step(self, action):
        toggles = action == 2 and self.position == POSITIONS - 1
        observation, _, terminated, truncated, info = super().step(action)
        return observation, float(toggles), terminated, truncated, info


CORRIDOR_ID, PAYING_CORRIDOR_ID = "test/NumberedCorridor-v0", "test/PayingCorridor-v0"
for env_id, entry_point in ((CORRIDOR_ID, NumberedCorridor), (PAYING_CORRIDOR_ID, PayingCorridor)):
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, max_episode_steps=40)

CORRIDOR = [f"env={CORRIDOR_ID}", "wrapper=test_cli_any_env:factored", "exploration_steps=200",
            "evaluation_interval=50", "task_steps=0", "combined_steps=0", "evaluation_samples=300"]


def run_cli(out, overrides, *extra):
    return train.main([*set_args(TINY_BUDGET + overrides), "--out", str(out), "--quiet", *extra])


@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("corridor")
    assert run_cli(out, CORRIDOR) == 0
    return out


def test_an_env_of_the_users_own_runs_through_the_cli_and_its_model_learns_the_held_out_transitions(corridor_run):
    rows = read_csv(corridor_run / "vanir_v1_n3" / "accuracy.csv")
    first, last = ([row for row in rows if int(row["step"]) == step] for step in (0, 200))
    # Held out: the mean probability of what the env did; the corridor is deterministic, so a
    # model that learned it gives each observed next state probability 1.
    assert all(float(row["joint"]) > 0.95 for row in last)
    assert all(float(row["joint"]) < 0.9 for row in first)
    header = (corridor_run / "vanir_v1_n3" / "exploration.csv").read_text().splitlines()[0]
    assert header == "step,trial,action,variance_reward,novelty_reward"  # no Light World presses
    references = json.loads((corridor_run / "summary.json").read_text())["references"]
    assert references == {"optimal_task_reward": None, "optimal_combined_reward": None,
                          "exact_marginals_joint_accuracy": None, "exact_accuracy": False}


def test_the_recording_of_another_env_traces_its_features_instead_of_rooms(corridor_run):
    entities = read_entities(corridor_run / "recording.rrd")
    assert not any(entity.startswith(("/scene", "/presses")) for entity in entities)
    positions = [values[0] for values in entities["/trace/vanir_v1_n3/trial_0/feature_0"]["Scalars:scalars"]]
    assert len(positions) == 201 and positions[0] == 0.0
    # A step moves at most one cell, except where the 40-step time limit reset the corridor.
    jumps = [step for step, (before, after) in enumerate(zip(positions, positions[1:], strict=False))
             if abs(after - before) > 1]
    assert set(jumps) <= {40, 80, 120, 160}
    assert {value for value in positions} <= set(map(float, range(POSITIONS)))


def test_the_same_config_and_seed_give_the_same_numbers_on_a_gymnasium_env(corridor_run, tmp_path):
    assert run_cli(tmp_path, CORRIDOR) == 0
    for name in ("accuracy.csv", "exploration.csv"):
        assert (tmp_path / "vanir_v1_n3" / name).read_bytes() == (corridor_run / "vanir_v1_n3" / name).read_bytes()


def test_a_task_on_an_env_without_a_reward_function_plans_on_the_learned_reward(tmp_path, capsys):
    paying = [f"env={PAYING_CORRIDOR_ID}", "wrapper=test_cli_any_env:factored", "exploration_steps=150",
              "evaluation_interval=50", "task_steps=60", "combined_steps=0", "evaluation_samples=300",
              "planner.num_simulations=16", "planner.parallel_rollouts=16", "planner.max_depth=10"]
    assert run_cli(tmp_path / "refused", paying) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "set model.reward_model=true to learn it, or task_steps=0" in error
    assert run_cli(tmp_path / "learned", [*paying, "model.reward_model=true"]) == 0
    rewards = read_csv(tmp_path / "learned" / "vanir_v1_n3" / "rewards.csv")
    totals = [sum(float(row["reward"]) for row in rewards if row["trial"] == trial) for trial in ("0", "1")]
    # The curious exploration toggled the switch and the model learned that it pays: the task
    # walks to the end and toggles (an optimal 60 steps: 5 moves, then 55 toggles).
    assert all(total >= 30 for total in totals), totals


TAXI = [f"env={envs.FACTORED_TAXI_ID}", "exploration_steps=60", "evaluation_interval=30", "task_steps=40",
        "combined_steps=30"]


@pytest.fixture(scope="module")
def taxi_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("taxi")
    assert run_cli(out, TAXI) == 0
    return out


def test_taxi_through_the_cli_is_scored_exactly_and_planned_on_its_own_reward(taxi_run):
    summary = json.loads((taxi_run / "summary.json").read_text())
    # Taxi is deterministic: the product of its exact marginals is its exact joint.
    assert summary["references"]["exact_marginals_joint_accuracy"] == pytest.approx(1.0)
    assert summary["references"]["exact_accuracy"] is True
    # The optimum over 40 task steps: no delivery fits in most starts, -1 a step (value iteration).
    taxi = ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID))
    assert summary["references"]["optimal_task_reward"] == pytest.approx(taxi.optimal_reward(40))
    rewards = read_csv(taxi_run / "vanir_v1_n3" / "rewards.csv")
    assert {row["phase"] for row in rewards} == {"task", "combined"}
    assert len(rewards) == 2 * (40 + 30)
    # Taxi's own rewards: -1 a step, -10 for an illegal pickup or drop-off, +20 for a delivery.
    assert {float(row["reward"]) for row in rewards} <= {-1.0, -10.0, 20.0}


def test_a_model_of_another_env_is_refused_by_task_from_in_one_line(taxi_run, tmp_path, capsys):
    model = taxi_run / "vanir_v1_n3" / "model.pt"
    assert train.main(["--task-from", str(model), "--out", str(tmp_path / "light"), "--quiet"]) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "4 features" in error and "17 features" in error
    assert run_cli(tmp_path / "taxi", TAXI, "--task-from", str(model)) == 0
    result = json.loads((tmp_path / "taxi" / "task_from_model.json").read_text())
    assert result["trials"] == 2 and result["optimal_task_reward"] == pytest.approx(
        ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID)).optimal_reward(40))
    assert set(result["task_reward_per_trial"]) <= {float(total) for total in range(-400, 801)}


def test_the_toy_text_table_gives_the_envs_own_rewards():
    taxi = ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID))
    # (row, column, passenger, destination): the passenger waits at R (0, 0), bound for G (0, 4).
    waiting, aboard_at_g, delivered = [0, 0, 0, 1], [0, 4, 4, 1], [0, 4, 1, 1]
    states = torch.tensor([waiting, waiting, waiting, aboard_at_g, aboard_at_g], dtype=torch.float32)
    actions = torch.tensor([4, 5, 0, 5, 4])  # pickup, drop-off (illegal), south, drop-off, pickup (illegal)
    next_states = torch.tensor([[0, 0, 4, 1], waiting, [1, 0, 0, 1], delivered, aboard_at_g], dtype=torch.float32)
    assert taxi.task_reward(states, actions, next_states).tolist() == [-1.0, -10.0, -1.0, 20.0, -10.0]
    # An outcome the table cannot reach (a model's imagined delivery) gets the action's expected
    # reward; a row that is not a state, 0. Any leading shape, as the planner asks.
    imagined = taxi.task_reward(states[:1], actions[:1] * 0 + 5, torch.tensor([delivered], dtype=torch.float32))
    assert imagined.tolist() == [-10.0]
    off_grid = torch.tensor([[[9.0, 0.0, 0.0, 0.0]]])
    assert taxi.task_reward(off_grid, torch.tensor([[0]]), off_grid).tolist() == [[0.0]]

    lake = ToyTextWorld(gymnasium.make(envs.FACTORED_FROZEN_LAKE_ID))  # 4 x 4, slippery: G at (3, 3)
    near_goal = torch.tensor([[3.0, 2.0], [3.0, 2.0]])
    rewards = lake.task_reward(near_goal, torch.tensor([2, 2]), torch.tensor([[3.0, 3.0], [2.0, 2.0]]))
    assert rewards.tolist() == [1.0, 0.0]
    assert (taxi.reward_range, lake.reward_range) == (30.0, 1.0)


def test_the_exact_model_of_an_episodic_world_knows_where_episodes_end(world):
    from vanir_torch.evaluation import ExactMarginalModel

    taxi = ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID))
    aboard_at_g = torch.tensor([[[0.0, 4.0, 4.0, 1.0], [0.0, 4.0, 4.0, 1.0], [0.0, 3.0, 4.0, 1.0]]])
    actions = torch.tensor([[5, 4, 5]])  # drop-off at G (delivered: the end), pickup, drop-off a cell short
    assert ExactMarginalModel(taxi).terminal_probability(aboard_at_g, actions).tolist() == [[1.0, 0.0, 0.0]]
    assert ExactMarginalModel(world).terminal_probability(world.initial_states(1)[None], torch.tensor([[0]])) is None


def test_the_optimum_of_a_toy_text_env_restarts_its_episodes():
    # The 4 x 4 lake without slipping: the goal is 6 moves away, pays 1 and ends the episode,
    # which starts afresh at the start: floor(T / 6) over T steps.
    lake = ToyTextWorld(gymnasium.make(envs.FACTORED_FROZEN_LAKE_ID, is_slippery=False))
    assert [lake.optimal_reward(steps) for steps in (0, 5, 6, 11, 12, 100)] == [0.0, 0.0, 1.0, 1.0, 2.0, 16.0]
    # Taxi: every step costs 1 until a delivery pays 20; the start is a uniform draw, so within
    # 3 steps nothing can be delivered (-3), and over long horizons each delivery nets about +8.
    taxi = ToyTextWorld(gymnasium.make(envs.FACTORED_TAXI_ID))
    assert taxi.optimal_reward(3) == pytest.approx(-3.0)
    assert 0.5 < taxi.optimal_reward(1000) / 1000 < 0.7


def test_the_planners_bonus_follows_the_tasks_reward_range():
    """UCB's bonus is scaled by the one-step reward's range: Taxi's 30, not Light World's 1."""
    from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
    from vanir_torch.domain import EnvSource, make_domain
    from vanir_torch.planner import PlannerConfig

    domain = make_domain(EnvSource(envs.FACTORED_TAXI_ID), "paper", 100, seed=0)
    assert domain.task_reward_range == 30.0
    planner = PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=4)
    agent = TexploreVanirAgent(TexploreVanirConfig(planner=planner), domain.spec, 2, seed=0)
    performer = agent.task_agent(domain.task_reward, learn=False, planner=planner,
                                 reward_range=domain.task_reward_range)
    assert performer.simulator.reward_range == 30.0  # external weight 1, no intrinsic terms


def test_task_from_refuses_a_model_without_the_learned_reward_the_config_plans_on(taxi_run, tmp_path, capsys):
    model = taxi_run / "vanir_v1_n3" / "model.pt"
    assert run_cli(tmp_path, [*TAXI, "model.reward_model=true"], "--task-from", str(model)) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "holds a model that learned no reward" in error
