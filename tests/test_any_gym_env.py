"""TEXPLORE-VANIR on a factored gymnasium env of the user's own, defined here."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.registration import register, registry

from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.environment import EnvSpec, GymBatchEnv
from vanir_torch.experiment import run_phase
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig
from vanir_torch.rewards import RewardWeights


class Corridor(gymnasium.Env):
    """A corridor of 6 cells with a switch at the far end: left / right / toggle (only at the end)."""

    observation_space = gymnasium.spaces.MultiDiscrete([6, 2])
    action_space = gymnasium.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.switch = 0, 0
        return np.array([self.position, self.switch]), {}

    def step(self, action):
        if action == 0:
            self.position = max(self.position - 1, 0)
        elif action == 1:
            self.position = min(self.position + 1, 5)
        elif self.position == 5:
            self.switch = 1 - self.switch
        return np.array([self.position, self.switch]), 0.0, False, False, {}


if "test/Corridor-v0" not in registry:
    register(id="test/Corridor-v0", entry_point=Corridor)


def test_the_agent_explores_a_custom_env_and_learns_its_dynamics():
    env = GymBatchEnv("test/Corridor-v0", num_trials=2, seed=0)
    spec = EnvSpec.of(env)
    assert spec.num_features == 2 and spec.num_actions == 3
    assert spec.feature_high.tolist() == [5.0, 1.0]
    config = TexploreVanirConfig(
        model=FactoredModelConfig(max_experiences=100),
        planner=PlannerConfig(num_simulations=8, parallel_rollouts=8, max_depth=8),
    )
    agent = TexploreVanirAgent(config, spec, num_trials=2, seed=0)
    generator = torch.Generator().manual_seed(0)
    states = env.initial_states(2, generator)
    toggled_by = torch.full((2,), -1)  # the step after which each trial had turned the switch on
    for step in range(60):
        actions = agent.act(states, generator)
        next_states, _ = env.step(states, actions, generator)
        # Exploration is reward-free: the agent learns from no external reward (a task's reward is
        # a function of (s, a, s') that the planner evaluates on the model, `agent.set_task`).
        agent.observe(states, actions, next_states, torch.zeros(2))
        toggled_by = torch.where((toggled_by < 0) & (next_states[:, 1] == 1), step + 1, toggled_by)
        states = env.continue_from(next_states)  # where an episode ended, its reset (Corridor's never end)
    # The novelty reward draws both trials down the whole corridor to the switch within 30 steps
    # (measured: 26 and 15 here; at most 28 over seeds 0-7, median 15). Uniform random actions do
    # it in both trials with probability 0.075 (200 seeds).
    assert ((toggled_by > 0) & (toggled_by <= 30)).all(), toggled_by
    # and its model knows that "right" moves right in the middle of the corridor
    prediction = agent.model.predict(torch.tensor([[[2.0, 0.0]]]).expand(2, 1, 2), torch.ones(2, 1, dtype=torch.long))
    next_states = prediction.sample(torch.tensor([[[2.0, 0.0]]]).expand(2, 1, 2), generator)
    assert next_states[:, 0, 0].tolist() == [3.0, 3.0]


@pytest.mark.parametrize(
    "observation_space, action_space, message",
    [
        (gymnasium.spaces.Box(0, 1, (2, 2)), gymnasium.spaces.Discrete(2), "flat Box or MultiDiscrete"),
        (gymnasium.spaces.Dict({"x": gymnasium.spaces.Discrete(2)}), gymnasium.spaces.Discrete(2), "flat Box"),
        (gymnasium.spaces.Box(0, 1, (2,)), gymnasium.spaces.Box(-1, 1, (1,)), "Discrete"),
        (gymnasium.spaces.Box(0, np.inf, (2,)), gymnasium.spaces.Discrete(2), "finite bounds"),
    ],
)
def test_unsupported_spaces_are_refused_with_a_clear_message(observation_space, action_space, message):
    with pytest.raises(ValueError, match=message):
        EnvSpec.from_spaces(observation_space, action_space)


def test_a_box_space_gives_its_bounds():
    box = gymnasium.spaces.Box(np.array([-1.0, 0.0], dtype=np.float32), np.array([1.0, 0.5], dtype=np.float32))
    spec = EnvSpec.from_spaces(box, gymnasium.spaces.Discrete(4))
    assert spec.feature_low.tolist() == [-1.0, 0.0] and spec.feature_high.tolist() == [1.0, 0.5]
    assert spec.num_actions == 4


class Walk(gymnasium.Env):
    """Cells 0..4, left / right; the episode terminates on reaching cell 4. Every reset starts at 0."""

    observation_space = gymnasium.spaces.MultiDiscrete([5])
    action_space = gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.cell = 0
        return np.array([self.cell]), {}

    def step(self, action):
        self.cell = min(max(self.cell + (1 if action == 1 else -1), 0), 4)
        return np.array([self.cell]), 0.0, self.cell == 4, False, {}


if "test/Walk-v0" not in registry:
    register(id="test/Walk-v0", entry_point=Walk, max_episode_steps=6)  # truncated after 6 steps


class RecordingAgent:
    """Acts at random and keeps every transition it is given to learn from."""

    def __init__(self) -> None:
        self.learned = []

    def act(self, states, generator):
        return torch.randint(2, (states.shape[0],), generator=generator)

    def observe(self, states, actions, next_states, rewards, terminated=None):
        self.learned.append((states.clone(), actions.clone(), next_states.clone(), terminated.clone()))


def test_an_ended_episode_is_learned_up_to_its_last_observation_and_never_across_the_reset():
    env = GymBatchEnv("test/Walk-v0", num_trials=3, seed=0)
    generator = torch.Generator().manual_seed(0)
    agent = RecordingAgent()
    run_phase(agent, env, env.initial_states(3, generator), 200, generator, show_progress=False)
    # [T, B, 1], [T, B]
    states, actions, next_states, terminal = (torch.stack(parts) for parts in zip(*agent.learned, strict=True))
    # Every learned transition is one of Walk's: one cell left or right, walls kept. A reset handed
    # over as the next state would show as a jump back to cell 0 (e.g. 3 -> 0 on "right").
    expected = (states[..., 0] + torch.where(actions == 1, 1.0, -1.0)).clamp(0, 4)
    assert torch.equal(next_states[..., 0], expected)
    # Both ways an episode ends happened, reaching cell 4 (terminated) and 6 steps without it
    # (truncated), and only there did the next step start elsewhere than the last one ended: at 0.
    restarted = states[1:, :, 0] != next_states[:-1, :, 0]
    terminated = next_states[:-1, :, 0] == 4
    assert (states[1:, :, 0][restarted] == 0).all()
    assert (restarted[terminated]).all() and terminated.sum() >= 5
    assert (restarted & ~terminated).sum() >= 5, "too few truncations: the test does not cover them"
    # The agent is told which steps terminated (reaching cell 4), never the truncations.
    assert torch.equal(terminal, next_states[..., 0] == 4)


def _walked(steps: int, seed: int, rollouts: int, depth: int):
    """Two trials of TEXPLORE-VANIR after `steps` reward-free steps of Walk: (env, agent, generator)."""
    env = GymBatchEnv("test/Walk-v0", num_trials=2, seed=0)
    generator = torch.Generator().manual_seed(seed)
    planner = PlannerConfig(num_simulations=rollouts, parallel_rollouts=rollouts, max_depth=depth)
    agent = TexploreVanirAgent(TexploreVanirConfig(planner=planner), EnvSpec.of(env), 2, seed=0)
    with torch.inference_mode():
        run_phase(agent, env, env.initial_states(2, generator), steps, generator, show_progress=False, rewarded=False)
    return env, agent, generator


def test_the_model_learns_where_episodes_end_and_the_planner_stops_there():
    from vanir_torch.simulator import LearnedModelSimulator

    env, agent, generator = _walked(300, seed=0, rollouts=8, depth=6)
    cells = torch.arange(5.0).view(1, 5, 1).expand(2, 5, 1)
    right, left = torch.ones(2, 5, dtype=torch.int64), torch.zeros(2, 5, dtype=torch.int64)
    ends_right = agent.model.terminal_probability(cells, right)
    # Right from cell 3 ends the episode; nothing else does (truncations are not ends). A forest
    # mean of 5 trees: a tree whose bag missed the ends, or that split elsewhere, disagrees.
    assert (ends_right[:, 3] >= 0.6).all() and (ends_right[:, [0, 1, 2]] < 0.25).all(), ends_right
    assert (agent.model.terminal_probability(cells, left)[:, :4] < 0.25).all()
    # The planner's step draws the end from that probability.
    simulator = LearnedModelSimulator(agent.model, None, RewardWeights(0.0, 0.0, 1.0), env.feature_low,
                                      env.feature_high, external_reward=lambda s, a, n: torch.zeros(a.shape))
    at_three = torch.full((2, 200, 1), 3.0)
    _, _, ended = simulator.step(at_three, torch.ones(2, 200, dtype=torch.int64), generator)
    assert ended.float().mean() > 0.75
    _, _, ended = simulator.step(at_three, torch.zeros(2, 200, dtype=torch.int64), generator)
    assert ended.float().mean() < 0.2


def test_stepping_on_from_an_ended_episode_without_continue_from_is_refused():
    env = GymBatchEnv("test/Walk-v0", num_trials=1, seed=0)
    states = env.initial_states(1)
    for _ in range(4):  # right four times: cell 4, terminated
        states, _ = env.step(states, torch.tensor([1]))
    assert states.tolist() == [[4.0]]
    with pytest.raises(ValueError, match=r"episodes of trials \[0\] ended on the last step: go on from continue_from"):
        env.step(states, torch.tensor([0]))
    assert env.continue_from(states).tolist() == [[0.0]]
    assert env.step(torch.tensor([[0.0]]), torch.tensor([1]))[0].tolist() == [[1.0]]


def test_envs_can_be_given_as_an_id_a_factory_or_instances_wrapped_or_not():
    from gymnasium.wrappers import TimeLimit

    by_id = GymBatchEnv("test/Corridor-v0", num_trials=2, seed=0)
    by_factory = GymBatchEnv(lambda: TimeLimit(Corridor(), max_episode_steps=50), num_trials=2, seed=0)
    by_instances = GymBatchEnv([Corridor(), TimeLimit(Corridor(), max_episode_steps=50)], num_trials=2, seed=0)
    one = GymBatchEnv(Corridor(), num_trials=1, seed=0)
    for env in (by_id, by_factory, by_instances):
        states = env.initial_states(2)
        next_states, _ = env.step(states, torch.tensor([1, 1]))
        assert next_states.tolist() == [[1.0, 0.0], [1.0, 0.0]]
    assert one.initial_states(1).tolist() == [[0.0, 0.0]]
    shared = Corridor()
    with pytest.raises(ValueError, match="its own env instance"):
        GymBatchEnv([shared, shared], num_trials=2, seed=0)
    with pytest.raises(ValueError, match="give 2 gymnasium.Env instances"):
        GymBatchEnv(Corridor(), num_trials=2, seed=0)
    with pytest.raises(ValueError, match="apply only to an env id"):
        GymBatchEnv(Corridor, num_trials=2, seed=0, max_episode_steps=5)
    with pytest.raises(ValueError, match="env must be a gymnasium id"):
        GymBatchEnv(3, num_trials=2, seed=0)
    with pytest.raises(ValueError, match="returned the same instance twice"):
        GymBatchEnv(lambda: shared, num_trials=2, seed=0)
    with pytest.raises(ValueError, match="same observation and action spaces"):
        GymBatchEnv([Corridor(), Walk()], num_trials=2, seed=0)


def test_a_saved_model_keeps_its_terminal_model(tmp_path):
    from vanir_torch.checkpoint import load_model, save_model

    _, agent, _ = _walked(120, seed=1, rollouts=4, depth=4)
    loaded, _ = load_model(save_model(tmp_path / "model.pt", agent.model, agent.seen))
    cells = torch.arange(5.0).view(1, 5, 1).expand(2, 5, 1)
    for action in (0, 1):
        actions = torch.full((2, 5), action)
        before = agent.model.terminal_probability(cells, actions)
        assert before is not None and torch.equal(before, loaded.terminal_probability(cells, actions))
    # and both go on learning alike (the stale trees and bags came along)
    state, step_action = torch.tensor([[3.0], [3.0]]), torch.tensor([1, 1])
    with torch.inference_mode():  # as the runs learn
        for model in (agent.model, loaded):
            model.add(state, step_action, torch.tensor([[4.0], [4.0]]), torch.tensor([True, True]))
            model.fit()
    right = torch.ones(2, 5, dtype=torch.int64)
    assert torch.equal(agent.model.terminal_probability(cells, right), loaded.terminal_probability(cells, right))


@pytest.mark.parametrize("refit_policy", ["on_surprise", "always"])
def test_the_terminal_model_on_hand_made_experiences(refit_policy):
    from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig

    config = FactoredModelConfig(num_trees=1, sample_prob=1.0, refit_policy=refit_policy)
    model = FactoredForestModel(config, 1, 1, 2, torch.zeros(1), torch.full((1,), 4.0), seeds=0)
    cells = torch.arange(5.0).view(1, 5, 1)
    right = torch.ones(1, 5, dtype=torch.int64)
    for cell in (0.0, 1.0, 2.0):  # episodes that go on: no terminal model yet
        model.add(torch.tensor([[cell]]), torch.tensor([1]), torch.tensor([[cell + 1]]), torch.tensor([False]))
        model.fit()
    assert model.terminal_probability(cells, right) is None
    model.add(torch.tensor([[3.0]]), torch.tensor([1]), torch.tensor([[4.0]]), torch.tensor([True]))
    assert model.fit().tolist() == [True]  # the new terminal forest changes the model
    assert model.terminal_probability(cells, right)[0, :4].tolist() == [0.0, 0.0, 0.0, 1.0]
    # A second termination the tree already predicts is no surprise: nothing is regrown.
    model.add(torch.tensor([[3.0]]), torch.tensor([1]), torch.tensor([[4.0]]), torch.tensor([True]))
    assert model.fit().tolist() == [refit_policy == "always"]


def test_the_reward_model_on_hand_made_rewards(tmp_path):
    from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
    from vanir_torch.rewards import LearnedTaskReward

    def model_of(reward_model):
        config = FactoredModelConfig(num_trees=1, sample_prob=1.0, reward_model=reward_model)
        model = FactoredForestModel(config, 1, 1, 2, torch.zeros(1), torch.full((1,), 4.0), seeds=0)
        # right from 0..3 pays 0, 0, 0, 5; left from 1 pays -1 (each seen twice)
        for cell, action, reward in [(0, 1, 0.0), (1, 1, 0.0), (2, 1, 0.0), (3, 1, 5.0), (1, 0, -1.0)] * 2:
            next_cell = cell + (1 if action == 1 else -1)
            model.add(torch.tensor([[float(cell)]]), torch.tensor([action]), torch.tensor([[float(next_cell)]]),
                      rewards=torch.tensor([reward]))
            model.fit()
        return model

    cells = torch.tensor([[[0.0], [1.0], [2.0], [3.0], [1.0]]])
    actions = torch.tensor([[1, 1, 1, 1, 0]])
    model = model_of(reward_model=True)
    assert model.expected_reward(cells, actions).tolist() == [[0.0, 0.0, 0.0, 5.0, -1.0]]
    assert model.learns_reward
    assert LearnedTaskReward(model)(cells, actions, cells).tolist() == [[0.0, 0.0, 0.0, 5.0, -1.0]]
    from vanir_torch.checkpoint import load_model, save_model

    loaded, _ = load_model(save_model(tmp_path / "model.pt", model))
    assert torch.equal(loaded.expected_reward(cells, actions), model.expected_reward(cells, actions))
    # Without reward_model the rewards are ignored: the planner's learned task reward is 0.
    ignoring = model_of(reward_model=False)
    assert ignoring.expected_reward(cells, actions) is None and not ignoring.learns_reward
    assert LearnedTaskReward(ignoring)(cells, actions, cells).tolist() == [[0.0] * 5]
