"""The paper-style figures: structure, style and files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.axes import Axes
from matplotlib.colors import to_hex
from matplotlib.figure import Figure

from coadapt.errors import CoadaptError
from coadapt.relations import RelationalNetwork
from coadapt.report import figures, tables

LEGEND = ["Blue Agent", "Red Agent", "Orange Agent", "Green Agent"]
OPTIMUM = {
    "before": dict.fromkeys(["blue", "red", "orange", "green"], 6.0),
    "after": {"blue": 10, "red": 9, "orange": 10, "green": 11},
}


@pytest.fixture(scope="module")
def small(make_metrics: Callable[..., pd.DataFrame]) -> pd.DataFrame:
    return make_metrics(seeds=(0, 1, 2), n_episodes=600, malfunction_episode=300, recovery=100)


class StubNetwork:
    """Stands in for coadapt.relations.RelationalNetwork: records the axes it drew on."""

    def __init__(self) -> None:
        self.axes: list[Axes] = []

    def draw(self, ax: Axes) -> Axes:
        self.axes.append(ax)
        ax.plot([0, 1], [0, 1])
        return ax


def _by_gid(ax: Axes, prefix: str) -> list:
    artists = [*ax.lines, *ax.collections]
    return [a for a in artists if (a.get_gid() or "").startswith(prefix)]


def _legend_texts(fig: Figure) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


def test_learning_curves_structure(small: pd.DataFrame) -> None:
    fig = figures.learning_curves(small, malfunction_episode=300, optimum=OPTIMUM, smooth=20)
    assert len(fig.axes) == 2
    left, right = fig.axes
    assert left.get_shared_y_axes().joined(left, right)
    assert [ax.get_title() for ax in fig.axes] == ["(a) VDN", "(b) CA-VDN"]
    assert left.get_ylabel() == "Average Reward" and right.get_ylabel() == ""
    assert left.get_xlabel() == right.get_xlabel() == "Episode #"
    assert _legend_texts(fig) == LEGEND
    for ax in fig.axes:
        assert len(_by_gid(ax, "test:")) == 4
        assert len(_by_gid(ax, "train:")) == 4
        (vline,) = _by_gid(ax, "malfunction")
        assert np.all(np.asarray(vline.get_xdata()) == 300)
        optimum_lines = _by_gid(ax, "optimum:")
        assert len(optimum_lines) == 8
        green_after = next(
            line for line in optimum_lines if line.get_gid() == "optimum:green:after"
        )
        assert list(green_after.get_xdata()) == [300.0, 599.0]
        assert list(green_after.get_ydata()) == [11.0, 11.0]
        assert green_after.get_linestyle() == "--"
    assert [to_hex(line.get_color()) for line in _by_gid(left, "test:")] == [
        "#0a2cf5", "#f0485a", "#ff7f0e", "#98e6a4",
    ]  # fmt: skip


def test_learning_curves_test_line_is_the_seed_mean(small: pd.DataFrame) -> None:
    fig = figures.learning_curves(small, malfunction_episode=300)
    (red,) = [line for line in fig.axes[1].lines if line.get_gid() == "test:red"]
    part = small[
        (small["algorithm"] == "ca-vdn") & (small["label"] == "red") & small["test_reward"].notna()
    ]
    expected = part.groupby("episode")["test_reward"].mean()
    np.testing.assert_allclose(red.get_xdata(), expected.index.to_numpy())
    np.testing.assert_allclose(red.get_ydata(), expected.to_numpy())


def test_learning_curves_band_is_the_smoothed_training_reward(small: pd.DataFrame) -> None:
    fig = figures.learning_curves(small, algorithms=("vdn",), malfunction_episode=None, smooth=10)
    assert len(fig.axes) == 1 and not _by_gid(fig.axes[0], "malfunction")
    (band,) = _by_gid(fig.axes[0], "train:blue")
    part = small[(small["algorithm"] == "vdn") & (small["label"] == "blue")]
    wide = part.pivot(index="episode", columns="seed", values="train_reward")
    smoothed = wide.rolling(10, min_periods=1).mean()
    mean = smoothed.mean(axis=1).to_numpy()
    # fill_between's polygon spans low..high around the seed mean at every episode.
    vertices = band.get_paths()[0].vertices
    at_100 = vertices[np.isclose(vertices[:, 0], 100.0), 1]
    assert at_100.min() < mean[100] < at_100.max()
    assert (at_100.min() + at_100.max()) / 2 == pytest.approx(mean[100])


def test_paper_style(small: pd.DataFrame) -> None:
    fig = figures.learning_curves(small, malfunction_episode=300)
    for ax in fig.axes:
        assert to_hex(ax.get_facecolor()) == "#eaeaf2"
        assert not any(spine.get_visible() for spine in ax.spines.values())
        gridlines = ax.xaxis.get_gridlines()
        assert gridlines and to_hex(gridlines[0].get_color()) == "#ffffff"
        assert gridlines[0].get_visible()


def test_relations_inset(small: pd.DataFrame) -> None:
    network = StubNetwork()
    fig = figures.learning_curves(small, malfunction_episode=300, relations={"ca-vdn": network})
    assert len(fig.axes) == 2 and not fig.axes[0].child_axes
    (inset,) = fig.axes[1].child_axes
    assert inset.get_gid() == "relations"
    assert network.axes == [inset]
    assert not inset.axison


def test_relations_inset_with_the_real_network(small: pd.DataFrame) -> None:
    network = RelationalNetwork.self_interested(4)
    fig = figures.learning_curves(small, malfunction_episode=300, relations={"vdn": network})
    (inset,) = fig.axes[0].child_axes
    assert len(inset.patches) > 0


def test_learning_curves_rejects_unknown_algorithms(small: pd.DataFrame) -> None:
    with pytest.raises(CoadaptError, match="qmix"):
        figures.learning_curves(small, algorithms=("vdn", "qmix"))
    with pytest.raises(CoadaptError, match="smooth"):
        figures.learning_curves(small, smooth=0)


def test_save_figure_writes_reproducible_png_and_svg(small: pd.DataFrame, tmp_path: Path) -> None:
    fig = figures.learning_curves(small, malfunction_episode=300, max_points=100)
    paths = figures.save_figure(fig, tmp_path, "curves")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curves.png", "curves.svg"]
    png, svg = paths["png"].read_bytes(), paths["svg"].read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000
    assert b"<svg" in svg[:1000] and b"<text" not in svg  # text is drawn as paths
    again = figures.save_figure(fig, tmp_path / "again", "curves")
    assert again["png"].read_bytes() == png and again["svg"].read_bytes() == svg
    rebuilt = figures.learning_curves(small, malfunction_episode=300, max_points=100)
    assert figures.figure_bytes(rebuilt, "svg") == svg
    with pytest.raises(CoadaptError, match="figure name"):
        figures.save_figure(fig, tmp_path, "../escape")


def test_detection_figure(detections: pd.DataFrame) -> None:
    fig = figures.detection_figure(detections)
    assert len(fig.axes) == 2
    assert [ax.get_title(loc="left") for ax in fig.axes] == ["VDN", "CA-VDN"]
    for ax in fig.axes:
        (hits,) = _by_gid(ax, "detection")
        (alarms,) = _by_gid(ax, "false_alarm")
        assert len(hits.get_offsets()) == 4  # one named agent per detection
        assert len(alarms.get_offsets()) == 4  # two false alarms naming two agents each
        (vline,) = _by_gid(ax, "malfunction")
        assert np.all(np.asarray(vline.get_xdata()) == 1000)  # episode - delay
        assert to_hex(hits.get_facecolors()[0]) == "#98e6a4"
    assert fig.axes[-1].get_xlabel() == "Episode #"
    texts = _legend_texts(fig)
    assert {
        "Blue Agent",
        "Red Agent",
        "Green Agent",
        "Detection",
        "False alarm",
        "Malfunction",
    } <= set(texts)
    moved = figures.detection_figure(detections, malfunction_episode=900, algorithms=["ca-vdn"])
    (vline,) = _by_gid(moved.axes[0], "malfunction")
    assert np.all(np.asarray(vline.get_xdata()) == 900)


def test_table_bar_chart(metrics: pd.DataFrame) -> None:
    table = tables.table_one(metrics, 1000, optimal=OPTIMUM)
    fig = figures.table_bar_chart(table)
    assert [ax.get_title() for ax in fig.axes] == ["Before Malfunction", "After Malfunction"]
    after = fig.axes[1]
    assert len(after.patches) == 2 * 5  # two algorithms x (four agents + team)
    heights = [p.get_height() for p in after.patches[5:]]
    expected = table[(table["algorithm"] == "ca-vdn") & (table["phase"] == "after")]["mean"]
    np.testing.assert_allclose(heights, expected)
    optimal = _by_gid(after, "optimal")
    assert len(optimal) == 5 and optimal[-1].get_ydata()[0] == 40.0
    assert _legend_texts(fig) == ["VDN", "CA-VDN", "Optimal"]
    assert [t.get_text() for t in after.get_xticklabels()] == [
        "Blue",
        "Red",
        "Orange",
        "Green",
        "Team (sum)",
    ]
