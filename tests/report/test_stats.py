"""Confidence intervals, rliable's estimators and the recovery metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats

from coadapt.errors import CoadaptError
from coadapt.report import stats

# Student-t quantile t_{0.975, 4} from a printed table, independent of scipy.
T_975_DF4 = 2.776445


def test_mean_ci_is_the_student_t_interval() -> None:
    result = stats.mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    half = T_975_DF4 * math.sqrt(2.5) / math.sqrt(5)
    assert result.mean == pytest.approx(3.0)
    assert result.low == pytest.approx(3.0 - half, rel=1e-6)
    assert result.high == pytest.approx(3.0 + half, rel=1e-6)
    assert result.n == 5
    assert result.half_width == pytest.approx(half, rel=1e-6)


def test_mean_ci_drops_nan_and_degrades_for_few_runs() -> None:
    assert stats.mean_ci([1.0, np.nan, 3.0]).n == 2
    single = stats.mean_ci([4.0, np.nan])
    assert single.mean == 4.0 and single.n == 1
    assert math.isnan(single.low) and math.isnan(single.high)
    empty = stats.mean_ci([])
    assert empty.n == 0 and math.isnan(empty.mean)


@pytest.mark.parametrize("confidence", [0.0, 1.0, 1.5, -0.2])
def test_mean_ci_rejects_bad_confidence(confidence: float) -> None:
    with pytest.raises(CoadaptError, match="confidence"):
        stats.mean_ci([1.0, 2.0], confidence)


def test_mean_ci_covers_the_true_mean_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(1)
    samples = rng.normal(3.0, 2.0, size=(2000, 5))
    covered = 0
    for row in samples:
        interval = stats.mean_ci(row)
        covered += interval.low <= 3.0 <= interval.high
    assert 0.93 <= covered / len(samples) <= 0.97


def test_normal_ci_is_the_papers_approximation() -> None:
    values = np.array([5.0, 6.0, 5.5, 6.5, 4.5, 5.8, 6.1, 5.2, 5.9, 5.4])
    result = stats.normal_ci(values)
    half = 1.96 * values.std(ddof=1) / math.sqrt(values.size)
    assert (result.low, result.high) == pytest.approx((values.mean() - half, values.mean() + half))
    # Converting the Student-t half-width gives the same number.
    t_half = stats.mean_ci(values).half_width
    assert stats.t_to_normal_half_width(t_half, values.size) == pytest.approx(half)
    assert t_half > half


def test_iqm_is_the_25_percent_trimmed_mean_over_all_cells() -> None:
    assert stats.iqm(np.arange(1.0, 9.0)) == pytest.approx(4.5)
    # Two tasks of four runs: the 8 cells are pooled, the 2 lowest and 2 highest dropped.
    matrix = np.array([[0.0, 100.0], [1.0, 2.0], [3.0, -50.0], [4.0, 5.0]])
    assert stats.iqm(matrix) == pytest.approx(np.mean([1.0, 2.0, 3.0, 4.0]))


def test_iqm_ci_matches_a_plain_stratified_bootstrap_loop() -> None:
    rng = np.random.default_rng(5)
    scores = rng.normal(size=(6, 3))
    result = stats.iqm_ci(scores, reps=400, seed=11)
    # The same estimator written out run by run (rliable's StratifiedBootstrap + percentile).
    draw = np.random.default_rng(11)
    replicates = []
    for _ in range(400):
        index = draw.integers(0, 6, size=(6, 3))
        resampled = scores[index, np.arange(3)[None, :]]
        replicates.append(scipy.stats.trim_mean(resampled, 0.25, axis=None))
    low, high = np.percentile(replicates, [2.5, 97.5])
    assert result.point == pytest.approx(stats.iqm(scores))
    assert (result.low, result.high) == pytest.approx((low, high))


def test_iqm_ci_resamples_within_tasks() -> None:
    # Every stratified resample keeps four 0s and four 10s, so the IQM is always 5; pooling the
    # runs across tasks would not.
    scores = np.column_stack([np.zeros(4), np.full(4, 10.0)])
    result = stats.iqm_ci(scores, reps=300, seed=0)
    assert (result.point, result.low, result.high) == pytest.approx((5.0, 5.0, 5.0))


def test_iqm_ci_is_seeded() -> None:
    scores = np.random.default_rng(2).normal(size=(10, 2))
    first = stats.iqm_ci(scores, reps=500, seed=3)
    assert stats.iqm_ci(scores, reps=500, seed=3) == first
    assert stats.iqm_ci(scores, reps=500, seed=4) != first
    assert first.low <= first.point <= first.high


def test_scores_with_nan_are_rejected() -> None:
    with pytest.raises(CoadaptError, match="NaN"):
        stats.iqm([[1.0, np.nan]])
    with pytest.raises(CoadaptError, match="matrix"):
        stats.iqm(np.zeros((2, 2, 2)))


def test_probability_of_improvement_is_mann_whitney_over_tasks() -> None:
    rng = np.random.default_rng(7)
    # Integers, so there are ties; different run counts per algorithm.
    x = rng.integers(0, 5, size=(7, 3)).astype(float)
    y = rng.integers(0, 5, size=(5, 3)).astype(float)
    expected = np.mean(
        [
            scipy.stats.mannwhitneyu(x[:, m], y[:, m], alternative="greater").statistic / 35
            for m in range(3)
        ]
    )
    assert stats.probability_of_improvement(x, y) == pytest.approx(expected)
    assert stats.probability_of_improvement(x, y) + stats.probability_of_improvement(
        y, x
    ) == pytest.approx(1.0)


def test_probability_of_improvement_limits() -> None:
    x = np.arange(10.0)[:, None]
    assert stats.probability_of_improvement(x, x) == pytest.approx(0.5)
    assert stats.probability_of_improvement(x + 100, x) == pytest.approx(1.0)
    with pytest.raises(CoadaptError, match="tasks"):
        stats.probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 1)))


def test_probability_of_improvement_ci() -> None:
    rng = np.random.default_rng(8)
    x = rng.normal(1.0, 1.0, size=(10, 2))
    y = rng.normal(0.0, 1.0, size=(8, 2))
    result = stats.probability_of_improvement_ci(x, y, reps=500, seed=1)
    assert result == stats.probability_of_improvement_ci(x, y, reps=500, seed=1)
    assert result.point == pytest.approx(stats.probability_of_improvement(x, y))
    assert 0.0 <= result.low <= result.point <= result.high <= 1.0
    separated = stats.probability_of_improvement_ci(x + 100, y, reps=200, seed=1)
    assert (separated.low, separated.high) == (1.0, 1.0)


# --------------------------------------------------------------------------------------------
# Recovery
# --------------------------------------------------------------------------------------------


def _curve(
    pre: list[float], post: list[float], malfunction: int = 1000
) -> tuple[list[int], list[float]]:
    episodes = [malfunction - 50 * (len(pre) - k) for k in range(len(pre))]
    episodes += [malfunction + 50 * k for k in range(len(post))]
    return episodes, [*pre, *post]


def test_recovery_metrics_on_a_hand_made_curve() -> None:
    pre = [0.0] * 5 + [10.0] * 10  # only the last 10 points count
    post = [2.0, 4.0, 9.5, 8.0, 9.2, 9.4, 9.9, 10.0]
    episodes, values = _curve(pre, post)
    result = stats.recovery_metrics(episodes, values, 1000, detection_episode=1030)
    assert result.pre_level == pytest.approx(10.0)
    assert result.post_min == 2.0
    assert result.drop_depth == pytest.approx(8.0)
    assert result.early_drop == pytest.approx(10.0 - np.mean([2.0, 4.0, 9.5]))
    assert result.recovery_target == pytest.approx(9.0)
    # 9.5 at episode 1100 is followed by 8.0: the first three-in-a-row start at 1200.
    assert result.recovery_episode == 1200.0
    assert result.episodes_to_recovery == 200.0
    post_x = [1000 + 50 * k for k in range(len(post))]
    assert result.post_auc == pytest.approx(np.trapezoid(post, post_x) / (post_x[-1] - post_x[0]))
    assert result.detection_delay == 30.0
    spike = stats.recovery_metrics(episodes, values, 1000, sustain=1)
    assert spike.recovery_episode == 1100.0


def test_recovery_threshold_for_negative_levels() -> None:
    episodes, values = _curve([-50.0] * 10, [-80.0, -70.0, -54.0, -53.0, -52.0])
    result = stats.recovery_metrics(episodes, values, 1000)
    assert result.recovery_target == pytest.approx(-55.0)
    assert result.recovery_episode == 1100.0
    never = stats.recovery_metrics(*_curve([-50.0] * 10, [-80.0, -56.0, -56.0, -57.0]), 1000)
    assert math.isnan(never.recovery_episode) and math.isnan(never.episodes_to_recovery)


def test_recovery_metrics_ignore_order_and_nan() -> None:
    episodes, values = _curve([5.0, 6.0, 7.0], [1.0, 3.0, 6.5, 6.6, 7.0])
    order = np.random.default_rng(0).permutation(len(values))
    shuffled = stats.recovery_metrics(
        [*np.asarray(episodes)[order], 2000], [*np.asarray(values)[order], np.nan], 1000
    )
    assert shuffled == stats.recovery_metrics(episodes, values, 1000)


def test_recovery_metrics_edge_cases() -> None:
    no_post = stats.recovery_metrics([0, 50], [1.0, 2.0], 1000)
    assert no_post.pre_level == 1.5 and math.isnan(no_post.post_auc)
    no_drop = stats.recovery_metrics(*_curve([5.0] * 3, [5.0, 5.0, 5.0]), 1000)
    assert no_drop.episodes_to_recovery == 0.0 and no_drop.drop_depth == 0.0
    assert math.isnan(stats.detection_delay(None, 1000))
    assert stats.detection_delay(900, 1000) == -100.0
    with pytest.raises(CoadaptError, match="length"):
        stats.recovery_metrics([0, 1], [1.0], 1)
    with pytest.raises(CoadaptError, match="at least 1"):
        stats.recovery_metrics([0, 1], [1.0, 2.0], 1, window=0)


def test_recovery_against_a_target_below_the_pre_level() -> None:
    """The paper's world: 24 before, an exact optimum of 20 after the malfunction. 90% of the
    pre level (21.6) is out of reach; the target is the new optimum, so VDN's 19 never
    recovers and a run that reaches 20 does, at its first test there."""
    pre = [24.0] * 10
    vdn = stats.recovery_metrics(*_curve(pre, [-30.0, 10.0, 19.0, 19.0, 19.0]), 1000, target=20.0)
    assert vdn.recovery_target == 20.0
    assert math.isnan(vdn.episodes_to_recovery) and math.isnan(vdn.episodes_to_target)
    ca = stats.recovery_metrics(
        *_curve(pre, [-30.0, 10.0, 20.0, 18.0, 20.0, 20.0, 20.0]), 1000, target=20.0
    )
    assert ca.episodes_to_target == 100.0  # the first single test at 20
    assert ca.episodes_to_recovery == 200.0  # the first of three in a row
    old = stats.recovery_metrics(*_curve(pre, [-30.0, 10.0, 20.0, 18.0, 20.0, 20.0, 20.0]), 1000)
    assert old.recovery_target == pytest.approx(21.6) and math.isnan(old.episodes_to_target)
