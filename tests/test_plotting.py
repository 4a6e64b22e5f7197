"""Figures: `plot_learning_curves` draws its lines and bands and refuses malformed curves."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest
import torch

from metadreamer_rl.plotting import plot_learning_curves, save_figure


def test_learning_curves_draw_one_line_per_curve_and_bands_where_std_is_given(tmp_path):
    fig = plot_learning_curves(
        {
            "R8": torch.tensor([[800.0, -250.0, 5.0], [1600.0, -200.0, 4.0]]),
            "R8I8": [(800, -240.0, 3.0), (1600, -150.0, 6.0)],
            "prior z": [(800, -260.0), (1600, -255.0)],
        },
        styles={"prior z": {"ls": "--"}},
        title="navigation2d",
    )
    ax = fig.axes[0]
    assert [line.get_label() for line in ax.get_lines()] == ["R8", "R8I8", "prior z"]
    assert ax.get_lines()[2].get_linestyle() == "--"
    assert ax.get_lines()[0].get_xydata().tolist() == [[800.0, -250.0], [1600.0, -200.0]]
    assert len(ax.collections) == 2  # the two mean +- std bands
    assert ax.get_xlabel() == "real transitions"
    path = save_figure(fig, tmp_path / "curves.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.get_fignums()  # save_figure closed it


def test_learning_curves_draw_dashed_horizontal_lines():
    fig = plot_learning_curves(
        {"R8": [(800, -250.0), (1600, -200.0)]},
        hlines={"oracle": -120.0, "other": -300.0},
        styles={"other": {"color": "tab:red", "ls": ":"}},
    )
    ax = fig.axes[0]
    assert [line.get_label() for line in ax.get_lines()] == ["R8", "oracle", "other"]
    oracle, other = ax.get_lines()[1:]
    assert oracle.get_linestyle() == "--"
    assert list(oracle.get_ydata()) == [-120.0, -120.0]
    assert other.get_linestyle() == ":"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["R8", "oracle", "other"]
    plt.close(fig)


def test_learning_curve_rows_of_another_width_are_refused():
    with pytest.raises(ValueError, match=r"curve 'R8': rows must be \(x, mean\[, std\]\)"):
        plot_learning_curves({"R8": [(1.0, 2.0, 3.0, 4.0)]})
    assert not plt.get_fignums()  # refused before any figure was made
