"""The two intrinsic rewards of TEXPLORE-VANIR (paper section 3.2) and the planning reward.

* `variance_reward`: D(s, a), the disagreement of the trees of each feature's forest, as the sum of
  pairwise KL divergences between their predicted change distributions (paper eq. 3).
* `novelty_reward`: delta(s, a), the L1 distance from (s, a) to the nearest state-action the model
  was trained on (paper eq. 5).

The two intrinsic rewards come in two scales (`RewardScale`): `"literal"` is the paper's formula
as printed; `"texplore_code"` (the default, docs/algorithm.md) is the scaling of the authors' code
that produced the figures, which keeps both rewards in [0, 1] so that the coefficients v and n
mean the same thing in every domain (the variance reward while every positive tree probability is
at least the KL floor, 0.01: always for hard-forest leaves of up to 100 samples; below it a KL can
exceed log 100, in the authors' code too).

`LearnedTaskReward` is the other reward a planner may be given: a task reward the model learned.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal, get_args

import torch
from torch import Tensor

from vanir_torch.model.chain import ChainLevel

RewardScale = Literal["texplore_code", "literal"]
REWARD_SCALES: tuple[str, ...] = get_args(RewardScale)


def _check_scale(scale: str) -> None:
    if scale not in REWARD_SCALES:
        raise ValueError(f"unknown reward scale {scale!r}; allowed: {', '.join(REWARD_SCALES)}")


def variance_reward(
    tree_probs: Tensor,
    class_mask: Tensor,
    probability_floor: float = 0.01,
    scale: RewardScale = "texplore_code",
    row_keys: Tensor | None = None,
) -> Tensor:
    """D(s, a) for every query: tree_probs [B, S, F, m, K], class_mask [B, F, K] -> [B, S].

    Zeros are floored as in the authors' code: in KL(P_j || P_k), a class that P_j gives mass and
    P_k gives none counts with P_k = `probability_floor` (other probabilities are used as they are,
    nothing is renormalised), so every term is finite and D is exactly 0 when all trees predict the
    same distribution (even a stochastic one). With probabilities below the floor a feature's sum
    can dip under 0 (the authors' code would return it; that feature's term is then 0), and a KL
    can exceed log(1 / probability_floor) (e.g. a soft forest's, whose probabilities are never 0).
    `"literal"`: sum over features and ordered tree pairs (paper eq. 3). `"texplore_code"`: per
    feature the mean over the m(m-1) ordered pairs divided by log(1 / probability_floor) (the KL
    of a certain prediction from a tree that gives it no mass), then the mean over features.

    A (query, feature)'s term depends only on its m tree distributions and class mask, and a
    planner's queries land in few distinct leaf combinations (4% of the rows were distinct in a
    32 x 20 planning run), so each distinct row is computed once (`_distinct_rows`). row_keys
    [B, S, F] int64 (optional, `FactoredPrediction.row_keys`): rows with equal keys must be equal
    (a forest's leaf ids); rows are then grouped by key, without comparing their values.
    """
    _check_scale(scale)
    if not 0.0 < probability_floor < 1.0:
        raise ValueError(f"probability_floor must be in (0, 1), got {probability_floor}")
    batch, queries, features, num_trees, num_classes = tree_probs.shape
    rows = tree_probs.reshape(batch * queries * features, num_trees, num_classes)
    row_mask = class_mask[:, None].expand(batch, queries, features, num_classes).reshape(-1, num_classes)
    if row_keys is not None:
        if row_keys.shape != (batch, queries, features) or row_keys.dtype != torch.int64:
            raise ValueError(f"row_keys must be int64 [B, S, F] = {(batch, queries, features)}, "
                             f"got {row_keys.dtype} {tuple(row_keys.shape)}")
        first, inverse = _first_of_each(*torch.unique(row_keys.reshape(-1), return_inverse=True))
    else:
        first, inverse = _distinct_rows(rows, row_mask)
    pairwise_kl_sum = _pairwise_kl_sum(rows.index_select(0, first), row_mask.index_select(0, first), probability_floor)
    pairwise_kl_sum = pairwise_kl_sum.index_select(0, inverse).view(batch, queries, features)
    if scale == "literal":
        return pairwise_kl_sum.sum(dim=2)
    num_pairs = max(num_trees * (num_trees - 1), 1)
    per_feature = pairwise_kl_sum / (num_pairs * math.log(1.0 / probability_floor))
    return per_feature.mean(dim=2)


def chain_variance_reward(
    levels: list[ChainLevel],
    class_mask: Tensor,
    probability_floor: float = 0.01,
    scale: RewardScale = "texplore_code",
) -> Tensor:
    """D(s, a) of a dependent prediction (`chain.JointOutcomes.levels`): class_mask [Q, F, K]
    (each query's classes) -> [Q].

    A feature's trees there predict its change given the changes before it, so its term is the
    expected disagreement over those prefixes: each prefix's pairwise KL sum (floored as in
    `variance_reward`) weighted by the prefix's probability, as the authors' FactoredModel
    weighs each conditional's confidence by the probability of the path to it. The terms are
    then scaled and combined over features as in `variance_reward`."""
    _check_scale(scale)
    if not 0.0 < probability_floor < 1.0:
        raise ValueError(f"probability_floor must be in (0, 1), got {probability_floor}")
    num_queries, num_features, num_classes = class_mask.shape
    # Query-major [Q, F], so that each query's sum over features is the same whatever the number
    # of queries asked with it (the prediction cache asks only its new pairs).
    per_feature = torch.zeros(num_queries * num_features, device=class_mask.device)
    num_trees = levels[0].tree_probs.shape[1] if levels else 1
    if levels:  # every level's prefixes at once: rows [N, m, K] of all levels, and their (query, feature)
        known = max(level.tree_probs.shape[2] for level in levels)
        tree_probs = torch.cat([torch.nn.functional.pad(level.tree_probs, (0, known - level.tree_probs.shape[2]))
                                for level in levels])
        row = torch.cat([level.query * num_features + level.feature for level in levels])
        row_mask = class_mask.reshape(-1, num_classes).index_select(0, row)
        row_mask = torch.nn.functional.pad(row_mask, (0, max(known - num_classes, 0)))[:, :known]
        kl_sum = _pairwise_kl_sum(tree_probs, row_mask, probability_floor)
        per_feature.index_add_(0, row, torch.cat([level.prefix_probs for level in levels]) * kl_sum)
    per_feature = per_feature.view(num_queries, num_features)
    if scale == "literal":
        return per_feature.sum(dim=1)
    num_pairs = max(num_trees * (num_trees - 1), 1)
    return (per_feature / (num_pairs * math.log(1.0 / probability_floor))).mean(dim=1)


def _pairwise_kl_sum(tree_probs: Tensor, class_mask: Tensor, probability_floor: float) -> Tensor:
    """sum_j sum_k KL(P_j || P_k) of each row, zeros floored (see `variance_reward`): tree_probs
    [N, m, K], class_mask [N, K] -> [N]."""
    probs = tree_probs * class_mask[:, None, :]  # padding classes: no mass in any tree
    # With L_k = log P_k, or log floor where P_k = 0: KL(P_j || P_k) = sum_c P_j(c) (L_j(c) - L_k(c))
    # (P_j's own zeros add nothing), and any common reference cancels, so with l_j = L_j - L_1,
    # for all ordered pairs at once sum_j sum_k KL = sum_c [m sum_j P_j l_j - (sum_j P_j)(sum_k l_k)].
    # Relative to the first tree the terms are small where trees nearly agree, and exactly 0 where
    # they agree.
    relative = torch.where(probs > 0, probs, probability_floor).log_()
    relative = relative.sub_(relative[:, :1].clone())
    num_trees = tree_probs.shape[1]
    self_term = torch.linalg.vecdot(probs, relative).sum(dim=1)  # [N]
    cross_term = torch.linalg.vecdot(probs.sum(dim=1), relative.sum(dim=1))  # [N]
    return (num_trees * self_term - cross_term).clamp_min(0.0)


def _distinct_rows(rows: Tensor, row_mask: Tensor) -> tuple[Tensor, Tensor]:
    """One representative per distinct (rows [N, m, K], row_mask [N, K]) row: first [U], the
    first row of each, and inverse [N], each row's representative's position in `first`.

    Rows are grouped by a random projection of their values and mask (one matrix-vector product),
    then every row is checked against its representative, so a collision (never seen) can only
    cost the saving: no row is merged with a different one."""
    count = rows.shape[0]
    values = torch.cat([rows.reshape(count, rows.shape[1] * rows.shape[2]), row_mask.to(rows.dtype)], dim=1).double()
    projected = values @ _projection(values.shape[1], values.device)
    first, inverse = _first_of_each(*torch.unique(projected, return_inverse=True))
    representative = first.index_select(0, inverse)
    if not (
        torch.equal(rows.index_select(0, representative), rows)
        and torch.equal(row_mask.index_select(0, representative), row_mask)
    ):
        positions = torch.arange(count, device=rows.device)
        return positions, positions
    return first, inverse


def _first_of_each(keys: Tensor, inverse: Tensor) -> tuple[Tensor, Tensor]:
    """`torch.unique`'s (keys [U], inverse [N]) -> (first [U], the first row of each key; inverse)."""
    positions = torch.arange(inverse.numel(), device=inverse.device)
    first = torch.full((keys.numel(),), inverse.numel(), dtype=torch.int64, device=inverse.device)
    return first.scatter_reduce(0, inverse, positions, reduce="amin"), inverse


@functools.lru_cache(maxsize=16)
def _projection(size: int, device: torch.device) -> Tensor:
    """A fixed random float64 vector [size] on `device` (made once per size: the planner's hot path)."""
    return torch.rand(size, generator=torch.Generator().manual_seed(0), dtype=torch.float64).to(device)


def novelty_reward(
    query_states: Tensor,
    query_actions: Tensor,
    seen_by_action: Tensor,
    rows_per_action: list[int],
    feature_range: Tensor,
    scale: RewardScale = "texplore_code",
) -> Tensor:
    """delta(s, a) for every query: the L1 distance to the nearest seen state-action, [B, S].

    query_states [B, S, F], query_actions [B, S]; the seen set grouped by action
    (`SeenStateActions.by_action`): seen_by_action [B, A', C, F], trial b's seen states of action a
    in seen_by_action[b, a] and +inf in its unused rows, rows_per_action [A'] the rows worth
    reading per action; feature_range [F] (high - low).
    `"texplore_code"`: only seen pairs with the query's action, each feature difference divided by
    its range, the sum divided by the number of features, at most 1 (so delta lies in [0, 1]).
    `"literal"` (paper eq. 5): L1 over <s, a> with the action one-hot, so a seen pair of another
    action lies 2 farther (a query action < 0 or beyond A' is another action to every pair), at
    most sum(feature_range) + 2.
    With nothing seen to compare with (under `"texplore_code"`: nothing of the query's action, or
    an action < 0 or beyond A'), delta is the largest distance the scale allows.

    A `"texplore_code"` query is only compared with its own action's pairs, so the queries are
    sorted by action and each action's queries searched against that action's rows alone: one
    `cdist` per action (a Python loop over the A actions, not over data) instead of one over every
    seen pair with the other actions masked out (half the time in a 32 x 20 planning run). A
    `"literal"` query is searched against every action's rows, the other actions' 2 farther.
    """
    _check_scale(scale)
    seen_by_action = seen_by_action.to(query_states.dtype)  # the seen set is float32; a query may not be
    if scale == "literal":
        return _nearest_over_actions(query_states, query_actions, seen_by_action, rows_per_action,
                                     largest=feature_range.sum() + 2.0)
    range_safe = torch.where(feature_range > 0, feature_range, torch.ones_like(feature_range))
    nearest = _nearest_of_own_action(query_states / range_safe, query_actions, seen_by_action, rows_per_action,
                                     range_safe)
    return (nearest / query_states.shape[-1]).clamp_max(1.0)


def _nearest_over_actions(query_states: Tensor, query_actions: Tensor, seen_by_action: Tensor,
                          rows_per_action: list[int], largest: Tensor) -> Tensor:
    """`"literal"` delta [B, S]: the minimum over actions a of the L1 distance to a's seen states,
    plus 2 for a's one-hot where a is not the query's action."""
    nearest = query_states.new_full(query_actions.shape, math.inf)
    for action, rows in enumerate(rows_per_action):
        if rows == 0:
            continue
        distance = torch.cdist(query_states, seen_by_action[:, action, :rows], p=1.0).amin(dim=2)
        nearest = torch.minimum(nearest, torch.where(query_actions == action, distance, distance + 2.0))
    return nearest.clamp_max(largest)


def _nearest_of_own_action(points: Tensor, query_actions: Tensor, seen_by_action: Tensor, rows_per_action: list[int],
                           range_safe: Tensor) -> Tensor:
    """Each query point's L1 distance [B, S] to the nearest seen state of its own action (states
    divided by range_safe), +inf where its action has none."""
    batch, num_queries, num_features = points.shape
    device = points.device
    num_known = len(rows_per_action)
    # Queries in action order within each trial; those of an action no trial has seen (or of no
    # action at all, < 0) are last, as novel as can be.
    query_actions = query_actions.long()
    action_key = torch.where((query_actions >= 0) & (query_actions < num_known), query_actions, num_known)
    order = torch.argsort(action_key, dim=1, stable=True)
    per_action = torch.zeros(batch, num_known + 1, dtype=torch.int64, device=device)
    per_action.scatter_add_(1, action_key, torch.ones_like(action_key))
    first = per_action.cumsum(dim=1) - per_action  # [B, A' + 1]: each action's first sorted query
    most_queries = per_action.amax(dim=0).tolist()
    # Each action's queries as one padded block [B, A', W]: the sorted positions of its queries in
    # each trial, num_queries (padding) past the trial's own; the blocks' points are gathered
    # once for all actions.
    widest = max(most_queries[:num_known], default=0)
    rank = torch.arange(widest, device=device)
    position = torch.where(rank < per_action[:, :num_known, None], first[:, :num_known, None] + rank, num_queries)
    position = position.view(batch, -1)
    query = order.gather(1, position.clamp_max(num_queries - 1))  # the query at each block slot
    points = points.gather(1, query[..., None].expand(-1, -1, num_features))
    points = points.view(batch, num_known, widest, num_features)
    nearest = points.new_full((batch, num_known, widest), math.inf)
    # most_queries has one entry more than rows_per_action, key num_known's (no known action): left novel.
    for action, (queries, rows) in enumerate(zip(most_queries, rows_per_action, strict=False)):
        if queries == 0 or rows == 0:
            continue
        seen_points = seen_by_action[:, action, :rows] / range_safe
        nearest[:, action, :queries] = torch.cdist(points[:, action, :queries], seen_points, p=1.0).amin(dim=2)
    # Back to query order (the padding writes to column num_queries, dropped).
    by_query = nearest.new_full((batch, num_queries + 1), math.inf)
    target = torch.where(position < num_queries, query, num_queries)
    return by_query.scatter_(1, target, nearest.view(batch, -1))[:, :num_queries]


MAX_REWARD_WEIGHT = 1e6


@dataclass(frozen=True)
class RewardWeights:
    """The coefficients of the planning reward v * D + n * delta + external (paper eqs. 4 and 6)."""

    variance: float = 1.0
    """v: weight of the variance (tree disagreement) reward."""
    novelty: float = 3.0
    """n: weight of the novelty reward; the paper's best agent uses v=1, n=3."""
    external: float = 1.0
    """weight of the task's external reward (0 in the exploration phase, which has none)."""

    def __post_init__(self) -> None:
        for name in ("variance", "novelty", "external"):
            value = getattr(self, name)
            # The planner's values are float32 sums over a horizon of 1 / (1 - gamma) steps.
            if not 0.0 <= value <= MAX_REWARD_WEIGHT:
                raise ValueError(f"reward weight {name} must be in [0, {MAX_REWARD_WEIGHT:g}], got {value}")


def planning_reward(weights: RewardWeights, variance: Tensor, novelty: Tensor, external: Tensor) -> Tensor:
    """The reward the planner maximises: v * D(s,a) + n * delta(s,a) + external(s,a,s')."""
    return weights.variance * variance + weights.novelty * novelty + weights.external * external


class LearnedTaskReward:
    """A task reward learned by a model (`TransitionModel.expected_reward`, e.g. the forest
    model's with `reward_model`), as a reward function of (s, a, s') for the planner: the
    expected reward of (s, a), 0 where the model has been shown no reward yet."""

    def __init__(self, model) -> None:
        self.model = model

    def __call__(self, states: Tensor, actions: Tensor, next_states: Tensor) -> Tensor:
        reward = self.model.expected_reward(states, actions)
        return torch.zeros(actions.shape, device=states.device) if reward is None else reward
