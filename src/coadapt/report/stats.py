"""Statistics across runs: confidence intervals, rliable's robust aggregates, recovery metrics.

* :func:`mean_ci` is the Student-t interval used for Table I; :func:`normal_ci` is the paper's
  normal approximation ``1.96 * sd / sqrt(n)`` (Table I caption: "95% confidence intervals for
  ten runs").
* :func:`iqm`, :func:`iqm_ci`, :func:`probability_of_improvement` and
  :func:`probability_of_improvement_ci` reimplement, with numpy/scipy only, the estimators of
  rliable (Agarwal et al., "Deep Reinforcement Learning at the Edge of the Statistical
  Precipice", NeurIPS 2021; https://github.com/google-research/rliable, v1.2.0
  ``metrics.py``/``library.py``). rliable itself is not a dependency: it pulls in ``arch``,
  ``statsmodels``, ``absl-py`` and ``seaborn``, and its bootstrap draws indices from numpy's
  global random state, so it cannot be seeded with a ``np.random.default_rng(seed)``.
* :func:`recovery_metrics` measures a test-reward curve around the malfunction (paper,
  "Results & Discussion": the green agent becomes immobile at episode 5000).

Every random draw comes from ``np.random.default_rng(seed)``: equal inputs give equal outputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import scipy.stats

from coadapt.errors import UserError

ArrayLike = npt.ArrayLike
FloatArray = npt.NDArray[np.float64]

#: rliable's default number of bootstrap replications (``get_interval_estimates(reps=50000)``).
DEFAULT_REPS = 50_000


class MeanCI(NamedTuple):
    """A mean with a confidence interval across ``n`` runs (NaN interval when ``n < 2``)."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2.0


class Estimate(NamedTuple):
    """A point estimate with a bootstrap confidence interval."""

    point: float
    low: float
    high: float


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise UserError(
            f"confidence must lie strictly between 0 and 1, got {confidence}; use e.g. 0.95"
        )


def _finite_1d(values: ArrayLike) -> FloatArray:
    """The finite entries of ``values`` as a flat float array (NaN marks a missing run)."""
    array = np.asarray(values, dtype=np.float64).ravel()
    return array[np.isfinite(array)]


def mean_ci(values: ArrayLike, confidence: float = 0.95) -> MeanCI:
    """Mean and Student-t confidence interval across runs.

    ``mean +- t_{(1+confidence)/2, n-1} * sd / sqrt(n)`` with the sample standard deviation
    (``ddof=1``). NaN values are dropped (a run without data); ``n`` counts the rest. With
    ``n == 1`` the interval is NaN, with ``n == 0`` everything is NaN.
    """
    _check_confidence(confidence)
    finite = _finite_1d(values)
    n = int(finite.size)
    if n == 0:
        return MeanCI(math.nan, math.nan, math.nan, 0)
    mean = float(finite.mean())
    if n == 1:
        return MeanCI(mean, math.nan, math.nan, 1)
    sem = float(finite.std(ddof=1)) / math.sqrt(n)
    half = float(scipy.stats.t.ppf((1.0 + confidence) / 2.0, df=n - 1)) * sem
    return MeanCI(mean, mean - half, mean + half, n)


def normal_ci(values: ArrayLike, z: float = 1.96) -> MeanCI:
    """Mean and the paper's normal-approximation interval ``mean +- z * sd / sqrt(n)``.

    ``sd`` is the sample standard deviation (``ddof=1``); NaN handling as in :func:`mean_ci`.
    For ten runs the Student-t interval is ``t_{0.975,9} / 1.96 = 1.15`` times wider.
    """
    if not z > 0:
        raise UserError(f"z must be positive, got {z}; use 1.96 for a 95% interval")
    finite = _finite_1d(values)
    n = int(finite.size)
    if n == 0:
        return MeanCI(math.nan, math.nan, math.nan, 0)
    mean = float(finite.mean())
    if n == 1:
        return MeanCI(mean, math.nan, math.nan, 1)
    half = z * float(finite.std(ddof=1)) / math.sqrt(n)
    return MeanCI(mean, mean - half, mean + half, n)


def t_to_normal_half_width(half_width: float, n: int, confidence: float = 0.95) -> float:
    """Convert a Student-t half-width over ``n`` runs into the paper's ``1.96 * sd / sqrt(n)``."""
    if n < 2 or not math.isfinite(half_width):
        return math.nan
    t_quantile = float(scipy.stats.t.ppf((1.0 + confidence) / 2.0, df=n - 1))
    return 1.96 * half_width / t_quantile


# --------------------------------------------------------------------------------------------
# rliable's estimators (Agarwal et al. 2021)
# --------------------------------------------------------------------------------------------


def _score_matrix(scores: ArrayLike, name: str = "scores") -> FloatArray:
    """``scores`` as a ``(num_runs, num_tasks)`` matrix; a 1-D input is one task."""
    matrix = np.asarray(scores, dtype=np.float64)
    if matrix.ndim == 1:
        matrix = matrix[:, None]
    if matrix.ndim != 2 or matrix.shape[0] == 0 or matrix.shape[1] == 0:
        raise UserError(
            f"{name} must be a non-empty (num_runs, num_tasks) matrix, got shape {matrix.shape}"
        )
    if not np.all(np.isfinite(matrix)):
        raise UserError(f"{name} contains NaN or inf; drop the incomplete runs first")
    return matrix


def iqm(scores: ArrayLike) -> float:
    """Interquartile mean over all runs and tasks: ``scipy.stats.trim_mean(x, 0.25, axis=None)``.

    As rliable's ``metrics.aggregate_iqm`` (Agarwal et al. 2021); ``scores`` is a
    ``(num_runs, num_tasks)`` matrix (a vector is one task).
    """
    return float(scipy.stats.trim_mean(_score_matrix(scores), proportiontocut=0.25, axis=None))


def _percentile_interval(replicates: FloatArray, confidence: float) -> tuple[float, float]:
    # arch's (and so rliable's) "percentile" method: np.percentile with linear interpolation.
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(replicates, [tail, 100.0 - tail])
    return float(low), float(high)


def _chunks(reps: int, cells_per_rep: int) -> list[int]:
    # Keep each batch of resampled matrices near 4M cells, whatever reps and sizes are.
    per_chunk = max(1, 4_000_000 // max(1, cells_per_rep))
    sizes = [per_chunk] * (reps // per_chunk)
    if reps % per_chunk:
        sizes.append(reps % per_chunk)
    return sizes


def _stratified_resample(
    matrix: FloatArray, batch: int, rng: np.random.Generator
) -> npt.NDArray[np.float64]:
    """``batch`` resamples of ``matrix``, each drawing runs with replacement within each task.

    Like rliable's ``StratifiedBootstrap.update_indices``: one run index per ``(run, task)``
    cell, so every task (stratum) keeps its own number of runs.
    """
    num_runs, num_tasks = matrix.shape
    run_index = rng.integers(0, num_runs, size=(batch, num_runs, num_tasks))
    return matrix[run_index, np.arange(num_tasks)[None, None, :]]


def stratified_bootstrap_ci(
    scores: ArrayLike,
    statistic: Callable[[FloatArray], FloatArray],
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> Estimate:
    """Percentile stratified-bootstrap interval of ``statistic`` (rliable's default method).

    ``statistic`` maps a batch of resampled ``(batch, num_runs, num_tasks)`` matrices to a
    ``(batch,)`` array; it is also applied to ``scores[None]`` for the point estimate.
    """
    _check_confidence(confidence)
    if reps < 1:
        raise UserError(f"reps must be at least 1, got {reps}; rliable uses 50000")
    matrix = _score_matrix(scores)
    rng = np.random.default_rng(seed)
    point = float(np.asarray(statistic(matrix[None]))[0])
    replicates = np.concatenate(
        [
            np.asarray(statistic(_stratified_resample(matrix, batch, rng)), dtype=np.float64)
            for batch in _chunks(reps, matrix.size)
        ]
    )
    low, high = _percentile_interval(replicates, confidence)
    return Estimate(point, low, high)


def _batched_iqm(batch: FloatArray) -> FloatArray:
    flat = batch.reshape(batch.shape[0], -1)
    return np.asarray(scipy.stats.trim_mean(flat, proportiontocut=0.25, axis=1))


def iqm_ci(
    scores: ArrayLike,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> Estimate:
    """IQM with a 95% percentile stratified-bootstrap interval, as rliable computes it.

    rliable: ``get_interval_estimates({...: scores}, lambda x: np.array([aggregate_iqm(x)]))``
    (Agarwal et al. 2021). Runs are resampled within each task.
    """
    return stratified_bootstrap_ci(
        scores, _batched_iqm, reps=reps, confidence=confidence, seed=seed
    )


def _pairwise_improvement(x: FloatArray, y: FloatArray) -> FloatArray:
    """``P(X > Y)`` per task with ties as 1/2: the Mann-Whitney ``U / (n_x n_y)``.

    ``x``: ``(batch, n_x, tasks)``, ``y``: ``(batch, n_y, tasks)`` -> ``(batch, tasks)``.
    """
    greater = x[:, :, None, :] > y[:, None, :, :]
    ties = x[:, :, None, :] == y[:, None, :, :]
    return (greater.mean(axis=(1, 2)) + 0.5 * ties.mean(axis=(1, 2))).astype(np.float64)


def probability_of_improvement(scores_x: ArrayLike, scores_y: ArrayLike) -> float:
    """Probability that algorithm X improves on Y, averaged over tasks (Agarwal et al. 2021).

    As rliable's ``metrics.probability_of_improvement``: per task the Mann-Whitney U statistic
    of X against Y (``scipy.stats.mannwhitneyu(x, y, alternative="greater")``, which counts
    ties as 1/2) divided by ``n_x * n_y``, then the mean over tasks. ``scores_x`` is
    ``(n_x, tasks)``, ``scores_y`` is ``(n_y, tasks)``; the run counts may differ.
    """
    x = _score_matrix(scores_x, "scores_x")
    y = _score_matrix(scores_y, "scores_y")
    _check_same_tasks(x, y)
    return float(_pairwise_improvement(x[None], y[None]).mean())


def _check_same_tasks(x: FloatArray, y: FloatArray) -> None:
    if x.shape[1] != y.shape[1]:
        raise UserError(
            f"scores_x has {x.shape[1]} tasks but scores_y has {y.shape[1]}; "
            "give both algorithms the same task columns"
        )


def probability_of_improvement_ci(
    scores_x: ArrayLike,
    scores_y: ArrayLike,
    *,
    reps: int = DEFAULT_REPS,
    confidence: float = 0.95,
    seed: int = 0,
) -> Estimate:
    """:func:`probability_of_improvement` with a percentile stratified-bootstrap interval.

    As rliable's ``StratifiedIndependentBootstrap`` (Agarwal et al. 2021): X's runs and Y's runs
    are resampled independently of each other, each within each task.
    """
    _check_confidence(confidence)
    if reps < 1:
        raise UserError(f"reps must be at least 1, got {reps}; rliable uses 50000")
    x = _score_matrix(scores_x, "scores_x")
    y = _score_matrix(scores_y, "scores_y")
    _check_same_tasks(x, y)
    rng = np.random.default_rng(seed)
    point = float(_pairwise_improvement(x[None], y[None]).mean())
    cells = x.shape[0] * y.shape[0] * x.shape[1]
    replicates = []
    for batch in _chunks(reps, cells):
        x_batch = _stratified_resample(x, batch, rng)
        y_batch = _stratified_resample(y, batch, rng)
        replicates.append(_pairwise_improvement(x_batch, y_batch).mean(axis=1))
    low, high = _percentile_interval(np.concatenate(replicates), confidence)
    return Estimate(point, low, high)


# --------------------------------------------------------------------------------------------
# Recovery after the malfunction
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoveryMetrics:
    """How one run's test-reward curve reacts to the malfunction; see :func:`recovery_metrics`."""

    pre_level: float
    post_min: float
    drop_depth: float
    early_drop: float
    recovery_target: float
    recovery_episode: float
    episodes_to_recovery: float
    episodes_to_target: float
    post_auc: float
    detection_delay: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def detection_delay(detection_episode: float | None, malfunction_episode: float) -> float:
    """Episodes from the malfunction to its detection (negative: a firing before the fault).

    NaN when there was no detection (``None`` or NaN).
    """
    if detection_episode is None or not math.isfinite(float(detection_episode)):
        return math.nan
    return float(detection_episode) - float(malfunction_episode)


def recovery_metrics(
    episodes: Sequence[float] | ArrayLike,
    values: Sequence[float] | ArrayLike,
    malfunction_episode: float,
    *,
    window: int = 10,
    early_points: int = 3,
    tolerance: float = 0.1,
    sustain: int = 3,
    detection_episode: float | None = None,
    target: float | None = None,
) -> RecoveryMetrics:
    """Recovery of one run's greedy test-reward curve from the malfunction.

    The curve is the test points ``(episodes[i], values[i])`` (any order; NaN values dropped).
    Points at ``episode < malfunction_episode`` are *pre*, the rest *post* (the test at the
    malfunction episode already runs with the malfunction).

    * ``pre_level``: mean of the last ``window`` pre points.
    * ``post_min``: the lowest post point; ``drop_depth = pre_level - post_min``.
    * ``early_drop``: ``pre_level`` minus the mean of the first ``early_points`` post points
      (the immediate drop, less sensitive to one bad test than ``drop_depth``).
    * ``recovery_target``: ``target`` where given (a run's exact optimum after the
      malfunction, which a malfunction can put below the pre level), else ``pre_level -
      tolerance * |pre_level|``: "90% of the pre level" for ``tolerance = 0.1``, written so
      that it is below the pre level for negative levels too.
    * ``recovery_episode``: the first post test episode from which ``sustain`` consecutive post
      points are all ``>= recovery_target`` (all of them, if fewer); ``episodes_to_recovery``
      is that minus ``malfunction_episode`` (0 when the curve never dropped). NaN if it never
      recovers. ``episodes_to_target``: the same for the first single post point at the
      target (the recovery speed: episodes to the first greedy test at the optimum).
    * ``post_auc``: the trapezoidal area under the post curve divided by the episodes it spans,
      i.e. the curve's time-average after the malfunction (the single value for one point).
    * ``detection_delay``: :func:`detection_delay` of ``detection_episode``.

    Values that cannot be computed (no pre or no post points) are NaN.
    """
    if window < 1 or early_points < 1 or sustain < 1:
        raise UserError(
            f"window, early_points and sustain must be at least 1, got {window}, "
            f"{early_points}, {sustain}"
        )
    if tolerance < 0:
        raise UserError(f"tolerance must be non-negative, got {tolerance}; use 0.1 for 90%")
    x = np.asarray(episodes, dtype=np.float64).ravel()
    y = np.asarray(values, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise UserError(
            f"episodes and values differ in length ({x.size} vs {y.size}); pass one test curve"
        )
    keep = np.isfinite(x) & np.isfinite(y)
    order = np.argsort(x[keep], kind="stable")
    x, y = x[keep][order], y[keep][order]
    pre = y[x < malfunction_episode]
    post_mask = x >= malfunction_episode
    post_x, post_y = x[post_mask], y[post_mask]

    pre_level = float(pre[-window:].mean()) if pre.size else math.nan
    nan = math.nan
    if post_y.size == 0:
        return RecoveryMetrics(
            pre_level, nan, nan, nan, nan, nan, nan, nan, nan,
            detection_delay(detection_episode, malfunction_episode),
        )  # fmt: skip
    post_min = float(post_y.min())
    early_drop = pre_level - float(post_y[:early_points].mean())
    if post_y.size == 1 or post_x[-1] == post_x[0]:
        post_auc = float(post_y.mean())
    else:
        post_auc = float(np.trapezoid(post_y, post_x) / (post_x[-1] - post_x[0]))

    if target is None:
        target = pre_level - tolerance * abs(pre_level) if math.isfinite(pre_level) else nan
    target = float(target)

    def first_run_at_target(length: int) -> float:
        """The episode that starts the first ``length`` consecutive post points at the
        target (all of them, if fewer), NaN if none."""
        if not math.isfinite(target):
            return nan
        meets = post_y >= target
        needed = min(length, meets.size)
        # `needed` consecutive points: a moving window sum over the boolean series.
        runs = np.convolve(meets.astype(np.int64), np.ones(needed, np.int64), "valid")
        hits = np.flatnonzero(runs == needed)
        return float(post_x[hits[0]]) if hits.size else nan

    def since_malfunction(episode: float) -> float:
        return max(0.0, episode - float(malfunction_episode)) if math.isfinite(episode) else nan

    recovery_episode = first_run_at_target(sustain)
    episodes_to_recovery = since_malfunction(recovery_episode)
    return RecoveryMetrics(
        pre_level=pre_level,
        post_min=post_min,
        drop_depth=pre_level - post_min,
        early_drop=early_drop,
        recovery_target=target,
        recovery_episode=recovery_episode,
        episodes_to_recovery=episodes_to_recovery,
        episodes_to_target=since_malfunction(first_run_at_target(1)),
        post_auc=post_auc,
        detection_delay=detection_delay(detection_episode, malfunction_episode),
    )
