"""The dependent (chained) factored model: the chain rule's outcome tables, the forests' input
masks, the joint accuracy a factored model cannot reach, checkpoints, and the exact oracle."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from test_evaluation import TwoFeatureWorld
from vanir_torch.checkpoint import load_model, save_model
from vanir_torch.evaluation import AccuracyProbe, ExactConditionalModel
from vanir_torch.model.chain import enumerate_chain
from vanir_torch.model.factored import FactoredForestModel, FactoredModelConfig
from vanir_torch.model.hard import HardForest, HardForestConfig
from vanir_torch.model.soft import SoftForest, SoftForestConfig
from vanir_torch.oracle_simulators import EnumeratedSimulator
from vanir_torch.planner import PlannerConfig, UCTPlanner
from vanir_torch.rewards import RewardWeights, chain_variance_reward
from vanir_torch.simulator import LearnedModelSimulator

# Two features, vocabularies (0, +1, -1): feature 0 moves +1 w.p. 0.7; feature 1 follows it when
# it moved, else goes 0 or -1 with equal chances.
VALUES = torch.tensor([[0.0, 1.0, -1.0], [0.0, 1.0, -1.0]])


def hand_made_conditional(position, rows, query):
    """[N, m=1, K=3] conditionals of the world above (rows: 1 input, then the prefix)."""
    if position == 0:
        return torch.tensor([[0.3, 0.7, 0.0]]).expand(len(query), -1)[:, None]
    moved = rows[:, 1] == 1.0
    return torch.where(moved[:, None], torch.tensor([0.0, 1.0, 0.0]), torch.tensor([0.5, 0.0, 0.5]))[:, None]


def enumerate_hand_made(num_queries, max_outcomes=16, keep_levels=False):
    values = VALUES.expand(num_queries, -1, -1)
    return enumerate_chain(hand_made_conditional, [0, 1], torch.zeros(num_queries, 1), values,
                           torch.ones_like(values, dtype=torch.bool), max_outcomes, keep_levels)


def test_the_chain_of_hand_made_conditionals_is_their_joint_most_likely_first():
    outcomes = enumerate_hand_made(2)
    # (c0, c1) = (+1, +1) 0.7, (0, 0) 0.15, (0, -1) 0.15, as class ids
    assert outcomes.classes.tolist() == [[[1, 1], [0, 0], [0, 2]]] * 2
    assert torch.allclose(outcomes.probs, torch.tensor([[0.7, 0.15, 0.15]] * 2))
    # At most two outcomes: the two most likely, renormalised.
    kept = enumerate_hand_made(1, max_outcomes=2)
    assert kept.classes.tolist() == [[[1, 1], [0, 0]]]
    assert torch.allclose(kept.probs, torch.tensor([[0.7 / 0.85, 0.15 / 0.85]]))


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 4), st.integers(2, 4), st.integers(1, 3), st.integers(0, 10**6))
def test_a_chains_outcome_probabilities_sum_to_one_and_match_the_chain_rule(features, classes, queries, seed):
    generator = torch.Generator().manual_seed(seed)
    # A random table of conditionals: P(c_i | c_{i-1}) for each feature i, keyed by the previous class.
    table = torch.rand(features, classes, classes, generator=generator) ** 3
    table[:, :, -1] += table.sum(dim=2) == 0  # no all-zero row
    table = table / table.sum(dim=2, keepdim=True)
    values = torch.arange(classes, dtype=torch.float32).expand(queries, features, -1)

    def conditional(position, rows, query):
        previous = rows[:, position].long() if position else torch.zeros(len(query), dtype=torch.int64)
        return table[position][previous][:, None]

    outcomes = enumerate_chain(conditional, list(range(features)), torch.zeros(queries, 1), values,
                               torch.ones_like(values, dtype=torch.bool), max_outcomes=classes**features)
    assert torch.allclose(outcomes.probs.sum(dim=1), torch.ones(queries))
    for query in range(queries):
        for classes_of, prob in zip(outcomes.classes[query], outcomes.probs[query], strict=True):
            if prob == 0:
                continue
            chain, previous = 1.0, 0
            for feature, kind in enumerate(classes_of.tolist()):
                chain *= table[feature, previous, kind].item()
                previous = kind
            assert prob.item() == pytest.approx(chain, rel=1e-5)


def test_queries_enumerated_together_equal_each_alone():
    generator = torch.Generator().manual_seed(3)
    forest_model = trained_model(dependent=True, steps=60, generator=generator)
    states = torch.randint(-2, 3, (2, 5, 2), generator=generator).float()
    actions = torch.randint(0, 2, (2, 5), generator=generator)
    together = forest_model.predict(states, actions).outcomes
    for trial in range(2):
        for query in range(5):
            alone = forest_model.predict_pairs(torch.tensor([trial]), states[trial, query : query + 1],
                                               actions[trial, query : query + 1]).outcomes
            live = alone.probs[0, 0] > 0
            assert torch.equal(alone.classes[0, 0][live], together.classes[trial, query][: int(live.sum())])
            assert torch.equal(alone.probs[0, 0][live], together.probs[trial, query][: int(live.sum())])


def trained_model(dependent, steps, generator, forest=None, sample_prob=0.55, tree_chains=False):
    """Two trials of a 2-feature world: action 1 moves both features +1 together w.p. 0.5 (else
    neither), action 0 moves neither."""
    model = FactoredForestModel(
        FactoredModelConfig(
            dependent=dependent, max_experiences=steps, sample_prob=sample_prob, tree_chains=tree_chains
        ),
        2, 2, 2,
        torch.full((2,), -10.0), torch.full((2,), 10.0), seeds=0, forest=forest,
    )
    for _ in range(steps):
        states = torch.randint(-2, 3, (2, 2), generator=generator).float()
        actions = torch.randint(0, 2, (2,), generator=generator)
        moves = (actions == 1) & (torch.rand(2, generator=generator) < 0.5)
        model.add(states, actions, states + moves.float()[:, None])
        model.fit()
    return model


def test_features_that_change_together_are_learned_jointly_only_by_the_dependent_model():
    world = TwoFeatureWorld()  # x grows w.p. 0.75, else y: the features never change together
    probe = AccuracyProbe(world, num_samples=4)
    scores = {}
    for dependent in (False, True):
        model = FactoredForestModel(FactoredModelConfig(dependent=dependent, max_experiences=40, sample_prob=1.0),
                                    2, 2, 1, torch.full((2,), -1.0), torch.full((2,), 50.0), seeds=0)
        for step in range(40):  # exactly 3 x-moves to 1 y-move
            x_moves = float(step % 4 != 0)
            model.add(torch.zeros(2, 2), torch.zeros(2, dtype=torch.int64),
                      torch.tensor([[x_moves, 1.0 - x_moves]]).expand(2, -1))
        model.fit()
        scores[dependent] = probe.accuracy(model)
    # Both models' marginals are exact; only the chain gives the joint: the independent product
    # puts 0.75 * 0.25 on each of "both" and "neither" and misses the joint by TV 0.375.
    for dependent in (False, True):
        assert scores[dependent]["per_feature"].tolist() == pytest.approx([1.0, 1.0])
    assert scores[False]["joint"].tolist() == pytest.approx([0.625, 0.625])
    assert scores[True]["joint"].tolist() == pytest.approx([1.0, 1.0])


@pytest.mark.parametrize("forest", ["hard", "soft"])
def test_a_dependent_forest_splits_only_on_the_changes_before_its_feature(forest):
    trees = SoftForest(SoftForestConfig(temperature=0.2), num_trees=5) if forest == "soft" else None
    model = trained_model(dependent=True, steps=50, generator=torch.Generator().manual_seed(0), forest=trees)
    # Inputs: 2 state features, 2 action columns, then the changes of features 0 and 1.
    if forest == "hard":
        split_input = model.forest.trees.split_input.view(2, 2, -1)  # [trial, feature, ...]
        assert (split_input[:, 0] < 4).all()  # feature 0 sees no change at all
        assert (split_input[:, 1] < 5).all() and (split_input[:, 1] == 4).any()  # feature 1 reads feature 0's
    states = torch.zeros(2, 1, 2)
    actions = torch.ones(2, 1, dtype=torch.int64)
    outcomes = model.predict(states, actions).outcomes
    both_or_neither = (outcomes.classes[..., 0] == outcomes.classes[..., 1]) | (outcomes.probs == 0)
    if forest == "hard":  # the trees learned that the features move together
        assert both_or_neither.all()
    assert torch.allclose(outcomes.probs.sum(dim=2), torch.ones(2, 1))


def test_a_groups_trees_never_test_an_input_its_mask_forbids():
    generator = torch.Generator().manual_seed(1)
    inputs = torch.randint(0, 4, (3, 80, 4), generator=generator).float()
    targets = ((inputs[..., 0] + inputs[..., 3]) % 3).long()  # input 3 explains the target best
    tree_mask = torch.rand(3, 5, 80, generator=generator) < 0.6
    allowed = torch.ones(3, 4, dtype=torch.bool)
    allowed[1, 3] = allowed[2, 0] = False
    forest = HardForest(HardForestConfig(), num_trees=5)
    forest.fit(inputs, targets, tree_mask, torch.ones(3, 3, dtype=torch.bool), torch.arange(3), input_mask=allowed)
    split_input = forest.trees.split_input
    assert (split_input[0] == 3).any() and (split_input[0] == 0).any()
    assert not (split_input[1] == 3).any() and not (split_input[2] == 0).any()
    # predict_in_groups walks each query through its own group's trees only, as predict does.
    queries = torch.randint(0, 4, (3, 7, 4), generator=generator).float()
    every_group = forest.predict(queries)  # [G, m, Q, K]
    groups = torch.tensor([0, 2, 1, 2, 0, 1, 1])
    asked = queries[groups, torch.arange(7)]
    assert torch.equal(forest.predict_in_groups(asked, groups), every_group[groups, :, torch.arange(7)])


def test_the_variance_reward_of_a_chain_weighs_each_prefix_by_its_probability():
    # Feature 0's two trees agree; feature 1's disagree (certain of different classes) after the
    # prefix c0 = +1 (probability 0.7) and agree after c0 = 0.
    def conditional(position, rows, query):
        if position == 0:
            return torch.tensor([[0.3, 0.7, 0.0]] * 2)[None].expand(len(query), -1, -1)
        moved = (rows[:, 1] == 1.0)[:, None, None]
        return torch.where(moved, torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), torch.tensor([[0.5, 0.0, 0.5]] * 2))

    values = VALUES.expand(1, -1, -1)
    mask = torch.ones_like(values, dtype=torch.bool)
    levels = enumerate_chain(conditional, [0, 1], torch.zeros(1, 1), values, mask, 16, keep_levels=True).levels
    # Two certain trees that disagree: KL(P1 || P2) = log(1 / 0.01) each way (the floor).
    pair_sum = 2 * math.log(100.0)
    assert chain_variance_reward(levels, mask, scale="literal").item() == pytest.approx(0.7 * pair_sum)
    # texplore_code: per feature / (m (m - 1) log 100), then the mean over the two features.
    assert chain_variance_reward(levels, mask).item() == pytest.approx(0.7 * pair_sum / (2 * math.log(100.0)) / 2)


@pytest.mark.parametrize("tree_chains", [False, True])
def test_a_dependent_checkpoint_predicts_as_the_model_it_saved(tmp_path, tree_chains):
    model = trained_model(dependent=True, steps=40, generator=torch.Generator().manual_seed(2), tree_chains=tree_chains)
    path = save_model(tmp_path / "model.pt", model)
    loaded, _ = load_model(path)
    states = torch.randint(-2, 3, (2, 6, 2), generator=torch.Generator().manual_seed(4)).float()
    actions = torch.randint(0, 2, (2, 6), generator=torch.Generator().manual_seed(5))
    for left, right in zip(
        (model.predict(states, actions).outcomes,), (loaded.predict(states, actions).outcomes,), strict=True
    ):
        assert torch.equal(left.classes, right.classes) and torch.equal(left.probs, right.probs)
    assert loaded.config.dependent and loaded.feature_order == model.feature_order
    assert loaded.config.tree_chains == tree_chains


def test_planning_on_the_exact_conditionals_in_chain_order_earns_what_the_exact_joint_earns(world):
    """The chain rule of exact conditionals is the joint, so UCT on it plans as on the world
    (measured: 3, 3, 3, 3 room changes on the joint, 3, 3, 3, 2 on the chain; their samples
    differ, the outcomes being listed in another order)."""
    trials, steps = 4, 120
    probe = AccuracyProbe(world, num_samples=300, seed=0)
    oracle = ExactConditionalModel(world, trials, feature_order=(4, 2, 3, 0, 1) + tuple(range(5, 17)))
    assert probe.accuracy(oracle)["joint"].tolist() == pytest.approx([1.0] * trials)
    simulators = {
        "joint": EnumeratedSimulator(world, world.task_reward),
        "chain": LearnedModelSimulator(oracle, None, RewardWeights(0.0, 0.0, 1.0), world.feature_low,
                                       world.feature_high, external_reward=world.task_reward),
    }
    earned = {}
    for name, simulator in simulators.items():
        generator = torch.Generator().manual_seed(0)
        planner = UCTPlanner(PlannerConfig(num_simulations=32, parallel_rollouts=32, max_depth=20), trials, 6)
        states, total = world.initial_states(trials, generator), torch.zeros(trials)
        with torch.inference_mode():
            for _ in range(steps):
                states, rewards = world.step(states, planner.act(simulator, states, generator), generator)
                total += rewards
        earned[name] = total.mean().item()
    assert earned["joint"] > 2.0  # the task is planned: about one room per 35 steps
    assert abs(earned["chain"] - earned["joint"]) <= 1.0, earned


def joint_as_dict(outcomes, query):
    """{classes tuple: total probability} of one query's outcome table (duplicates summed)."""
    joint = {}
    for classes_of, prob in zip(outcomes.classes[query].tolist(), outcomes.probs[query].tolist(), strict=True):
        if prob > 0:
            joint[tuple(classes_of)] = joint.get(tuple(classes_of), 0.0) + prob
    return joint


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 3), st.integers(2, 3), st.integers(1, 3), st.integers(2, 4), st.integers(0, 10**6))
def test_tree_chains_are_the_mean_of_each_trees_chain_computed_alone(features, classes, queries, trees, seed):
    generator = torch.Generator().manual_seed(seed)
    # Every tree's own table of conditionals P_t(c_i | c_{i-1}), each with zeros.
    table = torch.rand(trees, features, classes, classes, generator=generator) ** 3
    table = table * (torch.rand(table.shape, generator=generator) < 0.6)
    table[..., -1] += table.sum(dim=-1) == 0
    table = table / table.sum(dim=-1, keepdim=True)
    values = torch.arange(classes, dtype=torch.float32).expand(queries, features, -1)
    mask = torch.ones_like(values, dtype=torch.bool)

    def conditional_of(chosen):  # chosen: the trees the conditional answers with
        def conditional(position, rows, query):
            previous = rows[:, position].long() if position else torch.zeros(len(query), dtype=torch.int64)
            return table[chosen, position][:, previous].transpose(0, 1)  # [N, len(chosen), K]
        return conditional

    everything = classes**features * trees
    mixed = enumerate_chain(conditional_of(list(range(trees))), list(range(features)), torch.zeros(queries, 1), values,
                            mask, max_outcomes=everything, tree_chains=trees)
    alone = [enumerate_chain(conditional_of([t]), list(range(features)), torch.zeros(queries, 1), values, mask,
                             max_outcomes=everything) for t in range(trees)]
    assert torch.allclose(mixed.probs.sum(dim=1), torch.ones(queries))
    for query in range(queries):
        expected = {}
        for outcomes in alone:
            for key, prob in joint_as_dict(outcomes, query).items():
                expected[key] = expected.get(key, 0.0) + prob / trees
        got = joint_as_dict(mixed, query)
        assert got.keys() == expected.keys()
        for key in got:
            assert got[key] == pytest.approx(expected[key], rel=1e-5)


def test_with_tree_chains_a_trees_bag_is_the_same_in_every_features_forest():
    model = FactoredForestModel(FactoredModelConfig(dependent=True, tree_chains=True, max_experiences=50), 4, 3, 2,
                                torch.full((3,), -10.0), torch.full((3,), 10.0), seeds=7)
    bags = torch.stack([model._draw_bag(index) for index in range(50)])  # [N, B, F, m]
    assert torch.equal(bags, bags[:, :, :1].expand_as(bags))
    assert 0 < bags.float().mean() < 1  # yet a bag is a draw: not every tree gets every experience
    independent = FactoredForestModel(FactoredModelConfig(dependent=True, max_experiences=50), 4, 3, 2,
                                      torch.full((3,), -10.0), torch.full((3,), 10.0), seeds=7)
    other = torch.stack([independent._draw_bag(index) for index in range(50)])
    assert not torch.equal(other, other[:, :, :1].expand_as(other))


def test_an_experience_seen_once_comes_out_whole_in_the_trees_that_got_it():
    """Two features that change together once: the forests' mean chain multiplies each feature's
    share of trees that got it, the tree chains give that share itself (trees without split
    dropout, so that each tree that got the experience isolates it)."""
    forest = HardForestConfig(split_dropout=0.0)
    for tree_chains in (False, True):
        config = FactoredModelConfig(dependent=True, tree_chains=tree_chains, max_experiences=40, forest=forest)
        model = FactoredForestModel(config, 4, 2, 1, torch.full((2,), -10.0), torch.full((2,), 10.0), seeds=1)
        for step in range(40):  # state (0, 0) never changes; once, at (1, 1), both features jump +5
            jump = step == 20
            state = torch.tensor([[1.0, 1.0]] if jump else [[0.0, 0.0]]).expand(4, -1)
            model.add(state, torch.zeros(4, dtype=torch.int64), state + 5.0 * jump)
        model.fit()
        outcomes = model.predict(torch.ones(4, 1, 2), torch.zeros(4, 1, dtype=torch.int64)).outcomes
        both = outcomes.classes[:, 0].ne(0).all(dim=2)  # [B, O]: the outcomes where both features jump
        joint = (outcomes.probs[:, 0] * both).sum(dim=1)
        shares = model._tree_mask[:, :, :, 20].float().mean(dim=2)  # [B, F]: each forest's share that got it
        expected = shares[:, 0] if tree_chains else shares.prod(dim=1)
        assert torch.allclose(joint, expected), (tree_chains, joint, shares)
        assert (shares < 1).any()  # some forest left it out in some trial: the two rules differ


def test_tree_chains_are_refused_for_an_independent_model():
    with pytest.raises(ValueError, match="tree_chains .* needs dependent=True"):
        FactoredModelConfig(tree_chains=True)
