"""A run's analysis: schedule-aware detections, computed once and read back unchanged."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from coadapt.experiment import analysis
from coadapt.experiment.config import load_config
from coadapt.experiment.metrics import algorithm_frame
from coadapt.report.analysis import read_analysis, write_analysis
from coadapt.report.detections import detection_summary
from coadapt.report.summaries import recovery_table

EPISODES = 400
#: Two agents fail, staggered: orange (agent_2) at 200, green (agent_3) at 300.
STAGGERED = load_config(
    preset="tiny",
    overrides=[
        f"episodes={EPISODES}",
        "seeds=2",
        "malfunctions=[{agent='agent_2', type='immobile', episode=200},"
        " {agent='agent_3', type='immobile', episode=300}]",
    ],
)


def _frame(firings: dict[int, list[int]], seeds: tuple[int, ...] = (0, 1)) -> pd.DataFrame:
    """The production long format of one algorithm whose trigger fires at ``firings``
    (episode -> named agent indices), in every seed; test points every 10 episodes."""
    rng = np.random.default_rng(0)
    shape = (EPISODES, len(seeds), 4)
    test = rng.normal(5.0, 0.1, shape)
    test[np.arange(EPISODES) % 10 != 0] = np.nan
    fired = np.zeros(shape[:2], bool)
    named = np.zeros(shape, bool)
    broken = np.zeros(shape, bool)
    broken[200:, :, 2] = True  # as the schedule of STAGGERED breaks them
    broken[300:, :, 3] = True
    for episode, agents in firings.items():
        fired[episode] = True
        named[episode, :, agents] = True
    metrics = {
        "train_reward": rng.normal(5.0, 1.0, shape),
        "test_reward": test,
        "epsilon": np.full(shape[:2], 0.05),
        "episode_length": np.full(shape[:2], 20),
        "team_reward": np.zeros(shape[:2]),
        "relational_team_reward": np.zeros(shape[:2]),
        "loss": np.zeros(shape[:2]),
        "malfunctioning": broken,
        "trigger_fired": fired,
        "trigger_named": named,
        "relation_weights": np.broadcast_to(np.eye(4), (*shape, 4)).copy(),
    }
    return algorithm_frame("ca-vdn", list(seeds), metrics)


def test_a_staggered_detection_counts_its_delay_from_its_own_malfunction() -> None:
    """Green fails at 300 and is named at 310: a delay of 10, not 110 (since orange's 200)."""
    frame = _frame({205: [2], 310: [3], 100: [1], 320: [3]})
    found = analysis.detections(frame, STAGGERED)
    run = found[found["seed"] == 0].set_index("episode")
    assert run.loc[205, "kind"] == "detection" and run.loc[205, "delay"] == 5
    assert run.loc[205, "agents"] == ["orange"] and run.loc[205, "scheduled_episode"] == 200
    assert run.loc[310, "delay"] == 10 and run.loc[310, "agents"] == ["green"]
    assert run.loc[310, "scheduled_episode"] == 300 and not run.loc[310, "repeat"]
    assert run.loc[320, "repeat"]  # green's malfunction was detected already
    assert run.loc[100, "kind"] == "false_alarm" and math.isnan(run.loc[100, "delay"])
    # The first detection of each run sets the recovery table's detection delay.
    recovery = recovery_table(frame, 200, window=3, detections=found)
    assert (recovery["detection_delay"] == 5).all()


def test_a_late_first_detection_is_not_measured_from_the_first_malfunction() -> None:
    """Only green is detected (at 304): 4 episodes after its malfunction, in every summary."""
    frame = _frame({304: [3]})
    found = analysis.detections(frame, STAGGERED)
    assert list(found["delay"]) == [4.0, 4.0]
    summary = detection_summary(found).set_index("algorithm")
    assert summary.loc["ca-vdn", "delay_mean"] == 4.0
    recovery = recovery_table(frame, 200, window=3, detections=found)
    assert (recovery["detection_delay"] == 4).all()


def test_the_analysis_reads_back_as_written(tmp_path: Path) -> None:
    frame = _frame({205: [2], 310: [3]}, seeds=(0, 1, 2))
    config = STAGGERED.model_copy(update={"algorithms": ["ca-vdn"], "seeds": 3})
    computed = analysis.analyse(frame, config)
    write_analysis(tmp_path, computed)
    back = read_analysis(tmp_path)
    for name in ("table", "scores", "detections", "recovery", "recovery_summary", "robust"):
        pd.testing.assert_frame_equal(
            getattr(back, name), getattr(computed, name), check_dtype=False
        )
    assert back.table.attrs == computed.table.attrs
    assert back.optimum == computed.optimum and back.verdicts == computed.verdicts
    assert back.malfunction_episode == 200 and back.bootstrap_reps == computed.bootstrap_reps
    assert not back.robust.empty and (back.recovery["detection_delay"] == 5).all()
