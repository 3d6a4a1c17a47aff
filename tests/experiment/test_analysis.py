"""A run's analysis: schedule-aware detections, computed once and read back unchanged."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from coadapt.config.load import load_config
from coadapt.errors import SolverBudgetError
from coadapt.evaluation import optimum, run_analysis
from coadapt.report.analysis import read_analysis, write_analysis
from coadapt.report.detections import detection_summary
from coadapt.report.stats import DEFAULT_REPS
from coadapt.report.summaries import recovery_table, robust_summary
from coadapt.store.metrics import algorithm_frame
from tests.helpers import assert_optimum_unknown

EPISODES = 400
#: Two agents fail, staggered: orange (agent_2) at 200, green (agent_3) at 300.
STAGGERED_RUN = [
    f"episodes={EPISODES}",
    "seeds=2",
    "malfunctions=[{agent='agent_2', type='immobile', episode=200},"
    " {agent='agent_3', type='immobile', episode=300}]",
]
STAGGERED = load_config(preset="tiny", overrides=STAGGERED_RUN)
#: A stand-in for the exact optimum of STAGGERED's world (the solver takes seconds): the
#: tests that use it check what the analysis does with an optimum, not the solver.
OPTIMUM = {
    "before": {"blue": 6.0, "red": 6.0, "orange": 6.0, "green": 6.0},
    "after": {"blue": 6.0, "red": 4.0, "orange": 0.0, "green": 0.0},
}


def _frame(
    firings: dict[int, list[int]],
    seeds: tuple[int, ...] = (0, 1),
    *,
    floors: tuple[int, ...] | None = None,
    drop: float = 0.0,
) -> pd.DataFrame:
    """The production long format of one algorithm whose trigger fires at ``firings``
    (episode -> named agent indices), in every seed; test points every 10 episodes.
    ``floors``: the episode at which each seed's epsilon reaches its floor of 0.05 (from 1.0,
    linearly; else 0.05 throughout); ``drop``: how much a broken agent's greedy tests fall."""
    rng = np.random.default_rng(0)
    shape = (EPISODES, len(seeds), 4)
    test = rng.normal(5.0, 0.1, shape)
    test[200:, :, 2] -= drop  # as the schedule of STAGGERED breaks them
    test[300:, :, 3] -= drop
    test[np.arange(EPISODES) % 10 != 0] = np.nan
    epsilon = np.full(shape[:2], 0.05)
    if floors is not None:
        ramp = np.arange(EPISODES)[:, None] / np.asarray(floors)[None, :]
        epsilon = np.maximum(1.0 - 0.95 * ramp, 0.05)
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
        "epsilon": epsilon,
        "episode_length": np.full(shape[:2], 20),
        "team_reward": np.zeros(shape[:2]),
        "relational_team_reward": np.zeros(shape[:2]),
        "loss": np.zeros(shape[:2]),
        "malfunctioning": broken,
        "trigger_fired": fired,
        "trigger_named": named,
        "trigger_acted": named,
        "trigger_drop": np.full(shape, np.nan),
        "relation_weights": np.broadcast_to(np.eye(4), (*shape, 4)).copy(),
    }
    return algorithm_frame("ca-vdn", list(seeds), metrics)


def test_a_staggered_detection_counts_its_delay_from_its_own_malfunction() -> None:
    """Green fails at 300 and is named at 310: a delay of 10, not 110 (since orange's 200)."""
    frame = _frame({205: [2], 310: [3], 100: [1], 320: [3]})
    found = run_analysis.detections(frame, STAGGERED)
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
    found = run_analysis.detections(frame, STAGGERED)
    assert list(found["delay"]) == [4.0, 4.0]
    summary = detection_summary(found).set_index("algorithm")
    assert summary.loc["ca-vdn", "delay_mean"] == 4.0
    recovery = recovery_table(frame, 200, window=3, detections=found)
    assert (recovery["detection_delay"] == 4).all()


def test_the_analysis_reads_back_as_written(tmp_path: Path) -> None:
    frame = _frame({205: [2], 310: [3]}, seeds=(0, 1, 2))
    config = STAGGERED.model_copy(update={"algorithms": ["ca-vdn"], "seeds": 3})
    computed = run_analysis.analyse(frame, config)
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


def test_epsilon_counted_in_steps_reaches_its_floor_when_the_last_run_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Counted in steps, epsilon reaches its floor at a different episode in each run (40 and
    70 here): the "before" phase of the stability verdicts starts when every run is there."""
    monkeypatch.setattr(run_analysis, "optimal_returns", lambda config: OPTIMUM)
    config = load_config(preset="tiny", overrides=[*STAGGERED_RUN, "exploration.unit='steps'"])
    frame = _frame({205: [2]}, floors=(40, 70))
    assert run_analysis.exploration_floor_episode(frame, config) == 70
    (held,) = [
        v for v in run_analysis.analyse(frame, config).verdicts if "exact optimum" in v.claim
    ]
    assert "at episodes 70-199" in held.evidence


def test_the_robust_statistics_are_of_the_scores_at_the_end_of_training(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The IQM is of Table I's "after" scores: orange and green each score 2 less once broken,
    so the team's 20 before the malfunctions is 16 after them."""
    monkeypatch.setattr(run_analysis, "optimal_returns", lambda config: OPTIMUM)
    frame = _frame({205: [2], 310: [3]}, seeds=(0, 1, 2), drop=2.0)
    config = STAGGERED.model_copy(update={"algorithms": ["ca-vdn"], "seeds": 3})
    computed = run_analysis.analyse(frame, config)
    after = robust_summary(computed.scores, phase="after", reps=DEFAULT_REPS)
    pd.testing.assert_frame_equal(computed.robust, after)
    before = robust_summary(computed.scores, phase="before", reps=DEFAULT_REPS)
    assert list(computed.robust["statistic"]) == ["iqm"]
    assert computed.robust["estimate"].iloc[0] == pytest.approx(16.0, abs=0.2)
    assert before["estimate"].iloc[0] == pytest.approx(20.0, abs=0.2)


def test_an_optimum_past_the_budget_only_after_the_malfunction_is_unknown_in_both_phases(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The solver gives up on the world with its malfunctions in force, not on the world
    without: the run is told before training, and Table I marks both phases' optimum unknown."""
    from coadapt import solver

    def solve(params: object, **budget: object) -> SimpleNamespace:
        if np.asarray(params.malfunctions.kind).any():  # type: ignore[attr-defined]
            raise SolverBudgetError("the exact solver stopped at max_states=10")
        return SimpleNamespace(agent_returns=(6.0, 6.0, 6.0, 6.0))

    monkeypatch.setattr(solver, "solve", solve)
    monkeypatch.setattr(optimum, "_UNKNOWN", {})
    optimum._solve_cached.cache_clear()
    try:
        rows = assert_optimum_unknown(STAGGERED, "max_states=10")
        assert all(math.isnan(v) for phase in rows.values() for v in phase.values())
    finally:
        optimum._solve_cached.cache_clear()  # no faked solve outlives the test
