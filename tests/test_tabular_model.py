"""The tabular ML model: exact on seen deterministic pairs, no change on unseen, ML frequencies."""

import torch

from vanir_torch.model.tabular import TabularModel


def test_seen_deterministic_pairs_are_exact_and_unseen_pairs_predict_no_change():
    model = TabularModel(num_trials=2, num_features=2, num_actions=3)
    states = torch.tensor([[0.0, 1.0], [2.0, 0.5]])
    next_states = torch.tensor([[1.0, 1.0], [2.0, 0.25]])
    model.add(states, torch.tensor([1, 2]), next_states)
    assert model.fit().tolist() == [True, True]
    queries = torch.stack([states, states], dim=1)  # [B, S=2, F]
    actions = torch.tensor([[1, 0], [2, 1]])  # the seen action, then an unseen one
    prediction = model.predict(queries, actions)
    assert prediction.tree_probs.shape[3] == 1
    expected_next = torch.stack([next_states, states], dim=1)  # seen pair: its outcome; unseen: no change
    assert torch.equal(prediction.probability(queries, expected_next), torch.ones(2, 2))
    assert torch.equal(model.joint_probability(queries, actions, expected_next), torch.ones(2, 2))


def test_stochastic_pair_gets_maximum_likelihood_frequencies():
    model = TabularModel(num_trials=1, num_features=2, num_actions=1)
    state = torch.tensor([[0.0, 0.0]])
    action = torch.tensor([0])
    outcomes = [[1.0, 0.0]] * 3 + [[0.0, 1.0]] * 1  # 3/4 then 1/4; the features are correlated
    for outcome in outcomes:
        model.add(state, action, torch.tensor([outcome]))
    other = torch.tensor([[5.0, 5.0]])
    for _ in range(2):  # another pair, with the same next state as the first's most likely one
        model.add(other, action, torch.tensor([[1.0, 0.0]]))
    model.fit()
    query, query_action = state.unsqueeze(1), action.unsqueeze(1)
    prediction = model.predict(query, query_action)
    first = prediction.feature_probability(query, torch.tensor([[[1.0, 0.0]]]))
    assert torch.allclose(first, torch.tensor([[[0.75, 0.75]]]))
    # The factored product of marginals vs the exact joint ML estimate.
    assert torch.allclose(prediction.probability(query, torch.tensor([[[1.0, 1.0]]])), torch.tensor([[0.75 * 0.25]]))
    joint = model.joint_probability(query, query_action, torch.tensor([[[1.0, 0.0]]]))
    assert torch.allclose(joint, torch.tensor([[0.75]]))
    assert torch.equal(model.joint_probability(query, query_action, torch.tensor([[[1.0, 1.0]]])), torch.zeros(1, 1))
    # Outcomes are counted per (state, action): the other pair's shared next state is its own.
    assert torch.allclose(
        model.joint_probability(other[None], query_action, torch.tensor([[[1.0, 0.0]]])), torch.ones(1, 1)
    )


def test_trials_are_independent():
    model = TabularModel(num_trials=2, num_features=1, num_actions=1)
    model.add(torch.tensor([[0.0], [0.0]]), torch.tensor([0, 0]), torch.tensor([[1.0], [-1.0]]))
    model.fit()
    query = torch.zeros(2, 1, 1)
    prediction = model.predict(query, torch.zeros(2, 1, dtype=torch.long))
    assert torch.equal(prediction.probability(query, torch.tensor([[[1.0]], [[-1.0]]])), torch.ones(2, 1))
    assert torch.equal(prediction.probability(query, torch.tensor([[[-1.0]], [[1.0]]])), torch.zeros(2, 1))
