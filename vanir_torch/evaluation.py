"""The paper's model-accuracy metric (section 4) and the exact reference models it is checked with.

Every `interval` steps, a model is asked for the next-state distributions of a fixed sample of
state-actions (states uniform over the valid states, actions uniform), and its predictions are
compared with the exact distributions. The accuracy is `1 - mean total-variation error`, in two
versions:

* **per-feature**: the mean over features of the TV distance between the predicted and the true
  marginal distribution of the feature's next value;
* **joint**: the TV distance between the predicted joint distribution of the next state (the product
  of the per-feature predictions, or a dependent model's chain-rule joint, as the planner samples
  it) and the true joint distribution: 1/2 (the sum over the true outcomes of |predicted - true|
  plus the mass the model puts outside them).

`ExactMarginalModel`, the product of the true marginals, scores 1 per feature but well below 1 on
the joint version (Light World's moves correlate the position and sensor features); its joint
accuracy is the reference line drawn beside the curves. It is not a bound on factored models: the
joint score is a TV distance, and a product that puts each feature's mass on its most likely
change is closer to the true joint than the product of the marginals (docs/algorithm.md).

The sample is drawn once per run (from `seed`) and shared by all trials, so differences between trials
are differences between their models, not between their test sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from vanir_torch.model.base import FactoredPrediction, QueryMemo, TransitionModel, round_to_grid
from vanir_torch.model.chain import JointOutcomes, enumerate_chain


@dataclass
class _Pairs:
    """A flat list of (query, something) pairs with the true probability of each."""

    query: Tensor  # [P] index into the sample
    probability: Tensor  # [P] float64


@dataclass
class _ChunkPairs:
    """The pairs of one chunk of the sample (queries counted from the chunk's start): the joint
    pairs with their change ids [P, F]; the marginal pairs with their features and change ids [P]."""

    joint: _Pairs
    joint_change_id: Tensor
    marginal: _Pairs
    marginal_feature: Tensor
    marginal_change_id: Tensor


class AccuracyProbe:
    """A fixed sample of state-actions with their exact next-state distributions, to score models.

    world: an environment with `sample_valid_states`, `num_actions` and the exact
    `transition_distribution(states [N, F], actions [N]) -> (outcomes [N, K, F], probs [N, K], mask)`.
    The sample is asked chunk by chunk, each with its own `QueryMemo`, so that a hard forest
    scored again walks only the trees regrown since. The memos hold the leaves, 4 bytes per tree
    and state-action: about 51 MB for 30 trials x 17 features x 5 trees x 5000 state-actions.
    """

    def __init__(self, world, num_samples: int = 5000, seed: int = 0, chunk_size: int = 500) -> None:
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        generator = torch.Generator(device="cpu").manual_seed(seed)
        states = world.sample_valid_states(num_samples, generator)  # [S, F]
        actions = torch.randint(world.num_actions, (num_samples,), generator=generator).to(states.device)
        self._build(world, states, actions, chunk_size)

    @classmethod
    def at(cls, world, states: Tensor, actions: Tensor, chunk_size: int = 500) -> "AccuracyProbe":
        """A probe of the given state-actions (states [S, F] valid, actions [S]) instead of a
        uniform sample: the accuracy of a model on one part of a domain."""
        if states.shape[0] < 1 or states.shape[0] != actions.shape[0]:
            raise ValueError(f"need S >= 1 states and as many actions, got {states.shape[0]} and {actions.shape[0]}")
        probe = cls.__new__(cls)
        probe._build(world, states, actions, chunk_size)
        return probe

    def _build(self, world, states: Tensor, actions: Tensor, chunk_size: int) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        num_samples = states.shape[0]
        self.states, self.actions, self.chunk_size = states, actions, chunk_size
        self._memos = [QueryMemo() for _ in range(0, num_samples, chunk_size)]
        outcomes, probs, mask = world.transition_distribution(self.states, self.actions)
        self._joint_pairs(outcomes, probs, mask)
        self._marginal_pairs(outcomes, probs, mask)
        self._change_table()
        self._chunks = [self._chunk_pairs(start, min(start + chunk_size, num_samples))
                        for start in range(0, num_samples, chunk_size)]

    @property
    def num_samples(self) -> int:
        return self.states.shape[0]

    def _joint_pairs(self, outcomes: Tensor, probs: Tensor, mask: Tensor) -> None:
        """Every (query, possible next state) with its probability, flattened."""
        query, slot = mask.nonzero(as_tuple=True)
        self.joint = _Pairs(query, probs[query, slot].double())
        self.joint_change = round_to_grid(outcomes[query, slot] - self.states[query])  # [P, F]

    def _marginal_pairs(self, outcomes: Tensor, probs: Tensor, mask: Tensor) -> None:
        """Every (query, feature, possible change of the feature) with its marginal probability."""
        num_features = self.states.shape[1]
        change = round_to_grid(outcomes - self.states[:, None, :])  # [S, K, F]
        query, slot = mask.nonzero(as_tuple=True)
        query = query[:, None].expand(-1, num_features).reshape(-1)
        feature = torch.arange(num_features, device=change.device).repeat(slot.shape[0])
        value = change[mask].reshape(-1)
        weight = probs[mask].double()[:, None].expand(-1, num_features).reshape(-1)
        keys = torch.stack([query, feature, value.view(torch.int32).long()], dim=1)
        unique_keys, inverse = torch.unique(keys, dim=0, return_inverse=True)
        marginal = torch.zeros(unique_keys.shape[0], dtype=torch.float64, device=change.device)
        marginal.index_add_(0, inverse, weight)
        self.marginal = _Pairs(unique_keys[:, 0], marginal)
        self.marginal_feature = unique_keys[:, 1]
        self.marginal_value = unique_keys[:, 2].int().view(torch.float32)

    def _change_table(self) -> None:
        """The distinct (feature, change) pairs [V] of the true outcomes, and which one each joint
        pair's features [P, F] and each marginal pair [P] has: a model's class ids are looked up
        per distinct change, not per pair."""
        num_features = self.states.shape[1]
        features = torch.arange(num_features, device=self.states.device)
        feature = torch.cat([features.repeat(self.joint_change.shape[0]), self.marginal_feature])
        value = torch.cat([self.joint_change.reshape(-1), self.marginal_value])
        keys = torch.stack([feature, value.view(torch.int32).long()], dim=1)
        unique_keys, inverse = torch.unique(keys, dim=0, return_inverse=True)
        self.change_feature = unique_keys[:, 0]
        self.change_value = unique_keys[:, 1].int().view(torch.float32)
        joint_size = self.joint_change.numel()
        self.joint_change_id = inverse[:joint_size].view(-1, num_features)
        self.marginal_change_id = inverse[joint_size:]

    def _chunk_pairs(self, start: int, stop: int) -> _ChunkPairs:
        """The pairs whose queries are in [start, stop), found once: every call asks the same chunks."""
        joint = ((self.joint.query >= start) & (self.joint.query < stop)).nonzero().squeeze(1)
        marginal = ((self.marginal.query >= start) & (self.marginal.query < stop)).nonzero().squeeze(1)
        return _ChunkPairs(
            joint=_Pairs(self.joint.query[joint] - start, self.joint.probability[joint]),
            joint_change_id=self.joint_change_id[joint],
            marginal=_Pairs(self.marginal.query[marginal] - start, self.marginal.probability[marginal]),
            marginal_feature=self.marginal_feature[marginal],
            marginal_change_id=self.marginal_change_id[marginal],
        )

    def _class_ids(self, prediction: FactoredPrediction) -> Tensor:
        """Each distinct (feature, change)'s class in every trial's vocabulary, [B, V] (-1: absent)."""
        vocabulary = prediction.change_values[:, self.change_feature]  # [B, V, K]
        matches = (vocabulary == self.change_value[None, :, None]) & prediction.class_mask[:, self.change_feature]
        return torch.where(matches.any(dim=2), matches.int().argmax(dim=2), -1)

    def accuracy(self, model: TransitionModel) -> dict[str, Tensor]:
        """Score a model on the sample: {"joint": [B], "per_feature": [B]} accuracies in [0, 1]."""
        joint_error, feature_error = self.errors(model)
        num_features = self.states.shape[1]
        return {
            "joint": (1.0 - joint_error.sum(dim=1) / self.num_samples).float(),
            "per_feature": (1.0 - feature_error.sum(dim=1) / (self.num_samples * num_features)).float(),
        }

    def errors(self, model: TransitionModel) -> tuple[Tensor, Tensor]:
        """Each state-action's error, float64 [B, S]: the TV distance of the predicted joint next
        state, and the sum over features of each feature's TV distance."""
        batch = model.num_trials
        joint_errors, feature_errors = [], []
        starts = range(0, self.num_samples, self.chunk_size)
        for start, memo, pairs in zip(starts, self._memos, self._chunks, strict=True):
            stop = min(start + self.chunk_size, self.num_samples)
            states = self.states[start:stop].expand(batch, -1, -1)
            prediction = model.predict_mean(states, self.actions[start:stop].expand(batch, -1), memo=memo)
            class_ids = self._class_ids(prediction)
            mean = prediction.mean().contiguous()  # once: each error gathers from it as flat rows
            if prediction.outcomes is not None:  # a dependent model's joint: its outcome table
                joint_errors.append(self._joint_error_of_outcomes(prediction.outcomes, class_ids, pairs))
            else:
                joint_errors.append(self._joint_error(mean, class_ids, pairs))
            feature_errors.append(self._feature_error(mean, class_ids, pairs))
        return torch.cat(joint_errors, dim=1), torch.cat(feature_errors, dim=1)

    def _joint_error(self, mean: Tensor, class_ids: Tensor, pairs: _ChunkPairs) -> Tensor:
        """TV distance of each query's predicted joint distribution, [B, Q]: mean [B, Q, F, K]
        (the chunk's forest predictions), class_ids [B, V] (`_class_ids`), the chunk's pairs."""
        classes = class_ids[:, pairs.joint_change_id]  # [B, P, F]
        features = torch.arange(mean.shape[2], device=mean.device)
        joint = pairs.joint
        predicted = _probability_of(mean, joint.query[:, None], features, classes).double().prod(dim=2)  # [B, P]
        return _total_variation(predicted, joint.probability, joint.query, mean.shape[1])

    def _joint_error_of_outcomes(self, outcomes: JointOutcomes, class_ids: Tensor, pairs: _ChunkPairs) -> Tensor:
        """`_joint_error` of a dependent prediction, [B, Q]: the probability of each true next
        state is that of the outcome with its classes (0 if none has them)."""
        classes = class_ids[:, pairs.joint_change_id]  # [B, P, F], -1 for a change the model never saw
        joint = pairs.joint
        predicted = torch.zeros(classes.shape[:2], dtype=torch.float64, device=classes.device)
        for start in range(0, classes.shape[1], self.chunk_size):  # bounds the [B, p, O, F] comparison
            stop = min(start + self.chunk_size, classes.shape[1])
            query = joint.query[start:stop]
            same = (outcomes.classes[:, query] == classes[:, start:stop, None, :]).all(dim=3)  # [B, p, O]
            predicted[:, start:stop] = (outcomes.probs[:, query] * same).sum(dim=2).double()
        return _total_variation(predicted, joint.probability, joint.query, outcomes.probs.shape[1])

    def _feature_error(self, mean: Tensor, class_ids: Tensor, pairs: _ChunkPairs) -> Tensor:
        """Sum over features of each query's per-feature TV distance, [B, Q] (arguments as in
        `_joint_error`)."""
        classes = class_ids[:, pairs.marginal_change_id]  # [B, P]
        marginal = pairs.marginal
        predicted = _probability_of(mean, marginal.query, pairs.marginal_feature, classes).double()  # [B, P]
        # Each (query, feature) row is its own distribution; there are F rows per query.
        queries, num_features = mean.shape[1], mean.shape[2]
        row = marginal.query * num_features + pairs.marginal_feature
        per_row = _total_variation(predicted, marginal.probability, row, queries * num_features)
        return per_row.reshape(-1, queries, num_features).sum(dim=2)


def _probability_of(mean: Tensor, query: Tensor, feature: Tensor, classes: Tensor) -> Tensor:
    """mean[b, query, feature, class] for each class id in classes [B, ...] (query and feature
    broadcast to its trailing shape), 0 where the class is -1 (a change the model never saw)."""
    batch, queries, num_features, num_classes = mean.shape
    # One gather from each trial's contiguous [Q * F * K] (advanced indexing is ~5x slower).
    offset = (query * num_features + feature) * num_classes
    index = (offset + classes.clamp_min(0)).reshape(batch, -1)
    picked = torch.gather(mean.reshape(batch, -1), 1, index).view(classes.shape)
    return torch.where(classes >= 0, picked, torch.zeros_like(picked))


def _total_variation(predicted: Tensor, true: Tensor, row: Tensor, num_rows: int) -> Tensor:
    """TV distance per row from the pairs of the true support: predicted, true [B, P] / [P], row [P].

    TV = 1/2 (sum over the true support of |predicted - true| + predicted mass outside it), and the
    mass outside is 1 - the predicted mass on the support (the predictions are distributions).
    """
    batch = predicted.shape[0]
    gap = torch.zeros(batch, num_rows, dtype=torch.float64, device=predicted.device)
    gap.index_add_(1, row, (predicted - true[None]).abs())
    inside = torch.zeros_like(gap).index_add_(1, row, predicted)
    return 0.5 * (gap + (1.0 - inside).clamp_min(0.0))


class HeldOutTransitions:
    """Model accuracy on transitions an env produced, for an env without an exact model.

    `AccuracyProbe` needs the true next-state distributions; most envs offer only samples. A
    held-out set of sampled transitions (s, a, s') scores a model by the probability it gives
    what happened: per feature, the mean over transitions and features of P(s'_i | s, a); joint,
    the mean of P(s' | s, a) (the product of the marginals, or a dependent model's chain-rule
    joint). Both lie in [0, 1]; their expectation over the env's noise is sum_{s'} P(s') Q(s'),
    which is 1 only for a deterministic env and a model certain of it, so a score is read against
    other models on the same set (and the exact world's own score, where it is known), not
    against 1. They are not the paper's 1 - TV: that needs P.

    `collect` is the documented procedure: from the env's initial states, uniformly random
    actions drawn from `seed`; a transition that ends an episode (terminated or truncated) is kept
    up to the observation it ended on, and the next one starts from the reset state
    (`continue_from`), so no reset is ever recorded as a next state.
    """

    def __init__(self, states: Tensor, actions: Tensor, next_states: Tensor) -> None:
        if states.dim() != 2 or next_states.shape != states.shape or actions.shape != states.shape[:1]:
            raise ValueError(f"need states [N, F], actions [N] and next_states [N, F], got {tuple(states.shape)}, "
                             f"{tuple(actions.shape)} and {tuple(next_states.shape)}")
        if states.shape[0] < 1:
            raise ValueError("a held-out set needs at least one transition")
        self.states, self.actions, self.next_states = states, actions.long(), next_states

    @classmethod
    def collect(cls, env, num_transitions: int, seed: int, batch_size: int = 1) -> "HeldOutTransitions":
        """num_transitions transitions of a batched env (`initial_states`, `step`,
        `continue_from`, `num_actions`: a `GymBatchEnv` of batch_size envs, or `LightWorld`),
        batch_size at a time, all random draws from `seed`."""
        if num_transitions < 1 or batch_size < 1:
            raise ValueError(f"num_transitions and batch_size must be >= 1, got {num_transitions} and {batch_size}")
        generator = torch.Generator(device="cpu").manual_seed(seed)
        states = env.initial_states(batch_size, generator)
        collected = []
        for _ in range(-(-num_transitions // batch_size)):  # one env step per pass: the env is stateful
            actions = torch.randint(env.num_actions, (batch_size,), generator=generator).to(states.device)
            next_states, _ = env.step(states, actions, generator)
            collected.append((states, actions, next_states))
            states = env.continue_from(next_states)
        states, actions, next_states = (torch.cat(part)[:num_transitions] for part in zip(*collected, strict=True))
        return cls(states, actions, next_states)

    @property
    def num_transitions(self) -> int:
        return self.states.shape[0]

    def accuracy(self, model: TransitionModel, chunk_size: int = 500) -> dict[str, Tensor]:
        """Score a model of B trials on the set: {"joint": [B], "per_feature": [B]}, each the mean
        probability of what happened (see the class docstring)."""
        batch = model.num_trials
        joint, per_feature = [], []
        for start in range(0, self.num_transitions, chunk_size):
            stop = min(start + chunk_size, self.num_transitions)
            states = self.states[start:stop].expand(batch, -1, -1)
            next_states = self.next_states[start:stop].expand(batch, -1, -1)
            prediction = model.predict_mean(states, self.actions[start:stop].expand(batch, -1))
            joint.append(prediction.probability(states, next_states).double())
            per_feature.append(prediction.feature_probability(states, next_states).double().mean(dim=2))
        return {"joint": torch.cat(joint, dim=1).mean(dim=1).float(),
                "per_feature": torch.cat(per_feature, dim=1).mean(dim=1).float()}


class _FixedModel(TransitionModel):
    """A reference model that does not learn: add and fit do nothing."""

    def add(self, states: Tensor, actions: Tensor, next_states: Tensor, terminated: Tensor | None = None,
            rewards: Tensor | None = None) -> None:
        pass

    def fit(self) -> Tensor:
        return torch.zeros(self.num_trials, dtype=torch.bool)


class ExactMarginalModel(_FixedModel):
    """The true per-feature marginals of an exact world as a factored model (m = 1 tree).

    Its per-feature accuracy is 1; its joint accuracy is the runs' reference line (not the best a
    factored model can score: see the module docstring). A query at a state the world cannot be
    in (a planner's rollout on this model drifts into them) is answered for the nearest reachable
    state (L1 over the features); so is, in an `episodic` world, its probability that the step
    ends the episode. world: `reachable_states`, `is_valid`, `transition_distribution`,
    `episodic` (and if so `terminal_probability`), `num_features`, `num_actions` (as `LightWorld`
    and `envs.toy_text.ToyTextWorld`).
    """

    def __init__(self, world, num_trials: int = 1) -> None:
        self.world, self.num_trials = world, num_trials
        self.num_features, self.num_actions = world.num_features, world.num_actions
        # The vocabulary: every change value of each feature over all reachable state-actions.
        states = world.reachable_states().repeat_interleave(world.num_actions, dim=0)
        actions = torch.arange(world.num_actions, device=states.device).repeat(world.reachable_states().shape[0])
        outcomes, _, mask = world.transition_distribution(states, actions)
        changes = round_to_grid(outcomes - states[:, None, :])[mask]  # [P, F]
        values = [torch.unique(changes[:, feature]) for feature in range(self.num_features)]
        width = max(len(v) for v in values)
        self.change_values = torch.zeros(self.num_features, width, device=states.device)
        self.class_mask = torch.zeros(self.num_features, width, dtype=torch.bool, device=states.device)
        for feature, feature_values in enumerate(values):  # once, at construction
            self.change_values[feature, : len(feature_values)] = feature_values
            self.class_mask[feature, : len(feature_values)] = True

    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        batch, queries, num_features = states.shape
        reachable = nearest_reachable(self.world, states.reshape(-1, num_features))
        outcomes, probs, mask = self.world.transition_distribution(reachable, actions.reshape(-1))
        change = round_to_grid(outcomes - reachable[:, None, :])  # [N, K_o, F]
        matches = (change[..., None] == self.change_values[None, None]) & self.class_mask  # [N, K_o, F, K]
        weights = (probs * mask).float()[:, :, None, None]
        marginals = (matches.float() * weights).sum(dim=1)  # [N, F, K]
        tree_probs = marginals.reshape(batch, queries, num_features, 1, -1)
        expand = lambda table: table[None].expand(batch, -1, -1)  # noqa: E731
        return FactoredPrediction(tree_probs, expand(self.change_values), expand(self.class_mask))

    def terminal_probability(self, states: Tensor, actions: Tensor) -> Tensor | None:
        if not self.world.episodic:
            return None
        batch, queries, num_features = states.shape
        reachable = nearest_reachable(self.world, states.reshape(-1, num_features))
        return self.world.terminal_probability(reachable, actions.reshape(-1)).reshape(batch, queries)


class ExactConditionalModel(ExactMarginalModel):
    """The true next-state distribution of an exact world as a dependent model: each feature's
    exact conditional given the changes of the features before it (in `feature_order`), chained
    by `chain.enumerate_chain` as a dependent forest model's are. The chain rule of exact
    conditionals is the exact joint, so planning on it is planning on the world (up to the
    chain's `max_outcomes`, more than any Light World state-action has): the dependent model's
    oracle. The chain is enumerated once for every reachable state-action, at construction, and
    predictions look it up (without the chain's levels: it has no variance reward)."""

    def __init__(self, world, num_trials: int = 1, feature_order: tuple[int, ...] = (), max_outcomes: int = 64) -> None:
        super().__init__(world, num_trials)
        self.feature_order = list(feature_order or range(self.num_features))
        states = world.reachable_states().repeat_interleave(world.num_actions, dim=0)
        actions = torch.arange(world.num_actions, device=states.device).repeat(world.reachable_states().shape[0])
        outcomes, probs, mask = world.transition_distribution(states, actions)
        change = round_to_grid(outcomes - states[:, None, :])  # [M * A, K_o, F]
        probs = (probs * mask).float()
        num_features, order = self.num_features, self.feature_order

        def conditional(position: int, rows: Tensor, query: Tensor) -> Tensor:
            prefix = rows[:, num_features : num_features + position]  # the rows hold the states, then the prefix
            consistent = (change[query][:, :, order[:position]] == prefix[:, None, :]).all(dim=2)  # [N, K_o]
            feature = order[position]
            is_class = (change[query][:, :, feature, None] == self.change_values[feature]) & self.class_mask[feature]
            mass = ((probs[query] * consistent)[:, :, None] * is_class).sum(dim=1)  # [N, K]
            return (mass / mass.sum(dim=1, keepdim=True).clamp_min(1e-30))[:, None, :]

        change_values = self.change_values[None].expand(states.shape[0], -1, -1)
        self.joint = enumerate_chain(conditional, order, states, change_values,
                                     self.class_mask[None].expand_as(change_values), max_outcomes)

    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        batch, queries, num_features = states.shape
        reachable = nearest_reachable(self.world, states.reshape(-1, num_features))
        row = self.world.state_index(reachable) * self.num_actions + actions.reshape(-1)
        joint = JointOutcomes(self.joint.classes[row], self.joint.probs[row]).reshape(batch, queries)
        expand = lambda table: table[None].expand(batch, -1, -1)  # noqa: E731
        return FactoredPrediction(None, expand(self.change_values), expand(self.class_mask), outcomes=joint)


def nearest_reachable(world, states: Tensor) -> Tensor:
    """states [N, F] with the unreachable ones replaced by their nearest reachable state (L1)."""
    valid = world.is_valid(states)
    if bool(valid.all()):
        return states
    reachable = world.reachable_states()
    snapped = states.clone()
    snapped[~valid] = reachable[torch.cdist(states[~valid], reachable, p=1.0).argmin(dim=1)]
    return snapped


class NoChangeModel(_FixedModel):
    """Predicts that nothing changes, with certainty: the model of an agent that learned nothing."""

    def __init__(self, num_trials: int, num_features: int, num_actions: int) -> None:
        self.num_trials, self.num_features, self.num_actions = num_trials, num_features, num_actions

    def predict(self, states: Tensor, actions: Tensor) -> FactoredPrediction:
        batch, queries, num_features = states.shape
        tree_probs = torch.ones(batch, queries, num_features, 1, 1, device=states.device)
        values = torch.zeros(batch, num_features, 1, device=states.device)
        return FactoredPrediction(tree_probs, values, torch.ones_like(values, dtype=torch.bool))
