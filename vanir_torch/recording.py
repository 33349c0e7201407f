"""The rerun recording of a run (`<out>/recording.rrd`), with a blueprint that lays it out.

Play it back with `rerun <out>/recording.rrd`. Layout (docs/recording.md has the full table):
```
accuracy/{joint,per_feature}/<agent>/mean        model accuracy at each evaluation, mean over trials
accuracy/{joint,per_feature}/<agent>/trial_<b>   ... of one trial
accuracy/joint/exact_marginals                    the joint accuracy of the exact marginals (a reference)
intrinsic/{variance,novelty}/<agent>/mean|trial_<b>  the intrinsic reward of each action taken
rewards/{task,combined}/<agent>/mean|trial_<b>   cumulative external reward of the phase
rewards/{task,combined}/optimal                   the exact optimum, scaled by step / steps
presses/<agent>/<category>                        (Light World) cumulative presses of a category (and pickups) per trial
scene/<agent>/trial_<b>/room_<r>/...              walls, lock, door, key, agent, trail, events
scene/<agent>/trial_<b>/room_<r>/{curiosity,model_error}  per-cell maps at the map steps (images)
trace/<agent>/trial_<b>/feature_<i>               another env than Light World: each feature of the states (no scenes)
log/config, log/<agent>                           the config as JSON; one entry per phase
```
Timelines: `step`, the step within its phase (exploration, task or combined, as in the CSVs of
`vanir_torch.results`), and `run_step`, the step over one agent's run with its phases one after
another. Every time series is sent as one column (`send_columns`): a call per series and per trial and
room of the scene, none per step (a paper-scale run, 1000 steps and 30 trials, takes about a
thousand calls and 1.5 s).

Scene coordinates: x = ew, y = -ns (a cell per unit; the viewer's y axis points down, so north is
up). A row per exploration state t = 0..T (`step` t is the state before action t); where the agent
is in another room, the room's agent, key and trail are empty.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from envs.lightworld import (
    DOOR_CELLS,
    FEATURE_NAMES,
    LOCK_CELLS,
    NUM_ROOMS,
    PICKUP,
    ROOM_HAS_KEY,
    ROOM_HEIGHTS,
    ROOM_WIDTHS,
    LightWorld,
)
from vanir_torch.cell_maps import share_of_largest
from vanir_torch.config import to_dict
from vanir_torch.experiment import PRESS_CATEGORY_NAMES, AgentRun, ExperimentConfig, ExperimentReferences

APPLICATION_ID = "vanir-torch"
TRAIL_LENGTH = 50
"""The trail drawn at a step: the agent's last positions in the room, at most this many (a trail of
the whole visit would make the recording grow with the square of the steps)."""

NS, EW, HAVE_KEY, DOOR_OPEN, ROOM_ID = (
    FEATURE_NAMES.index(name) for name in ("ns", "ew", "have_key", "door_open", "room_id")
)
KEY_SENSORS = slice(FEATURE_NAMES.index("key_n"), FEATURE_NAMES.index("key_s") + 1)  # n, e, w, s

EVENT_NAMES = (*PRESS_CATEGORY_NAMES, "pickup")
"""Marked events: a press by its `PressCategory`, then a pickup (index len(PRESS_CATEGORY_NAMES))."""
EVENT_COLORS = np.array(
    [[0, 200, 0], [230, 120, 0], [200, 0, 200], [220, 0, 0], [150, 150, 150], [0, 200, 255]], dtype=np.uint8
)
WALL_COLOR, LOCK_COLOR, KEY_COLOR, AGENT_COLOR, TRAIL_COLOR = (
    (110, 110, 110), (255, 140, 0), (255, 215, 0), (30, 144, 255), (135, 206, 250),
)  # fmt: skip
DOOR_OPEN_COLOR, DOOR_CLOSED_COLOR = (255, 255, 80), (110, 60, 20)
MAP_COLORS = np.array(  # viridis at 0, 1/4, 1/2, 3/4, 1: dark purple (low) to yellow (high)
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
)
MAPS = ("curiosity", "model_error")
"""The per-cell maps (`vanir_torch.cell_maps`): curiosity scaled to each map's own largest value
(where the agent is most curious at that step), model error on a fixed scale (TV 0 to 1)."""


def cell_positions(ns: np.ndarray, ew: np.ndarray) -> np.ndarray:
    """Scene coordinates [..., 2] of cells (ns, ew): x = ew, y = -ns."""
    return np.stack([ew, -ns], axis=-1).astype(np.float32)


def key_cells(states: np.ndarray, world: LightWorld) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(key_ns, key_ew, shown) of states [..., F]: the key cell decoded from the key sensors, and
    whether the key lies in the room (not held, in a room with a key)."""
    preset = world.preset
    distance = lambda reading: np.rint(preset.sensor_range - reading * preset.sensor_divisor)  # noqa: E731
    key_n, key_e, key_w, key_s = np.moveaxis(states[..., KEY_SENSORS].astype(np.float64), -1, 0)
    ns, ew = states[..., NS], states[..., EW]
    key_ns = np.where(key_n > 0, ns + distance(key_n), ns - distance(key_s))
    key_ew = np.where(key_e > 0, ew + distance(key_e), ew - distance(key_w))
    rooms = states[..., ROOM_ID].astype(np.int64)
    shown = (states[..., HAVE_KEY] < 0.5) & np.asarray(ROOM_HAS_KEY)[rooms]
    return key_ns, key_ew, shown


VIEWER_PORT = 9876  # rerun's default
VIEWER_START_SECONDS = 10.0


class NoViewerError(RuntimeError):
    """No rerun viewer could be started for a recording (the message says why)."""


def viewer_sink(rec: rr.RecordingStream, blueprint) -> rr.GrpcSink:
    """A sink streaming `rec` to a rerun viewer spawned for it (NoViewerError where none starts).
    The sink is only made once the viewer listens: a gRPC sink with no viewer behind it buffers
    everything and makes the final flush wait forever."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise NoViewerError("no display (DISPLAY and WAYLAND_DISPLAY are unset)")
    try:
        rec.spawn(port=VIEWER_PORT, connect=False, default_blueprint=blueprint)
    except Exception as error:  # no viewer executable, ...
        raise NoViewerError(f"it could not be started ({error})") from None
    deadline = time.monotonic() + VIEWER_START_SECONDS
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", VIEWER_PORT), timeout=0.5).close()
            return rr.GrpcSink(f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy")
        except OSError:
            time.sleep(0.2)
    raise NoViewerError(f"it did not listen on port {VIEWER_PORT} within {VIEWER_START_SECONDS:.0f} s")


def write_recording(
    path: Path,
    config: ExperimentConfig,
    world: LightWorld | None,
    runs: list[AgentRun],
    refs: ExperimentReferences,
    spawn: bool = False,
) -> Path:
    """Write the recording of `runs` to `path` (and stream it to a viewer with spawn=True); returns
    path. world: Light World, whose rooms the scenes draw; None for another env, whose states are
    drawn as a time series per feature (`trace/...`) instead."""
    path = Path(path)
    config_json = json.dumps(to_dict(config), indent=2, sort_keys=True, allow_nan=False)
    run_id = f"{path.parent.name}-{hashlib.sha1(config_json.encode()).hexdigest()[:8]}"
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
    blueprint = make_blueprint(config, runs, scenes=world is not None)
    sinks = [rr.FileSink(str(path))]
    if spawn:
        try:
            sinks.append(viewer_sink(rec, blueprint))
        except NoViewerError as error:  # the file is still written
            warnings.warn(f"no rerun viewer: {error}; writing {path} only", stacklevel=2)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    rec.send_recording_name(path.parent.name)

    _send_text(rec, "log/config", [0], [0], [f"config\n{config_json}"])
    if any(run.accuracy_steps for run in runs) and refs.exact_marginals_joint_accuracy is not None:
        last = max(config.exploration_steps, 1)
        rec.log("accuracy/joint/exact_marginals", rr.SeriesLines(names="exact marginals", widths=2), static=True)
        _send_scalars(rec, "accuracy/joint/exact_marginals", [0, last], [refs.exact_marginals_joint_accuracy] * 2)
    for phase, steps, optimum in (
        ("task", config.task_steps, refs.optimal_task_reward),
        ("combined", config.combined_steps, refs.optimal_combined_reward),
    ):
        if steps > 0 and optimum is not None and any(getattr(run, f"{phase}_rewards") is not None for run in runs):
            offset = _phase_offsets(config)[phase]
            rec.log(f"rewards/{phase}/optimal", rr.SeriesLines(names="optimal", widths=2), static=True)
            _send_scalars(rec, f"rewards/{phase}/optimal", [0, steps], [0.0, optimum], offset)
    for run in runs:
        _log_agent(rec, config, world, run, refs)
    rec.flush()
    rec.disconnect()
    return path


def _phase_offsets(config: ExperimentConfig) -> dict[str, int]:
    """The run_step at which each phase starts: the phases run one after another."""
    return {
        "exploration": 0,
        "task": config.exploration_steps,
        "combined": config.exploration_steps + config.task_steps,
    }


def _indexes(steps, offset: int) -> list[rr.TimeColumn]:
    steps = np.asarray(steps, dtype=np.int64)
    return [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("run_step", sequence=steps + offset)]


def _send_scalars(rec: rr.RecordingStream, entity: str, steps, values, offset: int = 0) -> None:
    """One series as one column."""
    values = np.asarray(values, dtype=np.float64)
    rec.send_columns(entity, indexes=_indexes(steps, offset), columns=rr.Scalars.columns(scalars=values))


def _send_table(rec: rr.RecordingStream, entity: str, steps, table: np.ndarray, offset: int = 0) -> None:
    """A table [T, B]: its mean over trials at `entity`/mean (a thick line named after the
    agent), each trial at `entity`/trial_<b>."""
    agent = entity.rsplit("/", 1)[-1]
    rec.log(f"{entity}/mean", rr.SeriesLines(names=f"{agent} (mean)", widths=3), static=True)
    _send_scalars(rec, f"{entity}/mean", steps, table.mean(axis=1), offset)
    for trial in range(table.shape[1]):
        _send_scalars(rec, f"{entity}/trial_{trial}", steps, table[:, trial], offset)


def _send_text(rec: rr.RecordingStream, entity: str, steps, run_steps, texts: list[str]) -> None:
    rec.send_columns(
        entity,
        indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("run_step", sequence=run_steps)],
        columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)),
    )


def _log_agent(
    rec: rr.RecordingStream, config: ExperimentConfig, world: LightWorld | None, run: AgentRun,
    refs: ExperimentReferences,
) -> None:
    offsets = _phase_offsets(config)
    log_steps, log_run_steps, log_texts = [], [], []

    def note(phase: str, step: int, text: str) -> None:
        log_steps.append(step)
        log_run_steps.append(offsets[phase] + step)
        log_texts.append(f"{run.name} {phase}: {text}")

    note("exploration", 0, f"{config.exploration_steps} steps, no external reward, {config.num_trials} trials")
    if run.accuracy_steps:
        steps = run.accuracy_steps
        for name, values in (("joint", run.accuracy_joint), ("per_feature", run.accuracy_per_feature)):
            table = np.stack([value.cpu().double().numpy() for value in values])
            _send_table(rec, f"accuracy/{name}/{run.name}", steps, table)
        final = run.accuracy_joint[-1].double().mean().item()
        reference = refs.exact_marginals_joint_accuracy
        note("exploration", config.exploration_steps, f"done; joint accuracy {final:.3f} at step {steps[-1]}"
             + ("" if reference is None else f" (exact marginals {reference:.3f})")
             + ("" if refs.exact_accuracy else " (held out: mean probability of the observed next state)"))
    if run.actions is not None:
        steps = np.arange(run.actions.shape[0])
        _send_table(rec, f"intrinsic/variance/{run.name}", steps, run.variance_reward.cpu().double().numpy())
        _send_table(rec, f"intrinsic/novelty/{run.name}", steps, run.novelty_reward.cpu().double().numpy())
        if run.press_category is not None:
            _log_presses(rec, run)
    if run.states is not None and world is not None:
        _log_scenes(rec, world, run)
    elif run.states is not None:
        _log_traces(rec, run)
    if run.error_maps is not None:
        _log_maps(rec, run)
        note("exploration", 0, f"cell maps at steps {run.map_steps}: curiosity (best action's intrinsic reward, "
                               "bright = the most at that step), model error (TV, bright = 1)")

    for phase, table, optimum in (
        ("task", run.task_rewards, refs.optimal_task_reward),
        ("combined", run.combined_rewards, refs.optimal_combined_reward),
    ):
        if table is None:
            continue
        rewards = table.cpu().double().numpy()
        cumulative = np.concatenate([np.zeros((1, rewards.shape[1])), rewards.cumsum(axis=0)])  # after 0..T steps
        _send_table(rec, f"rewards/{phase}/{run.name}", np.arange(len(cumulative)), cumulative, offsets[phase])
        note(phase, 0, f"{len(rewards)} steps" + (" on the learned model" if phase == "task" else " from scratch"))
        note(phase, len(rewards), f"reward {cumulative[-1].mean():.2f} per trial"
             + ("" if optimum is None else f" (optimum {optimum:.2f})"))
    _send_text(rec, f"log/{run.name}", log_steps, log_run_steps, log_texts)


def _log_traces(rec: rr.RecordingStream, run: AgentRun) -> None:
    """Every trial's exploration states, one series per feature: trace/<agent>/trial_<b>/feature_<i>."""
    states = run.states.cpu().double().numpy()  # [T + 1, B, F]
    steps = np.arange(states.shape[0])
    for trial in range(states.shape[1]):
        for feature in range(states.shape[2]):
            entity = f"trace/{run.name}/trial_{trial}/feature_{feature}"
            rec.log(entity, rr.SeriesLines(names=f"feature {feature}"), static=True)
            _send_scalars(rec, entity, steps, states[:, trial, feature])


def _log_presses(rec: rr.RecordingStream, run: AgentRun) -> None:
    """Cumulative events per trial (mean over trials) after 0..T steps, one series per event kind."""
    events = _event_kinds(run.press_category.cpu().numpy(), run.actions.cpu().numpy())
    steps = np.arange(events.shape[0] + 1)
    for kind, name in enumerate(EVENT_NAMES):
        per_step = (events == kind).mean(axis=1)
        _send_scalars(rec, f"presses/{run.name}/{name}", steps, np.concatenate([[0.0], per_step.cumsum()]))


def _event_kinds(press_category: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """[T, B] index into EVENT_NAMES of each action, -1 for moves."""
    return np.where(actions == PICKUP, len(PRESS_CATEGORY_NAMES), press_category)


def _log_scenes(rec: rr.RecordingStream, world: LightWorld, run: AgentRun) -> None:
    """Every trial's rooms: static walls and lock, then per step the door, key, agent, trail, events."""
    states = run.states.cpu().numpy()  # [T + 1, B, F]
    num_states, trials = states.shape[:2]
    steps = np.arange(num_states)
    rooms = np.rint(states[..., ROOM_ID]).astype(np.int64)
    ns, ew = np.rint(states[..., NS]), np.rint(states[..., EW])
    positions = cell_positions(ns, ew)  # [T + 1, B, 2]
    key_ns, key_ew, key_shown = key_cells(states, world)
    key_positions = cell_positions(key_ns, key_ew)
    door_open = states[..., DOOR_OPEN] > 0.5
    events = np.full((num_states, trials), -1, dtype=np.int64)  # the event of the action taken in state t
    if run.actions is not None:
        events[:-1] = _event_kinds(run.press_category.cpu().numpy(), run.actions.cpu().numpy())

    indexes = _indexes(steps, 0)
    for trial in range(trials):
        for room in range(NUM_ROOMS):
            entity = f"scene/{run.name}/trial_{trial}/room_{room}"
            _log_room_geometry(rec, entity, room)
            here = rooms[:, trial] == room
            door_color = np.where(door_open[:, trial, None], DOOR_OPEN_COLOR, DOOR_CLOSED_COLOR).astype(np.uint8)
            door_label = np.where(door_open[:, trial], "door (open)", "door")
            rec.send_columns(
                f"{entity}/door",
                indexes=indexes,
                columns=rr.Boxes2D.columns(
                    centers=np.repeat(cell_positions(*np.array(DOOR_CELLS[room]))[None], num_states, axis=0),
                    half_sizes=np.full((num_states, 2), 0.5, dtype=np.float32),
                    colors=door_color,
                    labels=door_label.tolist(),
                ),
            )
            shown = here & key_shown[:, trial]
            rec.send_columns(
                f"{entity}/key",
                indexes=indexes,
                columns=rr.Points2D.columns(positions=key_positions[shown, trial]).partition(shown.astype(np.int64)),
            )
            rec.send_columns(
                f"{entity}/agent",
                indexes=indexes,
                columns=rr.Points2D.columns(positions=positions[here, trial]).partition(here.astype(np.int64)),
            )
            window = _trail_windows(here)
            lengths = np.array([len(rows) for rows in window])
            strips = [positions[rows, trial] for rows in window if len(rows)]
            rec.send_columns(
                f"{entity}/trail",
                indexes=indexes,
                columns=rr.LineStrips2D.columns(strips=strips).partition((lengths > 0).astype(np.int64)),
            )
            marks = [_event_marks(rows, positions[:, trial], events[:, trial]) for rows in window]
            rec.send_columns(
                f"{entity}/events",
                indexes=indexes,
                columns=rr.Points2D.columns(
                    positions=np.concatenate([mark[0] for mark in marks]),
                    colors=EVENT_COLORS[np.concatenate([mark[1] for mark in marks])],
                    labels=[label for mark in marks for label in mark[2]],
                ).partition(np.array([len(mark[1]) for mark in marks], dtype=np.int64)),
            )


def map_colors(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (any shape) -> uint8 RGB [..., 3] on MAP_COLORS, linearly between its stops."""
    position = np.clip(values, 0.0, 1.0) * (len(MAP_COLORS) - 1)
    low = np.minimum(np.floor(position).astype(np.int64), len(MAP_COLORS) - 2)
    fraction = (position - low)[..., None]
    return np.rint(MAP_COLORS[low] * (1 - fraction) + MAP_COLORS[low + 1] * fraction).astype(np.uint8)


def map_images(cells: np.ndarray, values: np.ndarray, room: int) -> np.ndarray:
    """The room's cells as an RGBA image [E, h, w, 4] (row 0 the north wall), one per map: cells
    [C, 3] (room, ns, ew), values [E, C] in [0, 1]; cells without a value are transparent."""
    height, width = ROOM_HEIGHTS[room], ROOM_WIDTHS[room]
    here = cells[:, 0] == room
    rows, cols = height - 1 - cells[here, 1], cells[here, 2]
    images = np.zeros((values.shape[0], height, width, 4), dtype=np.uint8)
    images[:, rows, cols, :3] = map_colors(values[:, here])
    images[:, rows, cols, 3] = 200
    return images


def _log_maps(rec: rr.RecordingStream, run: AgentRun) -> None:
    """Each trial's maps per room, as images under the scene (a cell per pixel, placed on the
    scene's cells) at the map steps."""
    cells = run.map_cells.cpu().numpy()
    maps = {"model_error": run.error_maps.cpu().double().numpy()}  # [E, B, C]
    if run.curiosity_maps is not None:
        maps["curiosity"] = share_of_largest(run.curiosity_maps.cpu().double()).numpy()
    for trial in range(maps["model_error"].shape[1]):
        for room in range(NUM_ROOMS):
            entity = f"scene/{run.name}/trial_{trial}/room_{room}"
            for name, values in maps.items():
                # Pixel (row i, col j) covers [j, j + 1] x [i, i + 1]; cell (ns, ew) covers
                # [ew - 0.5, ew + 0.5] x [-ns - 0.5, -ns + 0.5], and row i holds ns = h - 1 - i.
                translation = [-0.5, 0.5 - ROOM_HEIGHTS[room], 0.0]
                image_format = rr.components.ImageFormat(width=ROOM_WIDTHS[room], height=ROOM_HEIGHTS[room],
                                                         color_model="RGBA", channel_datatype="U8")
                rec.log(f"{entity}/{name}", rr.Transform3D(translation=translation),
                        rr.Image.from_fields(format=image_format, draw_order=-10.0), static=True)
                images = map_images(cells, values[:, trial], room)
                rec.send_columns(f"{entity}/{name}", indexes=_indexes(run.map_steps, 0),
                                 columns=rr.Image.columns(buffer=images.reshape(len(images), -1)))


def _event_marks(
    rows: np.ndarray, positions: np.ndarray, kinds: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The events at steps `rows` (positions [T, 2] and event kinds [T] of every step, -1 for no
    event) as one mark per (cell, kind), labelled with its count ("lock_correct x3"), so that
    repeated events at one cell do not pile their labels on each other: positions [M, 2], kinds [M],
    labels."""
    rows = rows[kinds[rows] >= 0]
    if len(rows) == 0:
        return np.zeros((0, 2), dtype=np.float32), np.zeros(0, dtype=np.int64), []
    at, which = positions[rows], kinds[rows]
    keys = np.concatenate([at, which[:, None].astype(at.dtype)], axis=1)
    _, first, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    labels = [EVENT_NAMES[kind] + (f" x{count}" if count > 1 else "")
              for kind, count in zip(which[first], counts, strict=True)]
    return at[first], which[first], labels


def _trail_windows(here: np.ndarray) -> list[np.ndarray]:
    """For each step t, the steps of the trail drawn at t: the last TRAIL_LENGTH steps of the
    current visit to the room, up to t ([] where the agent is elsewhere)."""
    steps = np.arange(len(here))
    entered = here & ~np.concatenate([[False], here[:-1]])
    visit_start = np.maximum.accumulate(np.where(entered, steps, 0))
    start = np.maximum(visit_start, steps - TRAIL_LENGTH + 1)
    return [np.arange(start[t], t + 1) if here[t] else np.zeros(0, dtype=np.int64) for t in steps]


def _log_room_geometry(rec: rr.RecordingStream, entity: str, room: int) -> None:
    """The room's wall cells and lock, static (the door changes: it is logged per step)."""
    height, width = ROOM_HEIGHTS[room], ROOM_WIDTHS[room]
    special = {LOCK_CELLS[room], DOOR_CELLS[room]}
    walls = [
        (row, col)
        for row in range(height)
        for col in range(width)
        if (row in (0, height - 1) or col in (0, width - 1)) and (row, col) not in special
    ]
    wall_ns, wall_ew = np.array(walls).T
    rec.log(
        f"{entity}/walls",
        # One half-size per box: a single one would draw one box, not the walls.
        rr.Boxes2D(centers=cell_positions(wall_ns, wall_ew), half_sizes=np.full((len(walls), 2), 0.5),
                   colors=WALL_COLOR),
        static=True,
    )
    rec.log(
        f"{entity}/lock",
        rr.Boxes2D(centers=cell_positions(*np.array(LOCK_CELLS[room])), half_sizes=[0.45, 0.45], colors=LOCK_COLOR,
                   labels="lock"),
        static=True,
    )


def make_blueprint(config: ExperimentConfig, runs: list[AgentRun], scenes: bool = True) -> rrb.Blueprint:
    """Time series on the left (accuracy, intrinsic rewards, external rewards, presses), each as a
    tab of the means and a tab with every trial; on the right the rooms of trial 0 of each agent,
    a tab per cell map (curiosity, model error; one "trail" tab without maps), and the text log.
    Without scenes (an env other than Light World), trial 0's states per feature instead of rooms."""
    names = [run.name for run in runs]

    def series(title: str, group: str, extra: list[str] = ()) -> rrb.Tabs:
        means = [f"+ {group}/{name}/mean" for name in names] + [f"+ {path}" for path in extra]
        every = [f"+ {group}/{name}/**" for name in names] + [f"+ {path}" for path in extra]
        return rrb.Tabs(
            rrb.TimeSeriesView(name=title, origin="/", contents=means),
            rrb.TimeSeriesView(name=f"{title}, per trial", origin="/", contents=every),
            name=title,
        )

    charts = [
        series("accuracy (joint)", "accuracy/joint", ["accuracy/joint/exact_marginals"]),
        series("accuracy (per feature)", "accuracy/per_feature"),
        rrb.Tabs(series("variance reward", "intrinsic/variance"), series("novelty reward", "intrinsic/novelty"),
                 name="intrinsic rewards"),
        rrb.Tabs(
            series("task reward (cumulative)", "rewards/task", ["rewards/task/optimal"]),
            series("combined reward (cumulative)", "rewards/combined", ["rewards/combined/optimal"]),
            name="external rewards",
        ),
        rrb.TimeSeriesView(name="presses per trial (cumulative)", origin="presses"),
    ]

    def room_grid(name: str, shown_map: str | None) -> rrb.Grid:
        """Trial 0's four rooms with their trail and events, over one map (or none)."""
        hidden = [f"- $origin/{other}/**" for other in MAPS if other != shown_map]
        title = f"{name}, " + (shown_map.replace("_", " ") if shown_map else "trail")
        return rrb.Grid(
            *[
                rrb.Spatial2DView(
                    name=f"{title}: trial 0 room {room}",
                    origin=f"scene/{name}/trial_0/room_{room}",
                    contents=["+ $origin/**", *hidden],
                    visual_bounds=rrb.VisualBounds2D(x_range=[-1, ROOM_WIDTHS[room]], y_range=[-ROOM_HEIGHTS[room], 1]),
                )
                for room in range(NUM_ROOMS)
            ],
            grid_columns=2,
            name=title,
        )

    with_maps = {run.name: (["curiosity"] if run.curiosity_maps is not None else [])
                 + (["model_error"] if run.error_maps is not None else []) for run in runs}
    if scenes:
        rooms = rrb.Tabs(
            *[grid for name in names for grid in [room_grid(name, shown) for shown in with_maps[name] or [None]]],
            name="rooms",
        )
    else:
        charts = charts[:-1]  # no presses
        rooms = rrb.Tabs(*[rrb.TimeSeriesView(name=f"{name}: trial 0 states", origin=f"trace/{name}/trial_0")
                           for name in names], name="states")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*charts),
            rrb.Vertical(rooms, rrb.TextLogView(name="log", origin="log"), row_shares=[3, 1]),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=False,
    )
