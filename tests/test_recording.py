"""The rerun recording: written by the real CLI on a tiny run, read back with rerun.chunk.RrdReader
and compared with the results folder (CSVs, run.pt)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import torch
from rerun.chunk import RrdReader

from envs.lightworld import NUM_ROOMS, PICKUP, PRESS, ROOM_HEIGHTS, ROOM_WIDTHS, LightWorld
from tiny import set_args
from vanir_torch import recording, train
from vanir_torch.experiment import PRESS_CATEGORY_NAMES, ExperimentReferences
from vanir_torch.results import load_agent_run

AGENT = "vanir_v1_n3"
TRIALS = 2
EXPLORATION_STEPS = 30
TINY = [
    f"num_trials={TRIALS}", f"exploration_steps={EXPLORATION_STEPS}", "evaluation_samples=200",
    "task_steps=10", "combined_steps=10", "cell_map_interval=10",
    "planner.num_simulations=4", "planner.parallel_rollouts=4", "planner.max_depth=5",
]  # fmt: skip


def train_args(out: Path, *extra: str) -> list[str]:
    return ["--quiet", "--out", str(out), *set_args(TINY), *extra]


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    assert train.main(train_args(out)) == 0
    return out


def read_entities(path: Path) -> dict[str, dict[str, list]]:
    """entity -> column name -> values, rows in `step` order; static components under their names too."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = [name for name in batch.schema.names if name != "rerun.controls.RowId"]
        columns = {name: batch.column(name).to_pylist() for name in names}
        for index in range(batch.num_rows):
            rows[chunk.entity_path].append({name: values[index] for name, values in columns.items()})
    entities = {}
    for entity, entity_rows in rows.items():
        temporal = sorted((row for row in entity_rows if "step" in row), key=lambda row: row["step"])
        static = [row for row in entity_rows if "step" not in row]
        merged = defaultdict(list)
        for row in temporal:
            for name, value in row.items():
                merged[name].append(value)
        for row in static:
            for name, value in row.items():
                merged.setdefault(name, []).append(value)
        entities[entity] = dict(merged)
    return entities


@pytest.fixture(scope="module")
def entities(results) -> dict[str, dict[str, list]]:
    return read_entities(results / "recording.rrd")


def scalars(entities, entity: str) -> tuple[list[int], list[float]]:
    columns = entities[entity]
    return columns["step"], [values[0] for values in columns["Scalars:scalars"]]


def read_csv(path: Path) -> list[dict]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_expected_entities_and_blueprint(results, entities):
    expected = {"/log/config", f"/log/{AGENT}", "/accuracy/joint/exact_marginals", "/rewards/task/optimal",
                "/rewards/combined/optimal"}  # fmt: skip
    for group in ("accuracy/joint", "accuracy/per_feature", "intrinsic/variance", "intrinsic/novelty",
                  "rewards/task", "rewards/combined"):  # fmt: skip
        expected |= {f"/{group}/{AGENT}/mean", *(f"/{group}/{AGENT}/trial_{trial}" for trial in range(TRIALS))}
    expected |= {f"/presses/{AGENT}/{name}" for name in (*PRESS_CATEGORY_NAMES, "pickup")}
    for trial in range(TRIALS):
        for room in range(NUM_ROOMS):
            scene = f"/scene/{AGENT}/trial_{trial}/room_{room}"
            parts = ("walls", "lock", "door", "key", "agent", "trail", "events", "curiosity", "model_error")
            expected |= {f"{scene}/{part}" for part in parts}
    assert expected <= set(entities)
    reader = RrdReader(results / "recording.rrd")
    assert [store.application_id for store in reader.recordings()] == ["vanir-torch"]
    blueprint_chunks = reader.stream(store=reader.blueprints()[0]).to_chunks()
    view_origins = {
        value.strip("/")
        for chunk in blueprint_chunks
        for name in chunk.to_record_batch().schema.names
        if "origin" in name.lower()
        for value in sum(chunk.to_record_batch().column(name).to_pylist(), [])
    }
    assert {f"scene/{AGENT}/trial_0/room_{room}" for room in range(NUM_ROOMS)} | {"log"} <= view_origins
    config_text = entities["/log/config"]["TextLog:text"][0][0]
    assert f'"exploration_steps": {EXPLORATION_STEPS}' in config_text


def test_accuracy_series_equal_accuracy_csv(results, entities):
    rows = read_csv(results / AGENT / "accuracy.csv")
    evaluations = sorted({int(row["step"]) for row in rows})
    assert evaluations == [0, 25]
    for name in ("joint", "per_feature"):
        for trial in range(TRIALS):
            steps, values = scalars(entities, f"/accuracy/{name}/{AGENT}/trial_{trial}")
            expected = [float(row[name]) for row in rows if int(row["trial"]) == trial]
            assert steps == evaluations
            assert values == pytest.approx(expected, abs=1e-8)
        steps, means = scalars(entities, f"/accuracy/{name}/{AGENT}/mean")
        assert steps == evaluations
        per_step = [np.mean([float(row[name]) for row in rows if int(row["step"]) == step]) for step in evaluations]
        assert means == pytest.approx(per_step, abs=1e-8)
    reference = json.loads((results / "summary.json").read_text())["references"]["exact_marginals_joint_accuracy"]
    assert scalars(entities, "/accuracy/joint/exact_marginals") == ([0, EXPLORATION_STEPS], [reference, reference])


def test_reward_series_equal_csvs(results, entities):
    exploration = read_csv(results / AGENT / "exploration.csv")
    for name in ("variance", "novelty"):
        for trial in range(TRIALS):
            steps, values = scalars(entities, f"/intrinsic/{name}/{AGENT}/trial_{trial}")
            expected = [float(row[f"{name}_reward"]) for row in exploration if int(row["trial"]) == trial]
            assert steps == list(range(EXPLORATION_STEPS))
            assert values == pytest.approx(expected, abs=1e-7)
    rewards = read_csv(results / AGENT / "rewards.csv")
    for phase in ("task", "combined"):
        for trial in range(TRIALS):
            steps, values = scalars(entities, f"/rewards/{phase}/{AGENT}/trial_{trial}")
            expected = [float(row["cumulative"]) for row in rewards
                        if row["phase"] == phase and int(row["trial"]) == trial]
            assert steps == list(range(11))  # after 0..10 steps: csv step s is recording step s + 1
            assert values == pytest.approx([0.0, *expected])
        assert scalars(entities, f"/rewards/{phase}/optimal")[0] == [0, 10]
    # the combined phase follows exploration and task on the run_step timeline
    assert entities[f"/rewards/combined/{AGENT}/mean"]["run_step"][0] == EXPLORATION_STEPS + 10


def test_scene_equals_trajectory(results, entities):
    run = load_agent_run(results / AGENT)
    states = run.states.numpy()
    world = LightWorld("paper")
    for trial in range(TRIALS):
        for room in range(NUM_ROOMS):
            scene = f"/scene/{AGENT}/trial_{trial}/room_{room}"
            agent, trail = entities[f"{scene}/agent"], entities[f"{scene}/trail"]
            assert agent["step"] == list(range(EXPLORATION_STEPS + 1))
            paths = zip(agent["Points2D:positions"], trail["LineStrips2D:strips"], strict=True)
            for step, (positions, strips) in enumerate(paths):
                state = states[step, trial]
                if int(state[4]) != room:
                    assert positions == [] and strips == []
                    continue
                assert positions == [[state[1], -state[0]]]  # x = ew, y = -ns
                visit = [step]
                while (visit[0] > 0 and int(states[visit[0] - 1, trial, 4]) == room
                       and len(visit) < recording.TRAIL_LENGTH):
                    visit.insert(0, visit[0] - 1)
                assert strips == [[[states[t, trial, 1], -states[t, trial, 0]] for t in visit]]
            key = entities[f"{scene}/key"]["Points2D:positions"]
            for step, positions in enumerate(key):
                state = states[step, trial]
                if int(state[4]) == room and state[2] == 0 and room != 2:
                    decoded = world._decode(torch.from_numpy(state))[0]  # the world's own decoder as the oracle
                    assert positions == [[int(decoded.key_ew), -int(decoded.key_ns)]]
                else:
                    assert positions == []
            door = entities[f"{scene}/door"]
            lit = [tuple(recording.DOOR_OPEN_COLOR) == _rgb(colors[0]) for colors in door["Boxes2D:colors"]]
            expected = [bool(states[t, trial, 3] > 0.5 and int(states[t, trial, 4]) == room) for t in range(len(lit))]
            assert lit == expected


def _rgb(packed: int) -> tuple[int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def test_events_mark_presses_and_pickups_by_category(results, entities):
    run = load_agent_run(results / AGENT)
    actions, categories, states = run.actions.numpy(), run.press_category.numpy(), run.states.numpy()
    for trial in range(TRIALS):
        marked = set()
        for room in range(NUM_ROOMS):
            events = entities[f"/scene/{AGENT}/trial_{trial}/room_{room}/events"]
            for positions, labels in zip(events["Points2D:positions"], events["Points2D:labels"], strict=True):
                marks = [(tuple(position), label.split(" x")[0])
                         for position, label in zip(positions, labels, strict=True)]
                assert len(set(marks)) == len(marks)  # one mark per cell and kind: no labels piled up
                marked |= set(marks)
        expected = {
            ((states[t, trial, 1], -states[t, trial, 0]),
             "pickup" if actions[t, trial] == PICKUP else PRESS_CATEGORY_NAMES[categories[t, trial]])
            for t in range(EXPLORATION_STEPS)
            if actions[t, trial] in (PICKUP, PRESS)
        }  # fmt: skip
        assert marked == expected
    # Each event kind's series: the events per trial (mean over trials) after 0 .. T steps.
    for name in (*PRESS_CATEGORY_NAMES, "pickup"):
        if name == "pickup":
            happened = actions == PICKUP
        else:
            happened = (actions == PRESS) & (categories == PRESS_CATEGORY_NAMES.index(name))
        steps, counts = scalars(entities, f"/presses/{AGENT}/{name}")
        assert steps == list(range(EXPLORATION_STEPS + 1))
        expected = np.concatenate([[0.0], happened[:EXPLORATION_STEPS].sum(axis=1).cumsum() / TRIALS])
        np.testing.assert_allclose(counts, expected, err_msg=name)


def test_trail_window_keeps_the_last_steps_of_the_visit(monkeypatch):
    monkeypatch.setattr(recording, "TRAIL_LENGTH", 2)
    here = np.array([False, True, True, True, False, True])
    windows = recording._trail_windows(here)
    assert [window.tolist() for window in windows] == [[], [1], [1, 2], [2, 3], [], [5]]


def test_key_cells_decode_the_key_sensors():
    world = LightWorld("texplore_code")
    states = torch.stack([
        world.make_state(0, 3, 2, key=(6, 5)),
        world.make_state(0, 3, 2, key=(1, 1)),
        world.make_state(1, 2, 2, have_key=True),
        world.make_state(2, 4, 2, have_key=True),
    ]).numpy()  # fmt: skip
    key_ns, key_ew, shown = recording.key_cells(states, world)
    assert shown.tolist() == [True, True, False, False]
    assert key_ns[:2].tolist() == [6, 1] and key_ew[:2].tolist() == [5, 1]


def test_no_record_writes_no_recording(tmp_path):
    assert train.main(train_args(tmp_path, "--no-record")) == 0
    assert (tmp_path / AGENT / "accuracy.csv").exists()
    assert not (tmp_path / "recording.rrd").exists()


def test_unwritable_results_folder_fails_before_the_run(tmp_path, capsys):
    regular_file = tmp_path / "file"
    regular_file.write_text("not a folder")
    assert train.main(train_args(regular_file / "run")) == 2
    error = capsys.readouterr().err
    assert "cannot be written" in error and str(regular_file / "run") in error


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_results_folder_fails_before_the_run(tmp_path, capsys):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        assert train.main(train_args(folder / "run")) == 2
    finally:
        folder.chmod(0o700)
    assert "cannot be written" in capsys.readouterr().err


def test_spawn_without_viewer_warns_and_still_writes(results, tmp_path, monkeypatch):
    """A spawn that raises (no viewer executable) is one warning, and the file is written."""
    def no_viewer(self, **kwargs):
        raise RuntimeError("no viewer here")

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(rr.RecordingStream, "spawn", no_viewer)
    config = train.load_config(str(train.DEFAULT_CONFIG), TINY)
    run = load_agent_run(results / AGENT)
    refs = ExperimentReferences(0.0, 0.0, 0.5)
    with pytest.warns(UserWarning, match=r"no rerun viewer: it could not be started \(no viewer here\)"):
        path = recording.write_recording(tmp_path / "recording.rrd", config, LightWorld("paper"), [run], refs,
                                         spawn=True)
    assert path == tmp_path / "recording.rrd"
    assert f"/scene/{AGENT}/trial_1/room_0/agent" in read_entities(path)


@pytest.mark.parametrize("display", [None, ":97"], ids=["no display", "a display with no server"])
def test_the_real_spawn_with_no_viewer_warns_once_and_never_hangs(results, tmp_path, monkeypatch, display):
    """The real `--spawn` path on a machine whose viewer cannot open a window: one warning line,
    the file written, and the run returns (it used to block in the final flush forever)."""
    if shutil.which("rerun") is None:
        pytest.skip("the rerun viewer executable is not installed")
    if display is None:
        monkeypatch.delenv("DISPLAY", raising=False)
        monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    else:
        monkeypatch.setenv("DISPLAY", display)
        monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(recording, "VIEWER_PORT", 9000 + os.getpid() % 500)  # not a viewer the user has open
    monkeypatch.setattr(recording, "VIEWER_START_SECONDS", 2.0)
    config = train.load_config(str(train.DEFAULT_CONFIG), TINY)
    run = load_agent_run(results / AGENT)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path = recording.write_recording(tmp_path / "recording.rrd", config, LightWorld("paper"), [run],
                                         ExperimentReferences(0.0, 0.0, 0.5), spawn=True)
    messages = [str(warning.message) for warning in caught if "rerun viewer" in str(warning.message)]
    assert len(messages) == 1 and "\n" not in messages[0], messages
    assert ("no display" in messages[0]) == (display is None)
    assert display is None or "did not listen on port" in messages[0]
    assert f"/scene/{AGENT}/trial_1/room_0/agent" in read_entities(path)


def test_repeated_events_at_a_cell_make_one_mark_with_their_count():
    positions = np.array([[1.0, -2.0], [1.0, -2.0], [3.0, -1.0], [1.0, -2.0]], dtype=np.float32)
    kinds = np.array([0, 0, 0, 4, -1])  # lock_correct twice at one cell, once elsewhere; a pickup; no event
    positions = np.concatenate([positions, [[9.0, -9.0]]]).astype(np.float32)
    where, which, labels = recording._event_marks(np.arange(5), positions, kinds)
    marks = sorted(zip(map(tuple, where.tolist()), which.tolist(), labels, strict=True))
    names = recording.EVENT_NAMES
    assert marks == [((1.0, -2.0), 0, f"{names[0]} x2"), ((1.0, -2.0), 4, names[4]), ((3.0, -1.0), 0, names[0])]
    assert recording._event_marks(np.array([4]), positions, kinds)[2] == []


def test_cell_maps_are_the_runs_maps_as_images_on_the_rooms(results, entities):
    run = load_agent_run(results / AGENT)
    assert run.map_steps == list(range(0, EXPLORATION_STEPS + 1, 10))
    cells = run.map_cells.numpy()
    curiosity = run.curiosity_maps.double().numpy()
    shown = {"curiosity": curiosity / curiosity.max(axis=2, keepdims=True),  # each map to its own largest value
             "model_error": run.error_maps.double().numpy()}
    for trial in range(TRIALS):
        for room in range(NUM_ROOMS):
            for name, values in shown.items():
                columns = entities[f"/scene/{AGENT}/trial_{trial}/room_{room}/{name}"]
                assert columns["step"] == run.map_steps
                image_format = columns["Image:format"][0][0]
                assert (image_format["width"], image_format["height"]) == (ROOM_WIDTHS[room], ROOM_HEIGHTS[room])
                buffers = np.array([buffer[0] for buffer in columns["Image:buffer"]], dtype=np.uint8)
                expected = recording.map_images(cells, values[:, trial], room)
                assert np.array_equal(buffers.reshape(expected.shape), expected)
                assert columns["Transform3D:translation"][0][0] == [-0.5, 0.5 - ROOM_HEIGHTS[room], 0.0]
