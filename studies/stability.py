"""Stability screen: greedy-test optimality before any malfunction, per seed.

    python studies/stability.py --episodes 3000 --seeds 4 --set learning.loss=huber ...

Runs the paper preset (or --preset) with no malfunction and the trigger off, and prints, per
seed, the share of greedy tests from --from on that score the exact optimum (team 24), plus
Q_total at the start state under the greedy joint action at every chunk end (through the
mixer: VDN's sum, QMIX's hypernetwork mixer; IQL's sum of the agents' values).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.config.load import load_config  # noqa: E402
from coadapt.env import core  # noqa: E402
from coadapt.learn.chunk import run_chunk  # noqa: E402


def before_phase_config(preset: str, episodes: int, seeds: int, overrides: list[str]):
    """``preset`` with no malfunction and the trigger off: the before-phase alone (the studies'
    one config; ``studies/diagnose.py`` and ``studies/adam_scale.py`` import it)."""
    settings = [f"episodes={episodes}", f"seeds={seeds}", "malfunctions=[]", "trigger.mode='off'"]
    return load_config(preset=preset, overrides=[*settings, *overrides])


def q_total_start(tr, params, obs0):
    """Q_total(start, greedy joint action): the mixer over each agent's best value (QMIX's
    monotonic mixer makes the per-agent argmax the greedy joint action); IQL's sum."""
    best = tr.networks.apply(params["agents"], obs0).max(-1)
    q_total = tr.mixer.apply(params["mixer"], best, obs0)
    return q_total.sum(-1) if tr.mixer.per_agent else q_total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--algorithm", default="vdn")
    ap.add_argument("--episodes", type=int, default=3000)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--from", dest="start", type=int, default=1500)
    ap.add_argument("--chunk", type=int, default=500)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--train-returns", default=None, help="save per-episode training returns (E, S, n) here"
    )
    args = ap.parse_args()
    cfg = before_phase_config(args.preset, args.episodes, args.seeds, args.overrides)
    tr = make_trainer(cfg, args.algorithm)
    state = tr.init_batch(cfg.seed_list)
    obs0, _ = core.reset(jax.random.PRNGKey(0), tr.env_params)
    t0 = time.time()
    tests, qstart, lengths, train_returns = [], [], [], []
    for start in range(0, args.episodes, args.chunk):
        n = min(args.chunk, args.episodes - start)
        state, m = run_chunk(tr, state, start, n)
        tr_ = np.asarray(m["test_reward"])  # (n, seeds, agents)
        tests.append(tr_)
        lengths.append(np.asarray(m["episode_length"]))
        train_returns.append(np.asarray(m["train_reward"]))
        qstart.append(np.asarray(jax.vmap(lambda p: q_total_start(tr, p, obs0))(state.params)))
    test = np.concatenate(tests)  # (E, S, n)
    length = np.concatenate(lengths)
    eps = np.arange(args.episodes)
    rows = ~np.isnan(test[:, 0, 0])
    team = test[rows].sum(-1)  # (T, S)
    test_eps = eps[rows]
    late = test_eps >= args.start
    frac = (np.abs(team[late] - 24.0) < 1e-3).mean(0)
    out = {
        "overrides": args.overrides,
        "algorithm": args.algorithm,
        "seconds": round(time.time() - t0, 1),
        "optimal_fraction_per_seed": [round(float(f), 3) for f in frac],
        "optimal_fraction": round(float(frac.mean()), 3),
        "min_seed": round(float(frac.min()), 3),
        "mean_team_late": round(float(team[late].mean()), 2),
        "q_start_per_chunk": np.round(np.stack(qstart), 1).tolist(),
        "mean_len_per_500": np.round(length.reshape(-1, 500, args.seeds).mean((1, 2)), 1).tolist()
        if args.episodes % 500 == 0
        else None,
    }
    print(json.dumps(out))
    if args.train_returns:
        np.save(args.train_returns, np.concatenate(train_returns))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({**out, "team": team.tolist(), "test_episodes": test_eps.tolist()}, f)


if __name__ == "__main__":
    main()
