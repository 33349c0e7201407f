"""Tests of the soft (differentiable) forest: distributions, masks, learning, the hard limit,
refits, determinism, bags, and accuracy on Light World transitions."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vanir_torch.model.soft import (
    SoftForest,
    SoftForestConfig,
    _hard_leaf_indices,
    _soft_leaf_probabilities,
)

# Small trees and short anneals keep the file fast; the defaults are exercised on Light World.
FAST = SoftForestConfig(depth=3, steps=80)


def threshold_problem(num_groups: int, num_samples: int, num_inputs: int, seed: int):
    """Integer inputs in 0..5 [G, N, D]; class = [x0 <= 2] in group 0 and [x_g <= 2] in group g."""
    generator = torch.Generator().manual_seed(seed)
    inputs = torch.randint(0, 6, (num_groups, num_samples, num_inputs), generator=generator).float()
    relevant = torch.arange(num_groups) % num_inputs
    relevant_values = inputs.gather(2, relevant.view(-1, 1, 1).expand(-1, num_samples, 1)).squeeze(2)
    targets = (relevant_values <= 2).long()
    return inputs, targets, generator


def random_bags(generator: torch.Generator, num_groups: int, num_trees: int, num_samples: int) -> torch.Tensor:
    return torch.rand(num_groups, num_trees, num_samples, generator=generator) < 0.55


def fitted_threshold_forest(config: SoftForestConfig = FAST, num_groups: int = 3, seed: int = 0):
    inputs, targets, generator = threshold_problem(num_groups, 400, 4, seed)
    forest = SoftForest(config)
    tree_mask = random_bags(generator, num_groups, forest.num_trees, 300)
    class_mask = torch.ones(num_groups, 2, dtype=torch.bool)
    forest.fit(inputs[:, :300], targets[:, :300], tree_mask, class_mask, torch.arange(num_groups) + 100)
    return forest, inputs, targets, tree_mask, class_mask


@pytest.fixture(scope="module")
def threshold_forest():
    """One fitted forest shared by the tests that only read it."""
    return fitted_threshold_forest()


@settings(max_examples=20, deadline=None)
@given(
    num_groups=st.integers(1, 3),
    num_trees=st.integers(1, 3),
    num_samples=st.integers(1, 12),
    num_inputs=st.integers(1, 4),
    num_classes=st.integers(1, 4),
    depth=st.integers(1, 3),
    seed=st.integers(0, 2**31),
)
def test_predictions_are_distributions_over_the_existing_classes(
    num_groups, num_trees, num_samples, num_inputs, num_classes, depth, seed
):
    generator = torch.Generator().manual_seed(seed)
    class_mask = torch.rand(num_groups, num_classes, generator=generator) < 0.6
    class_mask[:, 0] = True  # every group has at least one class
    existing = class_mask.float()
    drawn = torch.multinomial(existing, num_samples, replacement=True, generator=generator)  # [G, N]
    inputs = torch.randn(num_groups, num_samples, num_inputs, generator=generator)
    tree_mask = torch.rand(num_groups, num_trees, num_samples, generator=generator) < 0.5
    forest = SoftForest(SoftForestConfig(depth=depth, steps=3), num_trees=num_trees)
    forest.fit(inputs, drawn, tree_mask, class_mask, torch.arange(num_groups))

    queries = 3 * torch.randn(num_groups, 5, num_inputs, generator=generator)  # also outside the range
    for kwargs in ({}, {"temperature": 0.7}, {"hard": True}):
        probs = forest.predict(queries, **kwargs)
        assert probs.shape == (num_groups, num_trees, 5, num_classes)
        assert torch.all(probs >= 0)
        torch.testing.assert_close(probs.sum(-1), torch.ones(num_groups, num_trees, 5))
        assert torch.all(probs.masked_select(~class_mask[:, None, None, :]) == 0)


def test_hand_made_tree_routes_exactly():
    # One depth-2 tree over D = 2 inputs: the root tests x0 at 0.5, its left child x1 at 0.25,
    # its right child x1 at 0.75 (heap order: root, left, right). Logits far apart make the
    # selectors one-hot at T = 1 (softmax of (+-50) differences).
    selector_logits = torch.tensor([[[[50.0, 0.0], [0.0, 50.0], [0.0, 50.0]]]])  # [1, 1, 3, 2]
    thresholds = torch.tensor([[[0.5, 0.25, 0.75]]])
    inputs = torch.tensor([[[0.2, 0.1], [0.2, 0.9], [0.8, 0.5], [0.8, 0.9]]])  # [1, 4, 2]

    leaves = _hard_leaf_indices(inputs, selector_logits, thresholds)
    assert leaves.tolist() == [[[0, 1, 2, 3]]]

    soft = _soft_leaf_probabilities(inputs, selector_logits, thresholds, temperature=1.0)
    sigmoid = lambda z: 1 / (1 + math.exp(-z))  # noqa: E731
    root, left, right = sigmoid(0.2 - 0.5), sigmoid(0.1 - 0.25), sigmoid(0.1 - 0.75)
    expected_first = [(1 - root) * (1 - left), (1 - root) * left, root * (1 - right), root * right]
    torch.testing.assert_close(soft[0, 0, 0], torch.tensor(expected_first))
    torch.testing.assert_close(soft.sum(-1), torch.ones(1, 1, 4))


def test_learns_a_threshold_to_high_accuracy_soft_and_hard(threshold_forest):
    forest, inputs, targets, _, _ = threshold_forest
    held_out_inputs, held_out_targets = inputs[:, 300:], targets[:, 300:]
    for hard in (False, True):
        forest_probs = forest.predict(held_out_inputs, hard=hard).mean(dim=1)  # [G, Q, K]
        accuracy = (forest_probs.argmax(-1) == held_out_targets).float().mean()
        assert accuracy > 0.95, f"hard={hard}: accuracy {accuracy:.3f}"


def test_annealed_routing_is_the_hard_routing(threshold_forest):
    forest, inputs, _, _, _ = threshold_forest
    # Continuous queries: no query sits exactly on a threshold, where the soft limit is 1/2.
    queries = inputs[:, 300:] + 0.37 * torch.rand(inputs[:, 300:].shape, generator=torch.Generator().manual_seed(5))
    hard_routing = forest.leaf_probabilities(queries, hard=True)
    annealed_routing = forest.leaf_probabilities(queries, temperature=1e-6)
    assert torch.all(hard_routing.sum(-1) == 1)
    torch.testing.assert_close(annealed_routing, hard_routing, atol=1e-4, rtol=0)
    torch.testing.assert_close(
        forest.predict(queries, temperature=1e-6), forest.predict(queries, hard=True), atol=1e-4, rtol=0
    )
    # The trained temperature is soft only in the last digits on the grid.
    torch.testing.assert_close(
        forest.predict(inputs[:, 300:]), forest.predict(inputs[:, 300:], hard=True), atol=1e-2, rtol=0
    )


@pytest.mark.parametrize("warm_start", [False, True])
def test_refit_leaves_other_groups_untouched_and_relearns_the_refitted(warm_start):
    config = SoftForestConfig(depth=3, steps=80, warm_start=warm_start, warm_start_steps=40)
    forest, inputs, targets, tree_mask, class_mask = fitted_threshold_forest(config)
    queries = inputs[:, 300:]
    before = forest.predict(queries).clone()
    flipped = 1 - targets  # a new labelling the refitted group must learn
    refit = torch.tensor([False, True, False])
    forest.fit(inputs[:, :300], flipped[:, :300], tree_mask, class_mask, torch.arange(3) + 100, refit=refit)
    after = forest.predict(queries)
    assert torch.equal(after[~refit], before[~refit])
    accuracy = (after[1].mean(0).argmax(-1) == flipped[1, 300:]).float().mean()
    assert accuracy > 0.95, f"refit accuracy {accuracy:.3f}"


def test_cold_refit_equals_a_fresh_fit():
    config = SoftForestConfig(depth=3, steps=40, warm_start=False)
    forest, inputs, targets, tree_mask, class_mask = fitted_threshold_forest(config)
    seeds = torch.arange(3) + 100
    forest.fit(
        inputs[:, :300], 1 - targets[:, :300], tree_mask, class_mask, seeds, refit=torch.tensor([True, False, False])
    )
    fresh = SoftForest(config)
    fresh.fit(inputs[:1, :300], 1 - targets[:1, :300], tree_mask[:1], class_mask[:1], seeds[:1])
    torch.testing.assert_close(forest.predict(inputs[:, 300:])[:1], fresh.predict(inputs[:1, 300:]))


def test_same_seeds_same_predictions_other_seeds_other_trees():
    config = SoftForestConfig(depth=3, steps=30)
    first, inputs, _, _, _ = fitted_threshold_forest(config)
    second, _, _, _, _ = fitted_threshold_forest(config)
    queries = torch.rand(3, 50, 4, generator=torch.Generator().manual_seed(1)) * 5
    assert torch.equal(first.predict(queries), second.predict(queries))

    _, _, targets, tree_mask, class_mask = fitted_threshold_forest(config)
    reseeded = SoftForest(config)
    reseeded.fit(inputs[:, :300], targets[:, :300], tree_mask, class_mask, torch.arange(3) + 7)
    assert not torch.allclose(first.predict(queries, temperature=0.3), reseeded.predict(queries, temperature=0.3))


def test_a_group_does_not_depend_on_the_groups_fitted_beside_it():
    config = SoftForestConfig(depth=3, steps=40)
    together, inputs, targets, tree_mask, class_mask = fitted_threshold_forest(config)
    alone = SoftForest(config)
    alone.fit(inputs[2:, :300], targets[2:, :300], tree_mask[2:], class_mask[2:], torch.tensor([102]))
    queries = inputs[:, 300:]
    torch.testing.assert_close(together.predict(queries)[2:], alone.predict(queries[2:]), atol=1e-4, rtol=0)


def test_each_tree_learns_only_from_its_own_bag():
    # Class 2 occurs only where x0 = 5; tree 0's bag holds none of those experiences.
    inputs, targets, generator = threshold_problem(1, 300, 3, seed=3)
    targets = torch.where(inputs[..., 0] == 5, 2, targets)
    tree_mask = random_bags(generator, 1, SoftForest(FAST).num_trees, 300)
    tree_mask[:, 0] &= targets != 2
    tree_mask[:, 1:] |= targets.unsqueeze(1) == 2
    forest = SoftForest(FAST)
    forest.fit(inputs, targets, tree_mask, torch.ones(1, 3, dtype=torch.bool), torch.tensor([9]))
    class_two_queries = inputs[:, targets[0] == 2]
    mass_on_class_two = forest.predict(class_two_queries)[0, :, :, 2].mean(dim=1)  # [m]
    assert mass_on_class_two[0] < 0.05, mass_on_class_two
    assert torch.all(mass_on_class_two[1:] > 0.9), mass_on_class_two


def test_growing_class_vocabulary_gives_old_groups_no_mass_on_new_classes():
    forest, inputs, targets, tree_mask, class_mask = fitted_threshold_forest(SoftForestConfig(depth=3, steps=60))
    grown_targets = torch.where(inputs[..., 1] == 0, 2, targets)
    grown_mask = torch.ones(3, 3, dtype=torch.bool)
    refit = torch.tensor([True, False, False])
    forest.fit(inputs[:, :300], grown_targets[:, :300], tree_mask, grown_mask, torch.arange(3), refit=refit)
    probs = forest.predict(inputs[:, 300:])
    assert probs.shape[-1] == 3
    assert torch.all(probs[1:, ..., 2] == 0)
    assert probs[0, ..., 2].max() > 0.5


def test_bad_input_raises_value_error_naming_the_value():
    forest = SoftForest(SoftForestConfig(depth=2, steps=2))
    inputs = torch.zeros(1, 4, 2)
    tree_mask = torch.ones(1, 5, 4, dtype=torch.bool)
    class_mask = torch.tensor([[True, True, False]])
    seeds = torch.zeros(1, dtype=torch.int64)
    with pytest.raises(ValueError, match="got 7"):
        forest.fit(inputs, torch.tensor([[0, 1, 7, 0]]), tree_mask, class_mask, seeds)
    with pytest.raises(ValueError, match="class 2 is outside"):
        forest.fit(inputs, torch.tensor([[0, 1, 2, 0]]), tree_mask, class_mask, seeds)
    with pytest.raises(ValueError, match="no class"):
        forest.fit(inputs, torch.zeros(1, 4, dtype=torch.int64), tree_mask, torch.zeros(1, 3, dtype=torch.bool), seeds)
    with pytest.raises(ValueError, match="tree_mask"):
        forest.fit(inputs, torch.zeros(1, 4, dtype=torch.int64), tree_mask[:, :2], class_mask, seeds)
    with pytest.raises(RuntimeError, match="before fit"):
        forest.predict(inputs)
    with pytest.raises(ValueError, match="depth"):
        SoftForestConfig(depth=0)
    with pytest.raises(ValueError, match="optimiser"):
        SoftForestConfig(optimiser="lbfgs")


def lightworld_transitions(num_train: int, num_test: int, seed: int):
    """Random-agent transitions of Light World (uniform valid states, uniform actions).

    Returns inputs [n, 23] (state, one-hot action) and change-class targets [17, n] to train on;
    the held-out inputs [T, 23], their modal changes' classes [17, T] (the change of each query's
    most likely outcome), likely_effect [T, 17] (that outcome has probability >= 0.5 and changes
    the feature: a model that predicts "no change" is wrong on every one), the class of change 0
    per feature [17] and class_mask [17, K]; n = num_train, T = num_test.
    """
    from envs.lightworld import LightWorld
    from vanir_torch.model.base import round_to_grid

    env = LightWorld(preset="paper")
    generator = torch.Generator().manual_seed(seed)
    states = env.sample_valid_states(num_train + num_test, generator)
    actions = torch.randint(0, 6, (num_train + num_test,), generator=generator)
    next_states, _ = env.step(states, actions, generator)
    inputs = torch.cat([states, torch.nn.functional.one_hot(actions, 6).float()], dim=1)
    train_changes = round_to_grid(next_states[:num_train] - states[:num_train])  # [N, 17]
    outcomes, probs, outcome_mask = env.transition_distribution(states[num_train:], actions[num_train:])
    query = torch.arange(num_test)
    modal = probs.masked_fill(~outcome_mask, -1.0).argmax(dim=1)  # [T]
    modal_changes = round_to_grid(outcomes[query, modal] - states[num_train:])  # [T, 17]
    likely_effect = (probs[query, modal] >= 0.5)[:, None] & (modal_changes != 0)
    # The vocabulary of feature i: every change value seen in training or as a modal change.
    all_changes = torch.cat([train_changes, modal_changes], dim=0).T  # [17, N + T]
    vocabularies = [torch.unique(row, return_inverse=True) for row in all_changes]
    num_classes = max(len(values) for values, _ in vocabularies)
    class_mask = torch.stack([torch.arange(num_classes) < len(values) for values, _ in vocabularies])
    classes = torch.stack([index for _, index in vocabularies])  # [17, N + T]
    no_change = torch.stack([(values == 0).nonzero()[0, 0] for values, _ in vocabularies])  # [17]
    return (inputs[:num_train], classes[:, :num_train], inputs[num_train:], classes[:, num_train:], likely_effect,
            no_change, class_mask)


def test_lightworld_likely_effects_are_learned_beyond_predicting_no_change():
    """Measured at depth 5, 100 steps, N = 400 (docs/soft_trees.md): the forest mean's argmax is
    the modal change on 0.417 of the 905 held-out likely effects (moves' position and room
    changes; the hard forest: 0.830), and on 0.922 of all (query, feature) pairs, against 0.894
    for "no change" (seed 1: 0.237, and 0.914 against 0.898). The bounds are this seed's, with some room."""
    config = SoftForestConfig(depth=5, steps=100)
    inputs, targets, held_out_inputs, modal_classes, likely_effect, no_change, class_mask = (
        lightworld_transitions(400, 500, 0)
    )
    num_features = targets.shape[0]
    forest = SoftForest(config)
    tree_mask = torch.rand(num_features, forest.num_trees, 400, generator=torch.Generator().manual_seed(1)) < 0.55
    forest.fit(inputs.expand(num_features, -1, -1), targets, tree_mask, class_mask, torch.arange(num_features))
    predicted = forest.predict(held_out_inputs.expand(num_features, -1, -1), hard=True).mean(dim=1).argmax(-1)
    correct = (predicted == modal_classes).T  # [T, 17]
    no_change_correct = (no_change[:, None] == modal_classes).T
    effect_accuracy = correct[likely_effect].float().mean()
    assert likely_effect.sum() > 500 and not no_change_correct[likely_effect].any()
    assert effect_accuracy > 0.3, f"likely-effect accuracy {effect_accuracy:.4f}"
    gain = correct.float().mean() - no_change_correct.float().mean()
    assert gain > 0.015, f"accuracy above no change {gain:.4f}"


def test_groups_without_experience_predict_uniform_over_their_classes():
    forest = SoftForest(SoftForestConfig(depth=2, steps=5))
    class_mask = torch.tensor([[True, True, False], [True, True, True]])
    no_experience = torch.zeros(2, 0, dtype=torch.int64)
    forest.fit(torch.zeros(2, 0, 3), no_experience, torch.zeros(2, 5, 0, dtype=torch.bool), class_mask, torch.arange(2))
    probs = forest.predict(torch.rand(2, 4, 3, generator=torch.Generator().manual_seed(0)))
    torch.testing.assert_close(probs[0], torch.tensor([0.5, 0.5, 0.0]).expand(5, 4, 3))
    torch.testing.assert_close(probs[1], torch.full((5, 4, 3), 1 / 3))
