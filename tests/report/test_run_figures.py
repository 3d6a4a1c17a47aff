"""The run report's diagnostic figures: per-seed panels, the trigger's drop, loss and epsilon."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
import pytest
from matplotlib.axes import Axes

from coadapt.report import run_figures

OPTIMUM = {"before": dict.fromkeys(["blue", "red", "orange", "green"], 6.0), "after": {}}


@pytest.fixture(scope="module")
def small(make_metrics: Callable[..., pd.DataFrame]) -> pd.DataFrame:
    frame = make_metrics(seeds=(0, 1, 2), n_episodes=600, malfunction_episode=300, recovery=100)
    # A random policy's first tests: far below everything that follows.
    first = (frame["episode"] < 50) & frame["test_reward"].notna()
    return frame.assign(test_reward=frame["test_reward"].where(~first, -400.0))


def _panels(fig) -> dict[str, Axes]:
    return {ax.get_gid(): ax for ax in fig.axes if (ax.get_gid() or "").startswith("seed:")}


def _gids(ax: Axes) -> list[str]:
    return [line.get_gid() or "" for line in ax.lines]


def test_seed_panels_draw_every_run_with_its_team_and_optimum(small: pd.DataFrame) -> None:
    fig = run_figures.seed_panels(small, ["vdn", "ca-vdn"], 300, OPTIMUM)
    panels = _panels(fig)
    assert sorted(panels) == sorted(f"seed:{a}:{s}" for a in ("vdn", "ca-vdn") for s in range(3))
    ax = panels["seed:ca-vdn:1"]
    gids = _gids(ax)
    for label in ("blue", "red", "orange", "green", "team"):
        assert f"test:{label}" in gids
    assert "optimum:team:before" in gids and "malfunction" in gids
    # The team line is the agents' sum of this run's tests, not a mean over seeds.
    team = next(line for line in ax.lines if line.get_gid() == "test:team")
    run = small[(small["algorithm"] == "ca-vdn") & (small["seed"] == 1)].dropna(
        subset=["test_reward"]
    )
    expected = run.groupby("episode")["test_reward"].sum()
    np.testing.assert_allclose(team.get_ydata(), expected.to_numpy())
    # The y range leaves out the first tenth's -400s, and the ticks are short (5k, not 5000).
    low, _ = ax.get_ylim()
    assert -400 < low < expected[expected.index >= 60].min()


def test_drop_figure_marks_thresholds_and_each_firing(
    small: pd.DataFrame, detections: pd.DataFrame
) -> None:
    rng = np.random.default_rng(0)
    drops = small[["algorithm", "seed", "episode", "label"]].assign(
        drop=rng.normal(size=len(small))
    )
    fig = run_figures.drop_figure(
        drops, 12.0, name_threshold=6.0, detections=detections, malfunction_episode=300
    )
    panels = _panels(fig)
    ax = panels["seed:vdn:0"]
    gids = _gids(ax)
    assert {"threshold", "name-threshold", "malfunction", "drop:green"} <= set(gids)
    threshold = next(line for line in ax.lines if line.get_gid() == "threshold")
    assert set(threshold.get_ydata()) == {12.0}
    mine = detections[(detections["algorithm"] == "vdn") & (detections["seed"] == 0)]
    firings = [line for line in ax.lines if (line.get_gid() or "").startswith("firing:")]
    assert sorted(f.get_xdata()[0] for f in firings) == sorted(mine["episode"].astype(float))
    assert {f.get_gid() for f in firings} == {f"firing:{k}" for k in mine["kind"]}


def test_training_curves_show_loss_and_epsilon_per_algorithm(small: pd.DataFrame) -> None:
    frame = small.assign(loss=np.where(small["episode"] < 300, 2.0, 0.5))
    fig = run_figures.training_curves(frame, ["vdn", "ca-vdn"], 300)
    axes = [ax for ax in fig.axes if ax.lines]
    assert len(axes) == 2
    epsilon = axes[1]
    line = next(line for line in epsilon.lines if "vdn" in (line.get_gid() or ""))
    assert max(line.get_ydata()) == pytest.approx(1.0) and min(line.get_ydata()) >= 0.05
