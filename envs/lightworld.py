"""Light World (Konidaris & Barto 2007; Hester & Stone 2012, section 4): batched tensor dynamics,
the exact next-state distribution, and a gymnasium environment.

The agent walks through four rooms in a cycle 0 -> 1 -> 2 -> 3 -> 0. In each room it must pick up
the key (rooms 0, 1, 3; room 2 has none and the agent holds a key on entry), press the lock while
holding it, which opens the door, and walk out through the door.

State, 17 float32 features, in the authors' order::

    [ns, ew, have_key, door_open, room_id,
     key_n, key_e, key_w, key_s, lock_n, lock_e, lock_w, lock_s, door_n, door_e, door_w, door_s]

Actions: 0 north, 1 east, 2 west, 3 south, 4 pickup, 5 press.

Geometry. ``ns`` grows going north (``ns = 0`` is the south wall row, ``ns = h - 1`` the north
wall row); ``ew`` grows going east (``ew = 0`` is the west wall, ``ew = w - 1`` the east wall).
The interior is ``1 <= ns <= h - 2, 1 <= ew <= w - 2``. Lock and door are wall cells::

    room  h x w   lock (ns,ew)  door (ns,ew)  door wall  entry cell of this room
    0     8 x 7   (2,6)         (5,6)         east       (0,2)  from room 3's north door
    1     6 x 5   (0,3)         (0,1)         south      (3,0)  from room 0's east door
    2     8 x 5   (3,4)         (3,0)         west       (7,1)  from room 1's south door
    3     6 x 7   (0,4)         (5,2)         north      (3,6)  from room 2's west door

A move goes to the neighbouring cell if that cell is interior, or if it is the lock or the door
and the agent stands in the interior (also while the door is closed); otherwise it does nothing
(walls block, and wall cells are never connected to each other). On the door cell with the door
open, a move out through the door's wall leaves the room: room_id + 1 mod 4, have_key and
door_open reset (have_key is 1 on entering room 2, which has no key), the agent stands on the
entry cell of the new room (a wall cell: it can walk off it into the interior but never back
onto it) and the new room's key is placed uniformly at random in its interior. The entry rule is
the authors': exit north -> ns = 0, ew kept; south -> ns = h - 1; east -> ew = 0 and ns = 3 when
entering room 1; west -> ew = w - 1.

Sensors. For each light (the key while not held, the lock always, the door while open) and each
direction, the reading is a function of the per-axis distance d to the light on the side the
sensor faces (a light level with the agent is seen by both sensors of that axis; a light on the
other side reads 0): ``(20 - d) / 20`` in the paper preset, ``max(10 - d, 0)`` in the
``texplore_code`` preset. Values are the nearest float32 of the decimal (`round_to_grid`), so a
state produced here is bit-identical to a learned model's ``s + change``.

The key position is not a feature: while the key is not held it is decoded from the key sensors
(at least one of key_n / key_s and one of key_e / key_w is positive), and once held it no longer
matters. Internally a state is a `RoomState` of integers, packed into one int64 code.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import gymnasium
import numpy as np
import torch
from torch import Tensor

from vanir_torch.model.base import round_to_grid

FEATURE_NAMES = (
    "ns", "ew", "have_key", "door_open", "room_id",
    "key_n", "key_e", "key_w", "key_s",
    "lock_n", "lock_e", "lock_w", "lock_s",
    "door_n", "door_e", "door_w", "door_s",
)  # fmt: skip
ACTION_NAMES = ("north", "east", "west", "south", "pickup", "press")
NORTH, EAST, WEST, SOUTH, PICKUP, PRESS = range(6)
NUM_FEATURES = len(FEATURE_NAMES)
NUM_ACTIONS = len(ACTION_NAMES)
ROOM_ID_FEATURE = FEATURE_NAMES.index("room_id")

# Room table (docs/lightworld.md): height, width, lock (ns, ew), door (ns, ew), has a key.
ROOM_HEIGHTS = (8, 6, 8, 6)
ROOM_WIDTHS = (7, 5, 5, 7)
LOCK_CELLS = ((2, 6), (0, 3), (3, 4), (0, 4))
DOOR_CELLS = ((5, 6), (0, 1), (3, 0), (5, 2))
ROOM_HAS_KEY = (True, True, False, True)
NUM_ROOMS = len(ROOM_HEIGHTS)
# The authors place the agent at ns = 3 when it enters room 1 through its west wall.
ENTRY_NS_OVERRIDE = {1: 3}

# (d_ns, d_ew) of the four moves, indexed by action id.
MOVE_DELTAS = ((1, 0), (0, 1), (0, -1), (-1, 0))
# The two directions a move can slip to: perpendicular to the intended one.
SIDE_DIRECTIONS = ((EAST, WEST), (NORTH, SOUTH), (NORTH, SOUTH), (EAST, WEST))


@dataclass(frozen=True)
class LightWorldPreset:
    """The numbers in which the paper's text and the authors' C++ code differ."""

    name: str
    """Preset name, a key of `PRESETS`."""
    sensor_range: int
    """Distance at which a light's reading reaches 0 (20 in the paper, 10 in the code)."""
    sensor_divisor: float
    """A reading is max(sensor_range - d, 0) / sensor_divisor (20 in the paper, 1 in the code)."""
    move_success_prob: float
    """Probability that a move goes the intended way; each perpendicular side gets half the rest."""
    action_failure_prob: float
    """Probability that pickup or press does nothing even where it would act."""

    @property
    def sensor_max(self) -> float:
        """The reading at the light itself (d = 0)."""
        return self.sensor_range / self.sensor_divisor

    @property
    def side_prob(self) -> float:
        """Probability of slipping to one given perpendicular side."""
        return (1.0 - self.move_success_prob) / 2.0


PRESETS: dict[str, LightWorldPreset] = {
    "paper": LightWorldPreset(
        "paper", sensor_range=20, sensor_divisor=20.0, move_success_prob=0.8, action_failure_prob=0.0
    ),
    "texplore_code": LightWorldPreset(
        "texplore_code", sensor_range=10, sensor_divisor=1.0, move_success_prob=0.9, action_failure_prob=0.1
    ),
}


def get_preset(preset: str | LightWorldPreset) -> LightWorldPreset:
    """Look up a preset by name (or pass a `LightWorldPreset` through)."""
    if isinstance(preset, LightWorldPreset):
        return preset
    if preset not in PRESETS:
        raise ValueError(f"unknown Light World preset {preset!r}; allowed: {sorted(PRESETS)}")
    return PRESETS[preset]


class PressCategory(IntEnum):
    """Where a press action happens (paper Figure 5)."""

    LOCK_CORRECT = 0  # on the lock, key held, door closed: the press that opens the door
    LOCK_INCORRECT = 1  # on the lock otherwise
    KEY = 2  # on the key's cell, key not held
    DOOR = 3  # on the door's cell
    OTHER = 4


class RoomState(NamedTuple):
    """A state as integers, each an int64 (or bool) tensor of the same shape [...].

    key_ns / key_ew are 0 when the key is held or the room has none (it is irrelevant then), so
    that each state has one representation.
    """

    room: Tensor
    ns: Tensor
    ew: Tensor
    have_key: Tensor  # bool
    door_open: Tensor  # bool
    key_ns: Tensor
    key_ew: Tensor


# Bit widths of the packed int64 state code: room, ns, ew, have_key, door_open, key_ns, key_ew.
_CODE_BITS = (2, 3, 3, 1, 1, 3, 3)
_NUM_CODES = 1 << sum(_CODE_BITS)
_NO_OUTCOME = torch.iinfo(torch.int64).max  # sorts after every real code


def _pack(state: RoomState) -> Tensor:
    """RoomState -> int64 codes [...] (a dense integer in 0 .. 2**16 - 1)."""
    code = torch.zeros_like(state.room)
    for value, bits in zip(state, _CODE_BITS, strict=True):
        code = (code << bits) | value.long()
    return code


def _unpack(code: Tensor) -> RoomState:
    """int64 codes [...] -> RoomState."""
    values = []
    for bits in reversed(_CODE_BITS):
        values.append(code & ((1 << bits) - 1))
        code = code >> bits
    room, ns, ew, have_key, door_open, key_ns, key_ew = reversed(values)
    return RoomState(room, ns, ew, have_key.bool(), door_open.bool(), key_ns, key_ew)


class LightWorld:
    """Batched Light World dynamics on tensors of shape [..., 17] (no loop over the batch).

    Randomness comes only from the `torch.Generator` handed to each call.
    """

    num_features = NUM_FEATURES
    num_actions = NUM_ACTIONS
    feature_names = FEATURE_NAMES
    action_names = ACTION_NAMES
    episodic = False
    """its episodes never end (an episodic exact world also has `terminal_probability`)."""

    def __init__(self, preset: str | LightWorldPreset = "paper", device: str | torch.device = "cpu"):
        self.preset = get_preset(preset)
        self.device = torch.device(device)
        as_long = lambda values: torch.tensor(values, dtype=torch.int64, device=self.device)  # noqa: E731
        self._height = as_long(ROOM_HEIGHTS)
        self._width = as_long(ROOM_WIDTHS)
        self._lock_ns, self._lock_ew = as_long(LOCK_CELLS).unbind(1)
        self._door_ns, self._door_ew = as_long(DOOR_CELLS).unbind(1)
        self._has_key = torch.tensor(ROOM_HAS_KEY, device=self.device)
        self._door_exit_action = as_long([_door_exit_action(room) for room in range(NUM_ROOMS)])
        entry_cells = [_entry_cell(room) for room in range(NUM_ROOMS)]
        self._entry_ns, self._entry_ew = as_long(entry_cells).unbind(1)
        # Interior cells of each room, padded to the largest room: [R, I_max], and their count [R].
        interiors = [
            [(ns, ew) for ns in range(1, h - 1) for ew in range(1, w - 1)]
            for h, w in zip(ROOM_HEIGHTS, ROOM_WIDTHS, strict=True)
        ]
        self.max_interior = max(len(cells) for cells in interiors)
        padded = [cells + [cells[0]] * (self.max_interior - len(cells)) for cells in interiors]
        self._interior_ns, self._interior_ew = as_long(padded).unbind(2)
        self._interior_count = as_long([len(cells) for cells in interiors])
        self._move_deltas = as_long(MOVE_DELTAS)
        self._side_directions = as_long(SIDE_DIRECTIONS)

        sensor_max = self.preset.sensor_max
        low = torch.zeros(NUM_FEATURES, dtype=torch.float32)
        high = torch.full((NUM_FEATURES,), sensor_max, dtype=torch.float32)
        high[:5] = torch.tensor([max(ROOM_HEIGHTS) - 1, max(ROOM_WIDTHS) - 1, 1, 1, NUM_ROOMS - 1], dtype=torch.float32)
        self.feature_low = low.to(self.device)
        self.feature_high = round_to_grid(high).to(self.device)

        self._reachable_codes = self._enumerate_reachable_codes()
        # Dense lookup code -> index into reachable_states (-1 for unreachable codes).
        self._code_to_index = torch.full((_NUM_CODES,), -1, dtype=torch.int64, device=self.device)
        self._code_to_index[self._reachable_codes] = torch.arange(len(self._reachable_codes), device=self.device)
        self._reachable_states = self._encode(_unpack(self._reachable_codes))

    # ------------------------------------------------------------------ public API

    @property
    def num_reachable_states(self) -> int:
        """M, the number of reachable states."""
        return len(self._reachable_codes)

    def reachable_states(self) -> Tensor:
        """Every reachable state, [M, 17], sorted by internal code (cached; do not modify)."""
        return self._reachable_states

    def make_state(
        self,
        room: int,
        ns: int,
        ew: int,
        have_key: bool = False,
        door_open: bool = False,
        key: tuple[int, int] | None = None,
    ) -> Tensor:
        """One state [17] from its parts (key = (key_ns, key_ew), required while the key is not
        held in a room with a key); ValueError if that state is not reachable."""
        key_shown = ROOM_HAS_KEY[room] and not have_key if 0 <= room < NUM_ROOMS else False
        if key_shown and key is None:
            raise ValueError(f"room {room} without the key held needs key=(key_ns, key_ew)")
        key_ns, key_ew = key if key_shown else (0, 0)
        as_long = lambda value: torch.tensor(int(value), device=self.device)  # noqa: E731
        parts = (room, ns, ew, have_key, door_open, key_ns, key_ew)
        state = RoomState(*(as_long(part) for part in parts))
        state = state._replace(have_key=state.have_key.bool(), door_open=state.door_open.bool())
        fits_code = 0 <= room < NUM_ROOMS and all(0 <= int(part) < 8 for part in parts[1:])
        if not fits_code or int(self._code_to_index[_pack(state)]) < 0:
            raise ValueError(
                f"unreachable Light World state: room={room} ns={ns} ew={ew} "
                f"have_key={have_key} door_open={door_open} key={key}"
            )
        return self._encode(state)

    def initial_states(self, batch_size: int, generator: torch.Generator | None = None) -> Tensor:
        """[B, 17] start states: room 0, agent and key each uniform over the interior, no key, door closed."""
        if batch_size < 0:
            raise ValueError(f"batch_size must be >= 0, got {batch_size}")
        starts = self._start_states()
        drawn = torch.randint(0, len(starts.room), (batch_size,), generator=generator, device=self.device)
        return self._encode(RoomState(*(value[drawn] for value in starts)))

    def initial_state_indices(self) -> Tensor:
        """Indices into reachable_states of the start distribution's support, [30 * 30] (uniform)."""
        return self._code_to_index[_pack(self._start_states())]

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Sample next states. states [..., 17], actions int [...] -> (next_states [..., 17], rewards [...]).

        The reward is the task reward: 1.0 on a room transition, else 0.0.
        """
        self._check_actions(states, actions)
        state = self._decode_valid(states)
        actions = actions.to(self.device, torch.int64)
        preset = self.preset
        slip = torch.rand(actions.shape, generator=generator, device=self.device, dtype=torch.float64)
        key_draw = torch.rand(actions.shape, generator=generator, device=self.device, dtype=torch.float64)

        is_move = actions < PICKUP
        move_action = actions.clamp(max=SOUTH)
        sides = self._side_directions[move_action]  # [..., 2]
        direction = torch.where(
            slip < preset.move_success_prob,
            move_action,
            torch.where(slip < preset.move_success_prob + preset.side_prob, sides[..., 0], sides[..., 1]),
        )
        moved, left_room = self._move(state, direction)
        # A redrawn key: a uniform interior cell of the new room (ignored when the room has no key).
        key_cell = (key_draw * self._interior_count[moved.room]).long().clamp(max=self.max_interior - 1)
        moved = self._place_key(moved, left_room, key_cell)

        acted = self._interact(state, actions)
        interaction_failed = slip < preset.action_failure_prob
        acted = RoomState(*(torch.where(interaction_failed, old, new) for old, new in zip(state, acted, strict=True)))

        next_state = RoomState(*(torch.where(is_move, m, a) for m, a in zip(moved, acted, strict=True)))
        rewards = (is_move & left_room).to(torch.float32)
        return self._encode(next_state), rewards

    def transition_distribution(self, states: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The exact P(s' | s, a) of N valid state-actions.

        states [N, 17], actions int [N] -> (outcomes [N, K, 17], probs [N, K] float64, mask [N, K]).
        Each row lists every distinct next state once (a slip into a wall and a blocked move that
        both leave the agent in place are one outcome), sorted by internal code; padding has
        probability 0, mask False and a copy of the first outcome. K is the largest support size
        in the batch (up to 2 + 30, a room exit with its key re-draw).
        """
        if states.dim() != 2:
            raise ValueError(f"states must have shape [N, {NUM_FEATURES}], got {tuple(states.shape)}")
        self._check_actions(states, actions)
        state = self._decode_valid(states)
        codes, probs = self._outcome_codes(state, actions.to(self.device, torch.int64))
        codes, probs, mask = _merge_duplicates(codes, probs)
        outcomes = self._encode(_unpack(torch.where(mask, codes, codes[:, :1])))
        return outcomes, probs, mask

    def continue_from(self, next_states: Tensor) -> Tensor:
        """The states the next step starts from: next_states itself (Light World's episodes never end)."""
        return next_states

    def terminated(self, next_states: Tensor) -> None:
        """Which steps ended their episode: none ever (None), Light World's episodes never end."""
        return None

    def task_reward(self, states: Tensor, actions: Tensor, next_states: Tensor) -> Tensor:
        """[...] float32: 1 for a room transition (room_id changes), else 0. actions is unused."""
        if states.shape != next_states.shape:
            raise ValueError(f"states {tuple(states.shape)} and next_states {tuple(next_states.shape)} differ in shape")
        return (states[..., ROOM_ID_FEATURE] != next_states[..., ROOM_ID_FEATURE]).to(torch.float32)

    def is_valid(self, states: Tensor) -> Tensor:
        """bool [...]: the state is a reachable Light World state (bit-exact features)."""
        return self.state_index(states) >= 0

    def state_index(self, states: Tensor) -> Tensor:
        """int64 [...]: dense index into reachable_states, -1 for an invalid state."""
        self._check_last_dim(states)
        state, consistent = self._decode(states)
        index = self._code_to_index[_pack(state)]
        return torch.where(consistent, index, torch.full_like(index, -1))

    def sample_valid_states(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """[n, 17] states drawn uniformly (with replacement) from the reachable states."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        index = torch.randint(0, self.num_reachable_states, (n,), generator=generator, device=self.device)
        return self._reachable_states[index]

    def press_category(self, states: Tensor) -> Tensor:
        """int64 [...]: the `PressCategory` of pressing in each state."""
        state = self._decode_valid(states)
        on_lock = (state.ns == self._lock_ns[state.room]) & (state.ew == self._lock_ew[state.room])
        on_door = (state.ns == self._door_ns[state.room]) & (state.ew == self._door_ew[state.room])
        on_key = ~state.have_key & (state.ns == state.key_ns) & (state.ew == state.key_ew)
        category = torch.full_like(state.room, int(PressCategory.OTHER))
        category = torch.where(on_door, int(PressCategory.DOOR), category)
        category = torch.where(on_key, int(PressCategory.KEY), category)
        lock_correct = state.have_key & ~state.door_open
        lock_category = torch.where(lock_correct, int(PressCategory.LOCK_CORRECT), int(PressCategory.LOCK_INCORRECT))
        return torch.where(on_lock, lock_category, category)

    def render_ansi(self, state: Tensor) -> str:
        """Draw the agent's room, north at the top: '#' wall, 'A' agent, 'k' key, 'L' lock,
        'D' open door, 'd' closed door, '.' floor; then a line with the flags."""
        if state.shape != (NUM_FEATURES,):
            raise ValueError(f"render_ansi takes one state of shape [{NUM_FEATURES}], got {tuple(state.shape)}")
        decoded = [int(value) for value in self._decode_valid(state)]
        room, ns, ew, have_key, door_open, key_ns, key_ew = decoded
        height, width = ROOM_HEIGHTS[room], ROOM_WIDTHS[room]
        is_wall = lambda row, col: row in (0, height - 1) or col in (0, width - 1)  # noqa: E731
        grid = [["#" if is_wall(row, col) else "." for col in range(width)] for row in range(height)]
        grid[LOCK_CELLS[room][0]][LOCK_CELLS[room][1]] = "L"
        grid[DOOR_CELLS[room][0]][DOOR_CELLS[room][1]] = "D" if door_open else "d"
        if ROOM_HAS_KEY[room] and not have_key:
            grid[key_ns][key_ew] = "k"
        grid[ns][ew] = "A"
        rows = ["".join(row) for row in reversed(grid)]
        rows.append(f"room {room}  ns={ns} ew={ew}  have_key={have_key} door_open={door_open}")
        return "\n".join(rows) + "\n"

    # ------------------------------------------------------------------ validation

    def _check_last_dim(self, states: Tensor) -> None:
        if states.dim() == 0 or states.shape[-1] != NUM_FEATURES:
            raise ValueError(f"states must have last dimension {NUM_FEATURES}, got shape {tuple(states.shape)}")

    def _check_actions(self, states: Tensor, actions: Tensor) -> None:
        self._check_last_dim(states)
        if actions.dtype.is_floating_point or actions.dtype == torch.bool:
            raise ValueError(f"actions must be an integer tensor, got dtype {actions.dtype}")
        if actions.shape != states.shape[:-1]:
            raise ValueError(f"actions shape {tuple(actions.shape)} does not match states shape {tuple(states.shape)}")
        bad = (actions < 0) | (actions >= NUM_ACTIONS)
        if bool(bad.any()):
            raise ValueError(f"action {int(actions[bad][0])} is out of range 0..{NUM_ACTIONS - 1}")

    def _decode_valid(self, states: Tensor) -> RoomState:
        """Decode states [..., 17], raising ValueError on the first invalid one."""
        self._check_last_dim(states)
        state, consistent = self._decode(states)
        valid = consistent & (self._code_to_index[_pack(state)] >= 0)
        if not bool(valid.all()):
            position = tuple(int(i) for i in (~valid).nonzero()[0])
            values = [round(float(v), 6) for v in states[position]]
            raise ValueError(f"invalid Light World state at index {position}: {values}")
        return state

    # ------------------------------------------------------------------ features <-> integers

    def _decode(self, states: Tensor) -> tuple[RoomState, Tensor]:
        """Features [..., 17] -> (RoomState, consistent [...]).

        consistent is False where the features are not exactly the encoding of the decoded
        integers (non-integer position, out-of-range values, sensors that disagree, ...); the
        decoded integers are clamped into range so they can always be packed.
        """
        states = states.to(self.device)
        values = torch.nan_to_num(states.double(), nan=-1.0, posinf=-1.0, neginf=-1.0)
        as_int = lambda column, high: torch.round(column).clamp(0, high).long()  # noqa: E731
        room = as_int(values[..., ROOM_ID_FEATURE], NUM_ROOMS - 1)
        ns = as_int(values[..., 0], max(ROOM_HEIGHTS) - 1)
        ew = as_int(values[..., 1], max(ROOM_WIDTHS) - 1)
        have_key = values[..., 2] > 0.5
        door_open = values[..., 3] > 0.5
        # Key distance from its sensors: d = range - reading * divisor, on the side that reads > 0.
        preset = self.preset
        distance = lambda reading: torch.round(  # noqa: E731
            preset.sensor_range - reading * preset.sensor_divisor
        ).long()
        key_n, key_e, key_w, key_s = values[..., 5:9].unbind(-1)
        key_ns = torch.where(key_n > 0, ns + distance(key_n), ns - distance(key_s))
        key_ew = torch.where(key_e > 0, ew + distance(key_e), ew - distance(key_w))
        key_hidden = have_key | ~self._has_key[room]
        key_ns = torch.where(key_hidden, 0, key_ns.clamp(0, max(ROOM_HEIGHTS) - 1))
        key_ew = torch.where(key_hidden, 0, key_ew.clamp(0, max(ROOM_WIDTHS) - 1))
        state = RoomState(room, ns, ew, have_key, door_open, key_ns, key_ew)
        consistent = (self._encode(state) == states).all(dim=-1)
        return state, consistent

    def _encode(self, state: RoomState) -> Tensor:
        """RoomState [...] -> features float32 [..., 17] on the decimal grid."""
        room, ns, ew = state.room, state.ns, state.ew
        key_visible = ~state.have_key & self._has_key[room]
        lights = (
            (state.key_ns, state.key_ew, key_visible),
            (self._lock_ns[room], self._lock_ew[room], torch.ones_like(key_visible)),
            (self._door_ns[room], self._door_ew[room], state.door_open),
        )
        preset = self.preset
        reading = lambda d: (preset.sensor_range - d).clamp(min=0).double() / preset.sensor_divisor  # noqa: E731
        columns = [ns.double(), ew.double(), state.have_key.double(), state.door_open.double(), room.double()]
        for light_ns, light_ew, light_on in lights:
            facing = (  # (sensor faces the light, distance along that axis), in the order n, e, w, s
                (light_ns >= ns, light_ns - ns),
                (light_ew >= ew, light_ew - ew),
                (light_ew <= ew, ew - light_ew),
                (light_ns <= ns, ns - light_ns),
            )
            for faces, distance in facing:
                columns.append(torch.where(light_on & faces, reading(distance), 0.0))
        return round_to_grid(torch.stack(columns, dim=-1)).to(torch.float32)

    # ------------------------------------------------------------------ dynamics on integers

    def _move(self, state: RoomState, direction: Tensor) -> tuple[RoomState, Tensor]:
        """Deterministic move in `direction` (0..3, same shape as the state) -> (next, left_room).

        On leaving, the next state is on the new room's entry cell with key_ns = key_ew = 0; the
        caller places the key (`_place_key`).
        """
        room, ns, ew = state.room, state.ns, state.ew
        height, width = self._height[room], self._width[room]
        delta = self._move_deltas[direction]
        target_ns, target_ew = ns + delta[..., 0], ew + delta[..., 1]
        interior = lambda a, b: (a >= 1) & (a <= height - 2) & (b >= 1) & (b <= width - 2)  # noqa: E731
        target_is_lock = (target_ns == self._lock_ns[room]) & (target_ew == self._lock_ew[room])
        target_is_door = (target_ns == self._door_ns[room]) & (target_ew == self._door_ew[room])
        allowed = interior(target_ns, target_ew) | (interior(ns, ew) & (target_is_lock | target_is_door))
        on_door = (ns == self._door_ns[room]) & (ew == self._door_ew[room])
        left_room = on_door & state.door_open & (direction == self._door_exit_action[room])

        next_room = torch.where(left_room, (room + 1) % NUM_ROOMS, room)
        next_ns = torch.where(left_room, self._entry_ns[next_room], torch.where(allowed, target_ns, ns))
        next_ew = torch.where(left_room, self._entry_ew[next_room], torch.where(allowed, target_ew, ew))
        zero = torch.zeros_like(ns)
        moved = RoomState(
            room=next_room,
            ns=next_ns,
            ew=next_ew,
            have_key=torch.where(left_room, ~self._has_key[next_room], state.have_key),
            door_open=state.door_open & ~left_room,
            key_ns=torch.where(left_room, zero, state.key_ns),
            key_ew=torch.where(left_room, zero, state.key_ew),
        )
        return moved, left_room

    def _place_key(self, state: RoomState, left_room: Tensor, key_cell: Tensor) -> RoomState:
        """Put the key of a room just entered on interior cell number key_cell (rooms with a key)."""
        place = left_room & self._has_key[state.room]
        return state._replace(
            key_ns=torch.where(place, self._interior_ns[state.room, key_cell], state.key_ns),
            key_ew=torch.where(place, self._interior_ew[state.room, key_cell], state.key_ew),
        )

    def _interact(self, state: RoomState, actions: Tensor) -> RoomState:
        """Deterministic effect of pickup / press (other actions leave the state unchanged)."""
        on_key = ~state.have_key & (state.ns == state.key_ns) & (state.ew == state.key_ew) & self._has_key[state.room]
        picks_up = (actions == PICKUP) & on_key
        on_lock = (state.ns == self._lock_ns[state.room]) & (state.ew == self._lock_ew[state.room])
        opens = (actions == PRESS) & on_lock & state.have_key
        zero = torch.zeros_like(state.key_ns)
        return state._replace(
            have_key=state.have_key | picks_up,
            door_open=state.door_open | opens,
            key_ns=torch.where(picks_up, zero, state.key_ns),
            key_ew=torch.where(picks_up, zero, state.key_ew),
        )

    def _outcome_codes(self, state: RoomState, actions: Tensor) -> tuple[Tensor, Tensor]:
        """Every way a state-action can turn out, [N] -> (codes [N, 3 * I_max], probs [N, 3 * I_max]).

        Three branches (for a move: intended, side, side; for pickup / press: acts, fails, -),
        each expanded over the I_max possible key cells of a room exit. Impossible entries have
        probability 0 and code _NO_OUTCOME; duplicates are not merged yet.
        """
        preset = self.preset
        is_move = (actions < PICKUP).unsqueeze(1)  # [N, 1]
        move_action = actions.clamp(max=SOUTH)
        directions = torch.cat([move_action.unsqueeze(1), self._side_directions[move_action]], dim=1)  # [N, 3]
        branch_state = RoomState(*(value.unsqueeze(1).expand_as(directions) for value in state))
        moved, left_room = self._move(branch_state, directions)
        acted = self._interact(branch_state, actions.unsqueeze(1).expand_as(directions))
        fails = torch.arange(3, device=self.device) == 1  # branch 1 of pickup / press: no effect
        acted = RoomState(*(torch.where(fails, old, new) for old, new in zip(branch_state, acted, strict=True)))
        next_state = RoomState(*(torch.where(is_move, m, a) for m, a in zip(moved, acted, strict=True)))
        left_room = left_room & is_move

        as_probs = lambda values: torch.tensor(values, dtype=torch.float64, device=self.device)  # noqa: E731
        move_probs = as_probs([preset.move_success_prob, preset.side_prob, preset.side_prob])
        act_probs = as_probs([1 - preset.action_failure_prob, preset.action_failure_prob, 0.0])
        branch_probs = torch.where(is_move, move_probs, act_probs)  # [N, 3]

        # Expand each branch over key cells: [N, 3, I_max]; non-exits keep only cell 0.
        key_cell = torch.arange(self.max_interior, device=self.device)
        redraw = left_room & self._has_key[next_state.room]
        num_cells = torch.where(redraw, self._interior_count[next_state.room], 1)  # [N, 3]
        num_cells = num_cells.unsqueeze(2)
        cell_probs = torch.where(key_cell < num_cells, branch_probs.unsqueeze(2) / num_cells, 0.0)  # [N, 3, I_max]
        expanded = RoomState(*(value.unsqueeze(2).expand_as(cell_probs) for value in next_state))
        exits = left_room.unsqueeze(2).expand_as(cell_probs)
        expanded = self._place_key(expanded, exits, key_cell.expand_as(cell_probs))
        codes = torch.where(cell_probs > 0, _pack(expanded), _NO_OUTCOME)
        return codes.flatten(1), cell_probs.flatten(1)

    def _start_states(self) -> RoomState:
        """The support of the start distribution [30 * 30]: every (agent cell, key cell) of room 0."""
        count = int(self._interior_count[0])
        cells = torch.arange(count, device=self.device)
        agent_cell, key_cell = torch.cartesian_prod(cells, cells).unbind(1)
        zeros = torch.zeros_like(agent_cell)
        return RoomState(
            room=zeros,
            ns=self._interior_ns[0, agent_cell],
            ew=self._interior_ew[0, agent_cell],
            have_key=zeros.bool(),
            door_open=zeros.bool(),
            key_ns=self._interior_ns[0, key_cell],
            key_ew=self._interior_ew[0, key_cell],
        )

    def _enumerate_reachable_codes(self) -> Tensor:
        """Breadth-first closure of the start distribution under all actions, sorted int64 codes [M]."""
        known = torch.zeros(0, dtype=torch.int64, device=self.device)
        frontier = _pack(self._start_states()).unique()
        while len(frontier) > 0:  # one iteration per BFS depth
            known = torch.cat([known, frontier]).unique()
            frontier_states = _unpack(frontier.repeat_interleave(NUM_ACTIONS))
            actions = torch.arange(NUM_ACTIONS, device=self.device).repeat(len(frontier))
            codes, _ = self._outcome_codes(frontier_states, actions)
            codes = codes[codes != _NO_OUTCOME].unique()
            frontier = codes[~torch.isin(codes, known)]
        return known


def _merge_duplicates(codes: Tensor, probs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sum the probabilities of equal codes per row and compact: [N, R] -> [N, K] (codes, probs, mask)."""
    sorted_codes, order = codes.sort(dim=1)
    sorted_probs = probs.gather(1, order)
    starts_group = torch.ones_like(sorted_codes, dtype=torch.bool)
    starts_group[:, 1:] = sorted_codes[:, 1:] != sorted_codes[:, :-1]
    group = starts_group.long().cumsum(dim=1) - 1
    merged_probs = torch.zeros_like(sorted_probs).scatter_add_(1, group, sorted_probs)
    merged_codes = torch.full_like(sorted_codes, _NO_OUTCOME).scatter_(1, group, sorted_codes)
    mask = merged_codes != _NO_OUTCOME
    width = max(int(mask.sum(dim=1).max()), 1) if len(codes) else 1
    return merged_codes[:, :width], torch.where(mask, merged_probs, 0.0)[:, :width], mask[:, :width]


def _door_exit_action(room: int) -> int:
    """The move that leaves `room` through its door: outward through the door's wall."""
    door_ns, door_ew = DOOR_CELLS[room]
    if door_ns == ROOM_HEIGHTS[room] - 1:
        return NORTH
    if door_ns == 0:
        return SOUTH
    if door_ew == ROOM_WIDTHS[room] - 1:
        return EAST
    return WEST


def _entry_cell(room: int) -> tuple[int, int]:
    """Where the agent stands on entering `room` from the previous room's door (authors' rule)."""
    previous = (room - 1) % NUM_ROOMS
    door_ns, door_ew = DOOR_CELLS[previous]
    exit_action = _door_exit_action(previous)
    if exit_action == NORTH:
        return 0, door_ew
    if exit_action == SOUTH:
        return ROOM_HEIGHTS[room] - 1, door_ew
    if exit_action == EAST:
        return ENTRY_NS_OVERRIDE.get(room, door_ns), 0
    return door_ns, ROOM_WIDTHS[room] - 1


class LightWorldEnv(gymnasium.Env):
    """Light World as a single gymnasium environment (the batched dynamics are `LightWorld`).

    Never terminates; use ``max_episode_steps`` to truncate. ``info["press_category"]`` is the
    `PressCategory` of the state a press action was taken in.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, preset: str | LightWorldPreset = "paper", render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: {self.metadata['render_modes']}")
        self.world = LightWorld(preset)
        self.render_mode = render_mode
        self.observation_space = gymnasium.spaces.Box(
            low=self.world.feature_low.numpy(),
            high=self.world.feature_high.numpy(),
            shape=(NUM_FEATURES,),
            dtype=np.float32,
        )
        self.action_space = gymnasium.spaces.Discrete(NUM_ACTIONS)
        self._state: Tensor | None = None
        self._generator = torch.Generator()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # The torch stream is seeded from np_random, so one seed fixes the whole trajectory.
        self._generator = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**63 - 1)))
        self._state = self.world.initial_states(1, self._generator)[0]
        return self._state.numpy().copy(), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        action = int(action)
        info = {}
        if action == PRESS:
            info["press_category"] = PressCategory(int(self.world.press_category(self._state)))
        next_states, rewards = self.world.step(
            self._state.unsqueeze(0), torch.tensor([action]), self._generator
        )
        self._state = next_states[0]
        return self._state.numpy().copy(), float(rewards[0]), False, False, info

    def render(self):
        if self.render_mode == "ansi" and self._state is not None:
            return self.world.render_ansi(self._state)
        return None
