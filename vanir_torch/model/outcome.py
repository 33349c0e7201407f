"""A transition's outcomes besides its next state, each learned by its own forests: whether the
episode terminated, and the reward. The authors' FactoredModel has both (a terminal model for
episodic tasks, a reward model); the paper's Light World needs neither (it never ends, and its
task reward is known).

An `OutcomeModel` is one hard forest per trial on the feature forests' (state, one-hot action)
inputs, over the outcome's values seen so far (a `ChangeVocabulary` of one target; class 0 is
0.0, so a model that saw nothing predicts 0 with certainty). Each tree gets each experience as
a feature's trees do (with probability w, else one random tree: `FactoredForestModel` draws
the bag) and is regrown under the model's refit policy: on surprise (it got the experience and
gave its outcome a probability below the surprise threshold), or whenever it got one
("always"); an empty tree is regrown with its forest, as the feature forests' are.

Until some trial has seen a value other than 0 (a termination, a reward), nothing is fitted and
`expected` is None, so a run that never sees one (Light World) pays nothing and plans as before.
The terminal model's values are 0 (goes on) and 1 (terminated, never a time limit's
truncation): its expected value is P(terminated | s, a).
"""

from __future__ import annotations

import torch
from torch import Tensor

from vanir_torch.model.hard import HardForest, HardForestConfig
from vanir_torch.model.vocabulary import ChangeVocabulary


class OutcomeModel:
    """B forests of one outcome's distribution given (s, a) (see the module docstring)."""

    def __init__(self, forest_config: HardForestConfig, num_trees: int, surprise_threshold: float | None,
                 num_trials: int, capacity: int, seeds: Tensor, device: torch.device) -> None:
        """surprise_threshold: regrow a tree that got an experience whose outcome it gave less
        (None: regrow every tree that got one); seeds [B] int64: each trial's forest's own stream."""
        self.forest = HardForest(forest_config, num_trees=num_trees, device=device)
        self.surprise_threshold = surprise_threshold
        self.seeds = seeds
        self.device = device
        self.vocabulary = ChangeVocabulary(num_trials, 1, 2, device)
        self._targets = torch.zeros(num_trials, capacity, dtype=torch.int64, device=device)
        self._tree_mask = torch.zeros(num_trials, num_trees, capacity, dtype=torch.bool, device=device)
        self._stale = torch.zeros(num_trials, num_trees, dtype=torch.bool, device=device)
        self.seen_any = False
        """whether any trial has seen a value other than 0 (until then nothing is fitted)."""
        self._fitted = False

    def add(self, index: int, inputs: Tensor, values: Tensor, bag: Tensor) -> None:
        """Record experience `index` of each trial: inputs [B, D] (state, one-hot action), the
        outcome's values [B] (on the grid), bag [B, m] (the trees that get it)."""
        class_ids = self.vocabulary.encode(values.float().view(-1, 1))[:, 0]
        self._targets[:, index] = class_ids
        self._tree_mask[:, :, index] = bag
        self.seen_any = self.seen_any or bool((class_ids != 0).any())  # one host sync per step
        if not self.seen_any:
            return
        if not self._fitted or self.surprise_threshold is None:
            self._stale |= bag
            return
        probs = self.forest.predict(inputs.unsqueeze(1))[:, :, 0]  # [B, m, K_fit]
        known = class_ids < probs.shape[-1]  # a value new since the fit has probability 0
        index_of = class_ids.clamp_max(probs.shape[-1] - 1).view(-1, 1, 1).expand(-1, probs.shape[1], 1)
        outcome_prob = torch.where(known[:, None], probs.gather(2, index_of)[..., 0], torch.zeros_like(probs[..., 0]))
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
        self.forest.fit(inputs, self._targets[:, :count], tree_mask, self.vocabulary.class_mask()[:, 0], self.seeds,
                        refit=stale if self._fitted else None, regrow=regrow, appended=self._fitted)
        changed = stale if self._fitted else torch.ones_like(stale)
        self._fitted = True
        self._stale.zero_()
        return changed

    def expected(self, inputs: Tensor) -> Tensor | None:
        """The expected outcome [B, S] of queries inputs [B, S, D]; None before any trial saw a
        value other than 0."""
        if not self._fitted:
            return None
        probs = self.forest.predict_mean(inputs)  # [B, S, K_fit]
        values = self.vocabulary.change_values()[:, 0, : probs.shape[-1]]  # [B, K_fit]
        return (probs * values[:, None, :]).sum(dim=-1)

    def state_dict(self, count: int) -> dict[str, Tensor]:
        state = {"targets": self._targets[:, :count].clone(), "tree_mask": self._tree_mask[:, :, :count].clone(),
                 "stale": self._stale.clone(), "seen_any": torch.tensor(self.seen_any),
                 "fitted": torch.tensor(self._fitted), **self.vocabulary.state_dict()}
        if self._fitted:
            state.update({f"forest.{name}": tensor for name, tensor in self.forest.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, Tensor], count: int) -> None:
        self._targets.zero_()
        self._tree_mask.zero_()
        self._targets[:, :count] = state["targets"].to(self.device)
        self._tree_mask[:, :, :count] = state["tree_mask"].to(self.device)
        self._stale = state["stale"].to(self.device).clone()
        self.seen_any = bool(state["seen_any"])
        self._fitted = bool(state["fitted"])
        self.vocabulary.load_state_dict(state)
        forest_state = {name[len("forest."):]: t for name, t in state.items() if name.startswith("forest.")}
        if self._fitted:
            self.forest.load_state_dict(forest_state)
