"""The factored forest model: bagging, vocabulary, refit policies, Light World accuracy."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.lightworld import FEATURE_NAMES, PICKUP, PRESS, LightWorld
from vanir_torch.model.base import FactoredPrediction
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.model.soft import SoftForest, SoftForestConfig


def make_model(num_trials=2, num_features=2, num_actions=2, seeds=0, **config):
    config.setdefault("max_experiences", 64)
    return FactoredForestModel(
        FactoredModelConfig(**config), num_trials, num_features, num_actions,
        torch.full((num_features,), -10.0), torch.full((num_features,), 10.0), seeds,
    )


def test_before_any_experience_the_model_predicts_no_change():
    model = make_model()
    states = torch.zeros(2, 3, 2)
    prediction = model.predict(states, torch.zeros(2, 3, dtype=torch.long))
    assert prediction.tree_probs.shape == (2, 3, 2, 5, 1)
    assert torch.equal(prediction.change_values, torch.zeros(2, 2, 1))
    assert torch.equal(prediction.probability(states, states), torch.ones(2, 3))


def test_vocabulary_grows_past_its_initial_capacity():
    model = make_model(num_trials=1, num_features=1, initial_classes=1)
    for step in range(5):
        state = torch.tensor([[float(step)]])
        model.add(state, torch.tensor([0]), state + 0.5 * step)
    assert model.vocabulary.num_classes == 5
    assert sorted(model.vocabulary.change_values()[0, 0].tolist()) == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert model.fit().tolist() == [True]


def test_deterministic_rule_is_learned_and_on_surprise_skips_predicted_outcomes():
    # Feature 0 moves +1 under action 1 and stays under action 0; feature 1 never changes.
    model = make_model(num_trials=1, refit_policy="on_surprise", sample_prob=1.0)
    generator = torch.Generator().manual_seed(0)
    for _ in range(20):
        state = torch.randint(-5, 5, (1, 2), generator=generator).float()
        action = torch.randint(0, 2, (1,), generator=generator)
        model.add(state, action, state + torch.stack([action.float(), torch.zeros(1)], dim=1))
        model.fit()
    states = torch.tensor([[[3.0, 1.0], [3.0, 1.0]]])
    actions = torch.tensor([[0, 1]])
    next_states = torch.tensor([[[3.0, 1.0], [4.0, 1.0]]])
    assert torch.allclose(model.predict(states, actions).probability(states, next_states), torch.ones(1, 2))
    model.add(states[:, 1], actions[:, 1], next_states[:, 1])  # predicted with probability 1
    assert model.fit().tolist() == [False]
    model.add(states[:, 1], actions[:, 1], states[:, 1] + 2.0)  # a surprise
    assert model.fit().tolist() == [True]


def test_on_surprise_regrows_only_the_trees_that_got_a_surprising_experience():
    # The authors' rule is per tree: a tree is rebuilt when it received the experience and gave
    # the outcome probability < 0.75; every other tree keeps its structure and leaf counts.
    model = make_model(num_trials=1, num_features=1, refit_policy="on_surprise")
    generator = torch.Generator().manual_seed(5)
    grid = torch.arange(-3.0, 3.0).repeat(2).view(1, 12, 1)  # every (state, action) seen below
    grid_actions = torch.arange(2).repeat_interleave(6).view(1, 12)
    regrown = 0
    for step in range(60):
        state = torch.randint(-3, 3, (1, 1), generator=generator).float()
        action = torch.randint(0, 2, (1,), generator=generator)
        change = (torch.rand(1, 1, generator=generator) < 0.3).float()  # stochastic: surprises recur
        before = model.predict(grid, grid_actions)
        outcome = before.change_values[0, 0] == change  # [K]: the outcome's class, if known
        query = ((grid[0, :, 0] == state[0, 0]) & (grid_actions[0] == action[0])).nonzero()[0, 0]
        outcome_prob = (before.tree_probs[0, query, 0] * outcome).sum(dim=-1)  # [m]
        bag = model._draw_bag(model.num_experiences)[0, 0]
        model.add(state, action, state + change)
        if step > 0:  # the trees marked for regrowth are exactly those (the first fit grows all)
            assert torch.equal(model._stale[0, 0], bag & (outcome_prob < 0.75)), step
        model.fit()
        if step == 0:
            continue
        after = model.predict(grid, grid_actions).tree_probs
        old = torch.nn.functional.pad(before.tree_probs, (0, after.shape[-1] - before.tree_probs.shape[-1]))
        tree_changed = (after - old).abs().amax(dim=(0, 1, 2, 4)) > 0  # [m]
        surprised = bag & (outcome_prob < 0.75)
        assert not (tree_changed & ~surprised).any(), step
        regrown += int(tree_changed.sum())
    assert regrown > 10  # surprises happened, and they changed trees


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**40), sample_prob=st.sampled_from([0.1, 0.55, 0.9]))
def test_bagging_rate_is_w_and_every_experience_reaches_a_tree(seed, sample_prob):
    num_trees, experiences = 5, 400
    model = make_model(num_trials=2, num_features=3, seeds=torch.tensor([seed, seed + 1]),
                       sample_prob=sample_prob, max_experiences=experiences)
    bags = torch.stack([model._draw_bag(index) for index in range(experiences)], dim=-1)  # [B, F, m, N]
    assert bags.any(dim=2).all()  # each experience reaches >= 1 tree of every forest
    # P(tree gets it) = w + (1 - w)^m / m (the fallback tree); a 5-sigma binomial bound.
    rate = sample_prob + (1 - sample_prob) ** num_trees / num_trees
    trials = bags.numel()
    assert abs(bags.float().mean().item() - rate) < 5 * math.sqrt(rate * (1 - rate) / trials)
    # Every tree has that rate: the fallback tree is drawn uniformly.
    per_tree = bags.transpose(2, 3).reshape(-1, num_trees).float()
    assert (per_tree.mean(dim=0) - rate).abs().max() < 5 * math.sqrt(rate * (1 - rate) / per_tree.shape[0])


def test_batched_trials_equal_each_trial_alone():
    generator = torch.Generator().manual_seed(1)
    steps = 30
    states = torch.randint(-3, 3, (steps, 3, 2), generator=generator).float()
    actions = torch.randint(0, 2, (steps, 3), generator=generator)
    noise = torch.randint(-1, 2, (steps, 3, 2), generator=generator).float()
    seeds = torch.tensor([5, 9, 2])
    together = make_model(num_trials=3, seeds=seeds)
    alone = [make_model(num_trials=1, seeds=seeds[b : b + 1]) for b in range(3)]
    for step in range(steps):
        together.add(states[step], actions[step], states[step] + noise[step])
        for b, model in enumerate(alone):
            model.add(
                states[step, b : b + 1], actions[step, b : b + 1], states[step, b : b + 1] + noise[step, b : b + 1]
            )
    together.fit()
    queries = torch.randint(-3, 3, (3, 10, 2), generator=generator).float()
    query_actions = torch.randint(0, 2, (3, 10), generator=generator)
    batched = together.predict(queries, query_actions)
    for b, model in enumerate(alone):
        model.fit()
        single = model.predict(queries[b : b + 1], query_actions[b : b + 1])
        # Class ids depend on each trial's own order of first sightings: compare probabilities.
        next_states = queries[b : b + 1] + noise[0, b : b + 1].unsqueeze(1)
        assert torch.equal(single.feature_probability(queries[b : b + 1], next_states),
                           batched.feature_probability(queries, queries + noise[0].unsqueeze(1))[b : b + 1])


def test_state_dict_round_trip_predicts_the_same():
    model = make_model(refit_policy="on_surprise")
    generator = torch.Generator().manual_seed(2)
    for _ in range(10):
        states = torch.randint(-3, 3, (2, 2), generator=generator).float()
        model.add(states, torch.randint(0, 2, (2,), generator=generator), states + 1.0)
        model.fit()
    restored = make_model(refit_policy="on_surprise")
    restored.load_state_dict(model.state_dict())
    queries = torch.randint(-3, 3, (2, 6, 2), generator=generator).float()
    actions = torch.randint(0, 2, (2, 6), generator=generator)
    assert torch.equal(model.predict(queries, actions).tree_probs, restored.predict(queries, actions).tree_probs)
    assert torch.equal(restored.inputs(), model.inputs()) and restored.num_experiences == 10


def test_light_world_deterministic_effects_are_learned_for_unseen_state_actions():
    """Trained on 3000 random transitions per trial (uniform valid states, uniform actions), the
    model predicts the deterministic effects of pickup and press at every reachable state where
    they change a feature and whose (state, action) it never saw. A "no change" model scores 0
    on these. Measured: 0.976 for a key's pickup (have_key and the key sensors, 40 unseen pairs),
    and 1.0 for ns and ew staying put. Opening a door is not learned from this data (3 unseen
    pairs, probability 0: random transitions rarely press at a lock holding the key), so it is
    not asserted."""
    from vanir_torch.model.base import round_to_grid
    from vanir_torch.state_table import state_codes

    env = LightWorld()
    generator = torch.Generator().manual_seed(3)
    batch, steps = 2, 3000
    model = FactoredForestModel(FactoredModelConfig(max_experiences=steps), batch, 17, 6,
                                env.feature_low, env.feature_high, seeds=7)
    states = env.sample_valid_states(steps * batch, generator).view(steps, batch, 17)
    actions = torch.randint(0, 6, (steps, batch), generator=generator)
    for step in range(steps):
        model.add(states[step], actions[step], env.step(states[step], actions[step], generator)[0])
    model.fit()
    reachable = env.reachable_states()
    queries = torch.cat([reachable, reachable])
    query_actions = torch.cat([torch.full((len(reachable),), PICKUP), torch.full((len(reachable),), PRESS)])
    outcomes, _, outcome_mask = env.transition_distribution(queries, query_actions)
    change = round_to_grid(outcomes - queries[:, None])  # [Q, outcomes, F]
    deterministic = ((change == change[:, :1]) | ~outcome_mask[..., None]).all(dim=1)  # [Q, F]
    seen = set(state_codes(torch.cat([states, actions[..., None].float()], dim=2)).reshape(-1).tolist())
    query_codes = state_codes(torch.cat([queries, query_actions[:, None].float()], 1)).tolist()
    unseen = torch.tensor([code not in seen for code in query_codes])
    effect = deterministic & (change[:, 0] != 0) & unseen[:, None]  # [Q, F]
    probability = model.predict(queries.expand(batch, -1, -1), query_actions.expand(batch, -1)).feature_probability(
        queries.expand(batch, -1, -1), outcomes[:, 0].expand(batch, -1, -1))  # [B, Q, F]
    key = [FEATURE_NAMES.index(name) for name in ("have_key", "key_n", "key_e", "key_w", "key_s")]
    assert effect[:, key].sum() >= 5 * 30
    assert probability[:, effect[:, key].any(dim=1)][..., key].mean() > 0.95
    # Picking up or pressing never moves the agent: ns and ew do not change.
    assert probability[..., :2].mean() > 0.95


def test_bad_input_raises_value_error():
    model = make_model()
    with pytest.raises(ValueError, match="actions"):
        model.add(torch.zeros(2, 2), torch.tensor([0, 5]), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="states"):
        model.add(torch.zeros(3, 2), torch.tensor([0, 0, 0]), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="outside"):
        model.add(torch.full((2, 2), 11.0), torch.tensor([0, 0]), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="refit_policy"):
        FactoredModelConfig(refit_policy="sometimes")


def test_on_surprise_is_the_default_and_always_rebuilds_every_forest_each_step():
    assert FactoredModelConfig().refit_policy == "on_surprise"
    model = make_model(num_trials=2, refit_policy="always", sample_prob=1.0)
    state = torch.zeros(2, 2)
    for _ in range(3):  # the same, perfectly predicted experience: "always" still rebuilds
        model.add(state, torch.zeros(2, dtype=torch.long), state)
        assert model.fit().tolist() == [True, True]


def test_rebuilding_every_step_equals_one_fit_of_the_same_data():
    # A rebuild regrows only the trees whose samples changed and keeps the others: the forests
    # must be those a fit from scratch on the same experiences gives.
    generator = torch.Generator().manual_seed(4)
    stepwise = make_model(num_trials=2, refit_policy="always")
    for _ in range(40):
        states = torch.randint(-3, 3, (2, 2), generator=generator).float()
        actions = torch.randint(0, 2, (2,), generator=generator)
        stepwise.add(states, actions, states + torch.randint(-1, 2, (2, 2), generator=generator).float())
        stepwise.fit()
    fresh = make_model(num_trials=2, refit_policy="always")
    fresh.load_state_dict({name: t for name, t in stepwise.state_dict().items() if not name.startswith("forest.")})
    fresh.fit()  # no saved trees: every forest grown from scratch
    assert torch.equal(stepwise.forest.trees.tree_depth, fresh.forest.trees.tree_depth)
    queries = torch.randint(-3, 3, (2, 12, 2), generator=generator).float()
    query_actions = torch.randint(0, 2, (2, 12), generator=generator)
    assert torch.equal(
        stepwise.predict(queries, query_actions).tree_probs, fresh.predict(queries, query_actions).tree_probs
    )


def _three_trial_model(forest, generator, **config):
    """3 trials, 2 features, 2 actions; a hard or soft forest fitted on 30 random steps, or "unfitted"."""
    soft = SoftForest(SoftForestConfig(temperature=0.2), num_trees=5) if forest == "soft" else None
    model = FactoredForestModel(FactoredModelConfig(max_experiences=64, **config), 3, 2, 2, torch.full((2,), -10.0),
                                torch.full((2,), 10.0), seeds=0, forest=soft)
    if forest != "unfitted":
        for _ in range(30):
            states = torch.randint(-3, 3, (3, 2), generator=generator).float()
            model.add(
                states, torch.randint(0, 2, (3,), generator=generator),
                states + torch.randint(-1, 2, (3, 2), generator=generator),
            )
        model.fit()
    return model


@pytest.mark.parametrize("forest", ["hard", "soft", "unfitted"])
def test_predict_pairs_equals_predict_of_each_pair(forest):
    generator = torch.Generator().manual_seed(6)
    model = _three_trial_model(forest, generator)
    states = torch.randint(-3, 3, (3, 4, 2), generator=generator).float()
    actions = torch.randint(0, 2, (3, 4), generator=generator)
    dense = model.predict(states, actions)
    trials, queries = torch.tensor([0, 0, 2, 2, 2]), torch.tensor([1, 3, 0, 1, 2])  # trial 1 asks nothing
    pairs = model.predict_pairs(trials, states[trials, queries], actions[trials, queries])
    if forest == "soft":  # torch's sigmoid rounds differently in its vector and scalar loops
        torch.testing.assert_close(pairs.tree_probs[:, 0], dense.tree_probs[trials, queries], atol=1e-6, rtol=0)
    else:
        assert torch.equal(pairs.tree_probs[:, 0], dense.tree_probs[trials, queries])
    assert torch.equal(pairs.change_values, dense.change_values[trials])
    assert torch.equal(pairs.class_mask, dense.class_mask[trials])
    # The hard forest's keys of each (feature, leaves) combination: distinct features never share one.
    if forest == "hard":
        assert pairs.row_keys.shape == (5, 1, 2) and bool((pairs.row_keys[:, :, 0] != pairs.row_keys[:, :, 1]).all())
    else:
        assert pairs.row_keys is None
    with pytest.raises(ValueError, match="trials"):
        model.predict_pairs(trials + 1, states[trials, queries], actions[trials, queries])
    with pytest.raises(ValueError, match="actions"):
        model.predict_pairs(trials, states[trials, queries], actions[trials, queries] + 2)


@pytest.mark.parametrize("forest", ["hard", "soft", "unfitted"])
def test_queries_every_trial_shares_are_encoded_once_and_answered_as_copies(forest, monkeypatch):
    """An expanded view of the same queries for every trial (the accuracy probe's) reaches a hard
    forest as one row of inputs; the predictions equal those of per-trial copies."""
    generator = torch.Generator().manual_seed(9)
    model = _three_trial_model(forest, generator)
    states = torch.randint(-3, 3, (1, 5, 2), generator=generator).float().expand(3, -1, -1)
    actions = torch.randint(0, 2, (1, 5), generator=generator).expand(3, -1)
    copies = (states.contiguous(), actions.contiguous())
    encoded = []
    encode_inputs = model.encode_inputs
    monkeypatch.setattr(model, "encode_inputs", lambda *args: encoded.append(args[0].shape[0]) or encode_inputs(*args))
    assert torch.equal(model.predict(states, actions).tree_probs, model.predict(*copies).tree_probs)
    assert torch.equal(model.predict_mean(states, actions).mean(), model.predict_mean(*copies).mean())
    assert encoded == [1, 3, 1, 3]  # the shared queries once, the copies per trial


@pytest.mark.parametrize("forest", ["hard", "soft", "unfitted"])
def test_predict_mean_is_the_mean_of_predict_without_the_trees(forest):
    generator = torch.Generator().manual_seed(7)
    model = _three_trial_model(forest, generator, initial_classes=2)
    if forest != "unfitted":
        # A change seen after the fit: a class the trees do not know yet, padded with 0 in both.
        model.add(torch.zeros(3, 2), torch.zeros(3, dtype=torch.int64), torch.full((3, 2), 5.0))
    states = torch.randint(-3, 3, (3, 6, 2), generator=generator).float()
    actions = torch.randint(0, 2, (3, 6), generator=generator)
    dense, mean_only = model.predict(states, actions), model.predict_mean(states, actions)
    assert mean_only.tree_probs is None
    assert mean_only.mean().shape == dense.mean().shape == (3, 6, 2, model.vocabulary.num_classes)
    # The same average, summed in another order (tree by tree, not torch's mean over a strided axis).
    assert torch.allclose(mean_only.mean(), dense.mean(), rtol=0, atol=1e-6)
    assert torch.equal(mean_only.change_values, dense.change_values)
    assert torch.equal(mean_only.class_mask, dense.class_mask)
    with pytest.raises(ValueError, match="tree_probs, mean_probs or outcomes"):
        FactoredPrediction(None, dense.change_values, dense.class_mask)
