"""The run report's diagnostic figures, in the style of :mod:`coadapt.report.figures`: small
multiples per seed of the greedy test return and of the trigger's windowed drop, and the TD
loss and epsilon over training.

Artists carry a ``gid`` as in :mod:`coadapt.report.figures` (``"seed-test:<label>"``,
``"drop:<label>"``, ``"threshold"``, ``"firing:<kind>"``, ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter, MaxNLocator

from coadapt.report.figures import (
    MALFUNCTION_STYLE,
    SMOOTH,
    _band,
    _check_algorithms,
    _draw_optimum,
    _freeze_layout,
    _label_rank,
    _rolling_mean,
    agent_colors,
    algorithm_color,
    paper_style,
)
from coadapt.report.names import TEAM, agent_name, algorithm_name, algorithm_sort_key
from coadapt.report.tables import agent_labels, validate_metrics, wide_test_rewards


def _seed_grid(
    runs: Sequence[tuple[str, Sequence[int]]],
    columns: int = 5,
    size: tuple[float, float] = (2.7, 2.0),
) -> tuple[Figure, dict[tuple[str, int], Axes]]:
    """One small panel per ``(algorithm, seed)``, an algorithm's seeds on rows of at most
    ``columns`` panels; shared axes. Each panel's ``gid`` is ``"seed:<algorithm>:<seed>"``."""
    width = max(1, min(columns, max(len(seeds) for _, seeds in runs)))
    rows = [
        (a, list(seeds[i : i + width])) for a, seeds in runs for i in range(0, len(seeds), width)
    ]
    fig = Figure(figsize=(size[0] * width, 0.5 + size[1] * len(rows)), layout="constrained")
    grid = fig.subplots(len(rows), width, sharex=True, sharey=True, squeeze=False)
    panels: dict[tuple[str, int], Axes] = {}
    for (algorithm, seeds), axes in zip(rows, grid, strict=True):
        for position, ax in enumerate(axes):
            if position >= len(seeds):
                ax.set_axis_off()
                continue
            ax.set_gid(f"seed:{algorithm}:{seeds[position]}")
            ax.set_title(f"{algorithm_name(algorithm)} · seed {seeds[position]}", fontsize=10)
            ax.tick_params(labelsize=8)
            # Small panels: three episode ticks, written short (5k), so the labels never meet.
            ax.xaxis.set_major_locator(MaxNLocator(3, integer=True))
            ax.xaxis.set_major_formatter(FuncFormatter(_short_episode))
            panels[(algorithm, seeds[position])] = ax
    return fig, panels


def _short_episode(value: float, _: object) -> str:
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _runs(frame: pd.DataFrame, algorithms: Sequence[str]) -> list[tuple[str, list[int]]]:
    return [
        (a, sorted(set(map(int, frame.loc[frame["algorithm"] == a, "seed"])))) for a in algorithms
    ]


def seed_panels(
    metrics: pd.DataFrame,
    algorithms: Sequence[str],
    malfunction_episode: int | None = None,
    optimum: Mapping[str, Mapping[str, float]] | None = None,
) -> Figure:
    """The greedy test return of every run: one panel per seed and algorithm, the team
    (``gid="test:team"``) and each agent (``"test:<label>"``); the team's exact optimum before
    and after the malfunction dashed (``"optimum:team:<phase>"``); the malfunction dotted."""
    algorithms = _check_algorithms(metrics, algorithms)
    tests = wide_test_rewards(metrics)
    labels = [*agent_labels(metrics), TEAM]
    colors = agent_colors(labels)
    team = {phase: {TEAM: sum(v.values())} for phase, v in (optimum or {}).items()}
    with paper_style():
        fig, panels = _seed_grid(_runs(metrics, algorithms))
        for (algorithm, seed), ax in panels.items():
            run = tests.xs((algorithm, seed), level=("algorithm", "seed"))
            x = run.index.to_numpy(np.float64)
            for label in labels:
                ax.plot(
                    x, run[label].to_numpy(np.float64), color=colors[label],
                    linewidth=1.8 if label == TEAM else 0.9, gid=f"test:{label}",
                )  # fmt: skip
            if team:
                _draw_optimum(ax, team, [TEAM], colors, malfunction_episode, x.min(), x.max())
            if malfunction_episode is not None:
                ax.axvline(malfunction_episode, gid="malfunction", **MALFUNCTION_STYLE)
        # The first tenth of training (a random policy's -400s) would flatten what follows.
        later = tests[tests.index.get_level_values("episode") >= _first_tenth(tests)][labels]
        low, high = float(np.nanmin(later.to_numpy())), float(np.nanmax(later.to_numpy()))
        if math.isfinite(low) and math.isfinite(high):
            margin = max(1.0, 0.1 * (high - low))
            next(iter(panels.values())).set_ylim(low - margin, high + margin)  # shared y
        handles: list[Any] = [
            Line2D([], [], color=colors[label], linewidth=3.0) for label in labels
        ]
        names = [agent_name(label) for label in labels]
        if team:
            handles.append(Line2D([], [], color=colors[TEAM], linestyle="--"))
            names.append("Optimum (team)")
        _small_legend(fig, handles, names, malfunction_episode)
        fig.supxlabel("Episode #", fontsize=11)
        fig.supylabel("Greedy test return", fontsize=11)
        return _freeze_layout(fig)


def _first_tenth(tests: pd.DataFrame) -> float:
    episodes = tests.index.get_level_values("episode")
    return float(episodes.min() + 0.1 * (episodes.max() - episodes.min()))


def _small_legend(
    fig: Figure, handles: list[Any], names: list[str], malfunction_episode: float | None
) -> None:
    if malfunction_episode is not None:
        handles.append(Line2D([], [], **MALFUNCTION_STYLE))
        names.append("Malfunction")
    fig.legend(
        handles, names, loc="outside upper center", ncol=len(names), frameon=False, fontsize=9,
        handlelength=1.8, columnspacing=1.2,
    )  # fmt: skip


#: The columns of a detections frame that :func:`drop_figure` reads.
DETECTION_KEYS = ("algorithm", "seed", "episode", "kind")


def _stride(length: int, max_points: int = 2000) -> int:
    """Every how many points a curve of ``length`` points is drawn (at most ``max_points``)."""
    return max(1, math.ceil(length / max_points))


def _thinned(wide: pd.DataFrame) -> pd.DataFrame:
    """``wide`` sorted by its index, every :func:`_stride`-th row kept."""
    return wide.sort_index().iloc[:: _stride(len(wide))]


#: How the drop figure marks a firing, by its kind (:mod:`coadapt.report.detections`).
_FIRING_STYLE: dict[str, dict[str, Any]] = {
    "detection": {"color": "#2A7F3F", "linestyle": "-", "linewidth": 1.2},
    "false_alarm": {"color": "#B22222", "linestyle": "-.", "linewidth": 1.2},
}


def drop_figure(
    drops: pd.DataFrame,
    threshold: float,
    *,
    name_threshold: float | None = None,
    detections: pd.DataFrame | None = None,
    malfunction_episode: int | None = None,
) -> Figure:
    """The trigger's windowed drop per agent (``gid="drop:<label>"``) over the episodes: one
    panel per seed and algorithm, the threshold dashed (``"threshold"``), the naming threshold
    dotted (``"name-threshold"``), each firing of ``detections`` a vertical line
    (``"firing:detection"`` or ``"firing:false_alarm"``). ``drops`` has the columns
    ``algorithm, seed, episode, label, drop``."""
    algorithms = sorted(set(map(str, drops["algorithm"])), key=algorithm_sort_key)
    labels = sorted(set(map(str, drops["label"])), key=_label_rank)
    colors = agent_colors(labels)
    firings = detections if detections is not None else pd.DataFrame(columns=DETECTION_KEYS)
    with paper_style():
        fig, panels = _seed_grid(_runs(drops, algorithms))
        for (algorithm, seed), ax in panels.items():
            run = drops[(drops["algorithm"] == algorithm) & (drops["seed"] == seed)]
            wide = _thinned(run.pivot(index="episode", columns="label", values="drop"))
            for label in labels:
                if label in wide.columns:
                    ax.plot(wide.index, wide[label], color=colors[label], linewidth=0.9,
                            gid=f"drop:{label}")  # fmt: skip
            ax.axhline(threshold, color="black", linestyle="--", linewidth=1.2, gid="threshold")
            if name_threshold is not None:
                ax.axhline(name_threshold, color=".4", linestyle=":", linewidth=1.0,
                           gid="name-threshold")  # fmt: skip
            mine = firings[(firings["algorithm"] == algorithm) & (firings["seed"] == seed)]
            for row in mine.itertuples(index=False):
                ax.axvline(float(row.episode), gid=f"firing:{row.kind}", **_FIRING_STYLE[row.kind])
            if malfunction_episode is not None:
                ax.axvline(malfunction_episode, gid="malfunction", **MALFUNCTION_STYLE)
        handles: list[Any] = [
            Line2D([], [], color=colors[label], linewidth=3.0) for label in labels
        ]
        names = [agent_name(label) for label in labels]
        handles.append(Line2D([], [], color="black", linestyle="--"))
        names.append(f"Threshold {threshold:g}")
        if name_threshold is not None:
            handles.append(Line2D([], [], color=".4", linestyle=":"))
            names.append(f"Naming threshold {name_threshold:g}")
        for kind, style in _FIRING_STYLE.items():
            handles.append(Line2D([], [], **style))
            names.append(kind.replace("_", " ").capitalize())
        _small_legend(fig, handles, names, malfunction_episode)
        fig.supxlabel("Episode #", fontsize=11)
        fig.supylabel("Windowed drop", fontsize=11)
        return _freeze_layout(fig)


# --------------------------------------------------------------------------------------------
# Training diagnostics: TD loss and exploration
# --------------------------------------------------------------------------------------------


def training_curves(
    metrics: pd.DataFrame,
    algorithms: Sequence[str],
    malfunction_episode: int | None = None,
    smooth: int = SMOOTH,
) -> Figure:
    """Two panels: the TD loss (each run's trailing mean over ``smooth`` episodes, then the
    mean over seeds; ``gid="loss:<algorithm>"``) and epsilon (mean over seeds,
    ``"epsilon:<algorithm>"``), one colour per algorithm."""
    validate_metrics(metrics, ("algorithm", "seed", "episode", "agent", "loss", "epsilon"))
    algorithms = _check_algorithms(metrics, algorithms)
    # Both are per episode (repeated on every agent's row): one agent's rows hold them.
    first = metrics[metrics["agent"] == metrics["agent"].iloc[0]]
    with paper_style():
        fig = Figure(figsize=(11.0, 3.6), layout="constrained")
        loss_ax, eps_ax = fig.subplots(1, 2, sharex=True)
        for position, algorithm in enumerate(algorithms):
            runs = first[first["algorithm"] == algorithm]
            color = algorithm_color(algorithm, position)
            for ax, column, window in ((loss_ax, "loss", smooth), (eps_ax, "epsilon", 1)):
                wide = runs.pivot(index="episode", columns="seed", values=column).sort_index()
                mean, _, _ = _band(_rolling_mean(wide.to_numpy(np.float64), window), 0.95)
                stride = _stride(len(mean))
                ax.plot(wide.index[::stride], mean[::stride], color=color, linewidth=1.6, gid=f"{column}:{algorithm}",
                        label=algorithm_name(algorithm))  # fmt: skip
        values = first["loss"].to_numpy(np.float64)
        if np.all(values[np.isfinite(values)] > 0):
            loss_ax.set_yscale("log")
        loss_ax.set_ylabel(f"TD loss (mean of {smooth} episodes)")
        eps_ax.set_ylabel("Epsilon")
        for ax in (loss_ax, eps_ax):
            ax.set_xlabel("Episode #")
            if malfunction_episode is not None:
                ax.axvline(malfunction_episode, gid="malfunction", **MALFUNCTION_STYLE)
        handles, names = loss_ax.get_legend_handles_labels()
        _small_legend(fig, list(handles), list(names), malfunction_episode)
        return _freeze_layout(fig)
