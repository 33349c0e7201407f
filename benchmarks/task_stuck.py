"""Where a task agent planning on a learned model gets stuck: the state-action each trial repeats.

    python benchmarks/task_stuck.py runs/figure4_frozen/vanir_v1_n3               # frozen
    python benchmarks/task_stuck.py runs/figure4_frozen/vanir_v1_n3 --learning    # learning as it goes

Figure 4's task (a reward of 1 per room change, from the start distribution) is planned on a
saved model as `--task-from` plans it (the same seeds), at the task budget of
`train/figure4_learning.toml` (64 rollouts of depth 40). A trial is *stuck* when one
state-action takes at least half of its last `--window` steps. The table sorts the stuck trials by
where that state-action lies and gives, at it, what the world does (the probability that nothing
changes) and what the model at the end of the task predicts: P(room change), P(door opens) and
P(key taken), means over the trials of the row. Trials are run in one batch; prints one table.
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
from torch import Tensor

from envs.lightworld import DOOR_CELLS, LOCK_CELLS, PICKUP, PRESS, LightWorld, PressCategory
from vanir_torch.agents.texplore_vanir import planning_agent
from vanir_torch.checkpoint import batch_number, checkpoint_files, load_model
from vanir_torch.environment import EnvSpec
from vanir_torch.experiment import run_phase
from vanir_torch.files import checksum_problem
from vanir_torch.planner import PlannerConfig

HAVE_KEY, DOOR_OPEN, ROOM = 2, 3, 4


def place_of(state: Tensor, action: int) -> str:
    """Where a state-action (state [F]) lies, as a row of the table."""
    room, cell = int(state[ROOM]), (int(state[0]), int(state[1]))
    on_lock, on_door = cell == LOCK_CELLS[room], cell == DOOR_CELLS[room]
    have_key, door_open = bool(state[HAVE_KEY]), bool(state[DOOR_OPEN])
    if action == PRESS:
        if on_lock:
            return "press on the lock, door open" if door_open else (
                "press on the lock with the key" if have_key else "press on the lock without the key")
        return "press on the door's cell" if on_door else "press elsewhere"
    if action == PICKUP:
        return "pickup"
    if on_lock:
        return "a move on the lock's cell, door " + ("open" if door_open else "closed")
    return "a move on the door's cell, door closed" if on_door and not door_open else "any other move"


def rise_probability(mean: Tensor, values: Tensor, feature: int) -> Tensor:
    """P(feature's change > 0) of mean predictions [..., F, K] with change values broadcastable to them."""
    return (mean[..., feature, :] * (values[..., feature, :] > 0)).sum(dim=-1)


def lock_presses_without_key(world: LightWorld, model) -> None:
    """Print how often the model's experiences press the lock without the key (door closed), and
    in how many trials the model says such a press opens the door (P > 0.2 in any of the lock's
    states without the key: one per place of the key)."""
    inputs = model.inputs()  # [B, N, D]: the state, then the one-hot action
    features = model.num_features  # a dependent model's inputs then hold the changes: not read here
    states = inputs[..., :features]
    actions = inputs[..., features:features + model.num_actions].argmax(dim=-1)
    without_key = (states[..., HAVE_KEY] == 0) & (states[..., DOOR_OPEN] == 0)
    on_lock = world.press_category(states) == int(PressCategory.LOCK_INCORRECT)
    presses = ((actions == PRESS) & without_key & on_lock).sum(dim=1)  # [B]
    reachable = world.reachable_states()
    lock_states = reachable[(world.press_category(reachable) == int(PressCategory.LOCK_INCORRECT))
                            & (reachable[:, HAVE_KEY] == 0) & (reachable[:, DOOR_OPEN] == 0)]  # [L, F]
    with torch.inference_mode():
        prediction = model.predict_mean(lock_states.expand(model.num_trials, -1, -1),
                                        torch.full((model.num_trials, lock_states.shape[0]), PRESS))
        mean, values = prediction.mean(), prediction.change_values  # [B, L, F, K], [B, F, K]
        opens = rise_probability(mean, values[:, None], DOOR_OPEN)  # [B, L]
    print(f"lock presses without the key in the model's experiences: {float(presses.float().mean()):.1f} per "
          f"trial ({int(presses.min())}-{int(presses.max())}; none in {int((presses == 0).sum())} of "
          f"{model.num_trials} trials); models that open the door at such a press (P > 0.2 at one of the "
          f"lock's {lock_states.shape[0]} states without the key): {int((opens > 0.2).any(dim=1).sum())}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", help="an agent's results folder (with model.pt) or a checkpoint")
    parser.add_argument("--learning", action="store_true", help="the model learns during the task")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--window", type=int, default=200, help="the last steps a stuck trial repeats one pair in")
    parser.add_argument("--rollouts", type=int, default=64)
    parser.add_argument("--depth", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not 0 < args.window <= args.steps:
        parser.error(f"--window must be in [1, --steps], got {args.window}")
    files = checkpoint_files(args.folder)
    if len(files) != 1 or batch_number(files[0]) is not None:
        parser.error(f"{args.folder} holds a run in trial batches: this script plans on one model.pt")
    problem = checksum_problem(files[0], required=False)
    if problem is not None:
        parser.error(problem)
    torch.set_num_threads(1)
    world = LightWorld("paper")
    spec = EnvSpec.of(world)
    model, seen = load_model(files[0], spec=spec)
    lock_presses_without_key(world, model)
    planner = PlannerConfig(num_simulations=args.rollouts, parallel_rollouts=args.rollouts, max_depth=args.depth)
    generator = torch.Generator().manual_seed(args.seed)  # as --task-from: the task's seed
    states = world.initial_states(model.num_trials, generator)
    agent = planning_agent(model, spec, planner, "cpu", seen).task_agent(world.task_reward, args.learning, planner)
    trajectory: list[tuple[Tensor, Tensor]] = []
    rewards = run_phase(agent, world, states, args.steps, generator, "task",
                        on_step=lambda step, s, a, ns: trajectory.append((s.clone(), a.clone())))
    visited = torch.stack([s for s, _ in trajectory[-args.window:]])  # [W, B, F]
    taken = torch.stack([a for _, a in trajectory[-args.window:]])  # [W, B]
    totals = rewards.sum(dim=0)

    # Each trial's most repeated state-action in the window.
    stuck_state, stuck_action, repeats = [], [], []
    for trial in range(model.num_trials):  # a report over a few dozen trials, not a hot path
        pairs = Counter((tuple(visited[t, trial].tolist()), int(taken[t, trial])) for t in range(args.window))
        (state, action), count = pairs.most_common(1)[0]
        stuck_state.append(state)
        stuck_action.append(action)
        repeats.append(count)
    pair_states = torch.tensor(stuck_state)  # [B, F]
    pair_actions = torch.tensor(stuck_action)  # [B]
    outcomes, probs, mask = world.transition_distribution(pair_states, pair_actions)
    unchanged = ((outcomes == pair_states[:, None]).all(dim=2) & mask) * probs
    with torch.inference_mode():
        prediction = model.predict_mean(pair_states[:, None], pair_actions[:, None])
        mean, values = prediction.mean()[:, 0], prediction.change_values  # [B, F, K], [B, F, K]
        room_change = 1.0 - (mean[:, ROOM] * (values[:, ROOM] == 0)).sum(dim=1)
        door_opens, key_taken = rise_probability(mean, values, DOOR_OPEN), rise_probability(mean, values, HAVE_KEY)

    rows: dict[str, list[int]] = {}
    for trial in range(model.num_trials):
        is_stuck = repeats[trial] >= args.window / 2
        name = place_of(pair_states[trial], stuck_action[trial]) if is_stuck else "not stuck"
        rows.setdefault(name, []).append(trial)
    kind = "learning" if args.learning else "frozen"
    print(f"{args.folder}: task {kind}, {args.steps} steps at {args.rollouts} x {args.depth}, "
          f"{model.num_trials} trials, task reward {float(totals.mean()):.2f}; stuck: one state-action in at "
          f"least half of the last {args.window} steps")
    print(f"{'where the trial is stuck':<40} {'trials':>6} {'task reward':>11} {'world: nothing':>14} "
          f"{'model: P(room change)':>21} {'P(door opens)':>13} {'P(key taken)':>12}")
    for name in sorted(rows, key=lambda key: (key == "not stuck", -len(rows[key]))):
        trials = torch.tensor(rows[name])
        cells = [float(totals[trials].mean()), float(unchanged[trials].sum(dim=1).mean()),
                 float(room_change[trials].mean()), float(door_opens[trials].mean()), float(key_taken[trials].mean())]
        at_pair = "" if name == "not stuck" else (
            f" {cells[1]:>14.2f} {cells[2]:>21.2f} {cells[3]:>13.2f} {cells[4]:>12.2f}")
        print(f"{name:<40} {len(trials):>6} {cells[0]:>11.2f}{at_pair}")


if __name__ == "__main__":
    main()
