"""The accuracy metric on hand-made worlds, and the exact reference models on Light World."""

import pytest
import torch

from vanir_torch.environment import EnvSpec
from vanir_torch.evaluation import AccuracyProbe, ExactMarginalModel, HeldOutTransitions, NoChangeModel
from vanir_torch.model.base import FactoredPrediction
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig


class TwoFeatureWorld:
    """One state (0, 0) and one action: x grows w.p. 0.75, otherwise y grows."""

    num_features, num_actions = 2, 1

    def sample_valid_states(self, n, generator=None):
        return torch.zeros(n, 2)

    def reachable_states(self):
        return torch.zeros(1, 2)

    def is_valid(self, states):
        return (states == 0).all(dim=-1)

    def transition_distribution(self, states, actions):
        count = states.shape[0]
        outcomes = states[:, None, :] + torch.tensor([[1.0, 0.0], [0.0, 1.0]])[None]
        probs = torch.tensor([[0.75, 0.25]], dtype=torch.float64).expand(count, 2)
        return outcomes, probs, torch.ones(count, 2, dtype=torch.bool)


def test_no_change_model_scores_the_hand_computed_values():
    probe = AccuracyProbe(TwoFeatureWorld(), num_samples=4)
    scores = probe.accuracy(NoChangeModel(2, 2, 1))
    # joint: all predicted mass on (0, 0), outside the support -> TV 1
    assert scores["joint"].tolist() == [0.0, 0.0]
    # x: TV((1:.75, 0:.25), (0:1)) = .75; y: TV((0:.75, 1:.25), (0:1)) = .25; mean .5
    assert scores["per_feature"].tolist() == [pytest.approx(0.5)] * 2


def test_exact_marginals_are_perfect_per_feature_and_lose_the_correlation_jointly():
    world = TwoFeatureWorld()
    scores = AccuracyProbe(world, num_samples=3).accuracy(ExactMarginalModel(world, 2))
    assert scores["per_feature"].tolist() == [pytest.approx(1.0)] * 2
    # product of marginals: (1,0) .5625, (0,1) .0625, (1,1) .1875, (0,0) .1875 -> TV .375
    assert scores["joint"].tolist() == [pytest.approx(0.625)] * 2


class ExactModeModel(ExactMarginalModel):
    """Each feature's most likely change with probability 1: a factored model too."""

    def predict(self, states, actions):
        marginals = super().predict(states, actions)
        mode = marginals.tree_probs.argmax(dim=-1)
        one_hot = torch.nn.functional.one_hot(mode, marginals.tree_probs.shape[-1]).to(marginals.tree_probs.dtype)
        return FactoredPrediction(one_hot, marginals.change_values, marginals.class_mask)


def test_the_exact_marginals_are_a_reference_not_a_bound_on_factored_models():
    # TV is not what the marginals minimise: all mass on (1, 0), each feature's mode, scores .75
    # jointly against the marginals' product's .625, and .75 per feature.
    world = TwoFeatureWorld()
    scores = AccuracyProbe(world, num_samples=3).accuracy(ExactModeModel(world, 2))
    assert scores["joint"].tolist() == [pytest.approx(0.75)] * 2
    assert scores["per_feature"].tolist() == [pytest.approx(0.75)] * 2


def test_exact_marginal_model_is_exact_per_feature_on_world(world):
    probe = AccuracyProbe(world, num_samples=400, seed=1)
    scores = probe.accuracy(ExactMarginalModel(world, 1))
    assert scores["per_feature"].item() == pytest.approx(1.0, abs=1e-6)
    # moves correlate the position and sensor features, so the exact marginals' joint score is
    # well below 1, yet above a model that predicts no change
    assert probe.accuracy(NoChangeModel(1, 17, 6))["joint"].item() < scores["joint"].item() < 0.9


def test_chunking_does_not_change_the_scores(world):
    """A learned model, whose predictions differ from query to query, so a chunk that read
    another chunk's queries would score otherwise."""
    whole = AccuracyProbe(world, num_samples=300, seed=2, chunk_size=300)
    chunked = AccuracyProbe(world, num_samples=300, seed=2, chunk_size=70)
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(max_experiences=80), 2, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=5)
    generator = torch.Generator().manual_seed(5)
    states = world.sample_valid_states(2 * 80, generator).view(80, 2, 17)
    actions = torch.randint(6, (80, 2), generator=generator)
    for step in range(80):
        model.add(states[step], actions[step], world.step(states[step], actions[step], generator)[0])
    model.fit()
    for key in ("joint", "per_feature"):
        assert torch.allclose(whole.accuracy(model)[key], chunked.accuracy(model)[key])
    assert not torch.allclose(
        whole.accuracy(model)["per_feature"], whole.accuracy(NoChangeModel(2, 17, 6))["per_feature"]
    )
    with pytest.raises(ValueError, match="chunk_size must be >= 1, got 0"):
        AccuracyProbe(world, num_samples=10, chunk_size=0)


def test_a_probe_scoring_a_learning_forest_model_again_scores_as_a_new_probe(world):
    """The probe's memos keep the leaves of the trees a refit did not regrow; the scores are those
    of a probe that walks every tree."""
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(max_experiences=60), 2, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=3)
    generator = torch.Generator().manual_seed(3)
    states = world.initial_states(2, generator)
    probe = AccuracyProbe(world, num_samples=40, seed=4, chunk_size=15)
    for step in range(60):
        actions = torch.randint(6, (2,), generator=generator)
        next_states, _ = world.step(states, actions, generator)
        model.add(states, actions, next_states)
        model.fit()
        states = next_states
        if step % 6 == 5:
            scores = probe.accuracy(model)
            fresh = AccuracyProbe(world, num_samples=40, seed=4, chunk_size=15).accuracy(model)
            assert all(torch.equal(scores[name], fresh[name]) for name in fresh), step
    assert all(memo.contents is not None for memo in probe._memos)


def test_the_probe_sample_is_fixed_by_its_seed(world):
    first, second = AccuracyProbe(world, 50, seed=3), AccuracyProbe(world, 50, seed=3)
    assert torch.equal(first.states, second.states) and torch.equal(first.actions, second.actions)
    assert bool(world.is_valid(first.states).all())
    with pytest.raises(ValueError, match="num_samples"):
        AccuracyProbe(world, 0)


def _reference_accuracy(world, probe, model):
    """The two accuracies from the model's full prediction, query by query: [B] joint, [B] per-feature."""
    batch, num_features = model.num_trials, world.num_features
    prediction = model.predict(probe.states.expand(batch, -1, -1), probe.actions.expand(batch, -1))
    outcomes, probs, mask = world.transition_distribution(probe.states, probe.actions)
    joint_error = torch.zeros(batch, dtype=torch.float64)
    feature_error = torch.zeros(batch, dtype=torch.float64)
    for query in range(probe.num_samples):
        support, true = outcomes[query][mask[query]], probs[query][mask[query]]  # [K_s, F], [K_s]
        sub = FactoredPrediction(
            prediction.tree_probs[:, query : query + 1], prediction.change_values, prediction.class_mask
        )
        state = probe.states[query].expand(batch, 1, -1)
        predicted = torch.stack(
            [sub.probability(state, next_state.expand(batch, 1, -1))[:, 0] for next_state in support], 1
        )
        joint_error += 0.5 * ((predicted.double() - true).abs().sum(1) + (1 - predicted.double().sum(1)).clamp_min(0))
        for feature in range(num_features):
            values = support[:, feature].unique()
            true_marginal = torch.stack([true[support[:, feature] == value].sum() for value in values])
            next_states = probe.states[query].repeat(len(values), 1)
            next_states[:, feature] = values
            predicted = torch.stack(
                [sub.feature_probability(state, s.expand(batch, 1, -1))[:, 0, feature] for s in next_states], 1
            )
            predicted = predicted.double()
            feature_error += 0.5 * ((predicted - true_marginal).abs().sum(1) + (1 - predicted.sum(1)).clamp_min(0))
    return 1 - joint_error / probe.num_samples, 1 - feature_error / (probe.num_samples * num_features)


def test_a_forest_models_scores_equal_a_query_by_query_computation(world):
    spec = EnvSpec.of(world)
    model = FactoredForestModel(FactoredModelConfig(max_experiences=80), 2, 17, 6, spec.feature_low,
                                spec.feature_high, seeds=5)
    generator = torch.Generator().manual_seed(5)
    states = world.initial_states(2, generator)
    for _ in range(80):  # a short random walk: some true changes stay unseen (class -1 in the probe)
        actions = torch.randint(6, (2,), generator=generator)
        next_states, _ = world.step(states, actions, generator)
        model.add(states, actions, next_states)
        states = next_states
    model.fit()
    probe = AccuracyProbe(world, num_samples=40, seed=6, chunk_size=15)
    scores = probe.accuracy(model)
    joint, per_feature = _reference_accuracy(world, probe, model)
    assert torch.allclose(scores["joint"].double(), joint, atol=1e-5)
    assert torch.allclose(scores["per_feature"].double(), per_feature, atol=1e-5)
    assert 0.0 < float(scores["joint"].min()) and float(scores["per_feature"].max()) < 1.0


def test_a_probe_of_given_state_actions_scores_them_as_the_sampled_probe_scores_the_same_sample(world):
    """`AccuracyProbe.at` is the probe without the sampling: on the sampled probe's own
    state-actions it gives its scores exactly, and on one part of the domain that part's."""
    probe = AccuracyProbe(world, num_samples=300, seed=2, chunk_size=64)
    model = ExactMarginalModel(world, 1)
    given = AccuracyProbe.at(world, probe.states, probe.actions, chunk_size=64)
    for key, score in probe.accuracy(model).items():
        assert torch.equal(given.accuracy(model)[key], score)
    # a pickup or press that changes nothing is predicted exactly, jointly too
    no_op = (probe.actions >= 4) & (world.press_category(probe.states) == 4)
    outcomes, probs, mask = world.transition_distribution(probe.states, probe.actions)
    unchanged = ((outcomes == probe.states[:, None]).all(dim=2) | ~mask).all(dim=1)
    part = no_op & unchanged
    assert 0 < int(part.sum()) < part.numel()
    scores = AccuracyProbe.at(world, probe.states[part], probe.actions[part]).accuracy(model)
    assert scores["joint"].item() == pytest.approx(1.0) and scores["per_feature"].item() == pytest.approx(1.0)


def test_a_probe_of_given_state_actions_refuses_mismatched_lengths_in_one_line(world):
    with pytest.raises(ValueError, match="got 3 and 2"):
        AccuracyProbe.at(world, world.sample_valid_states(3), torch.zeros(2, dtype=torch.long))


def _walked_model(world, dependent: bool) -> FactoredForestModel:
    """A forest model of two trials after a 150-step random walk each."""
    spec = EnvSpec.of(world)
    config = FactoredModelConfig(max_experiences=150, dependent=dependent, tree_chains=dependent)
    model = FactoredForestModel(config, 2, 17, 6, spec.feature_low, spec.feature_high, seeds=7)
    generator = torch.Generator().manual_seed(7)
    states = world.initial_states(2, generator)
    for _ in range(150):
        actions = torch.randint(6, (2,), generator=generator)
        next_states, _ = world.step(states, actions, generator)
        model.add(states, actions, next_states)
        states = next_states
    model.fit()
    return model


@pytest.mark.parametrize("dependent", [False, True])
def test_held_out_scores_estimate_the_exact_expected_probability_within_sampling_error(world, dependent):
    """On 200 state-actions, each sampled 30 times, the held-out scores match sum_s' P(s') Q(s')
    computed from the exact distributions, within 4 standard errors of the 6000 transitions."""
    model = _walked_model(world, dependent)
    generator = torch.Generator().manual_seed(8)
    states = world.sample_valid_states(200, generator)
    actions = torch.randint(6, (200,), generator=generator)
    repeats = 30
    held_states, held_actions = states.repeat(repeats, 1), actions.repeat(repeats)
    held_out = HeldOutTransitions(held_states, held_actions, world.step(held_states, held_actions, generator)[0])
    scores = held_out.accuracy(model, chunk_size=700)

    outcomes, probs, mask = world.transition_distribution(states, actions)  # [S, K, F], [S, K]
    width = outcomes.shape[1]
    queries = states[:, None].expand(-1, width, -1).reshape(1, -1, 17).expand(2, -1, -1)
    prediction = model.predict_mean(queries, actions[:, None].expand(-1, width).reshape(1, -1).expand(2, -1))
    nexts = outcomes.reshape(1, -1, 17).expand(2, -1, -1)
    weights = (probs * mask).double().reshape(1, -1)
    exact_joint = (prediction.probability(queries, nexts).double() * weights).view(2, 200, width).sum(dim=2)
    exact_feature = (prediction.feature_probability(queries, nexts).double().mean(dim=2) * weights)
    exact_feature = exact_feature.view(2, 200, width).sum(dim=2)

    held_prediction = model.predict_mean(held_states.expand(2, -1, -1), held_actions.expand(2, -1))
    nexts_held = held_out.next_states.expand(2, -1, -1)
    samples = {"joint": held_prediction.probability(held_states.expand(2, -1, -1), nexts_held).double(),
               "per_feature": held_prediction.feature_probability(held_states.expand(2, -1, -1),
                                                                  nexts_held).double().mean(dim=2)}
    for key, exact in (("joint", exact_joint), ("per_feature", exact_feature)):
        assert torch.allclose(scores[key].double(), samples[key].mean(dim=1), atol=1e-6)  # the chunks add up
        standard_error = samples[key].std(dim=1) / samples[key].shape[1] ** 0.5
        gap = (scores[key].double() - exact.mean(dim=1)).abs()
        assert (gap < 4 * standard_error + 1e-9).all(), (key, gap, standard_error)
    assert (scores["joint"] < scores["per_feature"]).all()  # a walked model is far from certain of the joint


def test_held_out_scores_of_hand_made_cases(world):
    """Presses are deterministic in the paper preset: the exact marginals give every press's
    outcome probability 1. The "no change" model scores the share of transitions that changed
    nothing, jointly, and per feature the share of features that kept their value."""
    generator = torch.Generator().manual_seed(9)
    states = world.sample_valid_states(300, generator)
    presses = torch.full((300,), 5)
    pressed = HeldOutTransitions(states, presses, world.step(states, presses, generator)[0])
    exact = pressed.accuracy(ExactMarginalModel(world))
    assert exact["joint"].tolist() == [1.0] and exact["per_feature"].tolist() == [1.0]

    moves = torch.randint(4, (300,), generator=generator)
    next_states = world.step(states, moves, generator)[0]
    moved = HeldOutTransitions(states, moves, next_states).accuracy(NoChangeModel(1, 17, 6))
    unchanged = (next_states == states).all(dim=1).double().mean()
    kept = (next_states == states).double().mean()
    assert moved["joint"].item() == pytest.approx(unchanged.item(), abs=1e-6)
    assert moved["per_feature"].item() == pytest.approx(kept.item(), abs=1e-6)
    with pytest.raises(ValueError, match=r"need states \[N, F\], actions \[N\] and next_states \[N, F\]"):
        HeldOutTransitions(states, moves[:10], next_states)


def test_collected_transitions_never_record_a_reset_as_a_next_state(world):
    """Episodes truncated every 3 steps through gymnasium: every collected transition is one the
    exact world can make (a reset recorded as a next state would put the agent anywhere), and the
    same seed collects the same set."""
    import envs  # noqa: F401  (registers vanir/LightWorld-v0)
    from vanir_torch.environment import GymBatchEnv

    def collect(seed):
        env = GymBatchEnv("vanir/LightWorld-v0", num_trials=2, seed=seed, max_episode_steps=3)
        return HeldOutTransitions.collect(env, num_transitions=41, seed=seed, batch_size=2)

    held_out = collect(3)
    assert held_out.num_transitions == 41
    outcomes, probs, mask = world.transition_distribution(held_out.states, held_out.actions)
    possible = ((outcomes == held_out.next_states[:, None]).all(dim=2) & mask & (probs > 0)).any(dim=1)
    assert possible.all()
    states, next_states = held_out.states[0::2], held_out.next_states[0::2]  # trial 0's 21 transitions
    went_on = (states[1:] == next_states[:-1]).all(dim=1)
    assert (~went_on).nonzero().squeeze(1).add(1).tolist() == [3, 6, 9, 12, 15, 18]  # each after a reset
    again = collect(3)
    assert torch.equal(again.states, held_out.states) and torch.equal(again.next_states, held_out.next_states)
    with pytest.raises(ValueError, match="num_transitions and batch_size must be >= 1"):
        HeldOutTransitions.collect(world, num_transitions=0, seed=0)
