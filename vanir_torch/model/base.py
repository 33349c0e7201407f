"""The interfaces every model implements, so the planner, the rewards and the evaluation never
know which model they are talking to.

Two roles:

* `Forest`: G independent random forests at once (one per trial and state feature), each of m
  trees over D inputs predicting one of K classes. Hard (C4.5-style) trees and soft ones (the
  hard trees routed by sigmoids) implement it. A forest knows nothing of trials, features or Light World.
* `TransitionModel`: a factored model of P(s' | s, a) for a batch of B trials, predicting for
  every feature i a distribution over the relative change s'_i - s_i. The forest model and the
  tabular model implement it; its answer is a `FactoredPrediction`.

State values are float32. So that a state predicted by a model (s + change) is bit-identical to
the same state produced by an environment, values and changes are kept on a decimal grid:
`round_to_grid` rounds to `VALUE_DECIMALS` decimals (in float64, then back to float32), which
gives the nearest float32 to the decimal number, the same float that `(20 - d) / 20` gives.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.model.chain import JointOutcomes, outcome_changes, outcome_marginals, sample_outcomes

VALUE_DECIMALS = 6


def round_to_grid(values: Tensor) -> Tensor:
    """Round to `VALUE_DECIMALS` decimals; float32 in, float32 out (the arithmetic is float64)."""
    scale = 10.0**VALUE_DECIMALS
    return (torch.round(values.double() * scale) / scale).to(values.dtype)


class Forest(ABC):
    """G independent forests of `num_trees` trees each (G = trials x features).

    Groups may share their inputs: with `rows` [G] int64, group g reads inputs[rows[g]] (a trial's
    F forests read one copy of its experiences and queries). The fit hints `regrow` and `appended`
    and the prediction `memo` let a forest do less work; a forest may ignore them."""

    num_trees: int

    @abstractmethod
    def fit(
        self,
        inputs: Tensor,
        targets: Tensor,
        tree_mask: Tensor,
        class_mask: Tensor,
        seeds: Tensor,
        refit: Tensor | None = None,
        rows: Tensor | None = None,
        regrow: Tensor | None = None,
        appended: bool = False,
        input_mask: Tensor | None = None,
    ) -> None:
        """Fit every tree of the selected groups on its own subset of the experiences.

        inputs [G, N, D] float (may be an expanded view), or [R, N, D] with rows [G] (see the
        class), targets [G, N] int64 class ids, tree_mask [G, m, N] bool (experience n is in tree
        t's sample), class_mask [G, K] bool (classes that exist; targets only use these), seeds
        [G] int64 (each group's own random stream, so a group's trees do not depend on which other
        groups are fitted with it), refit [G] bool or None (None: all groups; otherwise the other
        groups keep their trees), input_mask [G, D] bool or None: the inputs each group's trees may
        use (None: all); a prediction then ignores the others' values. regrow [G, m] bool (with
        refit): only these trees of the refitted groups need regrowing; appended (with refit):
        since the last fit experiences were only appended.
        """

    @abstractmethod
    def predict(self, inputs: Tensor, rows: Tensor | None = None, memo=None) -> Tensor:
        """inputs [G, Q, D] (or [R, Q, D] with rows) -> class distributions [G, m, Q, K] of every
        tree (rows sum to 1). memo: a `QueryMemo` for queries that will be asked again."""

    def predict_mean(self, inputs: Tensor, rows: Tensor | None = None, memo=None) -> Tensor:
        """inputs as `predict` -> each forest's mean distribution [G, Q, K] (a forest may compute it
        without every tree's distribution)."""
        return self.predict(inputs, rows=rows, memo=memo).mean(dim=1)

    def predict_in_groups(self, inputs: Tensor, groups: Tensor) -> Tensor:
        """Each query asked of one group: inputs [Q, D], groups [Q] int64 -> every tree's class
        distribution [Q, m, K]. By default each group's queries are padded to the most any group
        has and sent to `predict`."""
        padded, rank = _padded_by(inputs, groups, self.num_groups)
        return self.predict(padded).permute(0, 2, 1, 3)[groups, rank]

    def predict_pairs_with_keys(self, inputs: Tensor, query_rows: Tensor, rows: Tensor) -> tuple[Tensor, Tensor | None]:
        """Each query asked of its own row's groups: inputs [Q, D], query_rows [Q] int64, rows [G]
        int64 (nondecreasing, every row the same number of groups G_r) -> every tree's class
        distribution [Q, G_r, m, K], and keys [Q, G_r] int64 equal where the distributions are
        (None: no keys). By default each row's queries are padded to the most any row has."""
        num_rows = int(rows.max()) + 1 if rows.numel() else 0
        padded, rank = _padded_by(inputs, query_rows, num_rows)
        probs = self.predict(padded, rows=rows)  # [G, m, P, K]
        groups_per_row = rows.numel() // max(num_rows, 1)
        probs = probs.view(num_rows, groups_per_row, *probs.shape[1:]).permute(0, 3, 1, 2, 4)  # [R, P, G_r, m, K]
        return probs[query_rows, rank], None

    @property
    @abstractmethod
    def num_groups(self) -> int:
        """G, the number of forests fitted (0 before the first fit)."""

    @abstractmethod
    def state_dict(self) -> dict[str, Tensor]:
        """The fitted trees as plain tensors (empty before the first fit)."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore trees saved by `state_dict` (into a forest built with the same config)."""


def fit_rows(inputs: Tensor, rows: Tensor | None, groups: int) -> tuple[Tensor, Tensor]:
    """`Forest.fit`'s inputs and the row [G] each group reads: rows as given, else group g reads
    inputs[g], or, for an expanded view (every group the same copy), the one copy, row 0."""
    if rows is None and groups > 1 and inputs.stride(0) == 0:
        return inputs[:1], torch.zeros(groups, dtype=torch.int64, device=inputs.device)
    if rows is None:
        return inputs, torch.arange(groups, device=inputs.device)
    return inputs, rows


def predict_rows(inputs: Tensor, rows: Tensor | None, groups: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """`Forest.predict`'s inputs (checked: [G, Q, D], or [R, Q, D] with rows [G]) on `device`, and
    the row [G] each group reads; an expanded view (every group the same queries) is read once."""
    if inputs.dim() != 3 or (rows is None and inputs.shape[0] != groups):
        raise ValueError(f"inputs must be [G={groups}, Q, D], got shape {tuple(inputs.shape)}")
    if rows is not None and rows.shape != (groups,):
        raise ValueError(f"rows must be [G={groups}], got shape {tuple(rows.shape)}")
    inputs = inputs.to(device)
    if inputs.shape[0] > 1 and inputs.stride(0) == 0:
        return inputs[:1], torch.zeros(groups, dtype=torch.int64, device=device)
    return inputs, torch.arange(groups, device=device) if rows is None else rows.to(device)


def checked_pair_rows(inputs: Tensor, query_rows: Tensor, rows: Tensor, groups: int,
                      device: torch.device) -> tuple[Tensor, Tensor, int]:
    """ValueError unless `predict_pairs_with_keys`' arguments are as it says (inputs [Q, D],
    query_rows [Q] nondecreasing row ids, rows [G] nondecreasing with the same number of groups in
    every row); returns rows and query_rows on `device`, and the number of rows R."""
    if inputs.dim() != 2 or query_rows.shape != inputs.shape[:1]:
        raise ValueError(
            f"inputs must be [Q, D] with query_rows [Q], got {tuple(inputs.shape)}, {tuple(query_rows.shape)}"
        )
    if rows.shape != (groups,):
        raise ValueError(f"rows must be [G={groups}], got shape {tuple(rows.shape)}")
    rows, query_rows = rows.to(device), query_rows.to(device)
    num_rows = int(rows[-1]) + 1  # the largest row, if rows are sorted (checked next)
    groups_per_row = torch.bincount(rows.clamp_min(0), minlength=num_rows)
    bad_rows = (rows[0] < 0) | (rows[1:] < rows[:-1]).any() | (groups_per_row != groups_per_row[0]).any()
    bad_queries = (query_rows[1:] < query_rows[:-1]).any() | ((query_rows < 0) | (query_rows >= num_rows)).any()
    bad_rows, bad_queries = torch.stack([bad_rows, bad_queries]).tolist()  # one host sync for both checks
    if bad_rows:
        raise ValueError("rows must be nondecreasing with the same number of groups in every row")
    if bad_queries:
        raise ValueError(f"query_rows must be nondecreasing row ids in [0, {num_rows})")
    return rows, query_rows, num_rows


def _padded_by(inputs: Tensor, owners: Tensor, num_owners: int) -> tuple[Tensor, Tensor]:
    """Queries inputs [Q, D] of owners [Q] as one padded [num_owners, most per owner, D] batch, and
    each query's rank [Q] among its owner's (its place in the padded batch)."""
    per_owner = torch.bincount(owners, minlength=num_owners)
    order = torch.argsort(owners, stable=True)
    rank = torch.empty_like(order)
    start = torch.cumsum(per_owner, 0) - per_owner
    rank[order] = torch.arange(owners.numel(), device=owners.device) - start[owners[order]]
    padded = inputs.new_zeros(num_owners, int(per_owner.max()) if owners.numel() else 0, inputs.shape[1])
    padded[owners, rank] = inputs
    return padded, rank


def sample_changes(cumulative: Tensor, last_class: Tensor, change_values: Tensor, states: Tensor,
                   generator: torch.Generator | None = None) -> Tensor:
    """Next states [B, S, F] of states [B, S, F], each feature's change class drawn from its
    distribution given as running sums over the classes, cumulative [B, S, F, K] (`cumsum`):
    change_values [B, F, K], and last_class (broadcast to [B, S, F]) the last class that exists.

    Inverse-CDF sampling: one uniform per feature, the first class whose cumulative mass passes
    it (cheaper than multinomial on many small rows): the number of cumulative sums <= the draw,
    a binary search as they never decrease. The last existing class takes any rounding shortfall
    of the cumulative sum."""
    draw = torch.rand(cumulative.shape[:3], generator=generator, device=cumulative.device, dtype=cumulative.dtype)
    drawn = torch.minimum(torch.searchsorted(cumulative, draw.unsqueeze(3), right=True).squeeze(3), last_class)
    change = change_values.unsqueeze(1).expand_as(cumulative).gather(3, drawn.unsqueeze(3)).squeeze(3)
    return round_to_grid(states + change)


@dataclass
class FactoredPrediction:
    """A model's answer for S state-actions in each of B trials.

    tree_probs [B, S, F, m, K]: each tree's distribution over the change classes of feature i
    (m = 1 for models without an ensemble), or None in a mean-only prediction
    (`TransitionModel.predict_mean`). change_values [B, F, K]: the change s'_i - s_i each class
    stands for (0 in padding). class_mask [B, F, K]: the classes that exist. mean_probs
    [B, S, F, K]: the forest prediction, computed from tree_probs when first asked for (so
    tree_probs must not change afterwards).
    row_keys [B, S, F] int64 or None: equal keys mark equal (tree_probs, class_mask) rows (a
    forest's leaf ids), so that per-row work is done once per distinct row.
    outcomes (a dependent model's prediction, `chain.JointOutcomes` [B, S, O, F]): the joint
    distribution over next states, which is then not the product of the features' marginals;
    tree_probs is None (each feature's trees are conditioned on the features before it: the
    chain's levels hold them), and mean() gives the marginals.
    """

    tree_probs: Tensor | None
    change_values: Tensor
    class_mask: Tensor
    mean_probs: Tensor | None = None
    row_keys: Tensor | None = None
    outcomes: JointOutcomes | None = None

    def __post_init__(self) -> None:
        if self.tree_probs is None and self.mean_probs is None and self.outcomes is None:
            raise ValueError("a FactoredPrediction needs tree_probs, mean_probs or outcomes")

    def mean(self) -> Tensor:
        """The forest prediction of each feature: the average of the trees' distributions (or a
        dependent prediction's marginals), [B, S, F, K]."""
        if self.mean_probs is None:  # once: scorers ask for it per metric
            if self.outcomes is not None:
                self.mean_probs = outcome_marginals(self.outcomes, self.change_values.shape[-1])
            else:
                self.mean_probs = self.tree_probs.mean(dim=3)
        return self.mean_probs

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Sample next states [B, S, F]: from the product of the per-feature mean predictions, or
        one of a dependent prediction's outcomes."""
        if self.outcomes is not None:
            classes = sample_outcomes(self.outcomes, generator)  # [B, S, F]
            change = self.change_values.unsqueeze(1).expand(*classes.shape, -1).gather(3, classes.unsqueeze(3))
            return round_to_grid(states + change.squeeze(3))
        last_class = (self.class_mask.sum(dim=2) - 1).unsqueeze(1)  # [B, 1, F]
        return sample_changes(self.mean().cumsum(dim=3), last_class, self.change_values, states, generator)

    def feature_probability(self, states: Tensor, next_states: Tensor) -> Tensor:
        """P(s'_i | s, a) of each feature under the mean prediction, [B, S, F].

        A change that is not in the vocabulary has probability 0.
        """
        change = round_to_grid(next_states - states)  # [B, S, F]
        matches = (change.unsqueeze(3) == self.change_values.unsqueeze(1)) & self.class_mask.unsqueeze(1)
        return (self.mean() * matches).sum(dim=3)

    def probability(self, states: Tensor, next_states: Tensor) -> Tensor:
        """P(s' | s, a), [B, S]: the product over features of the mean predictions, or a dependent
        prediction's probability of the outcome."""
        if self.outcomes is None:
            return self.feature_probability(states, next_states).prod(dim=2)
        change = round_to_grid(next_states - states)  # [B, S, F]
        matches = (outcome_changes(self.outcomes, self.change_values.unsqueeze(1)) == change.unsqueeze(2)).all(dim=3)
        return (self.outcomes.probs * matches).sum(dim=2)


@dataclass
class QueryMemo:
    """What a model computed for a query set that its caller will ask again (the accuracy probe's
    fixed sample), kept by the caller between calls: the model reuses the part still valid and
    recomputes the rest (a hard forest: the leaves of the trees not regrown since). Answers never
    depend on it, and a model may ignore it. Use one memo per query set: other queries (or another
    model) just replace its contents."""

    contents: object | None = None


class TransitionModel(ABC):
    """A factored model of P(s' | s, a) for B trials, learned from experience."""

    num_trials: int
    num_features: int
    num_actions: int
    num_trees: int = 1
    """trees per feature (the ensemble the variance reward compares; 1: no ensemble)."""
    caches_predictions: bool = False
    """whether a planner may cache its answers per (state, action) between fits: the model has a
    change `vocabulary` (values and class masks that only grow) and a ragged `predict_pairs`."""

    @abstractmethod
    def add(self, states: Tensor, actions: Tensor, next_states: Tensor, terminated: Tensor | None = None,
            rewards: Tensor | None = None) -> None:
        """Record one experience per trial: states [B, F], actions [B], next_states [B, F];
        terminated [B] bool where the step ended its episode (None: it did not); rewards [B] the
        env's reward. A model without a terminal or reward model ignores them."""

    @abstractmethod
    def fit(self) -> Tensor:
        """Bring the model up to date with the recorded experiences; returns changed [B] bool."""

    @abstractmethod
    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        """states [B, S, F], actions [B, S] -> the prediction for each state-action."""

    def predict_mean(self, states: Tensor, actions: Tensor, memo: QueryMemo | None = None) -> FactoredPrediction:
        """`predict` for what needs only the forest mean (scoring, sampling): its tree_probs may be
        None. A model may compute it more cheaply than `predict`, and reuse work kept in `memo`
        when the same queries come again; by default it is `predict`."""
        return self.predict(states, actions)

    def terminal_probability(self, states: Tensor, actions: Tensor) -> Tensor | None:
        """P(the episode terminates) [B, S] of states [B, S, F], actions [B, S]; None: the model
        predicts no termination (it has none, or has seen none)."""
        return None

    def expected_reward(self, states: Tensor, actions: Tensor) -> Tensor | None:
        """The learned expected reward [B, S] of states [B, S, F], actions [B, S]; None: the model
        learns no reward, or has been shown none but 0."""
        return None

    @property
    def learns_reward(self) -> bool:
        """whether `expected_reward` learns the env's reward (else it is always None)."""
        return False
