"""The figures' bands: Student-t intervals, cut at 0 for cumulative rewards, drawn by matplotlib."""

import pytest
import torch

from vanir_torch import plots

matplotlib = pytest.importorskip("matplotlib")  # the optional `plots` extra
matplotlib.use("Agg")
plt = pytest.importorskip("matplotlib.pyplot")


def _band_edges(table, floor):
    figure, axis = plt.subplots()
    plots._band(axis, range(table.shape[0]), table, "agent", floor=floor)
    vertices = axis.collections[0].get_paths()[0].vertices  # the band's outline
    plt.close(figure)
    return vertices[:, 1]


def test_a_cumulative_rewards_band_is_the_t_interval_cut_at_zero():
    # three trials: rewards 0, 0, 3 -> mean 1, std sqrt(3), half-width 4.3027 * sqrt(3) / sqrt(3) = 4.3027
    table = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]])
    edges = _band_edges(table, floor=0.0)
    assert min(edges) == 0.0
    assert abs(max(edges) - (1.0 + 4.3027)) < 1e-3
    uncut = _band_edges(table, floor=None)  # accuracy bands are not cut
    assert abs(min(uncut) - (1.0 - 4.3027)) < 1e-3


def test_the_title_says_what_the_band_is():
    assert (
        plots._band_note([torch.zeros(5, 10), torch.zeros(5, 10)]) == "mean and 95% Student-t interval over 10 trials"
    )
    assert plots._band_note([torch.zeros(5, 4), torch.zeros(5, 10)]).endswith("over 4 or 10 trials")


def test_the_figures_are_written_as_png_and_svg_with_the_papers_names(tmp_path):
    from vanir_torch.experiment import AgentRun, AgentSpec, ExperimentReferences, agent_label

    presses = torch.tensor([[0, -1], [4, 4], [0, 2]])  # lock_correct, other, key; -1: no press
    runs = [AgentRun(name, accuracy_steps=[0, 3], accuracy_joint=[torch.zeros(2), torch.ones(2)],
                     accuracy_per_feature=[torch.zeros(2), torch.ones(2)], press_category=presses,
                     task_rewards=torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
            for name in ("vanir_v1_n3", "random")]  # fmt: skip
    labels = {spec.name: agent_label(spec) for spec in (AgentSpec("vanir_v1_n3"), AgentSpec("random", kind="random"))}
    refs = ExperimentReferences(
        optimal_task_reward=1.0, optimal_combined_reward=1.0, exact_marginals_joint_accuracy=0.5
    )
    written = plots.write_plots(tmp_path, runs, refs, labels)
    assert sorted(path.name for path in written) == [f"{name}.{form}" for name in ("accuracy", "press", "task")
                                                     for form in ("png", "svg")]  # fmt: skip
    assert (tmp_path / "task.png").read_bytes().startswith(b"\x89PNG")
    svg = (tmp_path / "press.svg").read_text()
    assert "TEXPLORE-VANIR v=1, n=3" in svg and "vanir_v1_n3" not in svg and "lock correct" in svg


def test_agents_are_named_as_in_the_paper():
    from vanir_torch.experiment import AgentSpec, agent_label, agent_labels

    assert agent_label(AgentSpec("a", variance_weight=0.0, novelty_weight=1.0)) == "TEXPLORE-VANIR v=0, n=1"
    assert agent_label(AgentSpec("b", variance_weight=0.5, novelty_weight=3.0)) == "TEXPLORE-VANIR v=0.5, n=3"
    # Figure 6's "agent using only external rewards"
    external_only = AgentSpec("e", variance_weight=0.0, novelty_weight=0.0)
    assert agent_label(external_only) == "TEXPLORE-VANIR, external reward only"
    assert [agent_label(AgentSpec("c", kind=kind)) for kind in ("random", "least_taken", "tabular", "iac")] == [
        "random", "least-taken", "tabular model", "IAC"]
    twins = [AgentSpec("fast"), AgentSpec("slow", replan_on_change=False), AgentSpec("r", kind="random")]
    assert agent_labels(twins) == {"fast": "TEXPLORE-VANIR v=1, n=3 (fast)", "slow": "TEXPLORE-VANIR v=1, n=3 (slow)",
                                   "r": "random"}


def test_rooms_image_puts_each_cell_on_its_room_and_row():
    import numpy as np

    # rooms 7, 5, 5, 7 cells wide, a column apart: room 1 starts at column 8, room 3 at 20; height 8
    cells = np.array([[0, 0, 2], [1, 3, 0], [3, 5, 6]])
    image = plots.rooms_image(cells, np.array([0.25, 0.5, 0.75]))
    assert image.shape == (8, 27)
    assert image[7, 2] == 0.25 and image[4, 8] == 0.5 and image[2, 26] == 0.75
    assert np.isnan(image).sum() == image.size - 3


def test_cell_maps_are_drawn_for_the_agents_that_have_them(tmp_path):
    from vanir_torch.experiment import AgentRun, ExperimentReferences

    cells = torch.tensor([[0, 1, 1], [1, 1, 1], [2, 1, 1], [3, 1, 1]])
    maps = torch.rand(3, 2, 4, generator=torch.Generator().manual_seed(0))  # [E, B, C]
    vanir = AgentRun("vanir", map_cells=cells, map_steps=[0, 10, 20], curiosity_maps=maps, error_maps=maps)
    random_agent = AgentRun("random", map_cells=cells, map_steps=[0, 10, 20], error_maps=maps)
    written = plots.write_plots(tmp_path, [vanir, random_agent], ExperimentReferences(1.0, 1.0, 0.5))
    assert sorted(path.name for path in written) == ["curiosity.png", "curiosity.svg", "model_error.png",
                                                     "model_error.svg"]
    curiosity, error = (tmp_path / "curiosity.svg").read_text(), (tmp_path / "model_error.svg").read_text()
    assert "mean over 2 trials" in curiosity and "vanir" in curiosity and "random" not in curiosity
    assert "random" in error and "step 20" in error


def test_figure5_bars_are_each_agents_mean_presses_per_trial_by_category(tmp_path, monkeypatch):
    from vanir_torch.experiment import PRESS_CATEGORY_NAMES, AgentRun, ExperimentReferences

    closed = []
    monkeypatch.setattr(plt, "close", closed.append)  # keep the figures to read their bars
    # two trials, three steps: agent "a" presses lock_correct twice in trial 0, other once in trial 1
    a = torch.tensor([[0, 4], [0, -1], [-1, -1]])
    b = torch.tensor([[2, 2], [2, 2], [2, -1]])  # key presses: 3 and 2
    runs = [AgentRun("a", press_category=a), AgentRun("b", press_category=b)]
    plots.write_plots(tmp_path, runs, ExperimentReferences(1.0, 1.0, 0.5))
    (axis,) = next(figure for figure in closed if figure.axes[0].get_title().startswith("Press")).axes
    heights = [patch.get_height() for patch in axis.patches]
    categories = len(PRESS_CATEGORY_NAMES)
    expected_a = [1.0 if name == "lock_correct" else 0.5 if name == "other" else 0.0 for name in PRESS_CATEGORY_NAMES]
    expected_b = [2.5 if name == "key" else 0.0 for name in PRESS_CATEGORY_NAMES]
    assert heights == expected_a + expected_b and len(heights) == 2 * categories
