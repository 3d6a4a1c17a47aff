"""Stability figures (docs/stability.md) on metrics built with the production constructor."""

import numpy as np
import pytest

from coadapt.errors import CoadaptError
from coadapt.experiment.metrics import algorithm_frame
from coadapt.report.stability import stability_per_run, stability_summary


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
