"""Stability figures (docs/stability.md) on metrics built with the production constructor."""

import numpy as np
import pytest

from coadapt.errors import CoadaptError
from coadapt.report.stability import stability_per_run, stability_summary
from coadapt.store.metrics import algorithm_frame


def _frame(team_by_seed, fired_at=()):
    """Two seeds, a test every 10 episodes, each agent a quarter of the given team return."""
    episodes, seeds, n = 40, len(team_by_seed), 4
    test = np.full((episodes, seeds, n), np.nan, np.float32)
    for s, teams in enumerate(team_by_seed):
        for i, team in enumerate(teams):
            test[i * 10, s] = team / n
    zeros = np.zeros((episodes, seeds), np.float32)
    fired = np.zeros((episodes, seeds), bool)
    for episode, seed in fired_at:
        fired[episode, seed] = True
    metrics = {
        "train_reward": np.zeros((episodes, seeds, n), np.float32),
        "test_reward": test,
        "epsilon": zeros,
        "episode_length": zeros.astype(np.int32),
        "team_reward": zeros,
        "relational_team_reward": zeros,
        "loss": zeros,
        "malfunctioning": np.zeros((episodes, seeds, n), bool),
        "trigger_fired": fired,
        "trigger_named": np.zeros((episodes, seeds, n), bool),
        "trigger_acted": np.zeros((episodes, seeds, n), bool),
        "trigger_drop": np.full((episodes, seeds, n), np.nan, np.float32),
        "relation_weights": np.broadcast_to(np.eye(n), (episodes, seeds, n, n)),
    }
    return algorithm_frame("vdn", [0, 1], metrics)


def test_share_of_optimal_tests_per_seed_in_the_range():
    frame = _frame([[-100, 24, 24, 10], [24, 24, 24, 24]], fired_at=[(15, 0), (35, 1)])
    runs = stability_per_run(frame, optimum_team=24.0, start=10, end=40).set_index("seed")
    np.testing.assert_allclose(runs["optimal_share"], [2 / 3, 1.0])
    np.testing.assert_allclose(runs["mean_team"], [(24 + 24 + 10) / 3, 24.0])
    assert runs["tests"].tolist() == [3, 3]
    assert runs["false_alarms"].tolist() == [1, 1]
    early = stability_per_run(frame, optimum_team=24.0, start=0, end=20).set_index("seed")
    assert early["false_alarms"].tolist() == [1, 0]  # seed 1 fired at 35, outside the range
    summary = stability_summary(runs.reset_index()).iloc[0]
    assert summary["worst_seed"] == pytest.approx(2 / 3)
    assert summary["seeds_all_optimal"] == 1 and summary["false_alarms"] == 2


def test_an_empty_range_is_a_clear_error():
    with pytest.raises(CoadaptError, match="no greedy tests"):
        stability_per_run(_frame([[24] * 4, [24] * 4]), 24.0, start=35, end=39)
    with pytest.raises(CoadaptError, match="start < end"):
        stability_per_run(_frame([[24] * 4, [24] * 4]), 24.0, start=30, end=30)


def _detections(rows):
    import pandas as pd

    from coadapt.report.detections import DETECTION_COLUMNS

    return pd.DataFrame(rows, columns=list(DETECTION_COLUMNS))


def test_fidelity_verdicts_judge_stability_false_alarms_and_delay():
    from coadapt.report.stability import fidelity_verdicts

    frame = _frame([[24, 24, 24, 24], [24, 24, 24, 10]])
    nothing = _detections([])
    hit = [("vdn", 0, 35, ["green"], "detection", 5.0, 30.0, True, False, ["green"])]
    slow = [("vdn", 1, 39, ["green"], "detection", 150.0, 30.0, True, False, ["green"])]
    verdicts = fidelity_verdicts(frame, _detections(hit + slow), 24.0, 0, 30)
    stable, alarms, detected = verdicts
    # Tests at 0, 10, 20 before the malfunction at 30: all optimal in both seeds.
    assert stable.holds is True and stable.numbers["worst_seed"] == 1.0
    assert alarms.holds is True
    assert detected.holds is False and "in 1 of 2 runs" in detected.evidence
    late = fidelity_verdicts(frame, nothing, 24.0, 0, 40)[0]  # the test at 30 scores 10
    assert late.holds is False and late.numbers["worst_seed"] == pytest.approx(0.75)
    alarm = [("vdn", 0, 12, ["red"], "false_alarm", float("nan"), float("nan"), False, False, [])]
    assert fidelity_verdicts(frame, _detections(alarm + hit), 24.0, 0, 30)[1].holds is False
    assert fidelity_verdicts(frame, nothing, 24.0, 0, None) == []
    assert fidelity_verdicts(frame, nothing, None, 0, 30)[0].holds is None
    # No greedy test in the phase (tests at 0, 10, 20, 30; phase 21-29): no verdict, said so.
    empty = fidelity_verdicts(frame, nothing, 24.0, 21, 30)[0]
    assert empty.holds is None and "no greedy test falls in episodes 21-29" in empty.evidence


def test_recovery_verdict_counts_runs_at_ninety_percent_of_the_new_optimum():
    import pandas as pd

    from coadapt.report.stability import fidelity_verdicts

    frame = _frame([[24, 24, 24, 24], [24, 24, 24, 24]])
    scores = pd.DataFrame(
        {
            "algorithm": ["vdn", "vdn"],
            "seed": [0, 1],
            "agent": ["team", "team"],
            "phase": ["after", "after"],
            "value": [18.0, 17.9],
        }
    )
    verdict = fidelity_verdicts(
        frame, _detections([]), 24.0, 0, 30, after_optimum_team=20.0, scores=scores
    )[-1]
    assert verdict.holds is False and "1 of 2 runs at or above 18.0" in verdict.evidence
