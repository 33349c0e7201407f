"""What an agent expects and knows, cell by cell of Light World's rooms: the maps of the recording.

At a step of the exploration, for every cell the agent can stand on (room, ns, ew):
- **curiosity**: the intrinsic reward v * D + n * delta its planner gives the best action, averaged
  over reachable states at that cell (key positions, with and without the key, door open or
  closed);
- **model error**: the TV distance of its model's predicted next state from the true one
  (`AccuracyProbe`'s joint error), averaged over those states and the six actions.

Each cell is represented by up to `states_per_cell` of its reachable states, spread evenly over
them in `reachable_states` order (Light World: 92 cells, 609 of the 1,807 reachable states,
3,654 state-actions). A map
costs about as much as planning a few steps; `ExperimentConfig.cell_map_interval` sets how often
the exploration draws one.
"""

from __future__ import annotations

import torch
from torch import Tensor

from envs.lightworld import FEATURE_NAMES
from vanir_torch.agents.base import Agent
from vanir_torch.evaluation import AccuracyProbe

NS, EW, ROOM_ID = (FEATURE_NAMES.index(name) for name in ("ns", "ew", "room_id"))


def share_of_largest(curiosity: Tensor) -> Tensor:
    """Curiosity maps [E, B, C] as a share of each map's largest value (0 where a map is all 0):
    where an agent is most curious at that step, as the recording and the plots show it."""
    largest = curiosity.amax(dim=-1, keepdim=True)
    return torch.where(largest > 0, curiosity / largest.clamp_min(torch.finfo(curiosity.dtype).tiny), 0.0)


class CellMaps:
    """The cells of a Light World and the state-actions that stand on each (see the module)."""

    def __init__(self, world, states_per_cell: int = 8, chunk_size: int = 12000) -> None:
        """chunk_size: the state-actions asked of a model at a time."""
        if states_per_cell < 1:
            raise ValueError(f"states_per_cell must be >= 1, got {states_per_cell}")
        reachable = world.reachable_states()  # [R, F]
        cells = torch.stack([reachable[:, ROOM_ID], reachable[:, NS], reachable[:, EW]], dim=1).round().long()
        self.cells, cell_of = torch.unique(cells, dim=0, return_inverse=True)  # [C, 3], [R]
        # The rank of each state among its cell's, and a state kept where rank * K / n steps up: K
        # ranks spread evenly over the cell's n states (all of them where n <= K).
        order = torch.sort(cell_of, stable=True).indices
        count = torch.bincount(cell_of, minlength=len(self.cells))
        first = torch.cumsum(count, 0) - count
        rank = torch.empty_like(cell_of)
        rank[order] = torch.arange(len(cell_of), device=cell_of.device) - first[cell_of[order]]
        n = count[cell_of]
        kept = (rank * states_per_cell // n) != ((rank - 1) * states_per_cell // n)  # rank 0 always
        states, self.cell_of_state = reachable[kept], cell_of[kept]  # [M, F], [M]
        num_states, num_actions = states.shape[0], world.num_actions
        self.num_actions = num_actions
        self.chunk_size = chunk_size
        self.states = states
        # State-actions state-major: row m * A + a is (state m, action a).
        self.probe = AccuracyProbe.at(world, states.repeat_interleave(num_actions, dim=0),
                                      torch.arange(num_actions, device=states.device).repeat(num_states),
                                      chunk_size=chunk_size)
        self._states_per_cell = torch.bincount(self.cell_of_state, minlength=len(self.cells)).double()

    @property
    def num_cells(self) -> int:
        return self.cells.shape[0]

    def _cell_mean(self, per_state: Tensor) -> Tensor:
        """[B, M] values of the states -> [B, C] their mean over each cell's states."""
        total = torch.zeros(per_state.shape[0], self.num_cells, dtype=torch.float64, device=per_state.device)
        total.index_add_(1, self.cell_of_state, per_state.double())
        return (total / self._states_per_cell).float()

    def curiosity(self, agent: Agent, num_trials: int) -> Tensor | None:
        """[B, C] the best action's intrinsic reward, mean over each cell's states (None for an
        agent without intrinsic rewards)."""
        num_states, num_actions = self.states.shape[0], self.num_actions
        pairs = self.probe.states, self.probe.actions
        step = max(self.chunk_size // num_actions, 1) * num_actions  # whole states per chunk
        best = []
        for start in range(0, num_states * num_actions, step):
            stop = min(start + step, num_states * num_actions)
            states = pairs[0][start:stop].expand(num_trials, -1, -1)
            reward = agent.intrinsic_reward(states, pairs[1][start:stop].expand(num_trials, -1))
            if reward is None:
                return None
            best.append(reward.view(num_trials, -1, num_actions).amax(dim=2))
        return self._cell_mean(torch.cat(best, dim=1))

    def model_error(self, agent: Agent) -> Tensor | None:
        """[B, C] the model's joint TV error, mean over each cell's state-actions (None for an
        agent without a model)."""
        if agent.model is None:
            return None
        joint, _ = self.probe.errors(agent.model)  # [B, M * A]
        return self._cell_mean(joint.view(joint.shape[0], -1, self.num_actions).mean(dim=2))
