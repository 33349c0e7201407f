"""A dependent factored prediction: the next state's joint distribution by the chain rule.

A dependent model (`FactoredModelConfig.dependent`, the authors' FactoredModel `dep` option)
predicts each feature's change from the state-action and the changes of the features before it
in the chain's order, so that

    P(c | s, a) = prod_p P(c_order[p] | s, a, c_order[0], ..., c_order[p-1]).

A move's position change and the sensor changes it causes then come together, where independent
per-feature predictions combine into next states that no move produces.

`enumerate_chain` lists a query's possible next states with their probabilities, feature by
feature, as the authors' `FactoredModel::addFactorProb` does: a frontier of prefixes (the changes
of the features so far), each extended by every class its conditional gives mass. Unlike the
authors' recursion it keeps only the `max_outcomes` most likely prefixes at each step and
renormalises the kept outcomes at the end, so every query has a fixed-size outcome table (in a
Light World agent's model the outcomes past 16 carried 0.3% of the mass on average).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor


@dataclass
class ChainLevel:
    """One step of the chain: feature `feature`'s conditionals at the N live prefixes of the
    frontier. query [N]: each prefix's query; prefix_probs [N]: its probability; tree_probs
    [N, m, K]: every tree's distribution of the feature's change given the prefix."""

    feature: int
    query: Tensor
    prefix_probs: Tensor
    tree_probs: Tensor


@dataclass
class JointOutcomes:
    """The possible next states of Q queries: classes [Q, O, F] int64, the change class of every
    feature in each outcome; probs [Q, O], 0 for padding, each row summing to 1. levels: the
    chain's steps in order (for the variance reward), None when not kept."""

    classes: Tensor
    probs: Tensor
    levels: list[ChainLevel] | None = None

    def reshape(self, *batch: int) -> "JointOutcomes":
        """The tables with the query axis as `batch` (e.g. [B, S]); levels keep flat query ids."""
        return JointOutcomes(self.classes.reshape(*batch, *self.classes.shape[-2:]),
                             self.probs.reshape(*batch, self.probs.shape[-1]), self.levels)


Conditional = Callable[[int, Tensor, Tensor], Tensor]
"""conditional(p, rows [N, D + F], query [N]) -> tree_probs [N, m, K']: every tree's distribution
of the change of feature order[p] at N prefixes. A row is its query's `inputs` [D] followed by
the prefix's changes in chain order (the values of order[0], ..., order[p-1], then 0s)."""


def enumerate_chain(
    conditional: Conditional,
    order: list[int],
    inputs: Tensor,
    change_values: Tensor,
    class_mask: Tensor,
    max_outcomes: int,
    keep_levels: bool = False,
    tree_chains: int = 0,
) -> JointOutcomes:
    """The joint outcome table of Q queries: inputs [Q, D] (what the conditionals read besides
    the prefix), change_values and class_mask [Q, F, K] (each query's vocabulary), conditional:
    see `Conditional`; at most max_outcomes outcomes per query, the most likely (of equal ones,
    the lower prefix, then the lower class), renormalised.

    Prefixes with probability 0 are not asked about, so a query whose features are all certain
    costs one conditional per feature.

    tree_chains = 0: one chain of the trees' mean conditionals. tree_chains = m (the trees per
    forest): m chains, the t-th reading tree t of every feature alone, mixed with weight 1 / m;
    the frontier then starts with one prefix per tree, a prefix follows its tree's conditionals,
    and an outcome two trees' chains reach is listed once per tree (each with its share)."""
    num_queries, num_features, _ = change_values.shape
    device = inputs.device
    # The frontier, P prefixes per query: their changes in chain order [Q, P, p], each prefix's
    # parent in the previous frontier and its class of the feature just added, and the
    # probabilities [Q, P]. The outcomes' classes are read back through the parents at the end.
    chains = max(tree_chains, 1)
    prefix = inputs.new_zeros(num_queries, chains, 0)
    prefix_probs = torch.full((num_queries, chains), 1.0 / chains, device=device)
    tree = torch.arange(chains, device=device).expand(num_queries, -1)  # the tree each prefix follows
    parents, classes, levels = [], [], []
    for position, feature in enumerate(order):
        width = prefix_probs.shape[1]
        live = (prefix_probs > 0).view(-1).nonzero().squeeze(1)  # query-major: query ids nondecreasing
        query = live // width
        rows = torch.cat([
            inputs.index_select(0, query),
            prefix.reshape(num_queries * width, position).index_select(0, live),
            inputs.new_zeros(live.numel(), num_features - position),
        ], dim=1)
        tree_probs = conditional(position, rows, query)
        known = tree_probs.shape[2]
        live_probs = prefix_probs.view(-1).index_select(0, live)
        if tree_chains:
            own = tree.reshape(-1).index_select(0, live)
            followed = tree_probs.gather(1, own[:, None, None].expand(-1, 1, known)).squeeze(1)
        else:
            followed = tree_probs.mean(dim=1)
        mass = followed.mul_(class_mask[:, feature, :known].index_select(0, query)).mul_(live_probs[:, None])
        candidates = mass.new_zeros(num_queries * width, known).index_copy_(0, live, mass)
        top_probs, top = _most_likely(candidates.view(num_queries, width * known), max_outcomes)
        most = max(int((top_probs > 0).sum(dim=1).max()), 1) if num_queries else 1
        top_probs, top = top_probs[:, :most].contiguous(), top[:, :most]
        parent, new_class = top.div(known, rounding_mode="floor"), torch.where(top_probs > 0, top % known, 0)
        prefix = torch.cat([prefix.gather(1, parent[..., None].expand(-1, -1, position)),
                            change_values[:, feature].gather(1, new_class)[..., None]], dim=2)
        tree = tree.gather(1, parent)
        parents.append(parent)
        classes.append(new_class)
        if keep_levels:
            levels.append(ChainLevel(feature, query, live_probs, tree_probs))
        prefix_probs = top_probs
    # Each outcome's class of every feature, following the parents back from the last step.
    outcome_classes = torch.empty(num_queries, prefix_probs.shape[1], num_features, dtype=torch.int64, device=device)
    lineage = torch.arange(prefix_probs.shape[1], device=device).expand(num_queries, -1)
    for position in reversed(range(len(order))):
        outcome_classes[:, :, order[position]] = classes[position].gather(1, lineage)
        lineage = parents[position].gather(1, lineage)
    total = prefix_probs.sum(dim=1, keepdim=True)
    return JointOutcomes(outcome_classes, prefix_probs / total.clamp_min(1e-30), levels if keep_levels else None)


def _most_likely(candidates: Tensor, count: int) -> tuple[Tensor, Tensor]:
    """The `count` largest of each row of candidates [Q, C] (probabilities >= 0), largest first,
    equal ones in column order: (values [Q, count'], columns [Q, count']). A top-k of int64 keys
    (the float's bits, which order as the floats do, above the inverted column), not a sort."""
    columns = candidates.shape[1]
    inverted_column = columns - 1 - torch.arange(columns, device=candidates.device)
    keys = (candidates.view(torch.int32).to(torch.int64) << 32) | inverted_column
    top_keys = keys.topk(min(count, columns), dim=1).values
    top = columns - 1 - (top_keys & 0xFFFFFFFF)
    return candidates.gather(1, top), top


def outcome_changes(outcomes: JointOutcomes, change_values: Tensor) -> Tensor:
    """The change values [..., O, F] of the outcomes (classes [..., O, F]) under change_values
    [..., F, K] (the queries' vocabularies, broadcast over the outcome axis)."""
    return change_values.unsqueeze(-3).expand(*outcomes.classes.shape, change_values.shape[-1]).gather(
        -1, outcomes.classes.unsqueeze(-1)
    ).squeeze(-1)


def outcome_marginals(outcomes: JointOutcomes, num_classes: int) -> Tensor:
    """Each feature's marginal distribution [..., F, K] over its change classes."""
    marginals = torch.zeros(*outcomes.classes.shape[:-2], outcomes.classes.shape[-1], num_classes,
                            device=outcomes.probs.device)
    weights = outcomes.probs.unsqueeze(-1).expand_as(outcomes.classes)  # [..., O, F]
    return marginals.scatter_add_(-1, outcomes.classes.transpose(-1, -2), weights.transpose(-1, -2))


def sample_outcomes(outcomes: JointOutcomes, generator: torch.Generator | None = None) -> Tensor:
    """One outcome per query by inverse-CDF sampling: classes [..., F]."""
    cumulative = outcomes.probs.cumsum(dim=-1)
    draw = torch.rand(outcomes.probs.shape[:-1], generator=generator, device=outcomes.probs.device,
                      dtype=outcomes.probs.dtype)
    live = (outcomes.probs > 0).sum(dim=-1, keepdim=True) - 1  # the last live outcome takes any rounding
    drawn = torch.minimum((draw.unsqueeze(-1) >= cumulative).sum(dim=-1, keepdim=True), live.clamp_min(0))
    return outcomes.classes.gather(-2, drawn.unsqueeze(-1).expand(*drawn.shape, outcomes.classes.shape[-1])).squeeze(-2)
