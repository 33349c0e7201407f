"""The factored transition model of TEXPLORE-VANIR (paper section 3.1, Figure 1).

For each trial and each state feature i, a random forest predicts the relative change
s'_i - s_i from the input (state features, one-hot action). A change is a class of a per-feature
vocabulary of observed change values that grows when a new value is seen; class 0 is always the
change 0.0, so a model with no experience predicts "no change" with probability 1.

Each tree of feature i's forest gets each experience with probability w (`sample_prob`); if no tree
got it, one tree drawn at random does. The draws are counter-based (a hash of the trial's seed, the
feature, the tree and the experience index), so a trial's model depends only on its seed and
its experiences.

Refit policies (`fit()` after each `add`):
* "on_surprise" (the default; the authors' TEXPLORE code, the paper is silent): a tree is
  regrown only when it received the new experience and gave its outcome probability
  < `surprise_threshold` at its leaf (the authors' BUILD_ON_ERROR mode, decided per tree). A
  tree that received an experience it predicted well keeps its structure and leaf counts until
  its next surprise, as in the authors' code. Most steps then regrow nothing, and the caller's
  caches stay valid; a step costs what the regrown trees cost.
* "always": regrow every tree that received the new experience. Every experience reaches at
  least one tree of every feature's forest, so this refits every forest of every trial that
  added an experience: one full fit per step.
A regrown tree is grown from all of its current samples; trees whose samples did not change
would come out identical, tree growth being deterministic given the seed and data.

Independent or dependent features (`dependent`). The paper's model assumes "that each of the
state variables transitions independently" (section 3.1): every forest sees (s, a) and a next
state is sampled feature by feature from the product of the forests' predictions. A dependent
model (the authors' FactoredModel `dep` option) chains the features in `feature_order`: feature
order[p]'s forest also sees the changes of order[0], ..., order[p-1] (the true ones when it is
fitted), and a prediction is the joint distribution by the chain rule (`chain.enumerate_chain`).
Its inputs are then (state, one-hot action, the F changes in chain order); a group's trees may
split only on the changes before its own feature.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, get_args

import torch
from torch import Tensor

from vanir_torch.model.base import FactoredPrediction, Forest, QueryMemo, TransitionModel, round_to_grid
from vanir_torch.model.chain import JointOutcomes, enumerate_chain
from vanir_torch.model.hard import HardForest, HardForestConfig
from vanir_torch.model.outcome import OutcomeModel
from vanir_torch.model.random_streams import hash_keys, uniform
from vanir_torch.model.vocabulary import ChangeVocabulary

RefitPolicy = Literal["always", "on_surprise"]
REFIT_POLICIES = get_args(RefitPolicy)

# Stream ids, so that the different uses of a trial's seed never share random numbers.
_BAG_STREAM = 1
_FALLBACK_STREAM = 2
_FOREST_STREAM = 3
# The outcome models' forest ids, after the features' (F + these).
_TERMINAL, _REWARD = 0, 1


# Bounds on what one trial preallocates (experiences, trees): beyond them a run fails for memory
# only after its config is written.
MAX_TREES = 256
MAX_EXPERIENCES = 1 << 20


@dataclass(frozen=True)
class FactoredModelConfig:
    """Hyperparameters of the factored forest model."""

    num_trees: int = 5
    """Trees per feature forest (m), hard or soft."""
    sample_prob: float = 0.55
    """w: each tree gets each experience with this probability (one random tree if none did)."""
    refit_policy: RefitPolicy = "on_surprise"
    """"on_surprise" (the authors' code; default) or "always"; see the module docstring."""
    surprise_threshold: float = 0.75
    """on_surprise regrows a tree that received an experience and gave its outcome less than this probability."""
    max_experiences: int = 4096
    """Experiences stored per trial (preallocated); adding more raises ValueError."""
    initial_classes: int = 8
    """Initial capacity of each feature's change vocabulary (grows by reallocation when needed)."""
    dependent: bool = False
    """chain the features: each forest also sees the changes of the features before it in
    `feature_order`, and predictions are joint (the authors' `dep`); False: independent (paper)."""
    feature_order: tuple[int, ...] = ()
    """the chain's order as feature indices (a permutation; empty: the state order, as the authors')."""
    max_outcomes: int = 16
    """a dependent prediction keeps each query's most likely next states, at most this many."""
    reward_model: bool = False
    """learn the env's reward with a forest per trial (the authors' reward model, `model.outcome`),
    for a task planned on it; False: rewards handed to `add` are ignored."""
    tree_chains: bool = False
    """a dependent model's joint: the mean over t of the chain of every feature's tree t (the
    t-th trees share their bags, so the changes of an experience come together in the trees that
    got it); False: the chain of the forests' mean conditionals (the authors' dep)."""
    forest: HardForestConfig = field(default_factory=HardForestConfig)
    """The hard forest's hyperparameters (used when no forest object is given)."""

    def __post_init__(self) -> None:
        if not 1 <= self.num_trees <= MAX_TREES:
            raise ValueError(f"num_trees must be in [1, {MAX_TREES}], got {self.num_trees}")
        if not 0.0 < self.sample_prob <= 1.0:
            raise ValueError(f"sample_prob must be in (0, 1], got {self.sample_prob}")
        if self.refit_policy not in REFIT_POLICIES:
            raise ValueError(f"refit_policy must be one of {REFIT_POLICIES}, got {self.refit_policy!r}")
        if not 0.0 < self.surprise_threshold <= 1.0:
            raise ValueError(f"surprise_threshold must be in (0, 1], got {self.surprise_threshold}")
        if not 1 <= self.max_experiences <= MAX_EXPERIENCES:
            raise ValueError(f"max_experiences must be in [1, 2**20], got {self.max_experiences}")
        if self.initial_classes < 1:
            raise ValueError(f"initial_classes must be >= 1, got {self.initial_classes}")
        if self.max_outcomes < 1:
            raise ValueError(f"max_outcomes must be >= 1, got {self.max_outcomes}")
        if self.tree_chains and not self.dependent:
            raise ValueError("tree_chains chains a dependent model's trees; it needs dependent=True")
        if sorted(self.feature_order) != list(range(len(self.feature_order))):
            raise ValueError(
                f"feature_order must be a permutation of 0..F-1 (or empty), got {list(self.feature_order)}"
            )

    @classmethod
    def texplore_code(cls, **overrides) -> "FactoredModelConfig":
        """The authors' C++ behaviour: refit on surprise (also the default), gain-ratio trees with
        equality tests."""
        preset = cls(refit_policy="on_surprise", forest=HardForestConfig.texplore_code())
        return replace(preset, **overrides)


def check_transition_args(
    model: TransitionModel, states: Tensor, actions: Tensor, next_states: Tensor | None = None, batch: int | None = None
) -> None:
    """ValueError unless states [B, F] / [B, S, F] float, actions [B] / [B, S] int64 in range
    (B: the model's trials, or `batch`)."""
    batch, features = batch if batch is not None else model.num_trials, model.num_features
    if states.dim() not in (2, 3) or states.shape[0] != batch or states.shape[-1] != features:
        raise ValueError(f"states must be [B={batch}, (S,) F={features}], got shape {tuple(states.shape)}")
    if actions.shape != states.shape[:-1]:
        raise ValueError(f"actions must have shape {tuple(states.shape[:-1])}, got {tuple(actions.shape)}")
    if actions.dtype != torch.int64:
        raise ValueError(f"actions must be int64, got {actions.dtype}")
    if actions.numel():
        low, high = torch.stack(torch.aminmax(actions)).tolist()  # one host sync
        if low < 0 or high >= model.num_actions:
            raise ValueError(f"actions must be in [0, {model.num_actions}), got {low}..{high}")
    if next_states is not None and next_states.shape != states.shape:
        raise ValueError(f"next_states must have shape {tuple(states.shape)}, got {tuple(next_states.shape)}")


class FactoredForestModel(TransitionModel):
    """Per-trial, per-feature random forests over relative changes, for B trials at once."""

    caches_predictions = True

    def __init__(
        self,
        config: FactoredModelConfig | None,
        num_trials: int,
        num_features: int,
        num_actions: int,
        feature_low: Tensor,
        feature_high: Tensor,
        seeds: Tensor | int,
        forest: Forest | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        """feature_low, feature_high [F]: the range of each feature (states outside raise
        ValueError in `add`). seeds: [B] int64, one per trial, or an int (trial b gets seed + b).
        forest: any `Forest` with `config.num_trees` trees; default a `HardForest`."""
        self.config = config if config is not None else FactoredModelConfig()
        self.device = torch.device(device)
        if num_trials < 1 or num_features < 1 or num_actions < 1:
            raise ValueError(
                f"num_trials, num_features, num_actions must be >= 1, got {num_trials}, {num_features}, {num_actions}"
            )
        self.num_trials, self.num_features, self.num_actions = num_trials, num_features, num_actions
        self.feature_low = torch.as_tensor(feature_low, dtype=torch.float32, device=self.device)
        self.feature_high = torch.as_tensor(feature_high, dtype=torch.float32, device=self.device)
        if self.feature_low.shape != (num_features,) or self.feature_high.shape != (num_features,):
            raise ValueError(f"feature_low and feature_high must be [F={num_features}]")
        if (self.feature_low > self.feature_high).any():
            raise ValueError("feature_low must be <= feature_high")
        if isinstance(seeds, int):
            seeds = seeds + torch.arange(num_trials)
        self.seeds = torch.as_tensor(seeds, dtype=torch.int64, device=self.device)
        if self.seeds.shape != (num_trials,):
            raise ValueError(f"seeds must be an int or [B={num_trials}], got shape {tuple(self.seeds.shape)}")
        if forest is None:
            forest = HardForest(self.config.forest, num_trees=self.config.num_trees, device=self.device)
        if forest.num_trees != self.config.num_trees:
            raise ValueError(f"forest has {forest.num_trees} trees, config.num_trees is {self.config.num_trees}")
        self.forest = forest
        self.num_trees = self.config.num_trees
        features = torch.arange(num_features, device=self.device)
        self.forest_seeds = hash_keys(self.seeds.unsqueeze(1), features, _FOREST_STREAM).reshape(-1)  # [G]
        self._group_trial = torch.arange(num_trials, device=self.device).repeat_interleave(num_features)  # [G]
        self._action_ids = torch.arange(num_actions, device=self.device)
        order = list(self.config.feature_order or range(num_features))
        if sorted(order) != list(range(num_features)):
            raise ValueError(f"feature_order must be a permutation of 0..{num_features - 1}, got {order}")
        self.feature_order = order
        """the chain's order of the features (a dependent model's): the config's, or the state order."""

        capacity = self.config.max_experiences
        num_inputs = num_features + num_actions
        self._input_mask = None  # [G, D] bool: the inputs each forest may split on (None: all)
        if self.config.dependent:
            # Group (trial, feature i) may read the changes of the features before i in the chain.
            position = torch.empty(num_features, dtype=torch.int64)
            position[torch.tensor(order)] = torch.arange(num_features)
            visible = torch.arange(num_inputs + num_features) < num_inputs + position[:, None]  # [F, D]
            self._input_mask = visible.repeat(num_trials, 1).to(self.device)
            num_inputs += num_features
        self._inputs = torch.zeros(num_trials, capacity, num_inputs, device=self.device)
        self._targets = torch.zeros(num_trials, num_features, capacity, dtype=torch.int64, device=self.device)
        self._tree_mask = torch.zeros(
            num_trials, num_features, self.config.num_trees, capacity, dtype=torch.bool, device=self.device
        )
        self.vocabulary = ChangeVocabulary(num_trials, num_features, self.config.initial_classes, self.device)
        # The trees to regrow at the next fit (see the refit policies), [B, F, m].
        self._stale = torch.zeros(num_trials, num_features, self.config.num_trees, dtype=torch.bool, device=self.device)
        # Forest ids F and F + 1: the terminal and reward models' own bags and streams, apart from
        # the features' 0..F-1 (`model.outcome`).
        threshold = self.config.surprise_threshold if self.config.refit_policy == "on_surprise" else None
        self.terminal, self.reward = (
            OutcomeModel(self.config.forest, self.config.num_trees, threshold, num_trials, capacity,
                         self._outcome_seeds(outcome), self.device)
            for outcome in (_TERMINAL, _REWARD)
        )
        self.num_experiences = 0
        self._fitted = False
        self._some_tree_empty = True  # until a fit finds every tree with samples (they keep them)

    # -------------------------------------------------------------- experience
    def inputs(self) -> Tensor:
        """The seen state-action inputs [B, N, D] (state features, then the one-hot action; a
        dependent model's then the changes in chain order)."""
        return self._inputs[:, : self.num_experiences]

    def encode_inputs(self, states: Tensor, actions: Tensor) -> Tensor:
        """states [..., F], actions [...] -> model inputs [..., D]."""
        one_hot = (actions.unsqueeze(-1) == self._action_ids).to(states.dtype)  # no host sync, unlike one_hot()
        return torch.cat([states, one_hot], dim=-1)

    def _outcome_seeds(self, outcome: int) -> Tensor:
        return hash_keys(self.seeds, self.num_features + outcome, _FOREST_STREAM)

    def add(self, states: Tensor, actions: Tensor, next_states: Tensor, terminated: Tensor | None = None,
            rewards: Tensor | None = None) -> None:
        """Record one experience per trial: states [B, F], actions [B], next_states [B, F];
        terminated [B] bool: the step ended its episode (None: it did not); rewards [B]: the env's
        reward (ignored unless config.reward_model). The last two train `terminal` and `reward`
        (`model.outcome`)."""
        check_transition_args(self, states, actions, next_states)
        if states.dim() != 2:
            raise ValueError(f"add takes one experience per trial, states [B, F], got {tuple(states.shape)}")
        states, actions, next_states = (t.to(self.device) for t in (states, actions, next_states))
        for name, values in (("states", states), ("next_states", next_states)):
            if ((values < self.feature_low) | (values > self.feature_high) | values.isnan()).any():
                raise ValueError(f"{name} has values outside [feature_low, feature_high]")
        index = self.num_experiences
        if index >= self.config.max_experiences:
            raise ValueError(f"model is full: max_experiences={self.config.max_experiences} reached")
        changes = round_to_grid(next_states.float() - states.float())
        class_ids = self.vocabulary.encode(changes)  # [B, F]
        new_input = self.encode_inputs(states.float(), actions)  # [B, D]
        if self.config.dependent:  # each forest's trees see the true changes before their feature's
            new_input = torch.cat([new_input, changes[:, self.feature_order]], dim=1)
        bag = self._draw_bag(index)  # [B, F, m]
        if self.config.refit_policy == "always" or not self._fitted:
            self._stale |= bag
        else:
            outcome_prob = self._tree_probs_of(new_input, class_ids)  # [B, F, m]
            self._stale |= bag & (outcome_prob < self.config.surprise_threshold)
        self._inputs[:, index] = new_input
        self._targets[:, :, index] = class_ids
        self._tree_mask[:, :, :, index] = bag
        rewards = rewards if self.config.reward_model else None
        for outcome, model, values in ((_TERMINAL, self.terminal, terminated), (_REWARD, self.reward, rewards)):
            if values is not None:
                bag = self._draw_bag(index, forests=torch.tensor([self.num_features + outcome], device=self.device))
                state_action = new_input[:, : self.num_features + self.num_actions]
                model.add(index, state_action, round_to_grid(values.to(self.device).float()), bag[:, 0])
        self.num_experiences += 1

    def _draw_bag(self, index: int, forests: Tensor | None = None) -> Tensor:
        """Which trees get experience `index`, [B, F, m] (or [B, len(forests), m] for the given
        forest ids; the terminal and reward models' are F and F + 1): each w.p. w, else one random tree."""
        num_trees = self.config.num_trees
        seeds = self.seeds.view(-1, 1, 1)
        features = torch.arange(self.num_features, device=self.device) if forests is None else forests
        features = features.view(1, -1, 1)
        trees = torch.arange(num_trees, device=self.device).view(1, 1, -1)
        if self.config.tree_chains and forests is None:  # the t-th trees of all features form one model: one bag
            features = torch.zeros_like(features)
        bag = uniform(seeds, features, trees, index, _BAG_STREAM) < self.config.sample_prob
        fallback_tree = (uniform(seeds, features, index, _FALLBACK_STREAM) * num_trees).long()  # [B, F, 1]
        return bag | ((trees == fallback_tree) & ~bag.any(dim=2, keepdim=True))

    def _tree_probs_of(self, new_input: Tensor, class_ids: Tensor) -> Tensor:
        """Each current tree's probability of the given outcome, [B, F, m]; new_input [B, D],
        class_ids [B, F] (a class the trees do not know has probability 0)."""
        tree_probs = self._forest_predict(new_input.unsqueeze(1))  # [B, 1, F, m, K_fit]
        known_classes = tree_probs.shape[-1]
        index = class_ids.clamp_max(known_classes - 1).view(self.num_trials, 1, self.num_features, 1, 1)
        probs = tree_probs.gather(4, index.expand(-1, -1, -1, self.config.num_trees, 1))[:, 0, :, :, 0]
        return torch.where(class_ids.unsqueeze(2) < known_classes, probs, torch.zeros_like(probs))

    # ----------------------------------------------------------------- fitting
    def fit(self) -> Tensor:
        """Regrow the stale trees (see the refit policies); returns changed [B] bool: the trials
        whose trees were regrown (or all, at the first fit)."""
        changed = self._fit_features()
        for outcome in (self.terminal, self.reward):
            if outcome.seen_any:  # (a run that never ends, or sees no reward, fits no such forest)
                state_actions = self.inputs()[:, :, : self.num_features + self.num_actions]
                changed = changed | outcome.fit(state_actions, self.num_experiences)
        return changed

    def _fit_features(self) -> Tensor:
        stale_forests = self._stale.any(dim=2)  # [B, F]
        changed = stale_forests.any(dim=1)
        if self.num_experiences == 0 or not bool(changed.any()):
            return torch.zeros(self.num_trials, dtype=torch.bool, device=self.device)
        count, groups = self.num_experiences, self.num_trials * self.num_features
        problem = (
            self._targets[:, :, :count].reshape(groups, count),  # views: the forest reads only what it refits
            self._tree_mask[:, :, :, :count].reshape(groups, self.config.num_trees, count),
            self.vocabulary.class_mask().reshape(groups, -1),
            self.forest_seeds,
        )
        refit = stale_forests.reshape(-1) if self._fitted else None
        # An empty tree predicts its forest's class distribution, which every new experience
        # changes: regrow it with its forest.
        regrow = None
        if refit is not None:
            regrow = self._stale.reshape(groups, -1)
            if self._some_tree_empty:
                empty = ~problem[1].any(dim=2)
                self._some_tree_empty = bool(empty.any())
                regrow = regrow | empty
        # One copy of a trial's inputs serves its F forests; experiences are only ever appended,
        # so a forest that regrows by node may reuse a regrown tree's unchanged subtrees.
        self.forest.fit(
            self.inputs(), *problem, refit=refit, rows=self._group_trial, regrow=regrow, appended=refit is not None,
            input_mask=self._input_mask,
        )
        self._fitted = True
        self._stale.zero_()
        return changed

    def terminal_probability(self, states: Tensor, actions: Tensor) -> Tensor | None:
        """P(the episode terminates) [B, S] of states [B, S, F], actions [B, S] (`model.outcome`);
        None while no trial has seen a termination."""
        return self._expected(self.terminal, states, actions)

    def expected_reward(self, states: Tensor, actions: Tensor) -> Tensor | None:
        """The expected reward [B, S] of states [B, S, F], actions [B, S] (`model.outcome`); None
        while no trial has been shown a reward other than 0."""
        return self._expected(self.reward, states, actions)

    @property
    def learns_reward(self) -> bool:
        return self.config.reward_model

    def _expected(self, outcome: OutcomeModel, states: Tensor, actions: Tensor) -> Tensor | None:
        if not outcome.seen_any:
            return None
        return outcome.expected(self._query_inputs(states, actions)[..., : self.num_features + self.num_actions])

    # -------------------------------------------------------------- prediction
    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        """states [B, S, F], actions [B, S] -> FactoredPrediction (tree_probs [B, S, F, m, K]).

        Before the first fit every tree predicts class 0 ("no change") with probability 1.
        Between an `add` and the next `fit` the trees are those of the last fit.
        A dependent model answers with the joint outcomes and the chain's levels instead
        (tree_probs None; see `FactoredPrediction`).
        """
        if self.config.dependent:
            return self._joint_prediction(states, actions, keep_levels=True)
        tree_probs = self._padded(self._forest_predict(self._query_inputs(states, actions)))
        return FactoredPrediction(tree_probs, self.vocabulary.change_values(), self.vocabulary.class_mask())

    def predict_mean(self, states: Tensor, actions: Tensor, memo: QueryMemo | None = None) -> FactoredPrediction:
        """`predict` with the forest mean only (mean_probs [B, S, F, K], tree_probs None), which a
        hard forest computes without every tree's distribution (m times less memory): for the
        accuracy metric and sampling, not for the variance reward. With a memo, a hard forest walks
        only the trees regrown since the memo last saw these queries (`FittedForest.predict_mean`).
        A dependent model answers with the joint outcomes (and ignores the memo)."""
        if self.config.dependent:
            return self._joint_prediction(states, actions, keep_levels=False)
        mean = self._padded(self._forest_predict(self._query_inputs(states, actions), mean_only=True, memo=memo))
        return FactoredPrediction(None, self.vocabulary.change_values(), self.vocabulary.class_mask(), mean_probs=mean)

    def _query_inputs(self, states: Tensor, actions: Tensor) -> Tensor:
        """Checked states [B, S, F] and actions [B, S] -> model inputs [B, S, D]."""
        check_transition_args(self, states, actions)
        if states.dim() != 3:
            raise ValueError(f"predict takes states [B, S, F], got {tuple(states.shape)}")
        states, actions = states.to(self.device).float(), actions.to(self.device)
        if states.shape[0] > 1 and states.stride(0) == 0 and actions.stride(0) == 0:
            # Every trial asks the same queries (an expanded view, as the accuracy probe's): encoded
            # once and kept a view, so a hard forest computes their test outcomes once, not B times.
            return self.encode_inputs(states[:1], actions[:1]).expand(states.shape[0], -1, -1)
        return self.encode_inputs(states, actions)

    def _padded(self, probs: Tensor) -> Tensor:
        """Class distributions [..., K_fit] -> [..., K]: the classes seen since the last fit get 0."""
        num_classes = self.vocabulary.num_classes
        if probs.shape[-1] < num_classes:
            probs = torch.nn.functional.pad(probs, (0, num_classes - probs.shape[-1]))
        return probs

    def predict_pairs(self, trials: Tensor, states: Tensor, actions: Tensor) -> FactoredPrediction:
        """The prediction for Q state-actions of given trials: trials [Q] int64 (nondecreasing),
        states [Q, F], actions [Q] -> a FactoredPrediction of Q one-query trials (tree_probs
        [Q, 1, F, m, K]; change values and class masks those of each query's trial).

        `predict` pads every trial to the same number of queries; this asks each trial's forests
        only its own queries (the planner's cache misses, which differ widely between trials).
        With a hard forest its row_keys [Q, 1, F] name each (feature, leaves) combination, for the
        variance reward (None where they do not fit in int64, and for other forests)."""
        if states.dim() != 2 or trials.shape != actions.shape or trials.dtype != torch.int64:
            raise ValueError(f"predict_pairs takes trials [Q] int64, states [Q, F], actions [Q], got "
                             f"{tuple(trials.shape)}, {tuple(states.shape)}, {tuple(actions.shape)}")
        check_transition_args(self, states, actions, batch=states.shape[0])
        trials = trials.to(self.device)
        if trials.numel():
            low, high = torch.stack(torch.aminmax(trials)).tolist()  # one host sync
            if low < 0 or high >= self.num_trials:
                raise ValueError(f"trials must be in [0, {self.num_trials}), got {low}..{high}")
        inputs = self.encode_inputs(states.to(self.device).float(), actions.to(self.device))
        change_values = self.vocabulary.change_values().index_select(0, trials)
        class_mask = self.vocabulary.class_mask().index_select(0, trials)
        if self.config.dependent:
            outcomes = self._outcomes(inputs, trials, keep_levels=True)
            return FactoredPrediction(None, change_values, class_mask, outcomes=outcomes.reshape(trials.numel(), 1))
        row_keys = None
        if not self._fitted:
            tree_probs = torch.ones(trials.numel(), self.num_features, self.config.num_trees, 1, device=self.device)
        else:
            # [Q, F, m, K_fit], and keys [Q, F] of the (feature, leaves) combinations for the variance reward
            tree_probs, row_keys = self.forest.predict_pairs_with_keys(inputs, trials, self._group_trial)
        tree_probs = self._padded(tree_probs)
        return FactoredPrediction(
            tree_probs[:, None], change_values, class_mask, row_keys=None if row_keys is None else row_keys[:, None],
        )

    def _joint_prediction(self, states: Tensor, actions: Tensor, keep_levels: bool) -> FactoredPrediction:
        """A dependent model's prediction for states [B, S, F], actions [B, S]: the joint outcomes."""
        check_transition_args(self, states, actions)
        if states.dim() != 3:
            raise ValueError(f"predict takes states [B, S, F], got {tuple(states.shape)}")
        batch, queries = actions.shape
        inputs = self.encode_inputs(states.to(self.device).float(), actions.to(self.device))
        inputs = inputs.reshape(batch * queries, -1)
        trials = torch.arange(batch, device=self.device).repeat_interleave(queries)
        outcomes = self._outcomes(inputs, trials, keep_levels).reshape(batch, queries)
        return FactoredPrediction(
            None, self.vocabulary.change_values(), self.vocabulary.class_mask(), outcomes=outcomes
        )

    def _outcomes(self, inputs: Tensor, trials: Tensor, keep_levels: bool) -> JointOutcomes:
        """The joint outcome table of Q queries by the chain rule: inputs [Q, F + A] (state,
        one-hot action), trials [Q]. Before the first fit: one outcome, no change."""
        change_values = self.vocabulary.change_values().index_select(0, trials)  # [Q, F, K]
        class_mask = self.vocabulary.class_mask().index_select(0, trials)
        num_trees, order = self.config.num_trees, self.feature_order

        def conditional(position: int, rows: Tensor, query: Tensor) -> Tensor:
            # A row's changes past the prefix are 0, and this feature's trees never read them.
            if not self._fitted:
                return torch.ones(query.numel(), num_trees, 1, device=self.device)
            groups = trials.index_select(0, query) * self.num_features + order[position]
            return self.forest.predict_in_groups(rows, groups)

        return enumerate_chain(conditional, order, inputs, change_values, class_mask, self.config.max_outcomes,
                               keep_levels, tree_chains=num_trees if self.config.tree_chains else 0)

    def _forest_predict(self, inputs: Tensor, mean_only: bool = False, memo: QueryMemo | None = None) -> Tensor:
        """inputs [B, S, D] -> tree_probs [B, S, F, m, K_fit] (K_fit: classes at the last fit), or
        with mean_only the forests' means [B, S, F, K_fit]; memo: see `FittedForest.predict`."""
        batch, queries, _ = inputs.shape
        trees = () if mean_only else (self.config.num_trees,)
        if not self._fitted:
            return torch.ones(batch, queries, self.num_features, *trees, 1, device=self.device)
        forest_predict = self.forest.predict_mean if mean_only else self.forest.predict
        # [G, (m,) S, K_fit]; a trial's F forests read one copy of its queries
        probs = forest_predict(inputs, rows=self._group_trial, memo=memo)
        probs = probs.reshape(batch, self.num_features, *trees, queries, -1)
        return probs.permute(0, 2, 1, 3) if mean_only else probs.permute(0, 3, 1, 2, 4)

    # ----------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Tensor]:
        """Everything needed to resume, as plain tensors (the forest's trees under "forest.")."""
        count = self.num_experiences
        state = {
            "seeds": self.seeds.clone(),
            "inputs": self._inputs[:, :count].clone(),
            "targets": self._targets[:, :, :count].clone(),
            "tree_mask": self._tree_mask[:, :, :, :count].clone(),
            "stale_trees": self._stale.clone(),
            "num_experiences": torch.tensor(count),
            "fitted": torch.tensor(self._fitted),
            **self.vocabulary.state_dict(),
        }
        if self._fitted:
            state.update({f"forest.{name}": tensor for name, tensor in self.forest.state_dict().items()})
        for prefix, outcome in (("terminal", self.terminal), ("reward", self.reward)):
            state.update({f"{prefix}.{name}": tensor for name, tensor in outcome.state_dict(count).items()})
        return state

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore a `state_dict` of a model with the same config and sizes."""
        count = int(state["num_experiences"])
        if count > self.config.max_experiences:
            raise ValueError(f"state has {count} experiences, more than max_experiences={self.config.max_experiences}")
        self.seeds = state["seeds"].to(self.device).clone()
        features = torch.arange(self.num_features, device=self.device)
        self.forest_seeds = hash_keys(self.seeds.unsqueeze(1), features, _FOREST_STREAM).reshape(-1)
        self.terminal.seeds, self.reward.seeds = self._outcome_seeds(_TERMINAL), self._outcome_seeds(_REWARD)
        self._inputs.zero_()
        self._targets.zero_()
        self._tree_mask.zero_()
        self._inputs[:, :count] = state["inputs"].to(self.device)
        self._targets[:, :, :count] = state["targets"].to(self.device)
        self._tree_mask[:, :, :, :count] = state["tree_mask"].to(self.device)
        if "stale_trees" in state:
            self._stale = state["stale_trees"].to(self.device).clone()
        else:  # an older state: stale forests [B, F] and the trees changed since they were grown
            changed_trees = state.get("changed_trees", torch.ones_like(self._stale))
            self._stale = (state["stale"].unsqueeze(2) & changed_trees).to(self.device)
        self.num_experiences = count
        self._fitted = bool(state["fitted"])
        self._some_tree_empty = True
        self.vocabulary.load_state_dict(state)
        for prefix, outcome in (("terminal", self.terminal), ("reward", self.reward)):
            outcome_state = {name[len(prefix) + 1:]: t for name, t in state.items() if name.startswith(f"{prefix}.")}
            if outcome_state:  # (a state saved before these existed has none: it saw no end, no reward)
                outcome.load_state_dict(outcome_state, count)
        forest_state = {name[len("forest."):]: t for name, t in state.items() if name.startswith("forest.")}
        if self._fitted and forest_state:
            self.forest.load_state_dict(forest_state)
        elif self._fitted:
            # No saved trees: rebuild every forest at the next fit (growth is deterministic).
            self._fitted = False
            self._stale.fill_(True)
