"""P(the episode ends | s, a): the terminal model of an episodic env (the authors' FactoredModel
has one for episodic tasks; the paper's Light World never ends).

One hard forest per trial, on the feature forests' (state, one-hot action) inputs, over two
classes: 0 the episode goes on, 1 it terminated. A time-limit truncation is not a termination:
it is learned as going on. Each tree gets each experience as a feature's trees do (with
probability w, else one random tree: `FactoredForestModel` draws the bag) and is regrown under
the model's refit policy: on surprise (it got the experience and gave its outcome a probability
below the surprise threshold), or whenever it got one ("always"); an empty tree is regrown with
its forest, as the feature forests' are.

Until some trial has seen a termination, every tree would predict "goes on" with probability 1:
nothing is fitted, and `probability` is None, so an env that never ends (Light World) pays
nothing and plans as before.
"""

from __future__ import annotations

import torch
from torch import Tensor

from vanir_torch.model.hard import HardForest, HardForestConfig

TERMINATED = 1
"""The class of a transition that ended its episode (0: it goes on)."""


class TerminalModel:
    """B forests of P(terminated | s, a) (see the module docstring)."""

    def __init__(self, forest_config: HardForestConfig, num_trees: int, surprise_threshold: float | None,
                 num_trials: int, capacity: int, seeds: Tensor, device: torch.device) -> None:
        """surprise_threshold: regrow a tree that got an experience whose outcome it gave less
        (None: regrow every tree that got one); seeds [B] int64: each trial's forest's own stream."""
        self.forest = HardForest(forest_config, num_trees=num_trees, device=device)
        self.surprise_threshold = surprise_threshold
        self.seeds = seeds
        self.device = device
        self._targets = torch.zeros(num_trials, capacity, dtype=torch.int64, device=device)
        self._tree_mask = torch.zeros(num_trials, num_trees, capacity, dtype=torch.bool, device=device)
        self._stale = torch.zeros(num_trials, num_trees, dtype=torch.bool, device=device)
        self._class_mask = torch.ones(num_trials, 2, dtype=torch.bool, device=device)
        self.seen_termination = False
        """whether any trial has seen an episode terminate (until then nothing is fitted)."""
        self._fitted = False

    def add(self, index: int, inputs: Tensor, terminated: Tensor, bag: Tensor) -> None:
        """Record experience `index` of each trial: inputs [B, D] (state, one-hot action),
        terminated [B] bool, bag [B, m] (the trees that get it)."""
        self._targets[:, index] = terminated.long()
        self._tree_mask[:, :, index] = bag
        self.seen_termination = self.seen_termination or bool(terminated.any())  # one host sync per step
        if not self.seen_termination:
            return
        if not self._fitted or self.surprise_threshold is None:
            self._stale |= bag
            return
        probs = self.forest.predict(inputs.unsqueeze(1))[:, :, 0]  # [B, m, 2]
        outcome_prob = probs.gather(2, terminated.long().view(-1, 1, 1).expand(-1, probs.shape[1], 1))[..., 0]
        self._stale |= bag & (outcome_prob < self.surprise_threshold)

    def fit(self, inputs: Tensor, count: int) -> Tensor:
        """Regrow the stale trees on the first `count` experiences, inputs [B, count, D]; returns
        changed [B] bool (all, at the first fit)."""
        stale = self._stale.any(dim=1)
        if not bool(stale.any()):
            return stale
        tree_mask = self._tree_mask[:, :, :count]
        # An empty tree predicts its forest's class distribution, which a new experience changes.
        regrow = (self._stale | ~tree_mask.any(dim=2)) if self._fitted else None
        self.forest.fit(inputs, self._targets[:, :count], tree_mask, self._class_mask, self.seeds,
                        refit=stale if self._fitted else None, regrow=regrow, appended=self._fitted)
        changed = stale if self._fitted else torch.ones_like(stale)
        self._fitted = True
        self._stale.zero_()
        return changed

    def probability(self, inputs: Tensor) -> Tensor | None:
        """P(terminated) [B, S] of queries inputs [B, S, D]; None before any trial saw a termination."""
        if not self._fitted:
            return None
        return self.forest.predict_mean(inputs)[..., TERMINATED]

    def state_dict(self, count: int) -> dict[str, Tensor]:
        state = {"targets": self._targets[:, :count].clone(), "tree_mask": self._tree_mask[:, :, :count].clone(),
                 "stale": self._stale.clone(), "seen_termination": torch.tensor(self.seen_termination),
                 "fitted": torch.tensor(self._fitted)}
        if self._fitted:
            state.update({f"forest.{name}": tensor for name, tensor in self.forest.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, Tensor], count: int) -> None:
        self._targets.zero_()
        self._tree_mask.zero_()
        self._targets[:, :count] = state["targets"].to(self.device)
        self._tree_mask[:, :, :count] = state["tree_mask"].to(self.device)
        self._stale = state["stale"].to(self.device).clone()
        self.seen_termination = bool(state["seen_termination"])
        self._fitted = bool(state["fitted"])
        forest_state = {name[len("forest."):]: t for name, t in state.items() if name.startswith("forest.")}
        if self._fitted:
            self.forest.load_state_dict(forest_state)
