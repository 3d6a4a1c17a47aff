"""One statistic, one interval: the sweep report prints each cell's own analysis.

Before the analysis was computed once, a run's report drew 50,000 bootstrap replicates for the
IQM and the sweep report 10,000, so the same IQM printed two intervals.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from coadapt.config.load import load_config
from coadapt.evaluation import run_analysis
from coadapt.pages.sweep_report import analyse_cell, write_sweep_report
from coadapt.report.analysis import read_analysis, write_analysis
from coadapt.report.format import format_interval
from coadapt.report.stats import DEFAULT_REPS
from coadapt.store.metrics import algorithm_frame
from coadapt.store.provenance import config_text

EPISODES = 200
CONFIG = load_config(
    preset="tiny",
    overrides=[
        f"episodes={EPISODES}",
        "seeds=6",
        "malfunctions=[{agent='agent_3', type='immobile', episode=100}]",
    ],
)


def _frame() -> object:
    """Six runs per algorithm with spread-out scores, in the production long format."""
    import pandas as pd

    rng = np.random.default_rng(3)
    parts = []
    for algorithm, level in (("vdn", -5.0), ("ca-vdn", 5.0)):
        shape = (EPISODES, 6, 4)
        test = level + rng.normal(0.0, 3.0, shape) + rng.normal(0.0, 4.0, (1, 6, 1))
        test[np.arange(EPISODES) % 10 != 0] = np.nan
        zeros = np.zeros(shape[:2])
        metrics = {
            "train_reward": test.copy(),
            "test_reward": test,
            "epsilon": zeros + 0.05,
            "episode_length": zeros + 20,
            "team_reward": zeros,
            "relational_team_reward": zeros,
            "loss": zeros,
            "malfunctioning": np.zeros(shape, bool),
            "trigger_fired": np.zeros(shape[:2], bool),
            "trigger_named": np.zeros(shape, bool),
            "trigger_acted": np.zeros(shape, bool),
            "trigger_drop": np.full(shape, np.nan),
            "relation_weights": np.broadcast_to(np.eye(4), (*shape, 4)).copy(),
        }
        parts.append(algorithm_frame(algorithm, CONFIG.seed_list, metrics))
    return pd.concat(parts, ignore_index=True)


def test_the_sweep_report_prints_the_cells_own_iqm_interval(tmp_path: Path) -> None:
    cell = tmp_path / "cell"
    cell.mkdir()
    (cell / "config.toml").write_text(config_text(CONFIG))
    write_analysis(cell, run_analysis.analyse(_frame(), CONFIG))
    saved = read_analysis(cell)
    assert saved.bootstrap_reps == DEFAULT_REPS
    iqm = saved.robust[
        (saved.robust["statistic"] == "iqm") & (saved.robust["algorithm"] == "ca-vdn")
    ]
    (row,) = iqm.itertuples()
    assert row.ci_low < row.estimate < row.ci_high  # a real interval, not a degenerate one
    expected = format_interval(row.estimate, row.ci_low, row.ci_high, 3)

    from coadapt.pages.sweep_report import _summary_rows

    rows = {r["algorithm"]: r for r in _summary_rows(analyse_cell(tmp_path, "cell"), None)}
    assert rows["CA-VDN"]["IQM after"] == expected
    index = {
        "sweep": "s",
        "cells": [{"cell": "cell", "status": "done", "algorithms": CONFIG.algorithms}],
        "shards": [],
    }
    (tmp_path / "index.json").write_text(json.dumps(index))
    html = write_sweep_report(tmp_path, index).read_text()
    assert expected in html
