"""After the malfunction, seed by seed: why a run ends where it does (docs/stability.md).

    python studies/after_malfunction.py runs/paper

For every (algorithm, seed) of a finished run folder: Table I's after-phase team score, the
trigger's firings (episode, named agents, kind), the agents the relational network supports at
the end, the median gradient RMS per weight in Adam's moments at the end, and the greedy team
return every 1,000 episodes after the malfunction.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.config.load import load_config  # noqa: E402
from coadapt.store.checkpoints import existing_shards, load_checkpoint  # noqa: E402


def end_state(config, algorithm: str) -> dict[int, dict]:
    """Per seed: supported agents and the median gradient RMS at the end of training."""
    out = {}
    for (first, last), path in existing_shards(Path(RUN) / "checkpoints", algorithm).items():
        seeds = list(range(first, last + 1))
        _, leaves, _ = load_checkpoint(path)
        template = make_trainer(config, algorithm).init_batch(seeds)
        state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
        adam = next(
            x
            for x in jax.tree_util.tree_leaves(state.opt_state, is_leaf=lambda x: hasattr(x, "nu"))
            if hasattr(x, "nu")
        )
        count = float(np.asarray(adam.count).reshape(-1)[0])
        nu = np.concatenate(
            [np.asarray(x).reshape(len(seeds), -1) for x in jax.tree_util.tree_leaves(adam.nu)],
            axis=1,
        )
        rms = np.median(np.sqrt(nu / (1 - 0.999**count)), axis=1)
        for i, seed in enumerate(seeds):
            weights = np.asarray(state.weights)[i]
            out[int(seed)] = {
                "supported": [int(k) for k in np.flatnonzero(weights.sum(0) > 1.0 + 1e-6)],
                "grad_rms": round(float(rms[i]), 3),
            }
    return out


RUN = sys.argv[1] if len(sys.argv) > 1 else "runs/paper"

if __name__ == "__main__":
    config = load_config(Path(RUN) / "config.toml")
    analysis = json.loads((Path(RUN) / "analysis.json").read_text())
    split = analysis["malfunction_episode"]
    scores = pd.DataFrame(analysis["scores"]["rows"], columns=analysis["scores"]["columns"])
    after = scores[(scores.agent == "team") & (scores.phase == "after")]
    detections = pd.DataFrame(
        analysis["detections"]["rows"], columns=analysis["detections"]["columns"]
    )
    metrics = pd.read_parquet(
        Path(RUN) / "metrics.parquet", columns=["algorithm", "seed", "episode", "test_reward"]
    )
    tests = (
        metrics[metrics.test_reward.notna()]
        .groupby(["algorithm", "seed", "episode"])
        .test_reward.sum()
        .unstack("episode")
    )
    marks = [e for e in tests.columns if e >= split and (e - split) % 1000 == 0]
    for algorithm in config.algorithms:
        ends = end_state(config, algorithm)
        for seed in config.seed_list:
            fired = detections[(detections.algorithm == algorithm) & (detections.seed == seed)]
            firings = "; ".join(
                f"{r.episode} {'+'.join(r.agents)} {r.kind}" for r in fired.itertuples()
            )
            team = after[(after.algorithm == algorithm) & (after.seed == seed)].value.iloc[0]
            series = " ".join(f"{v:.0f}" for v in tests.loc[(algorithm, seed), marks])
            print(
                f"{algorithm:7s} seed {seed}: after {team:6.1f} | supported {ends[seed]['supported']}"
                f" | grad RMS {ends[seed]['grad_rms']} | firings: {firings or 'none'} | every"
                f" 1,000 episodes from {split}: {series}"
            )
