"""Replay the malfunction trigger's drop statistic offline from a run's metrics.

    python studies/trigger_replay.py runs/paper [--thresholds 10,12,15]

For every (algorithm, seed) of the run folder it recomputes, from ``metrics.parquet``'s
training returns, the windowed drop ``ref - rec`` per agent (docs/adaptation.md) with the
run's own window, reference window and arming episode, and prints:

* the largest drop of each agent between arming and the first scheduled malfunction (the
  healthy noise a threshold must stay above);
* per threshold, how many episodes after the malfunction the malfunctioning agent's drop
  first exceeds it (the detection delay that threshold would give);
* the largest drop of each agent after the trigger re-arms following the run's first firing,
  through its next firing if there is one (the re-learning shifts a threshold must also stay
  above);
* for every later firing, each agent's drop and the team's (their sum) in the windows that
  fired, and the largest drops after re-arming from the last firing.

The replay is exact up to the run's first firing; after it, exploration resets change the
returns themselves, so the later figures are what that run's threshold saw, not what another
would.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

from coadapt.env.core import agent_index


def windowed_drops(returns: np.ndarray, start: int, window: int, reference: int) -> np.ndarray:
    """``(T - start', n)`` drops for the episodes whose full buffer begins at ``start``."""
    c = np.cumsum(np.vstack([np.zeros((1, returns.shape[1])), returns]), axis=0)
    ends = np.arange(start + window + reference - 1, len(returns))
    recent = (c[ends + 1] - c[ends + 1 - window]) / window
    ref = (c[ends + 1 - window] - c[ends + 1 - window - reference]) / reference
    return np.column_stack([ends, ref - recent])


def largest_after(
    values: np.ndarray, fires: list[int], k: int, rearm: int, window: int, reference: int
) -> list[float] | None:
    """Each agent's largest drop after the trigger re-arms from firing ``k``, through the next
    firing inclusive. A firing resets exploration, and the trigger re-arms ``rearm`` episodes
    later; its windows then hold only returns after the re-arming, so a plain window over the
    returns is what it saw."""
    seen = values[: fires[k + 1] + 1] if k + 1 < len(fires) else values
    later = windowed_drops(seen, fires[k] + 1 + rearm, window, reference)[:, 1:]
    return np.round(later.max(axis=0), 1).tolist() if len(later) else None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--thresholds", default="10,12,15")
    args = ap.parse_args()
    config = tomllib.loads((args.run / "config.toml").read_text())
    trig, expl = config["trigger"], config["exploration"]
    if expl.get("unit", "episodes") != "episodes":
        raise SystemExit("trigger_replay: only exploration.unit = 'episodes' runs are supported")
    window, reference = trig["window"], trig["reference_window"]
    rearm = expl["decay_episodes"] + trig["settle_episodes"]
    malfunction = min(m["episode"] for m in config["malfunctions"])
    n_agents = None
    thresholds = [float(t) for t in args.thresholds.split(",")]
    columns = ["algorithm", "seed", "episode", "agent", "train_reward", "trigger_fired"]
    df = pd.read_parquet(args.run / "metrics.parquet", columns=columns)
    for (algorithm, seed), g in df.groupby(["algorithm", "seed"]):
        returns = g.pivot(index="episode", columns="agent", values="train_reward").sort_index()
        n_agents = returns.shape[1]
        hit = [agent_index(m["agent"], n_agents) for m in config["malfunctions"]]
        values = returns.to_numpy()
        fires = sorted(int(e) for e in g[g.trigger_fired].episode.unique())
        # The firing episode's own return is one the trigger saw: exact through it.
        exact_until = fires[0] + 1 if fires else len(values)
        drops = windowed_drops(values[:exact_until], rearm, window, reference)
        eps, d = drops[:, 0].astype(int), drops[:, 1:]
        before = d[eps < malfunction]
        healthy = np.round(before.max(axis=0), 1).tolist() if len(before) else None
        delays = {}
        for t in thresholds:
            over = np.nonzero((eps >= malfunction) & (d[:, hit].max(axis=1) > t))[0]
            delays[t] = int(eps[over[0]] - malfunction) if len(over) else None
        print(
            f"{algorithm:8s} seed {seed}: firings {fires}; largest drop before the "
            f"malfunction {healthy}; delay by threshold {delays}; largest drop after "
            f"re-arming {largest_after(values, fires, 0, rearm, window, reference) if fires else None}"
        )
        for fired in fires[1:]:
            # The one window pair that ends at the firing episode.
            start = fired + 1 - window - reference
            drop = windowed_drops(values[: fired + 1], start, window, reference)[-1, 1:]
            print(
                f"    firing at {fired}: drops {np.round(drop, 2).tolist()}, team drop "
                f"{drop.sum():.1f}"
            )
        if len(fires) > 1:
            last = largest_after(values, fires, len(fires) - 1, rearm, window, reference)
            print(f"    largest drop after re-arming from the last firing: {last}")


if __name__ == "__main__":
    main()
