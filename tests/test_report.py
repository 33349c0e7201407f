"""The results tables (`python -m vanir_torch.report`) on hand-made runs with known values."""

import json

import pytest
import torch

from envs.lightworld import ROOM_ID_FEATURE, PressCategory
from vanir_torch import report
from vanir_torch.experiment import AgentRun
from vanir_torch.results import mean_interval, save_agent_run, t_quantile_975

NUM_FEATURES = 17


def _states(trajectories):
    """[[(x, room), ...] per trial] -> states [T + 1, B, F]: feature 0 is x, the room feature the room."""
    states = torch.zeros(len(trajectories[0]), len(trajectories), NUM_FEATURES)
    for trial, trajectory in enumerate(trajectories):
        for step, (x, room) in enumerate(trajectory):
            states[step, trial, 0], states[step, trial, ROOM_ID_FEATURE] = x, room
    return states


TRAJECTORIES = [[(0, 0), (1, 0), (0, 0), (1, 1)], [(2, 0)] * 4]  # trial 0 comes back to (0, 0)


def _explorer(name, accuracy, presses, task_rewards):
    """Two trials, three steps: trial 0 visits 3 states and changes rooms once, trial 1 stays put."""
    return AgentRun(
        name,
        accuracy_steps=[0, 3],
        accuracy_joint=[torch.tensor([0.5, 0.5]), torch.tensor([0.25, 0.75])],
        accuracy_per_feature=[torch.tensor([0.9, 0.9]), torch.tensor(accuracy)],
        states=_states(TRAJECTORIES),
        actions=torch.zeros(3, 2, dtype=torch.int64),
        press_category=torch.tensor(presses),
        variance_reward=torch.zeros(3, 2),
        novelty_reward=torch.zeros(3, 2),
        task_rewards=torch.tensor(task_rewards),
        seconds={"exploration": 12.4, "task": 3.6},
    )


def test_the_exploration_measures_count_per_trial():
    states = _states(TRAJECTORIES)
    # trial 0: (0, 0), (1, 0), (1, 1) are 3 states (the room is a feature; (0, 0) twice); trial 1: 1
    assert report.distinct_states(states).tolist() == [3, 1]
    assert report.room_changes(states).tolist() == [1, 0]
    assert report.rooms_left(states).tolist() == [1, 0]
    # A lap (0 -> 1 -> 2 -> 3 -> 0 -> 1) leaves every room; a trial stuck in room 3 leaves three.
    lap, stuck = [(0, room) for room in (0, 1, 2, 3, 0, 1)], [(0, room) for room in (0, 1, 2, 3, 3, 3)]
    assert report.rooms_left(_states([lap, stuck])).tolist() == [4, 3]
    lock, other = PressCategory.LOCK_CORRECT, -1  # -1: not a press
    press_category = torch.tensor([[lock, other], [other, other], [lock, PressCategory.DOOR]])
    assert report.presses_per_trial(press_category).tolist() == [1.0, 0.0, 0.0, 0.5, 0.0]


def test_the_tables_hold_each_agents_numbers_best_first(tmp_path, capsys):
    door, other = int(PressCategory.DOOR), int(PressCategory.OTHER)
    runs = [
        _explorer("worse", [0.80, 0.90], [[door, -1], [-1, -1], [-1, -1]], [[0.0, 0.0], [1.0, 0.0]]),
        _explorer("better", [0.95, 0.95], [[other, other], [other, -1], [-1, -1]], [[1.0, 0.0], [1.0, 1.0]]),
    ]
    for run in runs:
        save_agent_run(run, tmp_path / run.name)
    (tmp_path / "config.json").write_text(
        json.dumps({"agents": [{"name": "worse"}, {"name": "better"}, {"name": "unfinished"}]})
    )
    loaded = report.finished_runs(tmp_path)
    assert [run.name for run in loaded] == ["worse", "better"]  # config order, finished agents only
    assert report.main([str(tmp_path)]) == 0
    assert capsys.readouterr().out.endswith("\nnot finished: unfinished\n\n")
    lines = report.tables(loaded).splitlines()
    # accuracy: "better" first; t(1) 12.7062 * std / sqrt(2) of (0.8, 0.9) is 0.635; 2 distinct
    # states, 0.5 room changes, no trial left every room
    assert lines[2] == "| better | 0.950 ± 0.000 | 0.500 ± 3.177 | 2 | 0.50 | 0 / 2 | 12 + 4 |"
    assert lines[3] == "| worse | 0.850 ± 0.635 | 0.500 ± 3.177 | 2 | 0.50 | 0 / 2 | 12 + 4 |"
    assert lines[7] == "| better | 0.0 | 0.0 | 0.0 | 0.0 | 1.5 | 1.5 |"  # presses per trial, same order
    assert lines[8] == "| worse | 0.0 | 0.0 | 0.0 | 0.5 | 0.0 | 0.5 |"
    # task reward, more first: "better" earned 2 and 1 in its trials, "worse" 1 and 0
    assert lines[12:14] == ["| better | 1.50 ± 6.35 | 2 / 2 | 4 |", "| worse | 0.50 ± 6.35 | 1 / 2 | 4 |"]
    assert len(lines) == 14 and "combined" not in report.tables(loaded)


def test_the_command_prints_each_folder_and_refuses_a_folder_that_is_not_one(tmp_path, capsys):
    (tmp_path / "config.json").write_text(json.dumps({"agents": [{"name": "missing"}]}))
    assert report.main([str(tmp_path)]) == 0
    assert capsys.readouterr().out == f"## {tmp_path}\n\nno finished agent\n\nnot finished: missing\n\n"
    assert report.main([str(tmp_path / "nothing")]) == 2
    assert "nothing is not a results folder: it has no config.json" in capsys.readouterr().err


@pytest.mark.parametrize("df, quantile", [(1, 12.7062), (4, 2.7764), (29, 2.0452), (35, 2.0301), (50, 2.0086),
                                          (100, 1.9840), (1000, 1.9623), (10**9, 1.9600)])
def test_the_intervals_use_student_t_quantiles(df, quantile):
    """Table values (1, 4, 29); between them (35, 50, 100, 1000) and far past them within 2e-4 of
    the published quantiles."""
    assert t_quantile_975(df) == pytest.approx(quantile, abs=2e-4)


def test_an_interval_of_four_trials_is_the_t_interval():
    values = torch.tensor([1.0, 2.0, 3.0, 6.0])  # std 2.1602
    assert mean_interval(values) == pytest.approx({"mean": 3.0, "ci95": 3.1824 * 2.1602469 / 2.0}, abs=1e-4)
    assert mean_interval(torch.tensor([5.0]))["ci95"] == 0.0
    with pytest.raises(ValueError, match="degrees of freedom must be >= 1, got 0"):
        t_quantile_975(0)
