"""The per-cell maps of curiosity and model error (vanir_torch.cell_maps), and their images in the
recording (vanir_torch.recording.map_images)."""

import numpy as np
import pytest
import torch

from envs.lightworld import NUM_ROOMS, PICKUP, PRESS, ROOM_HEIGHTS, ROOM_WIDTHS, LightWorld
from vanir_torch import recording
from vanir_torch.agents.random_agent import RandomAgent, RandomAgentConfig
from vanir_torch.agents.texplore_vanir import TexploreVanirAgent, TexploreVanirConfig
from vanir_torch.cell_maps import CellMaps
from vanir_torch.environment import EnvSpec
from vanir_torch.evaluation import AccuracyProbe, ExactMarginalModel
from vanir_torch.experiment import AgentSpec, ExperimentConfig, experiment_domain, run_agent
from vanir_torch.model.factored import FactoredModelConfig
from vanir_torch.planner import PlannerConfig


@pytest.fixture(scope="module")
def world():
    return LightWorld("paper")


@pytest.fixture(scope="module")
def maps(world):
    return CellMaps(world)


def test_the_cells_are_every_cell_an_agent_can_stand_on(maps):
    # Per room: the interior, the lock, the door and the entry cell (docs/lightworld.md).
    interiors = [30, 12, 18, 20]
    per_room = torch.bincount(maps.cells[:, 0], minlength=NUM_ROOMS).tolist()
    assert per_room == [cells + 3 for cells in interiors]
    assert torch.unique(maps.cells, dim=0).shape[0] == maps.num_cells == 92


def test_each_cell_keeps_up_to_k_of_its_states_spread_over_them(world):
    reachable = world.reachable_states()
    every = CellMaps(world, states_per_cell=10**6)
    assert every.states.shape[0] == reachable.shape[0]
    counts = torch.bincount(every.cell_of_state, minlength=every.num_cells)
    for k in (1, 3, 8):
        some = CellMaps(world, states_per_cell=k)
        kept = torch.bincount(some.cell_of_state, minlength=some.num_cells)
        assert torch.equal(kept, counts.clamp(max=k))
        # each kept state stands on its cell
        assert torch.equal(some.cells[some.cell_of_state, 1:].float(), some.states[:, :2])
    with pytest.raises(ValueError, match="states_per_cell must be >= 1, got 0"):
        CellMaps(world, states_per_cell=0)


def test_the_kept_states_of_a_cell_spread_over_its_key_positions(world):
    some = CellMaps(world, states_per_cell=8)
    room0 = some.cells[:, 0] == 0
    cell = int(torch.nonzero(room0 & (some.cells[:, 1] == 3) & (some.cells[:, 2] == 3))[0])
    states = some.states[some.cell_of_state == cell]
    # 30 key positions and the key-held states: not the first 8 in the order of reachable_states
    key_sensors = states[:, 5:9]
    assert torch.unique(key_sensors, dim=0).shape[0] >= 6


def test_a_cell_mean_averages_the_states_of_each_cell(maps):
    ew = maps.states[:, 1][None].expand(2, -1)  # each state's own ew: the mean over a cell is its ew
    assert torch.equal(maps._cell_mean(ew), maps.cells[:, 2].float()[None].expand(2, -1))


def test_the_exact_marginals_err_only_where_features_change_together(world):
    """A product of exact marginals is exact where at most one outcome is possible (pickup, press:
    deterministic in the paper preset) and wrong for a move, whose slips change several features."""
    states = world.reachable_states()[:200]
    actions = torch.tensor([0, PICKUP, PRESS]).repeat_interleave(200)
    probe = AccuracyProbe.at(world, states.repeat(3, 1), actions)
    joint, per_feature = probe.errors(ExactMarginalModel(world, 1))
    assert joint.shape == per_feature.shape == (1, 600)
    assert torch.all(joint[0, 200:] == 0) and torch.all(per_feature[0] < 1e-6)
    assert joint[0, :200].max() > 0.1
    assert torch.allclose(1 - joint.mean(), probe.accuracy(ExactMarginalModel(world, 1))["joint"].double())


def test_a_fresh_vanir_agent_is_equally_curious_everywhere_and_a_random_one_has_no_curiosity(world, maps):
    """With nothing seen every state-action is as novel as can be (delta = 1, times n = 3) and the
    trees, all empty, agree (D = 0)."""
    spec = EnvSpec.of(world)
    vanir = TexploreVanirAgent(TexploreVanirConfig(variance_weight=1.0, novelty_weight=3.0), spec, num_trials=2, seed=0)
    curiosity = maps.curiosity(vanir, 2)
    assert torch.equal(curiosity, torch.full((2, maps.num_cells), 3.0))
    random_agent = RandomAgent(RandomAgentConfig(), spec, num_trials=2, seed=0)
    assert maps.curiosity(random_agent, 2) is None
    error = maps.model_error(random_agent)
    assert error.shape == (2, maps.num_cells) and torch.all((error >= 0) & (error <= 1))


@pytest.mark.parametrize("model", [FactoredModelConfig(), FactoredModelConfig(dependent=True, tree_chains=True)],
                         ids=["independent", "dependent"])
def test_maps_follow_the_run_and_change_nothing_it_does(model):
    runs = []
    for interval in (0, 10):
        config = ExperimentConfig(
            agents=(AgentSpec("vanir_v1_n3", variance_weight=1.0, novelty_weight=3.0),), num_trials=2,
            exploration_steps=30, task_steps=0, combined_steps=0, evaluation_samples=200, cell_map_interval=interval,
            planner=PlannerConfig(num_simulations=4, parallel_rollouts=4, max_depth=5), model=model,
        )
        runs.append(run_agent(config.agents[0], config, experiment_domain(config), show_progress=False)[0])
    without, with_maps = runs
    assert torch.equal(without.states, with_maps.states) and torch.equal(without.actions, with_maps.actions)
    assert without.map_steps == [] and without.error_maps is None
    assert with_maps.map_steps == [0, 10, 20, 30]
    assert with_maps.curiosity_maps.shape == with_maps.error_maps.shape == (4, 2, 92)
    assert torch.all(with_maps.curiosity_maps[0] == 3.0)
    # the agent has seen the cells it walked: it is less curious there than it was
    assert torch.all(with_maps.curiosity_maps[-1].min(dim=1).values < 3.0)


def test_map_colors_run_from_the_first_stop_to_the_last():
    colors = recording.map_colors(np.array([0.0, 0.5, 1.0, -1.0, 2.0]))
    stops = recording.MAP_COLORS.astype(np.uint8)
    assert colors.tolist() == [stops[0].tolist(), stops[2].tolist(), stops[4].tolist(), stops[0].tolist(),
                               stops[4].tolist()]


def test_map_images_put_each_cell_on_its_pixel():
    # room 1 is 6 x 5: cell (ns 1, ew 2) is pixel row 6 - 1 - 1 = 4, column 2; (ns 0, ew 3), the
    # lock, is the bottom row
    cells = np.array([[1, 1, 2], [1, 0, 3], [0, 1, 1]])
    values = np.array([[1.0, 0.0, 0.5]])
    images = recording.map_images(cells, values, room=1)
    assert images.shape == (1, ROOM_HEIGHTS[1], ROOM_WIDTHS[1], 4)
    assert images[0, 4, 2].tolist() == [*recording.MAP_COLORS[4].astype(int).tolist(), 200]
    assert images[0, 5, 3].tolist() == [*recording.MAP_COLORS[0].astype(int).tolist(), 200]
    assert (images[0, ..., 3] > 0).sum() == 2  # room 0's cell is not in room 1's image
