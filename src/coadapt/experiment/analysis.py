"""A run's analysis, computed once from its metrics and config (saved by ``outputs``).

Table I, the per-run scores, the trigger's detections (schedule-aware: each firing is
attributed by ``adapt.trigger.detection_events`` to the scheduled malfunction it detects),
recovery, the robust statistics, the exact optimum and the verdicts against the paper. The
result is a :class:`coadapt.report.analysis.Analysis`: plain frames the reports only read.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from coadapt.errors import CoadaptError
from coadapt.experiment.config import ExperimentConfig
from coadapt.experiment.optimum import optimal_returns, unknown_optimum
from coadapt.experiment.schedule import host_schedule

if TYPE_CHECKING:
    import pandas as pd

    from coadapt.report.analysis import Analysis

#: Table I's window W: each run's last W greedy test points before the malfunction ("before")
#: and at the end of training ("after"). The paper does not give it; with a test every 50
#: episodes, W = 10 spans the last 500 episodes of a phase.
TABLE_WINDOW = 10


def detections(metrics: pd.DataFrame, config: ExperimentConfig) -> pd.DataFrame:
    """The trigger's firings of every run, classified against ``config``'s schedule.

    One row per ``(algorithm, seed, episode)`` where the trigger fired, with the columns of
    :data:`coadapt.report.detections.DETECTION_COLUMNS`; ``agents`` lists the named labels.
    """
    import pandas as pd

    from coadapt.adapt.trigger import detection_events
    from coadapt.report.detections import DETECTION_COLUMNS
    from coadapt.report.tables import agent_labels, validate_metrics

    validate_metrics(
        metrics,
        ("algorithm", "seed", "episode", "agent", "label", "trigger_fired", "trigger_named"),
    )
    labels = agent_labels(metrics)
    index = {
        str(agent): int(str(agent).removeprefix("agent_"))
        for agent in metrics["agent"].drop_duplicates()
    }
    schedule = host_schedule(config).breakdowns()
    fired = metrics[metrics["trigger_fired"].astype(bool)]
    rows: list[tuple[Any, ...]] = []
    for (algorithm, seed), run in fired.groupby(["algorithm", "seed"], observed=True, sort=True):
        wide = (
            run.assign(k=run["agent"].astype(str).map(index))
            .pivot_table(index="episode", columns="k", values="trigger_named", aggfunc="max")
            .reindex(columns=range(len(labels)), fill_value=False)
            .fillna(False)
            .sort_index()
        )
        episodes = wide.index.to_numpy()
        named = wide.to_numpy(bool)
        events = detection_events(np.ones(len(episodes), bool), named, schedule, episodes)
        for event in events:
            delay = event["delay"]
            scheduled = event["scheduled_episode"]
            rows.append(
                (
                    str(algorithm),
                    int(seed),
                    int(event["episode"]),
                    [labels[k] for k in event["agents"]],
                    event["kind"],
                    float(delay) if delay is not None else float("nan"),
                    float(scheduled) if scheduled is not None else float("nan"),
                    bool(event["agents_match"]),
                    bool(event["repeat"]),
                )
            )
    return pd.DataFrame(rows, columns=list(DETECTION_COLUMNS))


def analyse(metrics: pd.DataFrame, config: ExperimentConfig) -> Analysis:
    """The :class:`~coadapt.report.analysis.Analysis` of a run's metrics (see the module doc)."""
    import pandas as pd

    from coadapt.report.analysis import Analysis
    from coadapt.report.claims import run_verdicts
    from coadapt.report.stability import fidelity_verdicts
    from coadapt.report.stats import DEFAULT_REPS
    from coadapt.report.summaries import recovery_summary, recovery_table, robust_summary
    from coadapt.report.tables import per_run_scores, table_one

    split = host_schedule(config).first_malfunction()
    episode = split if split is not None else config.episodes
    optimum = optimal_returns(config)
    shown = optimum if optimum is not None else unknown_optimum(config)  # "unknown" rows
    table = table_one(metrics, episode, window=TABLE_WINDOW, optimal=shown)
    scores = per_run_scores(metrics, episode, TABLE_WINDOW)
    found = detections(metrics, config)
    recovery = pd.DataFrame()
    summary = pd.DataFrame()
    robust = pd.DataFrame(
        columns=["statistic", "algorithm", "estimate", "ci_low", "ci_high", "n_runs"]
    )
    try:
        robust = robust_summary(scores, phase="after", reps=DEFAULT_REPS)
    except (CoadaptError, ValueError):
        pass  # too few runs for the bootstrap; Table I still stands
    if split is not None:
        try:
            recovery = recovery_table(metrics, split, window=TABLE_WINDOW, detections=found)
            summary = recovery_summary(recovery)
        except (CoadaptError, ValueError):
            pass  # too few runs or points for these statistics
    return Analysis(
        window=TABLE_WINDOW,
        malfunction_episode=split,
        bootstrap_reps=DEFAULT_REPS,
        optimum=optimum,
        table=table,
        scores=scores,
        detections=found,
        recovery=recovery,
        recovery_summary=summary,
        robust=robust,
        verdicts=run_verdicts(table, optimum, config.algorithms)
        + fidelity_verdicts(
            metrics,
            found,
            sum(optimum["before"].values()) if optimum else None,
            exploration_floor_episode(metrics, config),
            split,
            after_optimum_team=sum(optimum["after"].values())
            if optimum and "after" in optimum
            else None,
            scores=scores,
        ),
    )


def exploration_floor_episode(metrics: pd.DataFrame, config: ExperimentConfig) -> int:
    """The first episode at which every run's epsilon is at its floor (the start of the
    "before" phase of docs/stability.md): ``decay_episodes`` when epsilon counts episodes."""
    if config.exploration.unit == "episodes":
        return config.exploration.decay_episodes
    floor = metrics["epsilon"] <= config.exploration.eps_end + 1e-6
    first = metrics[floor].groupby(["algorithm", "seed"])["episode"].min()
    return int(first.max()) if not first.empty else config.episodes
