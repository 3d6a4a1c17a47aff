"""How well the learners keep the optimum before any malfunction (docs/stability.md).

Per run: the share of greedy tests in an episode range that score the exact team optimum, and
the trigger's firings before the first malfunction (each one a false alarm).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from coadapt.errors import CoadaptError
from coadapt.report.names import TEAM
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
        raise CoadaptError(f"stability: need start < end, got {start} and {end}")
    wide = wide_test_rewards(metrics)
    episodes = wide.index.get_level_values("episode")
    team = wide.loc[(episodes >= start) & (episodes < end), TEAM]
    if team.empty:
        raise CoadaptError(
            f"stability: no greedy tests between episodes {start} and {end}; train longer"
        )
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
