"""How well the learners keep the optimum before any malfunction (docs/stability.md).

Per run: the share of greedy tests in an episode range that score the exact team optimum, and
the trigger's firings before the first malfunction (each one a false alarm); and the verdicts
on the paper's premise that a run's report and ``coadapt reproduce`` print.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from coadapt.errors import UserError
from coadapt.report.analysis import Verdict
from coadapt.report.format import format_number
from coadapt.report.names import TEAM, algorithm_name, algorithm_sort_key
from coadapt.report.tables import wide_test_rewards

#: Test returns are sums of float32 rewards: a team return within this of the optimum is it.
OPTIMUM_TOLERANCE = 1e-3


def stability_per_run(
    metrics: pd.DataFrame,
    optimum_team: float,
    start: int,
    end: int,
) -> pd.DataFrame:
    """One row per ``(algorithm, seed)``: ``optimal_share`` of the greedy tests at episodes
    ``start <= e < end`` that score ``optimum_team``, their ``mean_team``, the number of
    ``tests``, and ``false_alarms``: trigger firings at episodes ``< end``."""
    if not start < end:
        raise UserError(f"stability: need start < end, got {start} and {end}")
    team = _phase_team(metrics, start, end)
    if team.empty:
        raise UserError(
            f"stability: no greedy tests between episodes {start} and {end}; train longer"
        )
    return _per_run(metrics, team, optimum_team, end)


def _per_run(metrics: pd.DataFrame, team: pd.Series, optimum_team: float, end: int) -> pd.DataFrame:
    """:func:`stability_per_run` from the phase's team test returns (:func:`_phase_team`)."""
    hit = (team - optimum_team).abs() < OPTIMUM_TOLERANCE
    grouped = pd.DataFrame({"hit": hit, "team": team}).groupby(level=["algorithm", "seed"])
    out = pd.DataFrame(
        {
            "optimal_share": grouped["hit"].mean(),
            "mean_team": grouped["team"].mean(),
            "tests": grouped["hit"].size(),
        }
    )
    alarms = metrics.loc[metrics["episode"] < end].drop_duplicates(["algorithm", "seed", "episode"])
    fired = alarms.groupby(["algorithm", "seed"])["trigger_fired"].sum()
    out["false_alarms"] = fired.reindex(out.index).fillna(0).astype(np.int64)
    return out.reset_index()


def _phase_team(metrics: pd.DataFrame, start: int, end: int) -> pd.Series:
    """The team's greedy test returns at episodes ``start <= e < end``."""
    wide = wide_test_rewards(metrics)
    episodes = wide.index.get_level_values("episode")
    return wide.loc[(episodes >= start) & (episodes < end), TEAM]


def stability_summary(per_run: pd.DataFrame) -> pd.DataFrame:
    """Per algorithm: the mean and the lowest seed's optimal share, the runs, the seeds at
    100%, and the false alarms summed over its runs."""
    grouped = per_run.groupby("algorithm", sort=True)
    return pd.DataFrame(
        {
            "runs": grouped.size(),
            "optimal_share": grouped["optimal_share"].mean(),
            "worst_seed": grouped["optimal_share"].min(),
            "seeds_all_optimal": grouped["optimal_share"].apply(lambda s: int((s >= 1).sum())),
            "false_alarms": grouped["false_alarms"].sum(),
        }
    ).reset_index()


def fidelity_verdicts(
    metrics: pd.DataFrame,
    detections: pd.DataFrame,
    optimum_team: float | None,
    start: int,
    malfunction_episode: int | None,
    *,
    min_share: float = 0.95,
    min_seed_share: float = 0.8,
    max_delay: float = 100.0,
    min_detected: float = 0.9,
    after_optimum_team: float | None = None,
    scores: pd.DataFrame | None = None,
    recovered_fraction: float = 0.9,
    min_recovered: float = 0.8,
) -> list[Verdict]:
    """The paper's premise, checked per algorithm (docs/stability.md): the greedy tests hold
    the exact optimum from ``start`` (epsilon's floor) to the malfunction, the trigger raises
    no false alarm before it, it detects it within ``max_delay`` episodes, and (with
    ``after_optimum_team`` and Table I's per-run ``scores``) the team ends within
    ``recovered_fraction`` of the new optimum."""
    verdicts: list[Verdict] = []
    end = malfunction_episode
    if end is None or end <= start:
        return verdicts
    algorithms = sorted(metrics["algorithm"].astype(str).unique(), key=algorithm_sort_key)
    if optimum_team is None:
        claim = "Before the malfunction, the learners hold the exact optimum"
        verdicts.append(Verdict(claim, None, "the exact optimum is unknown for this config"))
    elif (team := _phase_team(metrics, start, end)).empty:
        # A config whose greedy tests all fall outside the phase (a ``test_every`` longer than
        # it): no evidence either way, said so, rather than a run refused after training.
        claim = "Before the malfunction, the learners hold the exact optimum"
        verdicts.append(
            Verdict(claim, None, f"no greedy test falls in episodes {start:,}-{end - 1:,}")
        )
    else:
        runs = _per_run(metrics, team, optimum_team, end)  # the phase's tests, pivoted once
        for algorithm in algorithms:
            mine = runs[runs["algorithm"] == algorithm]
            share, worst = float(mine["optimal_share"].mean()), float(mine["optimal_share"].min())
            holds = share >= min_share and worst >= min_seed_share
            verdicts.append(
                Verdict(
                    f"Before the malfunction, {algorithm_name(algorithm)} holds the exact "
                    f"optimum (team {format_number(optimum_team, 0)})",
                    holds,
                    f"{share:.1%} of greedy tests at episodes {start:,}-{end - 1:,} score it "
                    f"(need {min_share:.0%}); worst seed {worst:.1%} (need "
                    f"{min_seed_share:.0%}); {len(mine)} runs",
                    {"share": share, "worst_seed": worst},
                )
            )
    early = detections[(detections["kind"] == "false_alarm") & (detections["episode"] < end)].shape[
        0
    ]
    total_runs = metrics[["algorithm", "seed"]].drop_duplicates().shape[0]
    verdicts.append(
        Verdict(
            "The trigger raises no false alarm before the malfunction",
            early == 0,
            f"{early} false alarm(s) before episode {end:,} over {total_runs} runs",
            {"false_alarms": float(early)},
        )
    )
    for algorithm in algorithms:
        seeds = metrics.loc[metrics["algorithm"] == algorithm, "seed"].unique()
        hits = detections[
            (detections["algorithm"] == algorithm)
            & (detections["kind"] == "detection")
            & ~detections["repeat"].astype(bool)
        ]
        first = hits.sort_values("episode").groupby("seed")["delay"].first()
        fast = int((first <= max_delay).sum())
        delays = ", ".join(f"{d:.0f}" for d in sorted(first.tolist())) or "none"
        verdicts.append(
            Verdict(
                f"The trigger detects {algorithm_name(algorithm)}'s malfunction within "
                f"{max_delay:.0f} episodes",
                fast >= min_detected * len(seeds),
                f"in {fast} of {len(seeds)} runs (need {min_detected:.0%}); first-detection "
                f"delays: {delays}",
                {"detected_fast": float(fast), "runs": float(len(seeds))},
            )
        )
    if after_optimum_team is not None and scores is not None and after_optimum_team > 0:
        after = scores[(scores["agent"] == TEAM) & (scores["phase"] == "after")]
        bar = recovered_fraction * after_optimum_team
        for algorithm in algorithms:
            teams = after.loc[after["algorithm"] == algorithm, "value"].dropna()
            good = int((teams >= bar - OPTIMUM_TOLERANCE).sum())
            verdicts.append(
                Verdict(
                    f"At the end of training, {algorithm_name(algorithm)}'s team reaches "
                    f"{recovered_fraction:.0%} of the new optimum "
                    f"({format_number(after_optimum_team, 0)})",
                    good >= min_recovered * len(teams) if len(teams) else None,
                    f"{good} of {len(teams)} runs at or above {format_number(bar, 1)} (need "
                    f"{min_recovered:.0%}); per run: "
                    + ", ".join(format_number(v, 1) for v in sorted(teams.tolist())),
                    {"recovered": float(good), "runs": float(len(teams))},
                    at_end=True,
                )
            )
    return verdicts
