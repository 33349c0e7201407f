"""Intelligent Adaptive Curiosity (IAC; Oudeyer, Kaplan & Hafner 2007, IEEE TEC 11(2)), the
paper's fourth baseline (section 4, agent 4).

IAC splits the sensorimotor space (state features, then the action index) into regions, learns a
predictor of the outcome in each region, and acts to maximise the *learning progress* of the
region its next sensorimotor point falls into: the decrease of the region's smoothed prediction
error over a delay. It does not plan (the paper's remark: it maximises the immediate reward).

* Memory. Every experience is an exemplar: its sensorimotor point x = (s, a) [D = F + 1], its
  outcome (the relative change s' - s, as per-feature change classes of a `ChangeVocabulary`),
  and the prediction error its region's predictor made on it *before* learning it.
* Regions. A binary tree per trial, stored as flat tensors [B, R] (split dimension, cut, first
  child; the second child is first + 1). A leaf that holds more than `split_threshold` exemplars
  splits, by the dimension and cut that minimise the size-weighted sum of the children's output
  variance, sum over children of |child| * Var(outputs), i.e. the children's summed squared
  deviations. The output is the relative change divided by each feature's range, so that every
  feature weighs alike. The children inherit their exemplars and so their part of the error curve.
* Predictor. A region predicts, for a query x, each feature's empirical distribution of the change
  among the region's exemplars nearest to x (L1 distance over range-scaled state features, with a
  different action counting more than any state distance; every exemplar at the minimal distance
  counts, so a seen (s, a) predicts its own empirical distribution). A region with no exemplar
  (only the root before any experience) predicts no change.
* Error. e = mean over features of 1 - P(observed change of feature i), under the region's
  predictor before the exemplar is added (the original uses the squared error of a regression
  predictor; this is its analogue for a predictor of distributions, and the same quantity the
  model accuracy metric measures).
* Learning progress of region r, with window w and delay d (original notation theta and tau):
  LP_r = mean(errors ranked d .. d+w-1 from the newest) - mean(errors ranked 0 .. w-1), over the
  region's error curve in time order; a region with at most d errors has LP 0 (no curve yet).
* Action choice: with probability `random_action_prob` a uniform random action; otherwise the
  action whose point (s, a) falls into the region of largest LP (ties uniform at random).

Everything is batched over trials; the loops are over tree depth (routing), split rounds and
query chunks (bounded memory), never over trials or exemplars.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.agents.base import Agent
from vanir_torch.agents.random_agent import uniform_actions
from vanir_torch.environment import EnvSpec
from vanir_torch.model.base import FactoredPrediction, TransitionModel, round_to_grid
from vanir_torch.model.factored import check_transition_args
from vanir_torch.model.vocabulary import ChangeVocabulary

_SAME_DISTANCE = 1e-6
"""Exemplars within this (range-scaled L1) distance of the nearest one count as equally near."""
_QUERY_BLOCK = 1 << 23
"""Elements of the [B, S, N, F] neighbour-count block computed at once (bounds predict's memory)."""


@dataclass(frozen=True)
class IACConfig:
    """Hyperparameters of IAC; the original values are from Oudeyer, Kaplan & Hafner (2007)."""

    split_threshold: int = 50
    """C1: a region with more exemplars splits (original 250, for runs of 10^5 steps; 50 gives
    some 20-40 regions in a 1000-step Light World run)."""
    smoothing_window: int = 10
    """theta: errors averaged into a smoothed error (original 25? unverified; scaled to regions of 25-50 exemplars)."""
    progress_delay: int = 10
    """tau: learning progress compares smoothed errors this many exemplars apart (original 15? unverified)."""
    random_action_prob: float = 0.35
    """epsilon: probability of a uniform random action (original 0.35? unverified)."""
    max_experiences: int = 4096
    """Exemplars stored per trial (preallocated); adding more raises ValueError."""
    initial_classes: int = 8
    """Initial capacity of each feature's change vocabulary (grows when needed)."""

    def __post_init__(self) -> None:
        if self.split_threshold < 1:
            raise ValueError(f"split_threshold must be >= 1, got {self.split_threshold}")
        if self.smoothing_window < 1:
            raise ValueError(f"smoothing_window must be >= 1, got {self.smoothing_window}")
        if self.progress_delay < 1:
            raise ValueError(f"progress_delay must be >= 1, got {self.progress_delay}")
        if not 0.0 <= self.random_action_prob <= 1.0:
            raise ValueError(f"random_action_prob must be in [0, 1], got {self.random_action_prob}")
        if self.max_experiences < 1:
            raise ValueError(f"max_experiences must be >= 1, got {self.max_experiences}")
        if self.initial_classes < 1:
            raise ValueError(f"initial_classes must be >= 1, got {self.initial_classes}")


def best_split(inputs: Tensor, outputs: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The variance-minimising split of G exemplar sets at once.

    inputs [G, N, D], outputs [G, N, O], mask [G, N] bool (the exemplars of each set). For every
    dimension d and every cut between two consecutive distinct values of d in the set, the score is
    SSE(left) + SSE(right), the children's summed squared deviations of the outputs (= the
    size-weighted sum of their variances). Exact ties in the score go to the most balanced cut,
    then to the lowest dimension. Returns (dims [G] int64, cuts [G] float, found [G] bool); a set
    with no two distinct inputs has found False. A point goes left when x[dim] < cut.
    """
    groups, count, dims = inputs.shape
    if outputs.shape[:2] != (groups, count) or mask.shape != (groups, count):
        raise ValueError(f"outputs [G, N, O] and mask [G, N] must match inputs {tuple(inputs.shape)}, "
                         f"got {tuple(outputs.shape)} and {tuple(mask.shape)}")
    if count < 2:
        zeros = torch.zeros(groups, dtype=torch.int64, device=inputs.device)
        none_found = torch.zeros(groups, dtype=torch.bool, device=inputs.device)
        return zeros, torch.zeros(groups, device=inputs.device), none_found
    values = torch.where(mask.unsqueeze(2), inputs.double(), torch.full_like(inputs, float("inf"), dtype=torch.float64))
    sorted_values, order = values.sort(dim=1)  # [G, N, D]; the set's exemplars first
    y = (outputs.double() * mask.unsqueeze(2)).unsqueeze(1).expand(groups, dims, count, outputs.shape[2])
    y = y.gather(2, order.transpose(1, 2).unsqueeze(3).expand_as(y))  # [G, D, N, O], sorted by dim d
    prefix_sum = y.cumsum(dim=2)[:, :, :-1]  # left child after cut position j = 0..N-2
    prefix_square = (y * y).sum(dim=3).cumsum(dim=2)[:, :, :-1]  # [G, D, N-1]
    total_sum, total_square = y.sum(dim=2, keepdim=True), (y * y).sum(dim=(2, 3)).unsqueeze(2)
    size = mask.sum(dim=1).view(groups, 1, 1).double()
    left_size = torch.arange(1, count, device=inputs.device, dtype=torch.float64)
    right_size = (size - left_size).clamp_min(1)
    left_sse = prefix_square - (prefix_sum * prefix_sum).sum(dim=3) / left_size
    right_sum = total_sum - prefix_sum
    right_sse = (total_square - prefix_square) - (right_sum * right_sum).sum(dim=3) / right_size
    score = left_sse + right_sse  # [G, D, N-1]
    lower, upper = sorted_values[:, :-1].transpose(1, 2), sorted_values[:, 1:].transpose(1, 2)  # [G, D, N-1]
    valid = (left_size < size) & (lower < upper)
    score = torch.where(valid, score, torch.full_like(score, float("inf")))
    best = score.flatten(1).min(dim=1).values.view(groups, 1, 1)
    tied = valid & (score <= best + 1e-9 * (1.0 + best.abs()))  # float noise of equal scores
    imbalance = (2 * left_size - size).abs()
    choice = torch.where(tied, imbalance, torch.full_like(imbalance, float("inf"))).flatten(1).argmin(dim=1)
    dim, position = choice // (count - 1), choice % (count - 1)
    rows = torch.arange(groups, device=inputs.device)
    cuts = ((lower[rows, dim, position] + upper[rows, dim, position]) / 2).to(inputs.dtype)
    return dim, cuts, valid.flatten(1).any(dim=1)


def learning_progress(errors: Tensor, regions: Tensor, num_regions: int, window: int, delay: int) -> Tensor:
    """The learning progress [B, R] of every region from the error curves.

    errors [B, N] in time order, regions [B, N] the region (0 .. R-1) each error belongs to. With
    the errors of region r ranked from the newest (0), LP_r = mean(ranks delay .. delay+window-1)
    - mean(ranks 0 .. window-1): positive while the region's error decreases. A region with at
    most `delay` errors has LP 0.
    """
    if errors.shape != regions.shape or errors.dim() != 2:
        raise ValueError(
            f"errors and regions must both be [B, N], got {tuple(errors.shape)} and {tuple(regions.shape)}"
        )
    batch, count = errors.shape
    zeros = torch.zeros(batch, num_regions, dtype=errors.dtype, device=errors.device)
    if count == 0:
        return zeros
    time = torch.arange(count, device=errors.device)
    order = (regions * count + time).argsort(dim=1)  # by region, then time
    sorted_regions, sorted_errors = regions.gather(1, order), errors.gather(1, order)
    sizes = torch.zeros(batch, num_regions, dtype=torch.int64, device=errors.device)
    sizes.scatter_add_(1, regions, torch.ones_like(regions))
    start = sizes.cumsum(dim=1) - sizes  # where each region's run begins in the sorted order
    rank = start.gather(1, sorted_regions) + sizes.gather(1, sorted_regions) - 1 - time  # 0 = newest

    def window_mean(first_rank: int) -> Tensor:
        inside = ((rank >= first_rank) & (rank < first_rank + window)).to(errors.dtype)
        total = zeros.clone().scatter_add_(1, sorted_regions, sorted_errors * inside)
        return total / zeros.clone().scatter_add_(1, sorted_regions, inside).clamp_min(1)

    progress = window_mean(delay) - window_mean(0)
    return torch.where(sizes > delay, progress, zeros)


def greedy_actions(progress: Tensor, random_action_prob: float, generator: torch.Generator) -> Tensor:
    """progress [B, A] -> actions [B]: argmax (ties uniform), or w.p. `random_action_prob` uniform."""
    batch, num_actions = progress.shape
    device = generator.device
    keys = torch.rand(batch, num_actions, generator=generator, device=device).to(progress.device)
    is_best = progress == progress.max(dim=1, keepdim=True).values
    greedy = torch.where(is_best, keys, torch.full_like(keys, -1.0)).argmax(dim=1)
    explore = (torch.rand(batch, generator=generator, device=device) < random_action_prob).to(progress.device)
    return torch.where(explore, uniform_actions(batch, num_actions, generator, progress.device), greedy)


class RegionTreeModel(TransitionModel):
    """IAC's region tree, exemplar memory and region predictors for B trials (see the module docs).

    As a `TransitionModel` it predicts, m = 1, each feature's nearest-exemplar distribution of the
    change in the query's leaf region.
    """

    def __init__(
        self, config: IACConfig, num_trials: int, num_features: int, num_actions: int, feature_low: Tensor,
        feature_high: Tensor, device: torch.device | str = "cpu",
    ) -> None:
        if min(num_trials, num_features, num_actions) < 1:
            raise ValueError(
                f"num_trials, num_features, num_actions must be >= 1, got {num_trials}, {num_features}, {num_actions}"
            )
        self.config = config
        self.device = torch.device(device)
        self.num_trials, self.num_features, self.num_actions = num_trials, num_features, num_actions
        self.feature_low = torch.as_tensor(feature_low, dtype=torch.float32, device=self.device)
        self.feature_high = torch.as_tensor(feature_high, dtype=torch.float32, device=self.device)
        if self.feature_low.shape != (num_features,) or self.feature_high.shape != (num_features,):
            raise ValueError(f"feature_low and feature_high must be [F={num_features}]")
        self.feature_scale = (self.feature_high - self.feature_low).clamp_min(1e-6)  # [F]
        capacity = config.max_experiences
        self.points = torch.zeros(num_trials, capacity, num_features + 1, device=self.device)
        """[B, N, D] the exemplars' sensorimotor points (state features, then the action index)."""
        self.outputs = torch.zeros(num_trials, capacity, num_features, device=self.device)
        """[B, N, F] the relative changes divided by the feature ranges (the split criterion's outputs)."""
        self.targets = torch.zeros(num_trials, capacity, num_features, dtype=torch.int64, device=self.device)
        """[B, N, F] the change class of each feature."""
        self.errors = torch.zeros(num_trials, capacity, device=self.device)
        """[B, N] each exemplar's prediction error before it was learned (the error curves)."""
        self.regions = torch.zeros(num_trials, capacity, dtype=torch.int64, device=self.device)
        """[B, N] the leaf region of each exemplar."""
        nodes = 2 * capacity + 1  # every split needs a leaf of >= 2 exemplars, so < N splits
        self.split_dim = torch.full((num_trials, nodes), -1, dtype=torch.int64, device=self.device)
        """[B, R] the dimension a node splits on, -1 for a leaf."""
        self.cut = torch.zeros(num_trials, nodes, device=self.device)
        """[B, R] a point goes to the first child when x[split_dim] < cut."""
        self.first_child = torch.full((num_trials, nodes), -1, dtype=torch.int64, device=self.device)
        """[B, R] the first child's id (the second is first + 1)."""
        self.node_depth = torch.zeros(num_trials, nodes, dtype=torch.int64, device=self.device)
        """[B, R] each node's depth (the root is 0)."""
        self.num_nodes = torch.ones(num_trials, dtype=torch.int64, device=self.device)
        self.depth = 0
        """the deepest leaf of any trial: the number of routing steps."""
        self.vocabulary = ChangeVocabulary(num_trials, num_features, config.initial_classes, self.device)
        self.num_experiences = 0
        self._fitted_experiences = 0
        self._pending = torch.zeros(num_trials, nodes, dtype=torch.bool, device=self.device)  # leaves to check

    # ---------------------------------------------------------------- regions
    def sensorimotor_points(self, states: Tensor, actions: Tensor) -> Tensor:
        """states [..., F], actions [...] -> points [..., F + 1]."""
        return torch.cat([states.float(), actions.unsqueeze(-1).float()], dim=-1)

    def route(self, points: Tensor) -> Tensor:
        """points [B, S, D] -> the leaf region of each point [B, S]."""
        node = torch.zeros(points.shape[:2], dtype=torch.int64, device=self.device)
        for _ in range(self.depth):
            dim = self.split_dim.gather(1, node)
            value = points.gather(2, dim.clamp_min(0).unsqueeze(2)).squeeze(2)
            child = self.first_child.gather(1, node) + (value >= self.cut.gather(1, node)).long()
            node = torch.where(dim < 0, node, child)
        return node

    def leaves(self, states: Tensor, actions: Tensor) -> Tensor:
        """states [B, S, F], actions [B, S] -> the leaf region of each state-action [B, S]."""
        return self.route(self.sensorimotor_points(states.to(self.device), actions.to(self.device)))

    def region_sizes(self) -> Tensor:
        """[B, R] exemplars per node (0 for inner nodes and unused ids)."""
        sizes = torch.zeros_like(self.split_dim)
        regions = self.regions[:, : self.num_experiences]
        return sizes.scatter_add_(1, regions, torch.ones_like(regions))

    def num_leaves(self) -> Tensor:
        """[B] the number of regions (leaves) of each trial's tree."""
        return (self.num_nodes + 1) // 2

    def learning_progress(self) -> Tensor:
        """[B, R] the learning progress of every node (see `learning_progress`)."""
        count = self.num_experiences
        return learning_progress(
            self.errors[:, :count], self.regions[:, :count], self.split_dim.shape[1],
            self.config.smoothing_window, self.config.progress_delay,
        )

    # -------------------------------------------------------------- prediction
    def _region_probs(self, points: Tensor) -> Tensor:
        """points [B, S, D] -> each feature's nearest-exemplar change distribution [B, S, F, K]."""
        batch, queries, _ = points.shape
        features, classes, count = self.num_features, self.vocabulary.num_classes, self.num_experiences
        no_change = torch.zeros(batch, queries, features, classes, device=self.device)
        no_change[..., 0] = 1.0
        if count == 0:
            return no_change
        leaves = self.route(points)  # [B, S]
        known = self.points[:, :count]
        known_states = (known[..., :features] - self.feature_low) / self.feature_scale  # [B, N, F]
        query_states = (points[..., :features] - self.feature_low) / self.feature_scale
        other_action = float(features + 1)  # more than any scaled state distance (<= F)
        cells = (torch.arange(features, device=self.device) * classes + self.targets[:, :count]).view(batch, 1, -1)
        block = max(1, _QUERY_BLOCK // (batch * count * features))
        probs = []
        for begin in range(0, queries, block):
            end = min(queries, begin + block)
            distance = torch.cdist(query_states[:, begin:end], known_states, p=1)  # [B, s, N]
            distance = distance + other_action * (points[:, begin:end, -1:] != known[:, None, :, -1])
            in_region = leaves[:, begin:end, None] == self.regions[:, None, :count]
            distance = torch.where(in_region, distance, torch.full_like(distance, float("inf")))
            nearest = in_region & (distance <= distance.min(dim=2, keepdim=True).values + _SAME_DISTANCE)
            weights = nearest.float().unsqueeze(3).expand(-1, -1, -1, features).reshape(batch, end - begin, -1)
            counts = torch.zeros(batch, end - begin, features * classes, device=self.device)
            counts.scatter_add_(2, cells.expand(-1, end - begin, -1), weights)
            probs.append(counts.view(batch, end - begin, features, classes))
        counts = torch.cat(probs, dim=1)
        total = counts.sum(dim=3, keepdim=True)
        return torch.where(total > 0, counts / total.clamp_min(1), no_change)

    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        """states [B, S, F], actions [B, S] -> the leaf predictors' distributions, tree_probs [B, S, F, 1, K]."""
        check_transition_args(self, states, actions)
        if states.dim() != 3:
            raise ValueError(f"predict takes states [B, S, F], got {tuple(states.shape)}")
        probs = self._region_probs(self.sensorimotor_points(states.to(self.device), actions.to(self.device)))
        return FactoredPrediction(probs.unsqueeze(3), self.vocabulary.change_values(), self.vocabulary.class_mask())

    # ---------------------------------------------------------------- learning
    def add(self, states: Tensor, actions: Tensor, next_states: Tensor, terminated: Tensor | None = None,
            rewards: Tensor | None = None) -> None:
        """Record one experience per trial (states [B, F], actions [B], next_states [B, F]) with the
        error its region's predictor makes on it now. IAC has no terminal or reward model
        (`terminated` and `rewards` are ignored)."""
        check_transition_args(self, states, actions, next_states)
        if states.dim() != 2:
            raise ValueError(f"add takes one experience per trial, states [B, F], got {tuple(states.shape)}")
        states, actions, next_states = (t.to(self.device) for t in (states, actions, next_states))
        probs = self._region_probs(self.sensorimotor_points(states, actions).unsqueeze(1))[:, 0]  # [B, F, K]
        class_ids = self.vocabulary.encode(round_to_grid(next_states.float() - states.float()))  # [B, F]
        known = class_ids < probs.shape[2]  # a change never seen before had probability 0
        observed = probs.gather(2, class_ids.clamp_max(probs.shape[2] - 1).unsqueeze(2)).squeeze(2) * known
        self.record(states, actions, next_states, errors=(1.0 - observed).mean(dim=1))

    def record(self, states: Tensor, actions: Tensor, next_states: Tensor, errors: Tensor) -> None:
        """Store one exemplar per trial with the given prediction errors [B] (`add` computes them;
        this entry point lets a caller supply its own, e.g. a hand-made error curve)."""
        check_transition_args(self, states, actions, next_states)
        if errors.shape != (self.num_trials,):
            raise ValueError(f"errors must be [B={self.num_trials}], got shape {tuple(errors.shape)}")
        index = self.num_experiences
        if index >= self.config.max_experiences:
            raise ValueError(f"model is full: max_experiences={self.config.max_experiences} reached")
        states, actions, next_states = (t.to(self.device) for t in (states, actions, next_states))
        change = round_to_grid(next_states.float() - states.float())
        point = self.sensorimotor_points(states, actions)  # [B, D]
        leaf = self.route(point.unsqueeze(1))[:, 0]
        self.points[:, index] = point
        self.outputs[:, index] = change / self.feature_scale
        self.targets[:, index] = self.vocabulary.encode(change)
        self.errors[:, index] = errors.to(self.device, torch.float32)
        self.regions[:, index] = leaf
        self._pending[torch.arange(self.num_trials, device=self.device), leaf] = True
        self.num_experiences += 1

    def fit(self) -> Tensor:
        """Split every leaf that received exemplars and holds more than `split_threshold`; returns
        changed [B] (True where exemplars were added since the last fit: every exemplar changes
        its region's predictor)."""
        changed = self.num_experiences > self._fitted_experiences
        self._fitted_experiences = self.num_experiences
        rows = torch.arange(self.num_trials, device=self.device)
        while True:
            candidates = self._pending & (self.region_sizes() > self.config.split_threshold)
            self._pending &= candidates  # a leaf within the threshold needs no further check
            if not bool(candidates.any()):
                break
            # One leaf per trial per round: the fullest candidate.
            sizes = torch.where(candidates, self.region_sizes(), torch.zeros_like(self.split_dim))
            leaf = sizes.argmax(dim=1)  # [B]
            has_candidate = candidates.any(dim=1)
            self._pending[rows, leaf] &= ~has_candidate
            count = self.num_experiences
            members = (self.regions[:, :count] == leaf.unsqueeze(1)) & has_candidate.unsqueeze(1)  # [B, N]
            # Only the trials with a candidate search (usually one or two per step).
            searching = has_candidate.nonzero().squeeze(1)
            dim = torch.zeros_like(leaf)
            cut = torch.zeros(self.num_trials, device=self.device)
            split = torch.zeros_like(has_candidate)
            dim[searching], cut[searching], split[searching] = best_split(
                self.points[searching, :count], self.outputs[searching, :count], members[searching]
            )
            first = self.num_nodes
            self.split_dim[rows, leaf] = torch.where(split, dim, self.split_dim[rows, leaf])
            self.cut[rows, leaf] = torch.where(split, cut, self.cut[rows, leaf])
            self.first_child[rows, leaf] = torch.where(split, first, self.first_child[rows, leaf])
            self.num_nodes = self.num_nodes + 2 * split.long()
            moved = members & split.unsqueeze(1)
            value = self.points[:, :count].gather(2, dim.view(-1, 1, 1).expand(-1, count, 1)).squeeze(2)
            child = first.unsqueeze(1) + (value >= cut.unsqueeze(1)).long()
            self.regions[:, :count] = torch.where(moved, child, self.regions[:, :count])
            for child_id in (first[split], first[split] + 1):
                self.node_depth[rows[split], child_id] = self.node_depth[rows[split], leaf[split]] + 1
                # The children may still be too full (when fit runs rarely): check them next round.
                self._pending[rows[split], child_id] = True
            self.depth = int(self.node_depth.max())
        return torch.full((self.num_trials,), changed, dtype=torch.bool, device=self.device)


class IACAgent(Agent):
    """B IAC agents: greedy on the learning progress of the region each action leads into."""

    def __init__(
        self, config: IACConfig, spec: EnvSpec, num_trials: int, seed: int, device: torch.device | str = "cpu"
    ) -> None:
        """seed is unused: the region tree is deterministic given the experience, and the action
        choice draws from the generator handed to `act`."""
        if num_trials < 1:
            raise ValueError(f"num_trials must be >= 1, got {num_trials}")
        self.config, self.spec, self.num_trials = config, spec, num_trials
        self.device = torch.device(device)
        self.model = RegionTreeModel(
            config, num_trials, spec.num_features, spec.num_actions, spec.feature_low, spec.feature_high, self.device
        )
        self.learning = True
        self._last_log: dict[str, Tensor] = {}

    def set_task(self, external_reward, intrinsic: bool, learn: bool, planner=None, reward_range: float = 1.0) -> None:
        """IAC has no task reward to plan for; `learn=False` freezes the regions and predictors."""
        self.learning = learn

    def action_progress(self, states: Tensor) -> Tensor:
        """states [B, F] -> the learning progress [B, A] of the region each action falls into."""
        if states.dim() != 2 or states.shape != (self.num_trials, self.spec.num_features):
            raise ValueError(
                f"states must be [B={self.num_trials}, F={self.spec.num_features}], got shape {tuple(states.shape)}"
            )
        num_actions = self.spec.num_actions
        every_action = torch.arange(num_actions, device=self.device).expand(self.num_trials, num_actions)
        states = states.to(self.device).unsqueeze(1).expand(-1, num_actions, -1)
        leaves = self.model.leaves(states, every_action)  # [B, A]
        return self.model.learning_progress().gather(1, leaves)

    def act(self, states: Tensor, generator: torch.Generator) -> Tensor:
        progress = self.action_progress(states)
        actions = greedy_actions(progress, self.config.random_action_prob, generator)
        self._last_log = {
            "learning_progress": progress.gather(1, actions.unsqueeze(1))[:, 0],
            "num_regions": self.model.num_leaves().float(),
        }
        return actions

    def observe(self, states: Tensor, actions: Tensor, next_states: Tensor, rewards: Tensor,
                terminated: Tensor | None = None) -> None:
        if not self.learning:
            return
        self.model.add(states, actions, next_states, terminated, rewards)
        self.model.fit()

    def step_log(self) -> dict[str, Tensor]:
        """learning_progress [B] of the chosen action's region; num_regions [B] leaves of the tree."""
        return self._last_log
