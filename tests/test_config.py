"""Config loading: every bad field is a one-line error naming it; overrides and TOML round trips."""

import os
from pathlib import Path

import pytest
import torch

from vanir_torch.config import ConfigError, apply_overrides, from_dict, load_toml, parse_override, to_dict
from vanir_torch.experiment import AgentSpec, ExperimentConfig

BAD_CONFIGS = [
    ({"num_trials": 0}, "num_trials must be >= 1"),
    ({"num_trials": "many"}, "num_trials must be an integer"),
    ({"num_trials": 2.5}, "num_trials must be an integer"),
    ({"num_trails": 3}, "unknown config key num_trails; allowed: agents, cell_map_interval, combined_steps"),
    ({"cell_map_interval": -1}, "cell_map_interval must be >= 0, got -1"),
    ({"preset": "papers"}, "preset must be one of 'paper', 'texplore_code'"),
    ({"task_reset": "yes"}, "task_reset must be true or false"),
    ({"exploration_steps": -1}, "exploration_steps must be >= 0"),
    ({"evaluation_interval": 0}, "evaluation_interval must be >= 1"),
    ({"agents": []}, "agents must list at least one agent"),
    ({"agents": [{"name": "a", "novelty_weight": -1.0}]}, "reward weight novelty must be in [0, 1e+06], got -1.0"),
    ({"agents": [{"name": "a", "variance_weight": -2}]}, "reward weight variance must be in [0, 1e+06]"),
    ({"agents": [{"name": "a", "kind": "curious"}]}, "agents[0].kind must be one of"),
    ({"agents": [{"name": "a", "forest": "fuzzy"}]}, "agents[0].forest must be one of 'hard', 'soft'"),
    ({"agents": [{"name": "t", "kind": "tabular", "forest": "soft"}]},
     "forest applies to texplore_vanir, random, least_taken agents only, got 'soft' for kind 'tabular'"),
    ({"agents": [{"name": "r", "kind": "random", "novelty_weight": 1.0}]}, "novelty_weight applies to texplore_vanir"),
    ({"agents": [{"name": "r", "kind": "random", "external_weight": 10.0}]},
     "external_weight applies to texplore_vanir"),
    ({"agents": [{"name": "a", "external_weight": -1.0}]}, "reward weight external must be in [0, 1e+06], got -1.0"),
    ({"agents": [{"name": "a", "prediction_cache": 70000}]},
     "prediction_cache must be in [0, 65536] (0: off), got 70000"),
    ({"agents": [{"name": "r", "kind": "random", "prediction_cache": 0}]},
     "prediction_cache applies to texplore_vanir"),
    ({"agents": [{"name": "r", "kind": "iac", "replan_on_change": False}]},
     "replan_on_change applies to texplore_vanir"),
    ({"agents": [{"name": "a", "reward_scale": "log"}]}, "agents[0].reward_scale must be one of"),
    ({"iac": {"split_threshold": 0}}, "split_threshold must be >= 1"),
    ({"iac": {"max_experiences": 10}, "exploration_steps": 20, "agents": [{"name": "i", "kind": "iac"}]},
     "iac.max_experiences=10 is below exploration_steps=20"),
    ({"soft_forest": {"num_trees": 9}}, "unknown config key soft_forest.num_trees; allowed: min_path_probability,"),
    ({"model": {"forest": {"num_trees": 9}}}, "unknown config key model.forest.num_trees; allowed: candidate_tests,"),
    ({"agents": [{"name": "a"}, {"name": "a"}]}, "agent names must be unique"),
    ({"agents": [{"name": "a b"}]}, "agent name must be letters"),
    ({"agents": [{"name": "a", "colour": "red"}]}, "unknown config key agents[0].colour; allowed:"),
    ({"model": {"sample_prob": 0.0}}, "sample_prob must be in (0, 1]"),
    ({"model": {"sample_prob": 1.5}}, "sample_prob must be in (0, 1]"),
    ({"model": {"num_trees": 1}}, "needs model.num_trees >= 2"),
    ({"model": {"refit_policy": "sometimes"}}, "refit_policy must be one of"),
    ({"planner": {"discount": 1.0}}, "discount must be in (0, 1)"),
    ({"planner": {"learning_rate_offset": 0.0}}, "learning_rate_offset must be > 0, got 0.0"),
    ({"planner": {"max_depth": 0}}, "max_depth must be >= 1"),
    ({"planner": {"table_capacity": 1000}}, "table_capacity must be a power of two"),
    ({"planner": {"depth": 3}}, "unknown config key planner.depth; allowed:"),
    ({"task_planner": {"max_depth": 0}}, "task_planner: planner max_depth must be >= 1"),
    ({"task_planner": {"num_simulations": 4000, "max_depth": 20}}, "cannot hold one decision's 84001 states"),
    ({"model": {"feature_order": [0, 0, 1]}}, "feature_order must be a permutation of 0..F-1"),
    ({"model": {"max_outcomes": 0}}, "max_outcomes must be >= 1"),
    ({"model": {"feature_order": [1, 0]}}, "model.feature_order must order the env's 17 features, got 2"),
    ({"model": {"max_experiences": 100}, "exploration_steps": 500},
     "max_experiences=100 is below exploration_steps=500"),
    ({"model": {"max_experiences": 100}, "exploration_steps": 0, "combined_steps": 101},
     "max_experiences=100 is below combined_steps=101"),
    ({"model": {"max_experiences": 100}, "exploration_steps": 60, "task_steps": 41, "task_keep_learning": True},
     "max_experiences=100 is below exploration_steps + task_steps=101"),
    ({"env": "vanir/LightWorld-v9"}, "env 'vanir/LightWorld-v9': unknown env id 'vanir/LightWorld-v9'"),
    ({"model": {"bogus": 1}}, "unknown config key model.bogus; allowed: dependent"),
    ({"model": {"a b": 1}}, "unknown config key model.'a b'; allowed:"),
    ({"env": "CartPole-v1"}, "the Box observation space needs finite bounds"),
    ({"env": "FrozenLake-v1"}, "the observation space must be a flat Box or MultiDiscrete"),
    ({"env": "Acrobot-v1"}, "task_steps and combined_steps need a reward function the planner can use"),
    ({"env": "Acrobot-v1", "task_steps": 0}, "combined_steps need a reward function"),
    ({"env_kwargs": {"size": 3}}, "env_kwargs and wrapper do not apply to Light World"),
    ({"wrapper": "envs.toy_text:factored_taxi"}, "env_kwargs and wrapper do not apply to Light World"),
    ({"env": "vanir/FactoredTaxi-v0", "preset": "texplore_code"}, "preset applies to Light World only"),
    ({"env": "vanir/FactoredTaxi-v0", "env_kwargs": {"bogus": 1}}, "env_kwargs {'bogus': 1} do not fit"),
    ({"env": "vanir/FactoredTaxi-v0", "env_kwargs": 3}, "env_kwargs must be a table, got 3"),
    ({"env": "vanir/FactoredTaxi-v0", "wrapper": "no_such_module:wrap"},
     "wrapper 'no_such_module:wrap' cannot be imported"),
    ({"env": "vanir/FactoredTaxi-v0", "wrapper": "envs"}, "wrapper must be 'module:callable', got 'envs'"),
    ({"env": "vanir/FactoredTaxi-v0", "wrapper": "envs:LIGHT_WORLD_ID"},
     "wrapper 'envs:LIGHT_WORLD_ID' is not callable"),
    ({"env": "vanir/FactoredTaxi-v0", "wrapper": "builtins:repr"},
     "wrapper 'builtins:repr' must return a gymnasium.Env, got str"),
    ({"env": "vanir/FactoredTaxi-v0", "wrapper": "builtins:len"},
     "wrapper 'builtins:len' failed on the made env: TypeError"),
    ({"env": "vanir/FactoredTaxi-v0", "model": {"feature_order": [0, 1]}},
     "model.feature_order must order the env's 4 features, got 2"),
    ({"env": "MountainCarContinuous-v0"}, "the action space must be gymnasium.spaces.Discrete"),
    # Values that would pass the types and crash only after the run started (issue: values that
    # crash after work starts; non-finite floats).
    ({"planner": {"table_capacity": 2**62}}, "planner table_capacity must be <= 2**24"),
    ({"planner": {"num_simulations": 10**18}}, "cannot hold one decision's"),
    ({"num_trials": 10**12}, "num_trials must be <= 10000"),
    ({"evaluation_samples": 10**9}, "evaluation_samples must be <= 1000000"),
    ({"model": {"num_trees": 10**12}}, "num_trees must be in [1, 256]"),
    ({"model": {"max_experiences": 4194304}}, "max_experiences must be in [1, 2**20]"),
    ({"seed": 2**63}, "seed must be in [0, 2**63)"),
    ({"seed": -1}, "seed must be in [0, 2**63)"),
    ({"device": "bogus"}, "device 'bogus' is not a torch device"),
    ({"agents": [{"name": "plots"}]}, "agent name 'plots' is the name of a results folder's own plots folder"),
    ({"agents": [{"name": "a" * 250}]}, "agent name must be at most 64 characters, got 250"),
    ({"agents": [{"name": "a", "novelty_weight": 1e308}]}, "reward weight novelty must be in [0, 1e+06]"),
    ({"planner": {"initial_value_spread": float("inf")}},
     "planner.initial_value_spread must be a finite number, got inf"),
    ({"planner": {"learning_rate_offset": float("inf")}}, "planner.learning_rate_offset must be a finite number"),
    ({"planner": {"exploration_constant": float("inf")}}, "planner.exploration_constant must be a finite number"),
    ({"model": {"forest": {"min_gain": float("nan")}}}, "model.forest.min_gain must be a finite number, got nan"),
    ({"soft_forest": {"temperature": float("inf")}}, "soft_forest.temperature must be a finite number"),
    ({"soft_forest": {"temperature": -1.0}}, "soft_forest: temperature must be a finite number >= 0, got -1.0"),
    ({"soft_forest": {"min_path_probability": 0.0}}, "soft_forest: min_path_probability must be in (0, 0.5), got 0.0"),
]


@pytest.mark.parametrize("data, message", BAD_CONFIGS, ids=[message for _, message in BAD_CONFIGS])
def test_bad_config_is_a_one_line_error_naming_the_field(data, message):
    with pytest.raises(ConfigError) as caught:
        from_dict(ExperimentConfig, data)
    text = str(caught.value)
    assert message in text and "\n" not in text


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a torch without CUDA")
def test_cuda_on_a_torch_without_cuda_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"^device 'cuda' is not available on this machine"):
        from_dict(ExperimentConfig, {"device": "cuda"})


def test_a_good_config_round_trips_through_plain_data():
    config = from_dict(
        ExperimentConfig,
        {"num_trials": 3, "agents": [{"name": "vanir", "novelty_weight": 1}, {"name": "rand", "kind": "random"}],
         "planner": {"max_depth": 7}},
    )
    assert config.agents[1] == AgentSpec(name="rand", kind="random")
    assert config.task_planner is None  # the task phases plan with `planner`
    assert config.planner.max_depth == 7 and isinstance(config.agents[0].novelty_weight, float)
    assert from_dict(ExperimentConfig, to_dict(config)) == config


def test_every_agent_setting_reaches_its_agent():
    from envs.lightworld import LightWorld
    from vanir_torch.environment import EnvSpec
    from vanir_torch.experiment import make_agent

    config = from_dict(ExperimentConfig, {
        "exploration_steps": 50, "combined_steps": 50, "model": {"max_experiences": 64},
        "soft_forest": {"temperature": 0.3},
        "iac": {"split_threshold": 20},
        "agents": [{"name": "v", "reward_scale": "literal", "replan_on_change": False, "forest": "soft"},
                   {"name": "i", "kind": "iac"}, {"name": "r", "kind": "random", "forest": "soft"}],
    })
    vanir, iac, random = (make_agent(spec, config, EnvSpec.of(LightWorld()), 2, 0) for spec in config.agents)
    assert vanir.config.reward_scale == "literal" and vanir.config.replan_on_change is False
    assert vanir.model.forest.config.temperature == 0.3 and random.model.forest.config.temperature == 0.3
    assert iac.config.split_threshold == 20


def test_an_agents_override_reaches_the_agents_that_use_the_field():
    from vanir_torch.experiment import agent_takes

    data = {"agents": [{"name": "v"}, {"name": "r", "kind": "random"}, {"name": "t", "kind": "tabular"}]}
    updated = apply_overrides(data, ["agents.forest=soft", "agents.novelty_weight=1.0", "agents.name=x"],
                              takes=agent_takes)
    assert [agent.get("forest") for agent in updated["agents"]] == ["soft", "soft", None]
    assert [agent.get("novelty_weight") for agent in updated["agents"]] == [1.0, None, None]
    assert [agent["name"] for agent in updated["agents"]] == ["x"] * 3  # a field of every kind
    with pytest.raises(ConfigError, match="no entry of agents takes reward_scale"):
        apply_overrides(
            {"agents": [{"name": "r", "kind": "random"}]}, ["agents.reward_scale=literal"], takes=agent_takes
        )


def test_a_model_may_be_filled_exactly():
    config = from_dict(ExperimentConfig, {"model": {"max_experiences": 100}, "exploration_steps": 100,
                                          "combined_steps": 100})
    assert config.exploration_steps == config.combined_steps == config.model.max_experiences


def test_overrides_reach_nested_fields_and_every_agent():
    data = {"agents": [{"name": "a"}, {"name": "b"}]}
    updated = apply_overrides(
        data, ["num_trials=5", "planner.max_depth=9", "agents.forest=soft", "preset=texplore_code"]
    )
    assert updated["num_trials"] == 5 and updated["planner"] == {"max_depth": 9}
    assert [agent["forest"] for agent in updated["agents"]] == ["soft", "soft"]
    assert updated["preset"] == "texplore_code"
    assert data == {"agents": [{"name": "a"}, {"name": "b"}]}  # the input is not modified
    assert parse_override("task_reset=false") == (["task_reset"], False)
    with pytest.raises(ConfigError, match="key=value"):
        parse_override("num_trials")


def _config_file_cases(tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    plain = tmp_path / "plain.toml"
    plain.write_text("num_trials = 2\n")
    latin = tmp_path / "latin.toml"
    latin.write_bytes("# caf\xe9\nnum_trials = 2\n".encode("latin-1"))
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    return [
        (folder, "is a folder; name a .toml file"),
        ("", "is a folder; name a .toml file"),
        (plain / "under.toml", "does not exist"),
        (latin, "is not UTF-8 text (byte 5)"),
        (fifo, "is not a regular file"),  # a FIFO with no writer would block an open() forever
    ]


def test_a_config_file_that_cannot_be_read_is_one_line_naming_it(tmp_path):
    for path, message in _config_file_cases(tmp_path):
        with pytest.raises(ConfigError) as caught:
            load_toml(path)
        text = str(caught.value)
        assert text.startswith(f"config file {Path(path)} ") and message in text and "\n" not in text, text


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file whatever its mode")
def test_an_unreadable_config_file_is_one_line_naming_it(tmp_path):
    path = tmp_path / "secret.toml"
    path.write_text("num_trials = 2\n")
    path.chmod(0)
    with pytest.raises(ConfigError, match=r"^config file .*secret.toml cannot be read: Permission denied$"):
        load_toml(path)
