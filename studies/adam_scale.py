"""Adam's per-parameter gradient scale against its eps: how much eps damps each update.

    python studies/adam_scale.py --algorithm qmix --episodes 2500
    python studies/adam_scale.py --algorithm vdn --episodes 2500

Trains the paper preset (no malfunction, trigger off, 4 seeds) and prints, every 500 episodes,
for each parameter of the agents' networks and the mixer, the median and 99th percentile over
its entries and seeds of sqrt(nu), Adam's running root-mean-square gradient. Adam's update is
``lr * mu / (sqrt(nu) + eps)``: where sqrt(nu) is far below ``learning.adam_eps`` (3.0 in the
presets) the update is about ``lr / eps`` times the gradient (SGD-like, small); where it is
comparable, eps damps little. Also the share of greedy tests at the exact optimum (team 24).
"""

from __future__ import annotations

import argparse
import json
import os

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from stability import before_phase_config  # noqa: E402  (this folder's, as a script)

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.learn.chunk import run_chunk  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algorithm", default="qmix")
    ap.add_argument("--episodes", type=int, default=2500)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    cfg = before_phase_config("paper", args.episodes, args.seeds, args.overrides)
    tr = make_trainer(cfg, args.algorithm)
    state = tr.init_batch(cfg.seed_list)
    for start in range(0, args.episodes, 500):
        state, metrics = run_chunk(tr, state, start, min(500, args.episodes - start))
        adam = next(
            s
            for s in jax.tree_util.tree_leaves(state.opt_state, is_leaf=lambda x: hasattr(x, "nu"))
            if hasattr(s, "nu")
        )
        row: dict[str, object] = {"episode": start + 500}
        for path, leaf in jax.tree_util.tree_leaves_with_path(adam.nu):
            rms = np.sqrt(np.asarray(leaf))
            row[jax.tree_util.keystr(path)] = [
                round(float(np.median(rms)), 4),
                round(float(np.percentile(rms, 99)), 4),
            ]
        team = np.asarray(metrics["test_reward"]).sum(-1)
        tested = ~np.isnan(team[:, 0])
        row["optimal_share"] = round(float((np.abs(team[tested] - 24.0) < 1e-3).mean()), 3)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
