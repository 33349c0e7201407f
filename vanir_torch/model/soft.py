"""Soft (differentiable) forests: G independent forests of complete binary soft trees, trained
together by gradient descent, that anneal into ordinary axis-aligned decision trees.

The model (docs/soft_trees.md). Every tree has a fixed depth d: I = 2^d - 1
internal nodes in heap order and L = 2^d leaves. Internal node i holds

* a feature selector, logits w_i [D]: the node tests the value v_i = softmax(w_i / T) . x, a
  convex mix of the inputs that becomes the single input argmax(w_i) as T -> 0;
* a threshold t_i: the sample goes right with probability sigmoid((v_i - t_i) / T), which
  becomes the hard test "right iff x_f > t_i" (C4.5's x <= v goes left) as T -> 0.

A sample reaches leaf l with the product of the routing probabilities on l's path; leaf l holds a
distribution softmax(leaf logits) over the K change classes, masked to the classes that exist.
A tree predicts the mixture of its leaves' distributions; it is trained on the cross-entropy of
that mixture over its own bag (tree_mask), while the temperature T anneals geometrically from
`temperature_start` to `temperature_end`. Inputs are normalised per group to [0, 1] by the range
observed in the data, so one temperature suits every input.

Why a learned selector and not a fixed random input per node: the hard trees choose each split's
input by information gain, and in Light World the change of a feature hinges on one or two
inputs out of D = 23 (the action's one-hot, a position). A random input per node would put the
relevant input on a root-to-leaf path of a depth-6 tree only by luck, wasting most of the 63
nodes; the learned selector lets gradient descent do the choosing the gain criterion does. Its
price is the [Q, D] x [D, m * I] product per group, a cost of the same order as the routing
itself (both touch G * m * Q * I numbers), so it is not what bounds the speed.

Everything is batched: parameters are stacked as [G, m, ...], one loss sums every tree of every
group, and the only Python loops run over optimiser steps and tree depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.model.base import Forest
from vanir_torch.model.random_streams import uniform

# Key constants that name the random streams of the initial parameters (see `_initial_parameters`).
_SELECTOR_STREAM = 1
_THRESHOLD_STREAM = 2


@dataclass(frozen=True)
class SoftForestConfig:
    """Hyperparameters of `SoftForest`."""

    depth: int = 6
    """Depth of every complete binary tree: 2^depth leaves; 64 leaves cover Light World's cases."""
    temperature_start: float = 1.0
    """Routing and selector temperature of a cold fit's first step: every sample reaches every leaf."""
    temperature_end: float = 0.003
    """Temperature of the last step and of `predict`; gaps of 1/20 of a range route 1 - 1e-4 hard."""
    steps: int = 300
    """Optimiser steps of a cold fit (full batch); enough to anneal and settle the leaves."""
    learning_rate: float = 0.05
    """Step size of the optimiser; thresholds live in [0, 1], so 0.05 moves them a grid gap a step."""
    optimiser: str = "adam"
    """'adam' (scale-free steps, so one rate fits selectors, thresholds and leaves) or 'sgd'."""
    warm_start: bool = False
    """A refit starts from the group's old splits (leaves reset); off: warm trees rarely add splits."""
    warm_start_steps: int = 100
    """Optimiser steps of a warm refit: a shorter anneal from `warm_start_temperature`."""
    warm_start_temperature: float = 0.05
    """First temperature of a warm refit: reheated enough to move splits, not to forget them."""
    selector_init_scale: float = 0.1
    """Std of the initial selector logits: near-uniform mixes, so no node commits to an input early."""

    def __post_init__(self) -> None:
        if not 1 <= self.depth <= 12:
            raise ValueError(f"depth must be in 1..12, got {self.depth}")
        for name in ("temperature_start", "temperature_end", "warm_start_temperature", "learning_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.temperature_end > self.temperature_start:
            raise ValueError(
                f"temperature_end must be <= temperature_start, got {self.temperature_end} > {self.temperature_start}"
            )
        if self.steps < 1 or self.warm_start_steps < 1:
            raise ValueError(f"steps and warm_start_steps must be >= 1, got {self.steps}, {self.warm_start_steps}")
        if self.optimiser not in ("adam", "sgd"):
            raise ValueError(f"optimiser must be 'adam' or 'sgd', got {self.optimiser!r}")
        if self.selector_init_scale < 0:
            raise ValueError(f"selector_init_scale must be >= 0, got {self.selector_init_scale}")


@dataclass
class _SoftTrees:
    """The parameters of G forests of m soft trees (I internal nodes, L leaves, D inputs, K classes).

    selector_logits [G, m, I, D], thresholds [G, m, I] (normalised input units), leaf_logits
    [G, m, L, K], class_mask [G, K], input_lower [G, D] and input_scale [G, D] (x_norm =
    (x - lower) * scale).
    """

    selector_logits: Tensor
    thresholds: Tensor
    leaf_logits: Tensor
    class_mask: Tensor
    input_lower: Tensor
    input_scale: Tensor

    def select(self, groups: Tensor) -> "_SoftTrees":
        """The trees of the given groups [G'] (copies)."""
        return _SoftTrees(*(field.index_select(0, groups) for field in self._fields()))

    def assign(self, groups: Tensor, trees: "_SoftTrees") -> None:
        """Overwrite the trees of the given groups [G'] with `trees` (G' groups)."""
        for mine, theirs in zip(self._fields(), trees._fields(), strict=True):
            mine.index_copy_(0, groups, theirs.detach().to(mine.dtype))

    def _fields(self) -> tuple[Tensor, ...]:
        return (
            self.selector_logits,
            self.thresholds,
            self.leaf_logits,
            self.class_mask,
            self.input_lower,
            self.input_scale,
        )


class SoftForest(Forest):
    """G independent forests of m soft decision trees, fitted and queried all at once.

    `fit` trains the selected groups from scratch (or warm, see `SoftForestConfig.warm_start`);
    `predict` routes softly at `temperature_end` by default, at any `temperature` on request, or
    hard (`hard=True`: each node tests its argmax input against its threshold, the T -> 0 limit).
    """

    def __init__(self, config: SoftForestConfig | None = None, num_trees: int = 5,
                 device: torch.device | str = "cpu") -> None:
        if num_trees < 1:
            raise ValueError(f"num_trees must be >= 1, got {num_trees}")
        self.config = config if config is not None else SoftForestConfig()
        self.device = torch.device(device)
        self.num_trees = num_trees
        self.depth = self.config.depth
        self.num_internal = 2**self.depth - 1
        self.num_leaves = 2**self.depth
        self._trees: _SoftTrees | None = None
        self._fitted: Tensor | None = None  # [G] bool: the group has been trained at least once
        self._input_mask: Tensor | None = None  # [G, D] bool: the inputs each group uses (None: all)

    @property
    def num_groups(self) -> int:
        return 0 if self._trees is None else self._trees.selector_logits.shape[0]

    # ------------------------------------------------------------------ fitting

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
        """Train every tree of the selected groups on its own bag; see `Forest.fit` for shapes.
        An input a group may not use (input_mask) reads as 0, in training and in prediction.
        The refit unit is the forest: all m trees of a refitted group are trained (regrow and
        appended are not used).

        A group that is refitted after an earlier fit starts, with `warm_start`, from its old
        splits (thresholds carried over to the new input range) with fresh leaves, and runs the
        short `warm_start_steps` anneal; otherwise it is initialised from its seed and runs the
        full `steps` anneal. Groups outside `refit` keep their parameters bit for bit.
        """
        if rows is not None:
            inputs = inputs.index_select(0, rows.to(inputs.device))
        inputs, targets, tree_mask, class_mask, seeds, refit = self._checked_fit_arguments(
            inputs, targets, tree_mask, class_mask, seeds, refit
        )
        num_groups, _, num_inputs = inputs.shape
        self._prepare_storage(num_groups, num_inputs, class_mask, seeds)
        assert self._trees is not None and self._fitted is not None
        if input_mask is not None:
            if input_mask.shape != (num_groups, num_inputs) or input_mask.dtype != torch.bool:
                raise ValueError(f"input_mask must be bool [G, D] = ({num_groups}, {num_inputs}), got "
                                 f"{input_mask.dtype} {tuple(input_mask.shape)}")
            self._input_mask = input_mask.to(self.device)
            inputs = inputs * self._input_mask.unsqueeze(1)

        # The host sync of nonzero() happens once per fit, outside the optimiser loop.
        warm = refit & self._fitted & self.config.warm_start
        cold = refit & ~warm
        for chosen, is_warm in ((cold, False), (warm, True)):
            groups = chosen.nonzero().squeeze(1)
            if groups.numel() == 0:
                continue
            # Training needs autograd, also when the caller runs in inference mode (experiments
            # do): the tensors computed outside it are normal ones, which autograd may save.
            with torch.inference_mode(False), torch.enable_grad():
                trained = self._train(
                    inputs.index_select(0, groups),
                    targets.index_select(0, groups),
                    tree_mask.index_select(0, groups),
                    class_mask.index_select(0, groups),
                    seeds.index_select(0, groups),
                    self._trees.select(groups) if is_warm else None,
                )
            self._trees.assign(groups, trained)
        self._fitted |= refit

    def _checked_fit_arguments(
        self,
        inputs: Tensor,
        targets: Tensor,
        tree_mask: Tensor,
        class_mask: Tensor,
        seeds: Tensor,
        refit: Tensor | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Validate the shapes and values of `fit`'s arguments and move them to the device."""
        if inputs.dim() != 3:
            raise ValueError(f"inputs must be [G, N, D], got shape {tuple(inputs.shape)}")
        num_groups, num_samples, _ = inputs.shape
        if targets.shape != (num_groups, num_samples):
            raise ValueError(f"targets must be [G, N] = {(num_groups, num_samples)}, got {tuple(targets.shape)}")
        if tree_mask.shape != (num_groups, self.num_trees, num_samples):
            raise ValueError(
                f"tree_mask must be [G, m, N] = {(num_groups, self.num_trees, num_samples)}, "
                f"got {tuple(tree_mask.shape)}"
            )
        if class_mask.dim() != 2 or class_mask.shape[0] != num_groups:
            raise ValueError(f"class_mask must be [G, K] with G = {num_groups}, got {tuple(class_mask.shape)}")
        if seeds.shape != (num_groups,):
            raise ValueError(f"seeds must be [G] = ({num_groups},), got {tuple(seeds.shape)}")
        if refit is not None and refit.shape != (num_groups,):
            raise ValueError(f"refit must be [G] = ({num_groups},) or None, got {tuple(refit.shape)}")
        if targets.dtype != torch.int64:
            raise ValueError(f"targets must be int64, got {targets.dtype}")
        device = self.device
        inputs = inputs.to(device=device, dtype=torch.float32)
        targets = targets.to(device)
        tree_mask = tree_mask.to(device=device, dtype=torch.bool)
        class_mask = class_mask.to(device=device, dtype=torch.bool)
        seeds = seeds.to(device=device, dtype=torch.int64)
        if refit is None:
            refit = torch.ones(num_groups, dtype=torch.bool, device=device)
        else:
            refit = refit.to(device, torch.bool)

        num_classes = class_mask.shape[1]
        if not bool(class_mask.any(dim=1).all()):
            empty = int((~class_mask.any(dim=1)).nonzero()[0])
            raise ValueError(f"class_mask of group {empty} has no class; every group needs at least one")
        used = tree_mask.any(dim=1)  # [G, N]: experiences some tree learns from
        bad_range = used & ((targets < 0) | (targets >= num_classes))
        if bool(bad_range.any()):
            value = int(targets[bad_range][0])
            raise ValueError(f"targets must be class ids in [0, {num_classes}), got {value}")
        outside_mask = used & ~class_mask.gather(1, targets.clamp(0, num_classes - 1))
        if bool(outside_mask.any()):
            value = int(targets[outside_mask][0])
            raise ValueError(f"target class {value} is outside its group's class_mask")
        if not bool(torch.isfinite(inputs).all()):
            raise ValueError("inputs must be finite, got nan or inf")
        return inputs, targets, tree_mask, class_mask, seeds, refit

    def _prepare_storage(self, num_groups: int, num_inputs: int, class_mask: Tensor, seeds: Tensor) -> None:
        """Create the stored trees on the first fit; pad the leaves when the class count K grows."""
        num_classes = class_mask.shape[1]
        if self._trees is not None:
            stored_groups, _, _, stored_inputs = self._trees.selector_logits.shape
            if (stored_groups, stored_inputs) != (num_groups, num_inputs):
                raise ValueError(
                    f"inputs must keep the fitted [G, *, D] = {(stored_groups, stored_inputs)}, "
                    f"got {(num_groups, num_inputs)}"
                )
            stored_classes = self._trees.class_mask.shape[1]
            if num_classes < stored_classes:
                raise ValueError(f"class_mask may grow but not shrink: K was {stored_classes}, got {num_classes}")
            if num_classes > stored_classes:
                extra = num_classes - stored_classes
                # New classes get no mass in the groups that are not refitted (they never saw them).
                self._trees.leaf_logits = torch.nn.functional.pad(self._trees.leaf_logits, (0, extra))
                self._trees.class_mask = torch.nn.functional.pad(self._trees.class_mask, (0, extra), value=False)
            return
        # Before a group's first training it predicts its initial trees: uniform leaves.
        selector_logits, thresholds = self._initial_parameters(seeds, num_inputs)
        self._trees = _SoftTrees(
            selector_logits=selector_logits,
            thresholds=thresholds,
            leaf_logits=torch.zeros(num_groups, self.num_trees, self.num_leaves, num_classes, device=self.device),
            class_mask=class_mask.clone(),
            input_lower=torch.zeros(num_groups, num_inputs, device=self.device),
            input_scale=torch.ones(num_groups, num_inputs, device=self.device),
        )
        self._fitted = torch.zeros(num_groups, dtype=torch.bool, device=self.device)

    def _initial_parameters(self, seeds: Tensor, num_inputs: int) -> tuple[Tensor, Tensor]:
        """Split parameters drawn from each group's seed: selector logits [G, m, I, D] ~ N(0, s^2)
        and thresholds [G, m, I] ~ U(0, 1), as counter-based hashes of (seed, stream, tree, node, input).
        """
        tree = torch.arange(self.num_trees, device=self.device).view(1, -1, 1, 1)
        node = torch.arange(self.num_internal, device=self.device).view(1, 1, -1, 1)
        feature = torch.arange(num_inputs, device=self.device).view(1, 1, 1, -1)
        seed = seeds.view(-1, 1, 1, 1)
        # Box-Muller from two uniform streams; 1 - u keeps the logarithm's argument in (0, 1].
        radius = torch.sqrt(-2.0 * torch.log1p(-uniform(seed, _SELECTOR_STREAM, 0, tree, node, feature)))
        angle = 2.0 * math.pi * uniform(seed, _SELECTOR_STREAM, 1, tree, node, feature)
        selector_logits = (self.config.selector_init_scale * radius * torch.cos(angle)).float()
        thresholds = uniform(seed[..., 0], _THRESHOLD_STREAM, tree[..., 0], node[..., 0]).float()
        return selector_logits, thresholds

    def _train(
        self,
        inputs: Tensor,
        targets: Tensor,
        tree_mask: Tensor,
        class_mask: Tensor,
        seeds: Tensor,
        warm_trees: _SoftTrees | None,
    ) -> _SoftTrees:
        """Anneal-train G' groups' trees; inputs [G', N, D], targets [G', N], tree_mask [G', m, N],
        class_mask [G', K], seeds [G']; warm_trees: their previous trees, or None for a cold start.
        """
        input_lower, input_scale = _observed_range(inputs, tree_mask.any(dim=1))
        normalised = (inputs - input_lower.unsqueeze(1)) * input_scale.unsqueeze(1)
        num_groups, _, num_inputs = inputs.shape
        num_classes = class_mask.shape[1]

        if warm_trees is None:
            selector_logits, thresholds = self._initial_parameters(seeds, num_inputs)
            steps, temperature_start = self.config.steps, self.config.temperature_start
        else:
            selector_logits = warm_trees.selector_logits.clone()
            thresholds = _rescaled_thresholds(warm_trees, input_lower, input_scale)
            steps, temperature_start = self.config.warm_start_steps, self.config.warm_start_temperature
        # Leaves always start uniform: they re-learn in a few steps, and stale confident leaves
        # of a warm start would resist the new data.
        leaf_logits = torch.zeros(num_groups, self.num_trees, self.num_leaves, num_classes, device=self.device)
        parameters = [p.requires_grad_() for p in (selector_logits, thresholds, leaf_logits)]
        optimiser = self._optimiser(parameters)

        # Each tree's loss is the mean over its own bag, so a tree's gradient ignores other bags
        # and a group's does not depend on which other groups are trained beside it.
        bag_weights = tree_mask.float()
        bag_weights = bag_weights / bag_weights.sum(dim=2, keepdim=True).clamp_min(1.0)  # [G', m, N]
        # Unused experiences may carry any target; clamping keeps the gather in range.
        target_index = targets.clamp(0, num_classes - 1)[:, None, :, None].expand(-1, self.num_trees, -1, 1)
        temperatures = _geometric_schedule(temperature_start, self.config.temperature_end, steps)
        for temperature in temperatures:
            leaf_distributions = _masked_softmax(leaf_logits, class_mask)
            routing = _soft_leaf_probabilities(normalised, selector_logits, thresholds, temperature)
            class_probs = torch.einsum("gmnl,gmlk->gmnk", routing, leaf_distributions)
            # Probability each tree gives each sample's observed class: [G', m, N].
            target_probs = class_probs.gather(3, target_index).squeeze(3)
            log_likelihood = torch.log(target_probs.clamp_min(torch.finfo(target_probs.dtype).tiny))
            loss = -(log_likelihood * bag_weights).sum()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()

        return _SoftTrees(
            selector_logits=selector_logits.detach(),
            thresholds=thresholds.detach(),
            leaf_logits=leaf_logits.detach(),
            class_mask=class_mask,
            input_lower=input_lower,
            input_scale=input_scale,
        )

    def _optimiser(self, parameters: list[Tensor]) -> torch.optim.Optimizer:
        if self.config.optimiser == "adam":
            return torch.optim.Adam(parameters, lr=self.config.learning_rate)
        return torch.optim.SGD(parameters, lr=self.config.learning_rate, momentum=0.9)

    # ------------------------------------------------------------------ prediction

    def predict(self, inputs: Tensor, rows: Tensor | None = None, memo=None, temperature: float | None = None,
                hard: bool = False) -> Tensor:
        """inputs [G, Q, D] (or [R, Q, D] with rows [G]) -> every tree's class distribution [G, m, Q, K].

        temperature: routing temperature (default `temperature_end`, the one training ended at);
        hard: route every sample down its argmax path (the T -> 0 limit). Rows sum to 1 and are
        0 on classes outside the group's class_mask. memo is not used (every call routes anew).
        """
        if rows is not None:
            inputs = inputs.index_select(0, rows.to(inputs.device))
        routing = self.leaf_probabilities(inputs, temperature=temperature, hard=hard)
        assert self._trees is not None
        leaf_distributions = _masked_softmax(self._trees.leaf_logits, self._trees.class_mask)
        return torch.einsum("gmql,gmlk->gmqk", routing, leaf_distributions)

    def leaf_probabilities(self, inputs: Tensor, temperature: float | None = None, hard: bool = False) -> Tensor:
        """inputs [G, Q, D] -> probability of reaching each leaf [G, m, Q, L] (one-hot if hard)."""
        if self._trees is None:
            raise RuntimeError("SoftForest.predict called before fit")
        stored_groups, _, _, stored_inputs = self._trees.selector_logits.shape
        if inputs.dim() != 3 or (inputs.shape[0], inputs.shape[2]) != (stored_groups, stored_inputs):
            raise ValueError(
                f"inputs must be [G, Q, D] with (G, D) = {(stored_groups, stored_inputs)}, got {tuple(inputs.shape)}"
            )
        if temperature is not None and not temperature > 0:
            raise ValueError(f"temperature must be > 0 (use hard=True for the limit), got {temperature}")
        trees = self._trees
        inputs = inputs.to(device=self.device, dtype=torch.float32)
        if self._input_mask is not None:
            inputs = inputs * self._input_mask.unsqueeze(1)
        normalised = (inputs - trees.input_lower.unsqueeze(1)) * trees.input_scale.unsqueeze(1)
        if hard:
            leaves = _hard_leaf_indices(normalised, trees.selector_logits, trees.thresholds)
            return torch.nn.functional.one_hot(leaves, self.num_leaves).float()
        temperature = self.config.temperature_end if temperature is None else temperature
        return _soft_leaf_probabilities(normalised, trees.selector_logits, trees.thresholds, temperature)

    # ------------------------------------------------------------------ checkpointing

    def state_dict(self) -> dict[str, Tensor]:
        """The trees as plain tensors (empty before the first fit); the config is the caller's to keep."""
        if self._trees is None or self._fitted is None:
            return {}
        state = {name: getattr(self._trees, name).clone() for name in _SoftTrees.__dataclass_fields__}
        state["fitted"] = self._fitted.clone()
        if self._input_mask is not None:
            state["input_mask"] = self._input_mask.clone()
        return state

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Restore trees saved by `state_dict` (into a forest built with the same config)."""
        if not state:
            self._trees, self._fitted, self._input_mask = None, None, None
            return
        trees = _SoftTrees(**{name: state[name].to(self.device).clone() for name in _SoftTrees.__dataclass_fields__})
        _, num_trees, num_internal, _ = trees.selector_logits.shape
        if (num_trees, num_internal) != (self.num_trees, self.num_internal):
            raise ValueError(
                f"state holds {num_trees} trees of {num_internal} internal nodes, this forest has "
                f"{self.num_trees} of {self.num_internal}"
            )
        self._trees, self._fitted = trees, state["fitted"].to(self.device).clone()
        self._input_mask = state["input_mask"].to(self.device).clone() if "input_mask" in state else None


# ---------------------------------------------------------------------- tensor kernels


def _soft_leaf_probabilities(
    normalised: Tensor, selector_logits: Tensor, thresholds: Tensor, temperature: float
) -> Tensor:
    """Soft routing: normalised inputs [G, Q, D], selector_logits [G, m, I, D], thresholds
    [G, m, I] -> probability of reaching each leaf [G, m, Q, L], built level by level.
    """
    num_groups, num_trees, num_internal, num_inputs = selector_logits.shape
    selectors = torch.softmax(selector_logits / temperature, dim=-1)
    # One batched matmul per group: [Q, D] x [D, m * I] -> every node's tested value.
    node_values = torch.bmm(normalised, selectors.reshape(num_groups, -1, num_inputs).transpose(1, 2))
    node_values = node_values.view(num_groups, -1, num_trees, num_internal).transpose(1, 2)  # [G, m, Q, I]
    go_right = torch.sigmoid((node_values - thresholds.unsqueeze(2)) / temperature)
    reach = torch.ones_like(go_right[..., :1])  # [G, m, Q, 1]: the root is reached surely
    depth = int(math.log2(num_internal + 1))
    for level in range(depth):
        first = 2**level - 1  # heap index of the level's first node
        right = go_right[..., first : 2 * first + 1]
        # Children of the level's j-th node are the next level's (2j, 2j + 1): left, right.
        reach = torch.stack((reach * (1 - right), reach * right), dim=-1).flatten(-2)
    return reach


def _hard_leaf_indices(normalised: Tensor, selector_logits: Tensor, thresholds: Tensor) -> Tensor:
    """Hard routing: each node tests its argmax input, right iff value > threshold.

    normalised [G, Q, D], selector_logits [G, m, I, D], thresholds [G, m, I] -> leaf ids [G, m, Q].
    """
    num_groups, num_trees, num_internal, _ = selector_logits.shape
    num_queries = normalised.shape[1]
    selected_inputs = selector_logits.argmax(dim=-1)  # [G, m, I]
    node = torch.zeros(num_groups, num_trees, num_queries, dtype=torch.int64, device=normalised.device)
    depth = int(math.log2(num_internal + 1))
    for _ in range(depth):
        feature = selected_inputs.gather(2, node)  # [G, m, Q]
        threshold = thresholds.gather(2, node)
        # value[g, t, q] = normalised[g, q, feature[g, t, q]]
        value = normalised.gather(2, feature.transpose(1, 2)).transpose(1, 2)
        node = 2 * node + 1 + (value > threshold).long()
    return node - num_internal


def _masked_softmax(logits: Tensor, class_mask: Tensor) -> Tensor:
    """softmax over K of leaf logits [G, m, L, K] with classes outside class_mask [G, K] at 0."""
    masked = logits.masked_fill(~class_mask[:, None, None, :], float("-inf"))
    return torch.softmax(masked, dim=-1)


def _observed_range(inputs: Tensor, observed: Tensor) -> tuple[Tensor, Tensor]:
    """Per-group input normalisation from the observed experiences.

    inputs [G, N, D], observed [G, N] bool -> lower [G, D] and scale [G, D] with
    (x - lower) * scale in [0, 1] on the observed data; a constant input gets scale 1.
    """
    mask = observed.unsqueeze(2)
    # A padding row of +-inf keeps the reductions defined when N = 0.
    padding = inputs.new_full((inputs.shape[0], 1, inputs.shape[2]), torch.inf)
    lower = torch.cat([torch.where(mask, inputs, torch.inf), padding], dim=1).amin(dim=1)
    upper = torch.cat([torch.where(mask, inputs, -torch.inf), -padding], dim=1).amax(dim=1)
    seen = torch.isfinite(lower)  # False where the group has no experience at all
    lower = torch.where(seen, lower, 0.0)
    spread = torch.where(seen, upper - lower, 0.0)
    scale = torch.where(spread > 0, 1.0 / spread.clamp_min(torch.finfo(spread.dtype).tiny), 1.0)
    return lower, scale


def _rescaled_thresholds(trees: _SoftTrees, new_lower: Tensor, new_scale: Tensor) -> Tensor:
    """Warm-start thresholds [G, m, I] moved from the old normalisation to the new one, through
    each node's argmax input, so a split keeps testing the same raw value when the range grows.
    """
    selected = trees.selector_logits.argmax(dim=-1)  # [G, m, I]
    old_lower = trees.input_lower.unsqueeze(1).expand(-1, selected.shape[1], -1).gather(2, selected)
    old_scale = trees.input_scale.unsqueeze(1).expand(-1, selected.shape[1], -1).gather(2, selected)
    lower = new_lower.unsqueeze(1).expand(-1, selected.shape[1], -1).gather(2, selected)
    scale = new_scale.unsqueeze(1).expand(-1, selected.shape[1], -1).gather(2, selected)
    raw_threshold = old_lower + trees.thresholds / old_scale
    return ((raw_threshold - lower) * scale).clone()


def _geometric_schedule(start: float, end: float, steps: int) -> list[float]:
    """`steps` temperatures from start to end, evenly spaced in log T (one per optimiser step)."""
    if steps == 1:
        return [end]
    ratio = (end / start) ** (1.0 / (steps - 1))
    return [start * ratio**step for step in range(steps)]
