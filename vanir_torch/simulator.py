"""The planner's simulator of the learned model, with the intrinsic rewards and its prediction cache.

It implements `planner.Simulator`: `step(states [B, R, F], actions [B, R], generator) ->
(next_states [B, R, F], rewards [B, R], ended [B, R] or None)` and `reward_range` (as do the
exact references of `vanir_torch.oracle_simulators`); `ended` is drawn from the model's terminal
probability, None while it predicts no termination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from vanir_torch.model.base import FactoredPrediction, TransitionModel, sample_changes
from vanir_torch.model.chain import JointOutcomes
from vanir_torch.planner import OUT_OF_RANGE_RULES
from vanir_torch.rewards import (
    RewardScale,
    RewardWeights,
    chain_variance_reward,
    novelty_reward,
    planning_reward,
    variance_reward,
)
from vanir_torch.seen import SeenStateActions, pairs_by_action
from vanir_torch.state_table import StateTable, state_action_codes

ExternalReward = Callable[[Tensor, Tensor, Tensor], Tensor]
"""external(states [..., F], actions [...], next_states [..., F]) -> rewards [...]."""


@dataclass
class IntrinsicRewards:
    """The reward terms of a batch of state-actions, each [B, S]."""

    variance: Tensor
    novelty: Tensor


class PredictionCache:
    """What the learned model says about each (state, action) a planner visits, computed once.

    Rollouts revisit the same state-actions constantly (docs/model.md, "Speed"), so the simulator
    keeps, per trial, what sampling a next state needs and the two intrinsic rewards of every
    (state, action) it has evaluated, found by a `StateTable` keyed on (state, action). Entries stay
    valid until the trial's model changes (`invalidate`); a new experience only lowers novelty,
    which `on_experience` updates in place.

    The entries are kept by row (`StateTable.rows`, the order they came), row-major across the
    trials: `variance [R, B]`, `novelty [R, B]` and the `sampling` tables [R, B, ...] (an
    independent model's mean next-feature distributions as running sums over the classes, which
    is what sampling reads, "cumulative_probs" [R, B, F, K]; a dependent model's outcome table,
    "outcome_classes" [R, B, O, F] and "outcome_probs" [R, B, O]), R = C / 2
    the most a trial's table holds. The tables are left unfilled, and memory costs only once it is
    written, so what a run holds is the first rows, as many as the fullest table has had: the
    worst case of a decision sizes the tables (half a gigabyte at 100 x 200, B = 30), what the
    decisions really ask sizes the memory.
    """

    def __init__(self, num_trials: int, num_features: int, capacity: int, device: torch.device) -> None:
        self.table = StateTable(num_trials, capacity, device)
        self.device = device
        rows = capacity // 2
        self.states = torch.empty(rows, num_trials, num_features, device=device)
        self.actions = torch.empty(rows, num_trials, dtype=torch.int64, device=device)
        self.variance = torch.empty(rows, num_trials, device=device)
        self.novelty = torch.empty(rows, num_trials, device=device)
        self.sampling: dict[str, Tensor] = {}
        # The memory a new sampling table of each name is made in, kept when the vocabulary
        # grows: a table made anew at each growth would leave the old one's memory behind in the
        # process (`allocator.keep_freed_memory`), and write its first rows in new memory.
        self._storage: dict[str, Tensor] = {}
        self.num_classes = 0
        """the vocabulary size (K) the entries were computed with."""

    def fit_sampling(self, name: str, entries: Tensor) -> Tensor:
        """The sampling table `name`, made or widened so that entries [M, ...] of its kind fit.
        A new table is left unfilled: every entry is written whole (padded to the table's shape)
        before it is used. A widened one keeps its entries, zero-padded: only a dependent model's
        outcome tables widen (more outcomes, where zeros are outcomes of no mass); the running sums
        over the classes never do, as the cache restarts when the vocabulary grows."""
        table = self.sampling.get(name)
        rows, trials = self.variance.shape
        if table is None or table.dim() != entries.dim() + 1 or table.dtype != entries.dtype:
            table = self._new_table(name, (rows, trials, *entries.shape[1:]), entries.dtype)
        elif any(have < need for have, need in zip(table.shape[2:], entries.shape[1:], strict=True)):
            widths = tuple(map(max, zip(table.shape[2:], entries.shape[1:], strict=True)))
            grown = torch.empty(rows, trials, *widths, dtype=table.dtype, device=self.device)
            used = int(self.table.size.max())  # the rows beyond hold no entry: left unfilled
            grown[:used].zero_()
            grown[(slice(used), slice(None), *map(slice, table.shape[2:]))] = table[:used]
            table = grown
            self._storage[name] = grown.view(-1)
        self.sampling[name] = table
        return table

    def _new_table(self, name: str, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
        """An unfilled table of `shape`, the start of name's storage; a storage too small is
        replaced by one half as big again, so that a vocabulary growing class by class makes few."""
        size = math.prod(shape)
        storage = self._storage.get(name)
        if storage is None or storage.dtype != dtype or storage.numel() < size:
            self._storage.pop(name, None)  # freed first, so that the new storage may take its place
            storage = self._storage[name] = torch.empty(size + size // 2, dtype=dtype, device=self.device)
        return storage[:size].view(shape)

    def entry(self, trials: Tensor, rows: Tensor) -> Tensor:
        """The flat index of trial `trials`' row `rows` (broadcast) among the entries [R * B] of a
        table viewed flat (`_entries`), which `index_select` / `index_copy_` read and write fastest."""
        return rows * self.variance.shape[1] + trials

    def restart(self, num_classes: int) -> None:
        """Forget every entry and sampling table: the vocabulary grew to num_classes classes, so
        every entry's distributions are over too few (the tables are made anew at that width)."""
        self.invalidate(torch.ones_like(self.table.size, dtype=torch.bool))
        self.sampling.clear()
        self.num_classes = num_classes

    def invalidate(self, trials: Tensor) -> None:
        """Forget every entry of the trials [B] bool whose model changed."""
        self.table.forget(trials)

    def make_room(self, entries: int) -> None:
        """Empty the tables that could not take `entries` more (a decision's queries), so the next
        decision caches all it asks: a table that filled up mid-decision would keep none of its
        later misses, and the model would be asked about them again at every visit."""
        self.invalidate(self.table.size > self.table.capacity // 2 - entries)


class LearnedModelSimulator:
    """Plans on the learned model: next states sampled from the product of the per-feature forest
    predictions (or a dependent model's joint), rewards v * D + n * delta + external.

    A sampled next state with a feature outside [feature_low, feature_high] (a relative change
    learned in one place, applied where it overshoots) is handled by `out_of_range`: "stay" (the
    authors' planner, without its EPSILON margin: our features are exact) replaces the whole
    imagined state by the current one, so the rollout stays on a state that exists; "clamp" clips
    each feature into its range, which keeps the move but makes a state whose features disagree
    (`PlannerConfig.out_of_range`).

    With `cache` on, each distinct (state, action) is sent to the model once until the model
    changes (`PredictionCache`); the agent reports changes with `on_model_change` and new
    experiences with `on_experience`. `seen` (the novelty reward's seen set) may be None when
    the novelty weight is 0.
    """

    def __init__(
        self,
        model: TransitionModel,
        seen: SeenStateActions | None,
        weights: RewardWeights,
        feature_low: Tensor,
        feature_high: Tensor,
        reward_scale: RewardScale = "texplore_code",
        external_reward: ExternalReward | None = None,
        external_reward_range: float = 1.0,
        cache_capacity: int = 0,
        out_of_range: str = "stay",
    ) -> None:
        if out_of_range not in OUT_OF_RANGE_RULES:
            raise ValueError(f"out_of_range must be one of {', '.join(OUT_OF_RANGE_RULES)}, got {out_of_range!r}")
        if seen is None and weights.novelty > 0:
            raise ValueError(
                f"the novelty reward (weight {weights.novelty}) needs the seen state-actions, got seen=None"
            )
        self.model, self.seen, self.weights = model, seen, weights
        self.feature_low, self.feature_high = feature_low, feature_high
        self.feature_range = feature_high - feature_low  # [F] the novelty reward's scale
        self.reward_scale = reward_scale
        self.out_of_range = out_of_range
        self.external_reward = external_reward
        self.external_reward_range = external_reward_range
        self.cache = None
        if cache_capacity:
            if not model.caches_predictions:
                raise ValueError(
                    f"the prediction cache needs a model that caches its predictions, got {type(model).__name__}"
                )
            self.cache = PredictionCache(model.num_trials, model.num_features, cache_capacity, feature_low.device)

    @property
    def reward_range(self) -> float:
        """The one-step reward's range, the planner's bonus scale: each intrinsic term at most 1 under
        the default scale, D as a sum of KLs of at most log 100 under "literal". Those are D's bounds
        while every positive tree probability is at least the KL floor (0.01, `variance_reward`);
        below it D can be larger (in the authors' code too), and this stays the nominal range."""
        if self.reward_scale == "literal":
            features = self.model.num_features
            trees = self.model.num_trees
            variance_max = features * trees * (trees - 1) * math.log(100.0)
            novelty_max = float(self.feature_high.sum() - self.feature_low.sum()) + 2.0
        else:
            variance_max = novelty_max = 1.0
        external = self.external_reward_range if self.external_reward is not None else 0.0
        weights = self.weights
        return weights.variance * variance_max + weights.novelty * novelty_max + weights.external * external

    def intrinsic_rewards(self, states: Tensor, actions: Tensor, prediction=None) -> IntrinsicRewards:
        """D(s, a) and delta(s, a) for states [B, S, F], actions [B, S] (zeros for a zero weight)."""
        zeros = torch.zeros(actions.shape, device=states.device)
        variance = novelty = zeros
        if self.weights.variance > 0:
            variance = self.variance(prediction if prediction is not None else self.model.predict(states, actions))
        if self.weights.novelty > 0:
            novelty = self.novelty(states, actions)
        return IntrinsicRewards(variance, novelty)

    def variance(self, prediction: FactoredPrediction) -> Tensor:
        """D(s, a) of a prediction's queries, [B, S]."""
        outcomes = prediction.outcomes
        if outcomes is not None and outcomes.levels is not None:  # a dependent model's chain
            batch, queries = outcomes.probs.shape[:2]
            class_mask = prediction.class_mask.repeat_interleave(queries, dim=0)
            return chain_variance_reward(outcomes.levels, class_mask, scale=self.reward_scale).view(batch, queries)
        if prediction.tree_probs is None:
            raise ValueError("the variance reward needs every tree's distribution; this prediction is mean-only")
        return variance_reward(prediction.tree_probs, prediction.class_mask, scale=self.reward_scale,
                               row_keys=prediction.row_keys)

    def novelty(self, states: Tensor, actions: Tensor) -> Tensor:
        """delta(s, a) against the seen state-actions, [B, S]: states [B, S, F], actions [B, S]."""
        return novelty_reward(states, actions, self.seen.by_action, self.seen.rows_per_action, self.feature_range,
                              self.reward_scale)

    # ---- keeping the cache valid ------------------------------------------------------------

    def on_model_change(self, changed: Tensor) -> None:
        """The models of trials changed [B] bool: their cached predictions are void."""
        if self.cache is not None:
            self.cache.invalidate(changed)

    def on_experience(self, states: Tensor, actions: Tensor, is_new: Tensor | None = None) -> None:
        """A state-action per trial (states [B, F], actions [B]) joined the seen set (where is_new
        [B] bool, the seen set's answer; None: everywhere): the cached novelty of every entry
        becomes min(old, distance to it). Call it after `on_model_change`: only the trials whose
        cache still holds entries are searched."""
        cache = self.cache
        if cache is None or self.weights.novelty <= 0:
            return
        joined = torch.ones(states.shape[0], dtype=torch.bool, device=states.device) if is_new is None else is_new
        trials = (joined & (cache.table.size > 0)).nonzero().squeeze(1)
        if trials.numel() == 0:
            return
        joined_pairs, rows_per_action = pairs_by_action(states[trials], actions[trials], self.model.num_actions)
        # Only the entries the tables hold, each trial's first `size` rows.
        rows, real = cache.table.rows_in_use(trials)
        entry = cache.entry(trials[:, None], rows).view(-1)
        entry_states = _entries(cache.states).index_select(0, entry).view(*rows.shape, -1)
        # The padding rows ask with no action (-1), so that they join no action's block of the search.
        entry_actions = torch.where(real, _entries(cache.actions).index_select(0, entry).view(rows.shape), -1)
        distance = novelty_reward(entry_states, entry_actions, joined_pairs, rows_per_action, self.feature_range,
                                  self.reward_scale).view(-1)
        novelty = _entries(cache.novelty)
        updated = torch.minimum(novelty.index_select(0, entry), distance)
        real = real.view(-1)
        novelty.index_copy_(0, entry[real], updated[real])

    # ---- the planner's step -----------------------------------------------------------------

    def step(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor | None]:
        if self.cache is None:
            prediction = self.model.predict(states, actions)
            intrinsic = self.intrinsic_rewards(states, actions, prediction)
            next_states = _sample(prediction, states, generator)
        else:
            sampling, intrinsic = self._cached(states, actions)
            next_states = self._sample_cached(sampling, states, generator)
        next_states = self._in_range(next_states, states)
        external = torch.zeros_like(intrinsic.variance)
        if self.external_reward is not None and self.weights.external > 0:
            external = self.external_reward(states, actions, next_states)
        return next_states, planning_reward(self.weights, intrinsic.variance, intrinsic.novelty, external), \
            self._ended(states, actions, generator)

    def _ended(self, states: Tensor, actions: Tensor, generator: torch.Generator) -> Tensor | None:
        """Whether each imagined step ends its episode [B, S], drawn from the model's terminal
        probability (None, and no draw, while the model predicts no termination)."""
        terminal = self.model.terminal_probability(states, actions)
        if terminal is None:
            return None
        return torch.rand(terminal.shape, generator=generator, device=terminal.device) < terminal

    def _in_range(self, next_states: Tensor, states: Tensor) -> Tensor:
        """next_states [B, S, F] with the `out_of_range` rule applied."""
        if self.out_of_range == "clamp":
            return torch.maximum(torch.minimum(next_states, self.feature_high), self.feature_low)
        outside = ((next_states < self.feature_low) | (next_states > self.feature_high)).any(-1, keepdim=True)
        return torch.where(outside, states, next_states)

    def _cached(self, states: Tensor, actions: Tensor) -> tuple[dict[str, Tensor], IntrinsicRewards]:
        """What sampling needs (each sampling table's entries of the queries, name -> [B, S, ...])
        and the rewards of states [B, S, F], actions [B, S] from the cache, asking the model only
        about the pairs it does not hold: each new pair once (a repeat in the batch reads the entry
        its first wrote), and where a trial's table is full every query it could not keep, which
        is answered all the same."""
        cache = self.cache
        values = self.model.vocabulary.change_values()
        if values.shape[-1] != cache.num_classes:  # the vocabulary grew: start afresh
            cache.restart(values.shape[-1])
        keys = state_action_codes(states, actions)
        # One insert finds the hits and adds the misses (the first of repeats in the batch; a
        # repeat gets the same slot, -1 where the trial's table is full).
        slots, added = cache.table.insert(keys)
        rows = cache.table.rows(slots)
        asked = added | (slots < 0)  # the queries the model is asked about
        most_asked = int(asked.sum(dim=1).max())
        if most_asked:
            # Each trial's asked queries first, padded to the most any trial asks, for the
            # novelty search; the model is given the asked ones only.
            order = torch.argsort(asked.to(torch.int8), dim=1, descending=True, stable=True)[:, :most_asked]
            query_states = states.gather(1, order[..., None].expand(-1, -1, states.shape[-1]))
            query_actions = actions.gather(1, order)
            is_asked = asked.gather(1, order)  # [B, most_asked]
            asked_trial = is_asked.nonzero()[:, 0]  # [M], nondecreasing
            prediction = self.model.predict_pairs(asked_trial, query_states[is_asked], query_actions[is_asked])
            computed = _sampling_tables(prediction)  # name -> [M, ...]
            variance = novelty = torch.zeros(asked_trial.shape, device=states.device)
            if self.weights.variance > 0:
                variance = self.variance(prediction)[:, 0]
            if self.weights.novelty > 0:
                novelty = self.novelty(query_states, query_actions)[is_asked]
            # The asked queries' answers are numbered in (trial, query) order, which the stable
            # sort kept. Each new entry is written once, by the query that added it.
            answer_index = (asked.view(-1).cumsum(0) - 1).view_as(asked)
            trial, query = added.nonzero(as_tuple=True)
            at, computed_at = cache.entry(trial, rows[trial, query]), answer_index[trial, query]
            new_entries = [
                (cache.states, states[trial, query]),
                (cache.actions, actions[trial, query]),
                (cache.variance, variance.index_select(0, computed_at)),
                (cache.novelty, novelty.index_select(0, computed_at)),
            ] + [
                (cache.fit_sampling(name, entries), entries.index_select(0, computed_at))
                for name, entries in computed.items()
            ]
            for table, entries in new_entries:
                _entries(table).index_copy_(0, at, _padded_to(entries, table.shape[2:]))
        entry = cache.entry(torch.arange(keys.shape[0], device=keys.device)[:, None], rows.clamp_min(0)).view(-1)
        names = ["variance", "novelty", *cache.sampling]
        tables = [cache.variance, cache.novelty, *cache.sampling.values()]
        answer = {
            name: _entries(table).index_select(0, entry).view(*rows.shape, *table.shape[2:])
            for name, table in zip(names, tables, strict=True)
        }
        if most_asked:
            unstored = slots < 0  # a full table kept no entry: answer from the model's answers
            if bool(unstored.any()):
                trial, query = unstored.nonzero(as_tuple=True)
                computed_at = answer_index[trial, query]
                computed.update(variance=variance, novelty=novelty)
                for name, table in answer.items():
                    table[trial, query] = _padded_to(computed[name][computed_at], table.shape[2:])
        sampling = {name: answer[name] for name in cache.sampling}
        return sampling, IntrinsicRewards(answer["variance"], answer["novelty"])

    def _sample_cached(self, sampling: dict[str, Tensor], states: Tensor, generator: torch.Generator) -> Tensor:
        """Next states [B, S, F] drawn from the cache's sampling entries of the queries (`_cached`)."""
        values = self.model.vocabulary.change_values()
        if "outcome_probs" in sampling:
            joint = JointOutcomes(sampling["outcome_classes"].long(), sampling["outcome_probs"])
            prediction = FactoredPrediction(None, values, self.model.vocabulary.class_mask(), outcomes=joint)
            return prediction.sample(states, generator)
        return _sample_every_class(sampling["cumulative_probs"], values, states, generator)


def _entries(table: Tensor) -> Tensor:
    """A cache table [R, B, ...] as its flat entries [R * B, ...] (a view: writes reach the table)."""
    return table.view(-1, *table.shape[2:])


def _padded_to(entries: Tensor, trailing: tuple[int, ...]) -> Tensor:
    """entries [M, ...] zero-padded at the end of each trailing dimension to `trailing`."""
    padding = [
        pad
        for have, want in zip(reversed(entries.shape[1:]), reversed(trailing), strict=True)
        for pad in (0, want - have)
    ]
    return torch.nn.functional.pad(entries, padding) if any(padding) else entries


def _sampling_tables(prediction: FactoredPrediction) -> dict[str, Tensor]:
    """What sampling a next state needs of each query of a one-query-per-row prediction [M, 1]:
    the running sums over the classes of the mean distributions [M, F, K] (their K is always the
    table's: the cache restarts when the vocabulary grows, and a running sum must not be
    zero-padded), or the outcome table (classes [M, O, F] stored in int16 where the vocabulary
    allows, probabilities [M, O])."""
    if prediction.outcomes is None:
        return {"cumulative_probs": prediction.mean()[:, 0].cumsum(dim=2)}
    classes = prediction.outcomes.classes[:, 0]
    small = prediction.change_values.shape[-1] <= torch.iinfo(torch.int16).max
    return {"outcome_classes": classes.to(torch.int16) if small else classes,
            "outcome_probs": prediction.outcomes.probs[:, 0]}


def _sample(prediction: FactoredPrediction, states: Tensor, generator: torch.Generator) -> Tensor:
    """Next states [B, S, F] of a prediction: one of a dependent prediction's outcomes, or each
    feature's change drawn from the mean [B, S, F, K]."""
    if prediction.outcomes is not None:
        return prediction.sample(states, generator)
    return _sample_every_class(prediction.mean().cumsum(dim=3), prediction.change_values, states, generator)


def _sample_every_class(cumulative: Tensor, change_values: Tensor, states: Tensor,
                        generator: torch.Generator) -> Tensor:
    """`sample_changes` with every class counted as possible (the padding's mass is 0)."""
    last_class = torch.full((1, 1, 1), change_values.shape[-1] - 1, device=cumulative.device)
    return sample_changes(cumulative, last_class, change_values, states, generator)
