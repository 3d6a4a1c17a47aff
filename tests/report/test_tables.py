"""Table I from metrics, its files, and the per-run summaries."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats

from coadapt.errors import CoadaptError
from coadapt.report import detections as detections_module
from coadapt.report import summaries, tables

LABELS = ["blue", "red", "orange", "green"]


def ramp_metrics(n_episodes: int = 2000, seeds: tuple[int, ...] = (0, 1, 2)) -> pd.DataFrame:
    """Test reward = episode / 50 + seed + agent index, so every window mean is known exactly."""
    rows = []
    for seed in seeds:
        for episode in range(n_episodes):
            for k, label in enumerate(LABELS):
                test = episode / 50 + seed + k if episode % 50 == 0 else np.nan
                rows.append(("vdn", seed, episode, f"agent_{k}", label, 0.0, test))
    columns = ["algorithm", "seed", "episode", "agent", "label", "train_reward", "test_reward"]
    return pd.DataFrame(rows, columns=columns)


@pytest.fixture(scope="module")
def ramp() -> pd.DataFrame:
    return ramp_metrics()


def test_table_one_columns_and_rows(metrics: pd.DataFrame) -> None:
    table = tables.table_one(metrics, 1000)
    assert list(table.columns) == [
        "algorithm",
        "agent",
        "phase",
        "mean",
        "ci95_low",
        "ci95_high",
        "n",
    ]
    assert list(dict.fromkeys(table["algorithm"])) == ["vdn", "ca-vdn"]
    first = table[(table["algorithm"] == "vdn") & (table["phase"] == "before")]
    assert list(first["agent"]) == [*LABELS, "team"]
    assert len(table) == 2 * 2 * 5
    assert (table["n"] == 5).all()
    assert table.attrs["window"] == 10 and table.attrs["malfunction_episode"] == 1000


@pytest.mark.parametrize("window", [1, 5, 10])
def test_table_one_window_means_are_exact(ramp: pd.DataFrame, window: int) -> None:
    table = tables.table_one(ramp, 1000, window=window).set_index(["agent", "phase"])
    # Test points before episode 1000 are 0..950, i.e. values 0..19 (+ seed + k).
    before = 19 - (window - 1) / 2
    after = 39 - (window - 1) / 2  # the last test points are 1000..1950 -> 20..39
    seed_mean = 1.0  # seeds 0, 1, 2
    for k, label in enumerate(LABELS):
        assert table.loc[(label, "before"), "mean"] == pytest.approx(before + seed_mean + k)
        assert table.loc[(label, "after"), "mean"] == pytest.approx(after + seed_mean + k)
    assert table.loc[("team", "after"), "mean"] == pytest.approx(4 * (after + seed_mean) + 6)


def test_table_one_ci_is_student_t_across_runs(metrics: pd.DataFrame) -> None:
    table = tables.table_one(metrics, 1000).set_index(["algorithm", "agent", "phase"])
    # Independently: each seed's last 10 test points before episode 1000, for CA-VDN's red.
    part = metrics[
        (metrics["algorithm"] == "ca-vdn")
        & (metrics["label"] == "red")
        & metrics["test_reward"].notna()
    ]
    per_seed = part[part["episode"] < 1000].sort_values("episode").groupby("seed").tail(10)
    values = per_seed.groupby("seed")["test_reward"].mean().to_numpy()
    low, high = scipy.stats.t.interval(
        0.95, len(values) - 1, loc=values.mean(), scale=scipy.stats.sem(values)
    )
    row = table.loc[("ca-vdn", "red", "before")]
    assert (row["mean"], row["ci95_low"], row["ci95_high"]) == pytest.approx(
        (values.mean(), low, high)
    )


def test_team_is_summed_per_run_before_averaging(metrics: pd.DataFrame) -> None:
    table = tables.table_one(metrics, 1000).set_index(["algorithm", "agent", "phase"])
    agents_sum = sum(table.loc[("vdn", label, "after"), "mean"] for label in LABELS)
    assert table.loc[("vdn", "team", "after"), "mean"] == pytest.approx(agents_sum)
    # The team interval comes from the per-run sums, not from adding the agents' widths.
    team_width = (
        table.loc[("vdn", "team", "after"), "ci95_high"]
        - table.loc[("vdn", "team", "after"), "ci95_low"]
    )
    summed_width = sum(
        table.loc[("vdn", label, "after"), "ci95_high"]
        - table.loc[("vdn", label, "after"), "ci95_low"]
        for label in LABELS
    )
    assert team_width < summed_width


def test_runs_without_data_are_not_counted(ramp: pd.DataFrame) -> None:
    # Seed 2 stops at episode 900: it has no test point after the malfunction.
    short = ramp[~((ramp["seed"] == 2) & (ramp["episode"] >= 900))]
    table = tables.table_one(short, 1000).set_index(["agent", "phase"])
    assert table.loc[("blue", "before"), "n"] == 3
    assert table.loc[("blue", "after"), "n"] == 2


def test_optimal_rows(metrics: pd.DataFrame) -> None:
    optimal = {
        "before": dict.fromkeys(LABELS, 6.0),
        "after": {"blue": 10, "red": 9, "orange": 10, "green": 11},
    }
    table = tables.table_one(metrics, 1000, optimal=optimal)
    rows = table[table["algorithm"] == "optimal"].set_index(["agent", "phase"])
    assert rows.loc[("team", "before"), "mean"] == 24.0
    assert rows.loc[("team", "after"), "mean"] == 40.0
    assert rows.loc[("red", "after"), ["ci95_low", "ci95_high", "n"]].tolist() == [9.0, 9.0, 1]
    assert list(dict.fromkeys(table["algorithm"]))[-1] == "optimal"
    with pytest.raises(CoadaptError, match="phase"):
        tables.table_one(metrics, 1000, optimal={"during": {"blue": 1.0}})
    with pytest.raises(CoadaptError, match="unknown agent"):
        tables.table_one(metrics, 1000, optimal={"before": {"purple": 1.0}})


def test_bad_metrics_are_rejected(metrics: pd.DataFrame) -> None:
    with pytest.raises(CoadaptError, match="test_reward"):
        tables.table_one(metrics.drop(columns="test_reward"), 1000)
    with pytest.raises(CoadaptError, match="no test episodes"):
        tables.table_one(metrics.assign(test_reward=np.nan), 1000)
    with pytest.raises(CoadaptError, match="several rows"):
        tables.table_one(pd.concat([metrics.head(8), metrics.head(8)]), 1000)
    with pytest.raises(CoadaptError, match="DataFrame"):
        tables.table_one([1, 2, 3], 1000)  # type: ignore[arg-type]
    with pytest.raises(CoadaptError, match="window"):
        tables.table_one(metrics, 1000, window=0)


def test_paper_table_one() -> None:
    paper = tables.paper_table_one().set_index(["algorithm", "agent", "phase"])
    assert paper.loc[("vdn", "green", "after"), "mean"] == -35.7
    assert paper.loc[("vdn", "green", "after"), "ci95_low"] == pytest.approx(-64.3)
    assert paper.loc[("ca-vdn", "blue", "before"), "ci95_high"] == pytest.approx(6.14)
    assert paper.loc[("ca-vdn", "team", "after"), "mean"] == pytest.approx(37.0)
    assert math.isnan(paper.loc[("ca-vdn", "team", "after"), "ci95_low"])
    assert (paper["n"] == 10).all() and len(paper) == 20


def test_write_table_files(metrics: pd.DataFrame, tmp_path: Path) -> None:
    table = tables.table_one(metrics, 1000, window=8)
    paths = tables.write_table(table, tmp_path, paper=tables.paper_table_one())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv", "table.md"]
    read = pd.read_csv(paths["csv"])
    assert list(read.columns) == list(tables.TABLE_COLUMNS)
    np.testing.assert_allclose(read["mean"], table["mean"])
    text = paths["md"].read_text()
    assert "W = 8" in text and "1.96·sd/√n" in text and "Published Table I" in text
    row = table.set_index(["algorithm", "agent", "phase"]).loc[("ca-vdn", "green", "after")]
    half = (row["ci95_high"] - row["ci95_low"]) / 2
    assert f"{row['mean']:.2f} ± {half:.2f}" in text
    # The paper's normal half-width, from the per-run values.
    scores = tables.per_run_scores(metrics, 1000, 8)
    values = scores[
        (scores["algorithm"] == "ca-vdn")
        & (scores["agent"] == "green")
        & (scores["phase"] == "after")
    ]["value"]
    normal_half = 1.96 * values.std(ddof=1) / math.sqrt(len(values))
    assert f"{row['mean']:.2f} ± {normal_half:.2f}" in text
    assert "-74.20 ± 18.14" in text
    header = next(line for line in text.splitlines() if line.startswith("| Agent"))
    assert header == "| Agent | Before: VDN | Before: CA-VDN | After: VDN | After: CA-VDN |"


def test_write_table_is_atomic(
    metrics: pd.DataFrame, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    table = tables.table_one(metrics, 1000)
    tables.write_table(table, tmp_path)
    before = (tmp_path / "table.csv").read_bytes()

    def fail(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        tables.write_table(table.assign(mean=table["mean"] + 1), tmp_path)
    assert (tmp_path / "table.csv").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.csv", "table.md"]


def test_recovery_table(
    make_metrics: Callable[..., pd.DataFrame], detections: pd.DataFrame
) -> None:
    metrics = make_metrics(seeds=(0, 1, 2, 3), recovery=200)
    recovery = summaries.recovery_table(metrics, 1000, detections=detections)
    assert len(recovery) == 2 * 4 * 5
    team = recovery[recovery["agent"] == "team"].set_index(["algorithm", "seed"])
    assert team.loc["vdn", "episodes_to_recovery"].isna().all()
    ca = team.loc["ca-vdn", "episodes_to_recovery"]
    assert ca.notna().all() and (ca >= 100).all() and (ca <= 250).all()
    assert (team.loc["vdn", "drop_depth"] > 50).all()
    assert team.loc[("ca-vdn", 2), "detection_delay"] == 40.0
    summary = summaries.recovery_summary(recovery).set_index(["algorithm", "agent", "metric"])
    assert summary.loc[("vdn", "team", "episodes_to_recovery"), "n"] == 0
    assert summary.loc[("ca-vdn", "team", "episodes_to_recovery"), "n"] == 4
    assert summary.loc[("ca-vdn", "team", "episodes_to_recovery"), "runs"] == 4


def test_detection_summary(detections: pd.DataFrame) -> None:
    summary = detections_module.detection_summary(detections).set_index("algorithm")
    assert list(summary.index) == ["vdn", "ca-vdn"]
    assert summary.loc["vdn", "runs"] == 4 and summary.loc["vdn", "false_alarms"] == 2
    assert summary.loc["vdn", "delay_mean"] == pytest.approx(np.mean([30, 40, 50, 60]))
    assert summary.loc["ca-vdn", "delay_median"] == pytest.approx(35.0)
    with pytest.raises(CoadaptError, match="kind"):
        detections_module.detection_summary(detections.assign(kind="maybe"))


def test_robust_summary(metrics: pd.DataFrame) -> None:
    scores = tables.per_run_scores(metrics, 1000)
    summary = summaries.robust_summary(scores, reps=300, seed=0).set_index("algorithm")
    assert summary.loc["ca-vdn>vdn", "statistic"] == "P(X>Y)"
    assert summary.loc["ca-vdn>vdn", "estimate"] == 1.0
    team_after = scores[
        (scores["algorithm"] == "ca-vdn")
        & (scores["agent"] == "team")
        & (scores["phase"] == "after")
    ]
    assert summary.loc["ca-vdn", "estimate"] == pytest.approx(
        scipy.stats.trim_mean(team_after["value"], 0.25)
    )
    before = summaries.robust_summary(
        scores, phase="before", tasks=LABELS, reps=300, seed=0
    ).set_index("algorithm")
    assert 0.0 < before.loc["ca-vdn>vdn", "estimate"] < 1.0
    with pytest.raises(CoadaptError, match="tasks"):
        summaries.robust_summary(scores, tasks=("purple",), reps=10)
