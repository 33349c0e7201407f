"""Smoke tests of the real entry point on a tiny budget, one per agent kind, and its results folder."""

import json

import pytest
import torch

from tiny import TINY_BUDGET, set_args
from vanir_torch import train

TINY = TINY_BUDGET + ["exploration_steps=30", "evaluation_interval=10", "task_steps=5", "combined_steps=5"]


def _agents(*kinds):
    table = ", ".join(f'{{name = "{kind}", kind = "{kind}"}}' for kind in kinds)
    return f"agents=[{table}]"


@pytest.mark.parametrize("kind", ["texplore_vanir", "random", "least_taken", "tabular", "iac"])
def test_each_agent_runs_through_every_phase(kind, tmp_path, capsys):
    out = tmp_path / "run"
    code = train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY),
                       "--set", _agents(kind)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())["agents"][kind]
    accuracy = summary["final_accuracy_per_feature"]["mean"]
    assert 0.0 <= accuracy <= 1.0 and summary["final_step"] == 30
    lines = (out / kind / "accuracy.csv").read_text().splitlines()
    assert lines[0] == "step,trial,joint,per_feature" and len(lines) == 1 + 4 * 2  # steps 0, 10, 20, 30
    assert (out / kind / "exploration.csv").read_text().count("\n") == 1 + 30 * 2
    # The task and combined phases ran: 5 steps of 2 trials each, and their summaries.
    phases = [line.split(",")[0] for line in (out / kind / "rewards.csv").read_text().splitlines()[1:]]
    assert phases == ["task"] * 5 * 2 + ["combined"] * 5 * 2
    assert {"task_reward", "combined_reward"} <= summary.keys()
    assert "results:" in capsys.readouterr().out


def test_the_soft_forest_trains_inside_a_runs_inference_mode(tmp_path):
    # Runs go in inference mode; the soft forest's gradient training must turn autograd back on.
    out = tmp_path / "run"
    budget = TINY_BUDGET + ["exploration_steps=4", "evaluation_interval=4", "task_steps=2", "combined_steps=2"]
    code = train.main(["--quiet", "--no-record", "--out", str(out), *set_args(budget),
                       "--set", 'agents=[{name = "soft", kind = "texplore_vanir", forest = "soft"}]'])
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["agents"]["soft"]["final_step"] == 4


def test_same_seed_gives_identical_metric_files(tmp_path):
    outputs = []
    for name in ("first", "second"):
        out = tmp_path / name
        train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY)])
        outputs.append(out)
    for file in ("summary.json", "vanir_v1_n3/accuracy.csv", "vanir_v1_n3/exploration.csv", "vanir_v1_n3/rewards.csv"):
        assert (outputs[0] / file).read_bytes() == (outputs[1] / file).read_bytes(), file


def test_rerunning_skips_finished_agents_and_a_changed_config_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    arguments = ["--no-record", "--out", str(out), *set_args(TINY)]
    assert train.main(["--quiet", *arguments]) == 0
    before = (out / "vanir_v1_n3" / "run.pt").stat().st_mtime_ns
    assert train.main(arguments) == 0
    assert "finished earlier" in capsys.readouterr().err
    assert (out / "vanir_v1_n3" / "run.pt").stat().st_mtime_ns == before
    assert train.main(["--quiet", *arguments, "--set", "seed=1"]) == 2
    assert "holds a run of another config" in capsys.readouterr().err


def test_a_folder_written_before_a_config_field_existed_is_the_same_config_at_its_default(tmp_path, capsys):
    out = tmp_path / "run"
    arguments = ["--no-record", "--out", str(out), *set_args(TINY)]
    assert train.main(["--quiet", *arguments]) == 0
    stored = json.loads((out / "config.json").read_text())
    del stored["trial_batches"]  # as written before trial batches existed
    (out / "config.json").write_text(json.dumps(stored))
    assert train.main(arguments) == 0
    assert "finished earlier" in capsys.readouterr().err
    assert "trial_batches" in json.loads((out / "config.json").read_text())
    assert train.main(["--quiet", *arguments, "--set", "trial_batches=2"]) == 2  # another value is another config
    # Written before the forests' num_trees had one home: both forest tables held it too.
    stored = json.loads((out / "config.json").read_text())
    stored["soft_forest"]["num_trees"] = stored["model"]["forest"]["num_trees"] = 5
    (out / "config.json").write_text(json.dumps(stored))
    assert train.main(arguments) == 0
    assert "finished earlier" in capsys.readouterr().err


def test_a_folder_of_another_results_version_is_not_resumed(tmp_path, capsys):
    """A folder written before results versions existed (version 1: other seeds, another planner)
    is refused by name, and its finished runs are kept."""
    out = tmp_path / "run"
    arguments = ["--quiet", "--no-record", "--out", str(out), *set_args(TINY)]
    assert train.main(arguments) == 0
    stored = json.loads((out / "config.json").read_text())
    assert stored.pop("results_version") == train.RESULTS_VERSION
    (out / "config.json").write_text(json.dumps(stored))
    saved = (out / "vanir_v1_n3" / "run.pt").read_bytes()
    assert train.main(arguments) == 2
    assert "written by another version of vanir-torch (results version 1" in capsys.readouterr().err
    assert (out / "vanir_v1_n3" / "run.pt").read_bytes() == saved


def test_bad_config_and_unwritable_folder_fail_before_running(tmp_path, capsys):
    assert train.main(["--quiet", "--no-record", "--out", str(tmp_path / "x"), "--set", "num_trials=0"]) == 2
    assert "num_trials must be >= 1" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert train.main(["--quiet", "--no-record", "--out", str(blocker / "run")]) == 2
    assert "cannot be written" in capsys.readouterr().err
    taken = tmp_path / "taken"
    (taken / "config.json").mkdir(parents=True)
    assert train.main(["--quiet", "--no-record", "--out", str(taken)]) == 2
    assert capsys.readouterr().err == (
        f"error: {taken / 'config.json'} is not a file; remove it or choose another --out\n"
    )
    assert [path.name for path in taken.iterdir()] == ["config.json"]


def test_the_saved_model_loads_back(tmp_path):
    """The checkpoint holds the explored model: the 30 experiences of each trial, with the actions
    exploration.csv records, fitted (its predictions are distributions)."""
    from vanir_torch.checkpoint import load_model

    out = tmp_path / "run"
    assert train.main(["--quiet", "--no-record", "--out", str(out), *set_args(TINY)]) == 0
    model, seen = load_model(out / "vanir_v1_n3" / "model.pt")
    assert model.num_trials == 2 and model.num_experiences == 30 and seen is not None
    rows = [line.split(",") for line in (out / "vanir_v1_n3" / "exploration.csv").read_text().splitlines()[1:]]
    logged = torch.tensor([[int(row[2]) for row in rows if int(row[1]) == trial] for trial in range(2)])  # [B, 30]
    inputs = model.inputs()  # [B, 30, F + A]: the state, then the one-hot action
    assert torch.equal(inputs[..., model.num_features:].argmax(dim=2), logged)
    mean = model.predict_mean(inputs[:, :5, : model.num_features], logged[:, :5]).mean()  # [B, 5, F, K]
    assert torch.allclose(mean.sum(dim=-1), torch.ones(2, 5, model.num_features))


def test_a_packaged_config_is_named_like_a_file_of_train(tmp_path, monkeypatch):
    """The configs of train/ ship with the package: by name (with or without .toml or train/) they
    load from any folder, as the files do from the checkout; a name that is neither is one line."""
    from pathlib import Path

    shipped = sorted(path.stem for path in (Path(__file__).parent.parent / "train").glob("*.toml"))
    assert train.packaged_configs() == shipped
    expected = train.load_config(str(Path(__file__).parent.parent / "train" / "figure3_accuracy.toml"), [])
    monkeypatch.chdir(tmp_path)  # no train/ folder here
    for name in ("figure3_accuracy", "figure3_accuracy.toml", "train/figure3_accuracy.toml"):
        assert train.load_config(name, []) == expected
    with pytest.raises(train.ConfigError) as caught:
        train.load_config("figure9", [])
    assert str(caught.value) == (
        f"config file figure9 does not exist, nor is it a packaged config ({', '.join(shipped)})"
    )
    with pytest.raises(train.ConfigError, match="config file elsewhere/paper.toml does not exist$"):
        train.load_config("elsewhere/paper.toml", [])  # a path elsewhere is never replaced by a packaged config


def test_overwrite_discards_the_agents_of_the_old_config_and_a_rerun_drops_unfinished_writes(tmp_path, capsys):
    out = tmp_path / "run"
    tiny = ["--quiet", "--no-record", "--out", str(out), *set_args(TINY)]
    random_only = ["--set", 'agents=[{name = "rand", kind = "random"}]']
    assert train.main([*tiny, *random_only]) == 0
    # what a kill leaves: an agent folder and a batch file half written, a half summary
    (out / "ghost.partial").mkdir()
    (out / "rand" / "notes.partial").write_text("half")
    (out / "summary.json.partial").write_text("{")
    finished = {path: path.read_bytes() for path in (out / "rand").iterdir() if not path.name.endswith(".partial")}
    assert train.main([*tiny, *random_only]) == 0  # resumes: nothing to run
    assert not list(out.rglob("*.partial"))
    assert {path: path.read_bytes() for path in (out / "rand").iterdir()} == finished
    assert train.main([*tiny, "--overwrite"]) == 0  # another agent list
    assert {path.name for path in out.iterdir() if path.is_dir()} - {"plots"} == {"vanir_v1_n3"}
    assert list(json.loads((out / "summary.json").read_text())["agents"]) == ["vanir_v1_n3"]


def test_a_bad_thread_count_is_refused_before_anything_runs(tmp_path, capsys):
    assert train.main(["--quiet", "--no-record", "--out", str(tmp_path / "t"), "--threads", "-5"]) == 2
    assert capsys.readouterr().err == "error: --threads must be >= 1, got -5\n"
    assert not (tmp_path / "t").exists()


@pytest.mark.parametrize("name", ["default", "paper", "figure4_task"])
def test_print_config_writes_the_effective_config_as_toml_that_loads_back_the_same(name, tmp_path, capsys):
    overrides = ["task_planner={max_depth=30}", "model.feature_order=[4, 3, 2, 1, 0, 5, 6, 7, 8, 9, 10, 11, 12, 13, "
                 "14, 15, 16]", 'agents.forest="soft"', "planner.initial_value_spread=0.0001"]
    assert train.main([name, "--print-config", "--out", str(tmp_path / "never"), *set_args(overrides)]) == 0
    printed = capsys.readouterr().out
    assert not (tmp_path / "never").exists()  # nothing ran, nothing was written
    (tmp_path / "printed.toml").write_text(printed)
    assert train.load_config(str(tmp_path / "printed.toml"), []) == train.load_config(name, overrides)


def test_help_lists_every_config_field_with_its_default_and_docstring(capsys):
    from vanir_torch.config import to_dict
    from vanir_torch.experiment import AgentSpec, ExperimentConfig

    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = capsys.readouterr().out

    def leaves(data, prefix=""):
        for key, value in data.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict):
                yield from leaves(value, name + ".")
            elif key != "agents" and value is not None:
                yield name

    config = to_dict(ExperimentConfig())
    names = list(leaves(config)) + [f"agents[i].{key}" for key in to_dict(AgentSpec(name="a"))]
    for name in names:
        assert f"\n  {name} = " in text, name
    assert "\n  planner.discount = 0.99: gamma (authors)." in text


def test_every_packaged_config_loads_and_the_learning_task_config_runs(tmp_path):
    for name in train.packaged_configs():
        train.load_config(name, [])
    tiny = ["num_trials=2", "exploration_steps=6", "evaluation_interval=6", "evaluation_samples=100", "task_steps=3",
            "planner.num_simulations=4", "planner.parallel_rollouts=4", "planner.max_depth=4",
            "task_planner.num_simulations=4", "task_planner.parallel_rollouts=4", "task_planner.max_depth=4"]
    out = tmp_path / "learning"
    assert train.main(["figure4_learning", "--quiet", "--no-record", "--out", str(out), *set_args(tiny)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["agents"]) == {"vanir_v1_n3", "random"}
    assert json.loads((out / "config.json").read_text())["task_keep_learning"] is True
