"""A run's analysis, computed once from its metrics and config (saved by ``outputs``).

Table I, the per-run scores, the trigger's detections (schedule-aware: each firing is
attributed by ``adapt.events.detection_events`` to the scheduled malfunction it detects),
recovery, the robust statistics, the exact optimum and the verdicts against the paper. The
result is a :class:`coadapt.report.analysis.Analysis`: plain frames the reports only read.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pandas as pd

from coadapt.adapt.events import detection_events
from coadapt.agents import agent_label
from coadapt.config.bridge import host_schedule
from coadapt.config.model import ExperimentConfig
from coadapt.errors import CoadaptError
from coadapt.evaluation.optimum import optimal_returns, unknown_optimum, weighted_optimum
from coadapt.report.analysis import Analysis
from coadapt.report.claims import run_verdicts
from coadapt.report.detections import DETECTION_COLUMNS
from coadapt.report.names import TEAM
from coadapt.report.stability import fidelity_verdicts
from coadapt.report.stats import DEFAULT_REPS
from coadapt.report.summaries import recovery_summary, recovery_table, robust_summary
from coadapt.report.tables import agent_labels, per_run_scores, table_one, validate_metrics

#: Table I's window W: each run's last W greedy test points before the malfunction ("before")
#: and at the end of training ("after"). The paper does not give it; with a test every 50
#: episodes, W = 10 spans the last 500 episodes of a phase.
TABLE_WINDOW = 10


def detections(metrics: pd.DataFrame, config: ExperimentConfig) -> pd.DataFrame:
    """The trigger's firings of every run, classified against ``config``'s schedule.

    One row per ``(algorithm, seed, episode)`` where the trigger fired, with the columns of
    :data:`coadapt.report.detections.DETECTION_COLUMNS`; ``agents`` lists the named labels.
    """
    validate_metrics(
        metrics,
        (
            "algorithm",
            "seed",
            "episode",
            "agent",
            "label",
            "trigger_fired",
            "trigger_named",
            "trigger_acted",
        ),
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
        keyed = run.assign(k=run["agent"].astype(str).map(index))

        def wide(column: str, keyed: pd.DataFrame = keyed) -> pd.DataFrame:
            return (
                keyed.pivot_table(index="episode", columns="k", values=column, aggfunc="max")
                .reindex(columns=range(len(labels)), fill_value=False)
                .fillna(False)
                .sort_index()
            )

        named_frame = wide("trigger_named")
        episodes = named_frame.index.to_numpy()
        named = named_frame.to_numpy(bool)
        acted = wide("trigger_acted").reindex(index=episodes).to_numpy(bool)
        events = detection_events(np.ones(len(episodes), bool), named, schedule, episodes)
        for event, acted_row in zip(events, acted, strict=True):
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
                    [labels[k] for k in np.flatnonzero(acted_row)],
                )
            )
    return pd.DataFrame(rows, columns=list(DETECTION_COLUMNS))


#: The columns of :func:`objectives`.
OBJECTIVE_COLUMNS = (
    "algorithm",
    "seed",
    "from_episode",
    "final",
    "supported",
    "coefficients",
    "optimum_weighted",
    "optimum_team",
    "optimum_agents",
    "score_weighted",
    "score_team",
    "note",
)


def objectives(
    metrics: pd.DataFrame, config: ExperimentConfig, scores: pd.DataFrame
) -> pd.DataFrame:
    """Each relational network a run trained under after a firing acted, with the exact
    optimum under it (eq. 2's weighted return, in the world at the end of training).

    One row per run and network: ``from_episode`` (the first episode under it), ``final``
    (in force at the end), ``supported`` (labels whose coefficient ``c_j = sum_i w_ij`` grew
    above the base network's), ``coefficients``, the solver's best plan under it
    (``optimum_weighted``, its ``optimum_team`` return and per-agent ``optimum_agents``), and,
    for the final network, the run's Table I after scores valued under it
    (``score_weighted = sum_j c_j * score_j``) and as a team (``score_team``). ``note`` says
    why an optimum is missing.
    """
    labels = agent_labels(metrics)
    n = len(labels)
    acted_rows = metrics[metrics["trigger_acted"].astype(bool)]
    if acted_rows.empty:
        return pd.DataFrame(columns=list(OBJECTIVE_COLUMNS))
    last = int(metrics["episode"].max())
    base = None
    rows: list[tuple[Any, ...]] = []
    after = scores[scores["phase"] == "after"]
    for (algorithm, seed), acted in acted_rows.groupby(["algorithm", "seed"], sort=True):
        starts = sorted({min(int(e) + 1, last) for e in acted["episode"]})
        run = metrics[
            (metrics["algorithm"] == algorithm)
            & (metrics["seed"] == seed)
            & metrics["episode"].isin([0, *starts])
        ]
        by_episode = {
            int(e): np.stack(part.sort_values("agent")["relation_row"].to_list())
            for e, part in run.groupby("episode")
        }
        base = by_episode[0]
        base_c = base.sum(axis=0)
        seen: list[np.ndarray] = []
        for episode in starts:
            weights = by_episode[episode]
            if any(np.array_equal(weights, w) for w in seen) or np.array_equal(weights, base):
                continue  # a firing that acted on a base learner: the network did not change
            seen.append(weights)
            c = weights.sum(axis=0)
            final = episode == starts[-1] or all(
                np.array_equal(by_episode[e], weights) for e in starts if e > episode
            )
            found = weighted_optimum(config, weights.tolist())
            note = ""
            if found is None:
                note = "stochastic world: no exact optimum"
                opt_w = opt_t = math.nan
                opt_agents: list[float] = []
            elif "unknown" in found:
                note = str(found["unknown"])
                opt_w = opt_t = math.nan
                opt_agents = []
            else:
                opt_w, opt_t = float(found["weighted"]), float(found["team"])  # type: ignore[arg-type]
                opt_agents = [float(found["agents"][label]) for label in labels]  # type: ignore[index]
            score_w = score_t = math.nan
            if final:
                mine = after[(after["algorithm"] == algorithm) & (after["seed"] == seed)]
                values = dict(zip(mine["agent"], mine["value"], strict=True))
                if all(label in values for label in labels):
                    score_w = float(sum(c[k] * values[labels[k]] for k in range(n)))
                    score_t = float(sum(values[label] for label in labels))
            rows.append(
                (
                    str(algorithm), int(seed), int(episode), bool(final),
                    [labels[k] for k in range(n) if c[k] > base_c[k] + 1e-6],
                    [float(x) for x in c], opt_w, opt_t, opt_agents, score_w, score_t, note,
                )
            )  # fmt: skip
    return pd.DataFrame(rows, columns=list(OBJECTIVE_COLUMNS))


def analyse(metrics: pd.DataFrame, config: ExperimentConfig) -> Analysis:
    """The :class:`~coadapt.report.analysis.Analysis` of a run's metrics (see the module doc)."""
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
        targets = None
        if optimum is not None and "after" in optimum:
            # Recovery is reaching the new optimum, which a malfunction puts below the old.
            targets = {**optimum["after"], TEAM: sum(optimum["after"].values())}
        try:
            recovery = recovery_table(
                metrics, split, window=TABLE_WINDOW, detections=found, targets=targets
            )
            summary = recovery_summary(recovery)
        except (CoadaptError, ValueError):
            pass  # too few runs or points for these statistics
    verdicts = run_verdicts(table, optimum, config.algorithms, failed_labels(config))
    verdicts += fidelity_verdicts(
        metrics,
        found,
        sum(optimum["before"].values()) if optimum else None,
        exploration_floor_episode(metrics, config),
        split,
        after_optimum_team=sum(optimum["after"].values())
        if optimum and "after" in optimum
        else None,
        scores=scores,
    )
    need = config.evaluation.min_after_episodes
    if split is not None and config.episodes - split < need:
        reason = (
            f"not judged: this run trains {config.episodes - split:,} episodes after the "
            f"malfunction, and its config asks for {need:,} before judging the strategy learned "
            "by the end (evaluation.min_after_episodes)"
        )
        verdicts = [
            dataclasses.replace(v, holds=None, judged=False, evidence=reason) if v.at_end else v
            for v in verdicts
        ]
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
        objectives=objectives(metrics, config, scores),
        verdicts=verdicts,
    )


def failed_labels(config: ExperimentConfig) -> list[str]:
    """The labels of the agents malfunctioning at the end of training, in agent order."""
    return [
        agent_label(int(agent.removeprefix("agent_")))
        for agent in sorted(host_schedule(config).at_end(), key=lambda a: int(a[6:]))
    ]


def exploration_floor_episode(metrics: pd.DataFrame, config: ExperimentConfig) -> int:
    """The first episode at which every run's epsilon is at its floor (the start of the
    "before" phase of docs/stability.md): ``decay_episodes`` when epsilon counts episodes."""
    if config.exploration.unit == "episodes":
        return config.exploration.decay_episodes
    floor = metrics["epsilon"] <= config.exploration.eps_end + 1e-6
    first = metrics[floor].groupby(["algorithm", "seed"])["episode"].min()
    return int(first.max()) if not first.empty else config.episodes
