"""The figures' bands: Student-t intervals, cut at 0 for cumulative rewards, drawn by matplotlib."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from vanir_torch import plots  # noqa: E402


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
    assert plots._band_note([torch.zeros(5, 10), torch.zeros(5, 10)]) == "mean and 95% Student-t interval over 10 trials"
    assert plots._band_note([torch.zeros(5, 4), torch.zeros(5, 10)]).endswith("over 4 or 10 trials")
