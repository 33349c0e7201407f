"""Model checkpoints: a round trip predicts bit-identically; damaged or foreign files are refused."""

import json

import pytest
import torch

from envs.lightworld import LightWorld
from tiny import TINY_BUDGET, set_args
from vanir_torch import experiment, train
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.checkpoint import CheckpointError, checkpoint_files, load_model, save_model
from vanir_torch.environment import EnvSpec
from vanir_torch.experiment import BATCH_SEED_STRIDE
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.model.soft import SoftForest, SoftForestConfig
from vanir_torch.model.tabular import TabularModel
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
    assert torch.equal(seen.counts(), agent.seen.counts()) and 1 <= seen.rows_used <= 40
    count = seen.rows_used
    assert torch.equal(seen.states[:, :count], agent.seen.states[:, :count])
    assert torch.equal(seen.actions[:, :count], agent.seen.actions[:, :count])
    # the loaded set still knows its pairs: a seen pair is not added again, a new one is
    assert not seen.add(seen.states[:, 0], seen.actions[:, 0]).any()
    unseen = seen.states[:, 0].clone()
    unseen[:, 0] = -1.0  # off the grid: no trial has seen it
    assert seen.add(unseen, seen.actions[:, 0]).all()
    assert torch.equal(seen.counts(), agent.seen.counts() + 1)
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


def test_a_model_of_another_domain_is_refused_by_the_task_in_one_line(trained, tmp_path, capsys):
    """A model of the texplore_code preset (sensors up to 10, not 1), a 9-action tabular model and a
    10-feature forest are each refused naming the file, before any planning."""
    _, _, path = trained
    code_world = LightWorld("texplore_code")
    other_preset = save_model(tmp_path / "code.pt", FactoredForestModel(
        FactoredModelConfig(max_experiences=8), 2, 17, 6, code_world.feature_low, code_world.feature_high, seeds=0))
    nine_actions = save_model(tmp_path / "nine.pt", TabularModel(2, 17, 9, 8))
    ten_features = save_model(tmp_path / "ten.pt", FactoredForestModel(
        FactoredModelConfig(max_experiences=8), 2, 10, 6, torch.zeros(10), torch.ones(10), seeds=0))
    expected = {other_preset: "plan it on the preset it was learned on", nine_actions: "17 features and 9 actions",
                ten_features: "10 features and 6 actions; this world has 17 features and 6 actions"}
    for bad, message in expected.items():
        code = train.main(
            ["--quiet", "--no-record", "--out", str(tmp_path / bad.stem), "--task-from", str(bad), *TINY_TASK]
        )
        error = capsys.readouterr().err
        assert code == 2 and error.count("\n") == 1 and str(bad) in error and message in error, error
        assert not (tmp_path / bad.stem / "task_from_model.json").exists()
    assert load_model(path, spec=EnvSpec.of(trained[0]))[0].num_actions == 6  # its own world's model loads


TINY_TASK = ["--set", "task_steps=5", "--set", "planner.num_simulations=4", "--set", "planner.parallel_rollouts=4",
             "--set", "planner.max_depth=4"]


def test_a_folder_of_batch_checkpoints_plans_every_batch_with_its_own_seed(trained, tmp_path, monkeypatch):
    _, _, path = trained
    folder = tmp_path / "vanir"
    folder.mkdir()
    for batch in range(2):  # two batches of the same 2-trial model
        (folder / f"model-batch{batch}.pt").write_bytes(path.read_bytes())
    planned = []

    def fake_run_phase(agent, world, states, steps, generator, label="phase", show_progress=True, **_):
        """Rewards [T=2, B] that name the call and the trial; records each call's seed."""
        planned.append(generator.initial_seed())
        return (10 * len(planned) + torch.arange(states.shape[0], dtype=torch.float32)).expand(2, -1)

    monkeypatch.setattr(experiment, "run_phase", fake_run_phase)

    def task(source, out):
        args = ["--quiet", "--no-record", "--out", str(tmp_path / out), "--task-from", str(source), *TINY_TASK]
        assert train.main(args) == 0
        return json.loads((tmp_path / out / "task_from_model.json").read_text())

    joined = task(folder, "joined")
    seed = train.load_config(str(train.DEFAULT_CONFIG), TINY_TASK[1::2]).seed
    assert planned == [seed, seed + BATCH_SEED_STRIDE]
    assert joined["trials"] == 4 and joined["checkpoints"] == [str(folder / f"model-batch{k}.pt") for k in range(2)]
    assert joined["task_reward_per_trial"] == [20.0, 22.0, 40.0, 42.0]  # batch order, trial order
    assert joined["task_reward"]["mean"] == pytest.approx(31.0)
    # one batch's checkpoint alone plans with that batch's seed
    alone = task(folder / "model-batch1.pt", "alone")
    assert planned[2] == seed + BATCH_SEED_STRIDE
    assert alone["trials"] == 2


def test_checkpoint_files_of_a_folder_and_their_errors(trained, tmp_path):
    _, _, path = trained
    assert checkpoint_files(path) == [path]
    assert checkpoint_files(path.parent) == [path]  # a folder with model.pt
    folder = tmp_path / "batches"
    folder.mkdir()
    with pytest.raises(CheckpointError, match="holds no model checkpoint"):
        checkpoint_files(folder)
    for batch in (0, 1, 10, 2):
        (folder / f"model-batch{batch}.pt").write_bytes(path.read_bytes())
    with pytest.raises(CheckpointError, match=r"batches \[0, 1, 2, 10\], not 0 to 3"):
        checkpoint_files(folder)
    (folder / "model-batch10.pt").unlink()
    assert [file.name for file in checkpoint_files(folder)] == ["model-batch0.pt", "model-batch1.pt", "model-batch2.pt"]
    (folder / "model-batch-1.pt").write_bytes(path.read_bytes())
    with pytest.raises(CheckpointError, match="named unlike model-batch<k>.pt: model-batch-1.pt"):
        checkpoint_files(folder)
    (folder / "model-batch-1.pt").unlink()
    with pytest.raises(
        CheckpointError, match="model.pt does not exist; .* holds per-batch checkpoints: pass the folder"
    ):
        checkpoint_files(folder / "model.pt")


def _explore_randomly(world, model, steps: int, seed: int) -> None:
    """Feed `steps` random transitions of 2 trials to a model, fitting after each."""
    generator = torch.Generator().manual_seed(seed)
    states = world.initial_states(2, generator)
    for _ in range(steps):
        actions = torch.randint(6, (2,), generator=generator)
        next_states, _ = world.step(states, actions, generator)
        model.add(states, actions, next_states)
        model.fit()
        states = next_states


def _queries(world):
    states = world.sample_valid_states(2 * 40, torch.Generator().manual_seed(5)).reshape(2, 40, 17)
    return states, torch.randint(6, (2, 40), generator=torch.Generator().manual_seed(6))


def _assert_same_predictions(original, loaded, world) -> None:
    states, actions = _queries(world)
    before, after = original.predict(states, actions), loaded.predict(states, actions)
    assert torch.equal(before.tree_probs, after.tree_probs)
    assert torch.equal(before.change_values, after.change_values)
    assert torch.equal(before.class_mask, after.class_mask)


def _assert_keeps_learning_alike(original, loaded, world) -> None:
    states, actions = _queries(world)
    state, action = states[:, 0], actions[:, 0]
    next_state, _ = world.step(state, action, torch.Generator().manual_seed(7))
    for learner in (original, loaded):
        learner.add(state, action, next_state)
        learner.fit()
    _assert_same_predictions(original, loaded, world)


def test_tabular_model_round_trip_predicts_bit_identically(tmp_path):
    world = LightWorld("paper")
    model = TabularModel(2, 17, 6, max_experiences=64)
    _explore_randomly(world, model, 30, seed=8)
    state, action = world.initial_states(2, torch.Generator().manual_seed(9)), torch.tensor([0, 1])
    model.add(state, action, world.step(state, action, torch.Generator().manual_seed(9))[0])  # added, not fitted
    loaded, seen = load_model(save_model(tmp_path / "tabular.pt", model))
    assert isinstance(loaded, TabularModel) and seen is None
    assert loaded.num_experiences == 31 and loaded.max_experiences == 64
    _assert_same_predictions(model, loaded, world)
    queries, actions = _queries(world)
    assert torch.equal(
        model.joint_probability(queries, actions, queries), loaded.joint_probability(queries, actions, queries)
    )
    _assert_keeps_learning_alike(model, loaded, world)


def test_a_tabular_model_of_a_version_5_checkpoint_is_refused_in_one_line(tmp_path):
    """Up to version 5 the tabular model keyed its experiences by its own hash; the stored keys
    cannot be rekeyed (the states they hashed are not stored), and read as they are every query
    would miss."""
    world = LightWorld("paper")
    model = TabularModel(2, 17, 6, max_experiences=64)
    _explore_randomly(world, model, 5, seed=8)
    payload = torch.load(save_model(tmp_path / "new.pt", model), weights_only=True)
    payload["version"] = 5
    torch.save(payload, tmp_path / "v5.pt")
    with pytest.raises(CheckpointError, match=r"v5.pt holds a tabular model keyed by an older state-action hash "
                                              r"\(checkpoint version 5\)"):
        load_model(tmp_path / "v5.pt")


def test_soft_forest_model_round_trip_predicts_bit_identically(tmp_path):
    world = LightWorld("paper")
    spec = EnvSpec.of(world)
    soft = SoftForestConfig(temperature=0.2)
    model = FactoredForestModel(FactoredModelConfig(num_trees=2, max_experiences=64), 2, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=11, forest=SoftForest(soft, num_trees=2))
    _explore_randomly(world, model, 12, seed=10)
    loaded, _ = load_model(save_model(tmp_path / "soft.pt", model))
    assert isinstance(loaded.forest, SoftForest) and loaded.forest.config == soft and loaded.forest.num_trees == 2
    _assert_same_predictions(model, loaded, world)
    _assert_keeps_learning_alike(model, loaded, world)  # appended refits extend the loaded trees


def test_models_checkpoints_do_not_hold_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="got object"):
        save_model(tmp_path / "model.pt", object())


def test_a_version_2_seen_set_with_repeats_loads_as_its_distinct_pairs(trained, tmp_path):
    _, agent, path = trained
    payload = torch.load(path, weights_only=True)
    states, actions = agent.seen.states[:, :3].clone(), agent.seen.actions[:, :3].clone()
    # version 2 stored every experience, repeats included, without counts or capacity
    payload["version"] = 2
    payload["seen"] = {
        "states": torch.cat([states, states[:, :1]], 1), "actions": torch.cat([actions, actions[:, :1]], 1)
    }
    old = tmp_path / "v2.pt"
    torch.save(payload, old)
    _, seen = load_model(old)
    assert seen.counts().tolist() == [3, 3]
    assert torch.equal(seen.states[:, :3], states) and torch.equal(seen.actions[:, :3], actions)


def test_a_version_3_checkpoint_with_num_trees_in_its_forest_config_loads_as_it_was_saved(tmp_path):
    """Up to version 3 the forest configs held num_trees too (always the model's); it is dropped."""
    world = LightWorld("paper")
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(num_trees=3, max_experiences=64), 2, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=12)
    _explore_randomly(world, model, 10, seed=12)
    payload = torch.load(save_model(tmp_path / "new.pt", model), weights_only=True)
    payload["version"] = 3
    payload["config"]["forest"]["num_trees"] = 5  # ignored then as now: the model's 3 counted
    torch.save(payload, tmp_path / "v3.pt")
    loaded, _ = load_model(tmp_path / "v3.pt")
    assert loaded.forest.num_trees == loaded.num_trees == 3
    _assert_same_predictions(model, loaded, world)


def test_a_soft_forest_of_a_version_4_checkpoint_is_refused_in_one_line(tmp_path):
    """Up to version 4 soft trees were trained from scratch by gradient descent; they are not
    this code's soft trees (hard trees routed softly)."""
    world = LightWorld("paper")
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(num_trees=2, max_experiences=64), 2, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=12, forest=SoftForest(num_trees=2))
    _explore_randomly(world, model, 10, seed=12)
    payload = torch.load(save_model(tmp_path / "new.pt", model), weights_only=True)
    payload["version"] = 4
    torch.save(payload, tmp_path / "v4.pt")
    with pytest.raises(CheckpointError, match=r"v4.pt holds soft trees trained from scratch \(checkpoint version 4\)"):
        load_model(tmp_path / "v4.pt")


@pytest.mark.parametrize("counts, message", [([5, 1], r"counts must be 2 values in \[0, 3\], got \[5, 1\]"),
                                             ([-1, 1], r"got \[-1, 1\]"), ([1], r"got \[1\]")])
def test_seen_counts_that_do_not_fit_the_stored_rows_are_refused(trained, tmp_path, counts, message):
    _, agent, path = trained
    payload = torch.load(path, weights_only=True)
    payload["seen"] = {"states": agent.seen.states[:, :3], "actions": agent.seen.actions[:, :3],
                       "counts": torch.tensor(counts), "capacity": torch.tensor(64)}
    bad = tmp_path / "bad.pt"
    torch.save(payload, bad)
    with pytest.raises(CheckpointError, match=message):
        load_model(bad)


def test_task_from_a_model_inside_the_folder_that_overwrite_would_delete_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    budget = ["exploration_steps=6", "evaluation_interval=6", "task_steps=2", "combined_steps=0"]
    assert train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY_BUDGET + budget)]) == 0
    saved = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    assert out / "vanir_v1_n3" / "model.pt" in saved
    for source in (out / "vanir_v1_n3", out / "vanir_v1_n3" / "model.pt", out):
        code = train.main(["--quiet", "--no-record", "--out", str(out), "--task-from", str(source), "--overwrite",
                           *set_args(TINY_BUDGET + budget)])
        assert code == 2
        error = capsys.readouterr().err
        assert error.count("\n") == 1 and str(source) in error and "--overwrite" in error
    # nothing was deleted or rewritten
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == saved


def test_a_flipped_bit_in_a_saved_model_is_refused_by_the_task_in_one_line(tmp_path, capsys):
    """torch's zip reader checks no CRC, so a flipped bit in a tensor used to load and plan on
    changed trees; the agent folder's checksums.json catches it."""
    out = tmp_path / "run"
    budget = ["exploration_steps=6", "evaluation_interval=6", "task_steps=2", "combined_steps=0"]
    assert train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY_BUDGET + budget)]) == 0
    model = out / "vanir_v1_n3" / "model.pt"
    content = bytearray(model.read_bytes())
    content[len(content) * 3 // 4] ^= 0x01
    model.write_bytes(bytes(content))
    for source in (out / "vanir_v1_n3", model):
        code = train.main(["--quiet", "--no-record", "--out", str(tmp_path / "task"), "--task-from", str(source),
                           *set_args(TINY_BUDGET + budget)])
        error = capsys.readouterr().err
        assert code == 2 and error == (f"error: {model} does not match the SHA-256 recorded when it was saved "
                                       "(damaged or replaced)\n")


def test_a_checkpoint_whose_sizes_are_not_its_tensors_is_refused_before_allocating(trained, tmp_path):
    """A small crafted file that claims many trials (or a huge tabular capacity) would make
    loading allocate gigabytes; the claims are checked against the tensors it holds."""
    _, _, path = trained
    payload = torch.load(path, weights_only=True)
    payload["shape"] = torch.tensor([10**6, 17, 6])
    many = tmp_path / "many.pt"
    torch.save(payload, many)
    with pytest.raises(
        CheckpointError, match=r"many.pt is a damaged .*its shape claims 1000000 trials, its tensors hold 2"
    ):
        load_model(many)
    tabular = save_model(tmp_path / "tabular.pt", TabularModel(2, 17, 6, 8))
    payload = torch.load(tabular, weights_only=True)
    payload["max_experiences"] = torch.tensor(4194304)
    torch.save(payload, tabular)
    with pytest.raises(CheckpointError, match=r"max_experiences must be in \[1, 2\*\*20\], got 4194304"):
        load_model(tabular)
