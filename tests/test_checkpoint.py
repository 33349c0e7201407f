"""Model checkpoints: a round trip predicts bit-identically; damaged or foreign files are refused."""

import pytest
import torch

from envs.lightworld import LightWorld
from vanir_torch import train
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.checkpoint import CheckpointError, load_model, save_model
from vanir_torch.environment import EnvSpec
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    world = LightWorld("paper")
    config = TexploreVanirConfig(
        model=FactoredModelConfig(max_experiences=64),
        planner=PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=4),
    )
    agent = TexploreVanirAgent(config, EnvSpec.of(world), num_trials=2, seed=4)
    generator = torch.Generator().manual_seed(0)
    states = world.initial_states(2, generator)
    for _ in range(40):
        actions = agent.act(states, generator)
        next_states, rewards = world.step(states, actions, generator)
        agent.observe(states, actions, next_states, rewards)
        states = next_states
    path = save_model(tmp_path_factory.mktemp("checkpoint") / "model.pt", agent.model, agent.seen)
    return world, agent, path


def test_round_trip_predicts_bit_identically_and_keeps_the_seen_set(trained):
    world, agent, path = trained
    model, seen = load_model(path)
    queries = world.sample_valid_states(2 * 50, torch.Generator().manual_seed(1)).reshape(2, 50, 17)
    actions = torch.randint(6, (2, 50), generator=torch.Generator().manual_seed(2))
    before, after = agent.model.predict(queries, actions), model.predict(queries, actions)
    assert torch.equal(before.tree_probs, after.tree_probs)
    assert torch.equal(before.change_values, after.change_values)
    assert seen.count == agent.seen.count == 40
    assert torch.equal(seen.states[:, :40], agent.seen.states[:, :40])
    # the loaded model keeps learning exactly like the original
    state, action = queries[:, 0], actions[:, 0]
    next_state, _ = world.step(state, action, torch.Generator().manual_seed(3))
    for learner in (agent.model, model):
        learner.add(state, action, next_state)
        learner.fit()
    assert torch.equal(agent.model.predict(queries, actions).tree_probs, model.predict(queries, actions).tree_probs)


def test_truncated_foreign_and_missing_files_are_refused_naming_the_file(trained, tmp_path):
    _, _, path = trained
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    for bad in (truncated, foreign, text, tmp_path / "missing.pt"):
        with pytest.raises(CheckpointError, match=str(bad.name)):
            load_model(bad)


def test_the_cli_plans_a_task_on_a_saved_model(trained, tmp_path, capsys):
    _, _, path = trained
    code = train.main(["--quiet", "--no-record", "--out", str(tmp_path / "task"), "--task-from", str(path),
                       "--set", "task_steps=5", "--set", "planner.num_simulations=4",
                       "--set", "planner.parallel_rollouts=4", "--set", "planner.max_depth=4"])
    assert code == 0
    assert (tmp_path / "task" / "task_from_model.json").exists()
    assert "task reward on" in capsys.readouterr().out
    assert train.main(["--quiet", "--out", str(tmp_path / "bad"), "--task-from", str(tmp_path / "nope.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
