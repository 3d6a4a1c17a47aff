"""Figures in the style of the paper's Figs. 2-3 (/work/shared/seed/published-results-figure.png).

The look is seaborn's ``darkgrid`` (grey ``#EAEAF2`` panels, white grid, no spines or ticks),
rebuilt from plain matplotlib rcParams (:data:`PAPER_STYLE`) so that seaborn is not needed.
Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot state), so they
work headless and are freed with their last reference. :func:`save_figure` writes PNG and SVG
atomically and reproducibly (no timestamps, fixed SVG ids).

Artists carry a ``gid`` naming what they show (``"test:<label>"``, ``"train:<label>"``,
``"malfunction"``, ``"optimum:<label>:<phase>"``, ``"relations"``, ...): tests and readers of
the SVG can find them.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import matplotlib
import numpy as np
import pandas as pd
import scipy.stats
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from coadapt.agents import AGENT_LABELS, agent_color
from coadapt.errors import UserError
from coadapt.io import atomic_write_bytes
from coadapt.report.detections import check_detections
from coadapt.report.names import (
    OPTIMAL,
    PHASE_NAMES,
    PHASES,
    TEAM,
    agent_name,
    algorithm_name,
    algorithm_sort_key,
)
from coadapt.report.tables import agent_labels, check_table, validate_metrics, wide_test_rewards

#: seaborn's "darkgrid" style with the paper's font sizes, as plain rcParams.
PAPER_STYLE: dict[str, Any] = {
    "figure.facecolor": "white",
    "savefig.facecolor": "white",
    "axes.facecolor": "#EAEAF2",
    "axes.edgecolor": "white",
    "axes.linewidth": 0.0,
    "axes.grid": True,
    "axes.axisbelow": True,
    "axes.labelcolor": ".15",
    "axes.spines.left": False,
    "axes.spines.right": False,
    "axes.spines.top": False,
    "axes.spines.bottom": False,
    "axes.labelsize": 13,
    "axes.titlesize": 13,
    "grid.color": "white",
    "grid.linestyle": "-",
    "grid.linewidth": 1.0,
    "xtick.color": ".15",
    "ytick.color": ".15",
    "xtick.major.size": 0.0,
    "ytick.major.size": 0.0,
    "xtick.minor.size": 0.0,
    "ytick.minor.size": 0.0,
    "xtick.labelsize": 11,
    "ytick.labelsize": 11,
    "text.color": ".15",
    "font.family": "sans-serif",
    "font.sans-serif": ["Arial", "Liberation Sans", "DejaVu Sans", "sans-serif"],
    "legend.frameon": False,
    "legend.fontsize": 12,
    "lines.solid_capstyle": "round",
    "patch.edgecolor": "white",
    "svg.hashsalt": "coadapt",
    "svg.fonttype": "path",
}

#: Bar colours of the algorithms (seaborn's "deep" palette), for charts that compare them.
ALGORITHM_COLORS = {
    "vdn": "#4C72B0",
    "ca-vdn": "#DD8452",
    "qmix": "#55A868",
    "ca-qmix": "#C44E52",
    "iql": "#8172B3",
    "ca-iql": "#937860",
}
_FALLBACK_COLORS = ("#DA8BC3", "#8C8C8C", "#CCB974", "#64B5CD")
#: Episodes of the trailing mean that smooths the training curves (reward, loss).
SMOOTH = 50
MALFUNCTION_STYLE: dict[str, Any] = {
    "color": ".25",
    "linestyle": ":",
    "linewidth": 1.6,
    "zorder": 4,
}


class DrawsOnAxes(Protocol):
    """What the learning-curve inset needs of a ``coadapt.relations.RelationalNetwork``."""

    def draw(self, ax: Axes) -> Any: ...


@contextmanager
def paper_style() -> Iterator[None]:
    """Apply :data:`PAPER_STYLE` to the figures created (and saved) inside the block."""
    with matplotlib.rc_context(PAPER_STYLE):  # type: ignore[arg-type]
        yield


def agent_colors(labels: Sequence[str]) -> dict[str, str]:
    """The paper's colour of each label (:data:`coadapt.agents.AGENT_COLORS`); team is dark grey."""
    colors = {}
    for position, label in enumerate(labels):
        if label == TEAM:
            colors[label] = "#333333"
            continue
        k = AGENT_LABELS.index(label) if label in AGENT_LABELS else position
        colors[label] = agent_color(k)
    return colors


def algorithm_color(algorithm: str, position: int = 0) -> str:
    return ALGORITHM_COLORS.get(algorithm, _FALLBACK_COLORS[position % len(_FALLBACK_COLORS)])


# --------------------------------------------------------------------------------------------
# Saving
# --------------------------------------------------------------------------------------------


def figure_bytes(fig: Figure, fmt: str = "png", dpi: int = 150) -> bytes:
    """The rendered figure; reproducible (no date metadata, SVG ids salted with a constant)."""
    buffer = io.BytesIO()
    metadata: dict[str, Any] = {"Date": None} if fmt in ("svg", "pdf") else {}
    if fmt == "png":
        metadata = {"Software": None}
    with paper_style():
        fig.savefig(buffer, format=fmt, dpi=dpi, metadata=metadata, bbox_inches="tight")
    return buffer.getvalue()


def save_figure(
    fig: Figure,
    out_dir: str | os.PathLike[str],
    stem: str,
    *,
    formats: Sequence[str] = ("png", "svg"),
    dpi: int = 150,
) -> dict[str, Path]:
    """Write ``<out_dir>/<stem>.png`` and ``.svg`` atomically; returns ``{format: path}``."""
    if not stem or os.sep in stem or stem.startswith("."):
        raise UserError(f"invalid figure name {stem!r}; use a plain file stem like 'curves'")
    return {
        fmt: atomic_write_bytes(Path(out_dir) / f"{stem}.{fmt}", figure_bytes(fig, fmt, dpi))
        for fmt in formats
    }


# --------------------------------------------------------------------------------------------
# Learning curves (paper, Figs. 2-3)
# --------------------------------------------------------------------------------------------


def _rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` rows (fewer at the start), ignoring NaN; ``(T, S)`` input."""
    finite = np.isfinite(values)
    sums = np.cumsum(np.where(finite, values, 0.0), axis=0)
    counts = np.cumsum(finite, axis=0)
    sums[window:] = sums[window:] - sums[:-window]
    counts[window:] = counts[window:] - counts[:-window]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def _band(values: np.ndarray, confidence: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row of ``(T, S)``: mean over seeds and its Student-t interval (zero width if n < 2)."""
    finite = np.isfinite(values)
    n = finite.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.nansum(values, axis=1) / np.maximum(n, 1), np.nan)
        centred = np.where(finite, values - mean[:, None], 0.0)
        sd = np.sqrt((centred**2).sum(axis=1) / np.maximum(n - 1, 1))
        quantile = scipy.stats.t.ppf((1.0 + confidence) / 2.0, np.maximum(n - 1, 1))
        half = np.where(n > 1, quantile * sd / np.sqrt(np.maximum(n, 1)), 0.0)
    return mean, mean - half, mean + half


def _check_algorithms(metrics: pd.DataFrame, algorithms: Sequence[str]) -> list[str]:
    available = sorted(set(map(str, metrics["algorithm"].unique())), key=algorithm_sort_key)
    missing = [a for a in algorithms if a not in available]
    if missing or not algorithms:
        raise UserError(
            f"metrics has no runs of {missing or 'any algorithm'}; choose among {available}"
        )
    return list(algorithms)


def _freeze_layout(fig: Figure) -> Figure:
    """Run the constrained layout once and keep it, so every later save renders the same bytes.

    (Left on, the layout engine starts from the previous solution at each draw and drifts by a
    pixel between saves.)
    """
    fig.draw_without_rendering()
    fig.set_layout_engine("none")
    return fig


def _top_legend(fig: Figure, handles: Sequence[Any], labels: Sequence[str]) -> None:
    fig.legend(
        handles, labels, loc="outside upper center", ncol=len(labels), frameon=False,
        handlelength=2.2, columnspacing=1.6,
    )  # fmt: skip


def learning_curves(
    metrics: pd.DataFrame,
    algorithms: Sequence[str] = ("vdn", "ca-vdn"),
    malfunction_episode: int | None = 5000,
    optimum: Mapping[str, Mapping[str, float]] | None = None,
    relations: Mapping[str, DrawsOnAxes] | None = None,
    smooth: int = SMOOTH,
    *,
    confidence: float = 0.95,
    max_points: int = 2000,
    panel_titles: bool = True,
) -> Figure:
    """The paper's learning-curve figure: one panel per algorithm, one colour per agent.

    Per agent: the training reward (smoothed per run by a trailing mean over ``smooth``
    episodes) as a shaded band, mean ± Student-t CI across seeds; the greedy test reward, mean
    across seeds at the test episodes, as a solid line (``gid="test:<label>"``). A dotted
    vertical line marks the malfunction (``gid="malfunction"``, skipped if
    ``malfunction_episode`` is None). ``optimum`` (``{"before": {label: v}, "after": {...}}``)
    adds one dashed line per agent and phase in the agent's colour, the before-optimum left of
    the malfunction and the after-optimum right of it: the per-agent optima differ after the
    fault (the helpers now collect the broken agent's share), which a single team line would
    hide. ``relations`` maps an algorithm to the relational network drawn as an inset in the
    lower right of its panel (``net.draw(ax)``, as ``coadapt.relations.RelationalNetwork``).
    The band is drawn at no more than ``max_points`` episodes (after smoothing).
    """
    validate_metrics(
        metrics, ("algorithm", "seed", "episode", "agent", "label", "train_reward", "test_reward")
    )
    if smooth < 1 or max_points < 2:
        raise UserError(
            f"smooth must be >= 1 episode and max_points >= 2, got {smooth} and {max_points}"
        )
    algorithms = _check_algorithms(metrics, algorithms)
    labels = agent_labels(metrics)
    colors = agent_colors(labels)
    tests = wide_test_rewards(metrics)
    with paper_style():
        fig = Figure(figsize=(4.3 * len(algorithms), 4.3), layout="constrained")
        axes = fig.subplots(1, len(algorithms), sharey=True, squeeze=False)[0]
        for position, (ax, algorithm) in enumerate(zip(axes, algorithms, strict=True)):
            runs = metrics.loc[metrics["algorithm"] == algorithm]
            train = runs.pivot_table(
                index="episode", columns=["label", "seed"], values="train_reward", aggfunc="mean"
            ).sort_index()
            episodes = train.index.to_numpy(np.float64)
            stride = max(1, math.ceil(len(episodes) / max_points))
            for label in labels:
                if label not in train.columns.get_level_values("label"):
                    continue
                smoothed = _rolling_mean(train[label].to_numpy(np.float64), smooth)
                _, low, high = _band(smoothed[::stride], confidence)
                ax.fill_between(
                    episodes[::stride], low, high, color=colors[label], alpha=0.35,
                    linewidth=0.0, gid=f"train:{label}",
                )  # fmt: skip
            if algorithm in tests.index.get_level_values("algorithm"):
                test_mean = tests.xs(algorithm, level="algorithm").groupby(level="episode").mean()
                for label in labels:
                    ax.plot(
                        test_mean.index.to_numpy(np.float64), test_mean[label].to_numpy(),
                        color=colors[label], linewidth=2.0, gid=f"test:{label}",
                        label=agent_name(label),
                    )  # fmt: skip
            x_low, x_high = float(episodes.min()), float(episodes.max())
            if optimum is not None:
                _draw_optimum(ax, optimum, labels, colors, malfunction_episode, x_low, x_high)
            if malfunction_episode is not None:
                ax.axvline(malfunction_episode, gid="malfunction", **MALFUNCTION_STYLE)
            ax.set_xlim(x_low - 0.03 * (x_high - x_low), x_high + 0.03 * (x_high - x_low))
            ax.set_xlabel("Episode #")
            if position == 0:
                ax.set_ylabel("Average Reward")
            if panel_titles:
                ax.set_title(f"({chr(ord('a') + position)}) {algorithm_name(algorithm)}")
            if relations is not None and algorithm in relations:
                inset = ax.inset_axes((0.58, 0.03, 0.4, 0.42))
                inset.set_gid("relations")
                inset.patch.set_alpha(0.0)
                relations[algorithm].draw(inset)
                inset.set_axis_off()
        handles = [Line2D([], [], color=colors[label], linewidth=4.0) for label in labels]
        _top_legend(fig, handles, [agent_name(label) for label in labels])
        return _freeze_layout(fig)


def _draw_optimum(
    ax: Axes,
    optimum: Mapping[str, Mapping[str, float]],
    labels: Sequence[str],
    colors: Mapping[str, str],
    malfunction_episode: int | None,
    x_low: float,
    x_high: float,
) -> None:
    unknown = set(optimum) - set(PHASES)
    if unknown:
        raise UserError(f"optimum has the phase(s) {sorted(unknown)}; use 'before' and 'after'")
    split = x_high if malfunction_episode is None else float(malfunction_episode)
    spans = {"before": (x_low, split), "after": (split, x_high)}
    for phase, values in optimum.items():
        start, stop = spans[phase]
        for label, value in values.items():
            if label not in colors:
                raise UserError(
                    f"optimum[{phase!r}] names unknown agent {label!r}; use {list(labels)}"
                )
            ax.plot(
                [start, stop], [float(value), float(value)], color=colors[label], linestyle="--",
                linewidth=1.3, alpha=0.9, gid=f"optimum:{label}:{phase}", zorder=3,
            )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Detections of the malfunction trigger
# --------------------------------------------------------------------------------------------


def _scheduled_episode(detections: pd.DataFrame) -> float | None:
    if "delay" not in detections.columns:
        return None
    hits = detections[(detections["kind"] == "detection") & detections["delay"].notna()]
    if hits.empty:
        return None
    return float(
        np.median(hits["episode"].to_numpy(np.float64) - hits["delay"].to_numpy(np.float64))
    )


def detection_figure(
    detections: pd.DataFrame,
    malfunction_episode: float | None = None,
    algorithms: Sequence[str] | None = None,
) -> Figure:
    """Raster of the trigger's firings: one panel per algorithm, x = episode, y = seed.

    Each firing gets one marker per named agent in that agent's colour (stacked a little in y
    when it names several; grey if it names none): filled circles for true detections
    (``gid="detection"``), crosses for false alarms (``gid="false_alarm"``). A dotted vertical
    line marks the scheduled malfunction: ``malfunction_episode``, or else ``episode - delay``
    of the true detections. ``detections`` has the columns ``algorithm, seed, episode, agents,
    kind, delay``.
    """
    check_detections(detections)
    present = sorted(set(map(str, detections["algorithm"])), key=algorithm_sort_key)
    algorithms = list(algorithms) if algorithms is not None else present
    scheduled = (
        malfunction_episode if malfunction_episode is not None else _scheduled_episode(detections)
    )
    labels_seen = sorted(
        {str(a) for agents in detections["agents"] for a in agents}, key=_label_rank
    )
    colors = agent_colors(labels_seen)
    seeds = sorted(set(map(int, detections["seed"]))) or [0]
    with paper_style():
        fig = Figure(
            figsize=(8.5, 0.9 + max(1, len(algorithms)) * (0.6 + 0.28 * len(seeds))),
            layout="constrained",
        )
        axes = fig.subplots(max(1, len(algorithms)), 1, sharex=True, squeeze=False)[:, 0]
        for ax, algorithm in zip(axes, algorithms or ["(none)"], strict=True):
            part = detections[detections["algorithm"] == algorithm]
            for kind, marker in (("detection", "o"), ("false_alarm", "X")):
                xs, ys, cs = [], [], []
                for row in part[part["kind"] == kind].itertuples(index=False):
                    named = [str(a) for a in row.agents] or [""]
                    offsets = (np.arange(len(named)) - (len(named) - 1) / 2.0) * 0.22
                    for label, offset in zip(named, offsets, strict=True):
                        xs.append(float(row.episode))
                        ys.append(float(row.seed) + float(offset))
                        cs.append(colors.get(label, "#8C8C8C"))
                if xs:
                    ax.scatter(
                        xs, ys, c=cs, marker=marker, s=46 if kind == "detection" else 52,
                        edgecolors="black" if kind == "detection" else "none", linewidths=0.5,
                        zorder=5, gid=kind,
                    )  # fmt: skip
            if part.empty:
                ax.text(
                    0.5, 0.5, "no trigger firings", transform=ax.transAxes, ha="center", va="center"
                )
            if scheduled is not None:
                ax.axvline(scheduled, gid="malfunction", **MALFUNCTION_STYLE)
            ax.set_yticks(seeds)
            ax.set_ylim(min(seeds) - 0.7, max(seeds) + 0.7)
            ax.set_ylabel("Seed")
            ax.set_title(algorithm_name(algorithm), loc="left", fontsize=11)
        axes[-1].set_xlabel("Episode #")
        handles: list[Any] = [Patch(color=colors[label]) for label in labels_seen]
        names = [agent_name(label) for label in labels_seen]
        handles += [
            Line2D([], [], marker="o", linestyle="", color=".5", markeredgecolor="black"),
            Line2D([], [], marker="X", linestyle="", color=".5"),
        ]
        names += ["Detection", "False alarm"]
        if scheduled is not None:
            handles.append(Line2D([], [], **MALFUNCTION_STYLE))
            names.append("Malfunction")
        fig.legend(
            handles, names, loc="outside upper center", ncol=len(names), frameon=False,
            fontsize=9, handlelength=1.6, columnspacing=1.2,
        )  # fmt: skip
        return _freeze_layout(fig)


def _label_rank(label: str) -> tuple[int, str]:
    if label in AGENT_LABELS:
        return (AGENT_LABELS.index(label), "")
    return (len(AGENT_LABELS), label)


# --------------------------------------------------------------------------------------------
# Table I as bars
# --------------------------------------------------------------------------------------------


def table_bar_chart(table: pd.DataFrame) -> Figure:
    """Table I as grouped bars: one panel per phase, one group per agent (and team), one bar
    per algorithm with its CI as an error bar. Optimal rows are dashed black segments across
    their group (``gid="optimal"``).
    """
    check_table(table)
    agents = list(dict.fromkeys(map(str, table["agent"])))
    algorithms = [
        a for a in sorted(set(map(str, table["algorithm"])), key=algorithm_sort_key) if a != OPTIMAL
    ]
    phases = [p for p in PHASES if p in set(table["phase"])]
    width = 0.8 / max(1, len(algorithms))
    with paper_style():
        fig = Figure(figsize=(1.2 + 1.1 * len(agents) * len(phases), 4.0), layout="constrained")
        axes = fig.subplots(1, max(1, len(phases)), squeeze=False)[0]
        for ax, phase in zip(axes, phases, strict=True):
            part = table[table["phase"] == phase]
            centres = np.arange(len(agents), dtype=np.float64)
            for k, algorithm in enumerate(algorithms):
                rows = part[part["algorithm"] == algorithm].set_index("agent").reindex(agents)
                means = rows["mean"].to_numpy(np.float64)
                errors = np.vstack(
                    [
                        means - rows["ci95_low"].to_numpy(np.float64),
                        rows["ci95_high"].to_numpy(np.float64) - means,
                    ]
                )
                ax.bar(
                    centres - 0.4 + width * (k + 0.5), means, width=width * 0.92,
                    yerr=np.nan_to_num(errors), capsize=3, color=algorithm_color(algorithm, k),
                    label=algorithm_name(algorithm), gid=f"bars:{algorithm}",
                    error_kw={"elinewidth": 1.0, "ecolor": ".2"},
                )  # fmt: skip
            optimal = part[part["algorithm"] == OPTIMAL].set_index("agent")
            for position, agent in enumerate(agents):
                if agent in optimal.index:
                    value = float(optimal.loc[agent, "mean"])
                    ax.plot(
                        [position - 0.45, position + 0.45], [value, value], color="black",
                        linestyle="--", linewidth=1.4, gid="optimal", zorder=6,
                    )  # fmt: skip
            ax.axhline(0.0, color=".6", linewidth=0.8, zorder=1)
            ax.set_xticks(centres, [agent_name(a).replace(" Agent", "") for a in agents])
            ax.set_title(PHASE_NAMES[phase])
        axes[0].set_ylabel("Average Reward")
        handles: list[Any] = [Patch(color=algorithm_color(a, k)) for k, a in enumerate(algorithms)]
        names = [algorithm_name(a) for a in algorithms]
        if (table["algorithm"] == OPTIMAL).any():
            handles.append(Line2D([], [], color="black", linestyle="--"))
            names.append("Optimal")
        _top_legend(fig, handles, names)
        return _freeze_layout(fig)
