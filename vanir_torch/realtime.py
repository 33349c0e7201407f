"""RTMBA, the real-time model-based architecture (Hester, Quinlan & Stone 2012) TEXPLORE-VANIR runs in.

Three threads share one TEXPLORE-VANIR agent:

* the **actor** (the calling thread) acts at a fixed rate `hz`: at every tick it takes the
  planner's greedy action at the current state — whatever the planner has found so far — steps
  the environment and hands the experience to the model thread; it never waits for planning or
  learning;
* the **planner** thread runs UCT waves from the current state on the latest model, without pause;
* the **model** thread adds each experience to the model as it arrives and refits.

The planner and the model thread take turns on one lock (a refit must not change the model under
a rollout). The actor reads the planner's values without the lock: a read that races a wave sees
the values from before or after that update, which is what acting "with the best action found so
far" means. Lockstep mode (`experiment.py`) is the deterministic default for experiments; this
mode is for running the agent against a clock, as on a robot.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.agents.texplore_vanir import TexploreVanirAgent
from vanir_torch.state_table import state_codes


@dataclass
class RealTimeResult:
    """What a real-time run did: tensors over its steps T."""

    states: Tensor  # [T + 1, B, F] the states acted from (after an episode ended: its reset), then the last
    actions: Tensor  # [T, B]
    action_times: Tensor  # [T] float64 seconds since the start at which each action was taken
    planner_waves: int  # UCT waves the planner thread completed
    experiences_learned: int  # experiences the model thread added (all T once the run returns)

    @property
    def mean_action_interval(self) -> float:
        return float(self.action_times.diff().mean()) if self.action_times.numel() > 1 else float("nan")


class RealTimeRunner:
    """Run a TEXPLORE-VANIR agent on a batched world at `hz` actions per second."""

    def __init__(self, agent: TexploreVanirAgent, world, hz: float = 10.0, seed: int = 0) -> None:
        if not hz > 0:
            raise ValueError(f"hz must be > 0, got {hz}")
        self.agent, self.world, self.hz, self.seed = agent, world, hz, seed

    def run(self, steps: int, states: Tensor | None = None) -> RealTimeResult:
        """Act for `steps` ticks from `states` [B, F] (default: the world's start states)."""
        agent, period = self.agent, 1.0 / self.hz
        env_generator = torch.Generator(device=agent.device).manual_seed(self.seed)
        plan_generator = torch.Generator(device=agent.device).manual_seed(self.seed + 1)
        if states is None:
            states = self.world.initial_states(agent.num_trials, env_generator)
        lock, stop = threading.Lock(), threading.Event()
        experiences: queue.Queue = queue.Queue()
        shared = {"states": states, "waves": 0, "learned": 0}
        errors: list[BaseException] = []

        def guarded(loop):
            def body():
                try:
                    loop()
                except BaseException as error:  # surfaced in the actor after join
                    errors.append(error)
                    stop.set()
            return body

        @guarded
        def plan_forever():
            while not stop.is_set():
                with lock:
                    agent.plan(shared["states"], plan_generator)
                shared["waves"] += 1

        @guarded
        def learn_forever():
            while not (stop.is_set() and experiences.empty()):
                try:
                    experience = experiences.get(timeout=0.01)
                except queue.Empty:
                    continue
                with lock:
                    agent.observe(*experience)
                shared["learned"] += 1

        threads = [
            threading.Thread(target=plan_forever, daemon=True),
            threading.Thread(target=learn_forever, daemon=True),
        ]
        for thread in threads:
            thread.start()
        trajectory, actions_taken, times = [states], [], []
        start = time.perf_counter()
        try:
            for step in range(steps):
                # Sleep to the tick, not for a period: lateness does not accumulate.
                delay = start + step * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                times.append(time.perf_counter() - start)
                actions = self._best_so_far(states, env_generator)
                next_states, rewards = self.world.step(states, actions, env_generator)
                experiences.put((states, actions, next_states, rewards, self.world.terminated(next_states)))
                states = shared["states"] = self.world.continue_from(next_states)
                trajectory.append(states)
                actions_taken.append(actions)
                if errors:
                    break
        finally:
            stop.set()
            for thread in threads:
                thread.join()
        if errors:
            raise errors[0]
        return RealTimeResult(
            torch.stack(trajectory), torch.stack(actions_taken), torch.tensor(times, dtype=torch.float64),
            shared["waves"], shared["learned"],
        )

    def _best_so_far(self, states: Tensor, generator: torch.Generator) -> Tensor:
        """The planner's greedy action; a random one where it has not reached the state yet."""
        planner = self.agent.planner
        known = planner.table.lookup(state_codes(states)[:, None])[:, 0] >= 0
        random_actions = torch.randint(planner.num_actions, known.shape, generator=generator, device=known.device)
        return torch.where(known, planner.greedy_actions(states), random_actions)
