"""Cost per seed-episode against the number of seeds batched in one process (CPU).

For each seed count, the paper preset's trainer (CA-VDN, single-threaded XLA) runs a warm-up
chunk (the compile) and then ``--seed-episodes / seeds`` timed episodes (at least
``--min-episodes``). Prints milliseconds per seed-episode and the speed-up over one seed.

    python benchmarks/bench_scaling.py [--seeds 1 10 30 100] [--seed-episodes 1000]

A user planning a 100-seed study reads off how the cost grows; on a shared machine the
figures are upper bounds.
"""

from __future__ import annotations

import argparse
import os
import time

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
os.environ.setdefault("JAX_PLATFORMS", "cpu")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 10, 30, 100])
    ap.add_argument("--seed-episodes", type=int, default=1000, help="timed, per seed count")
    ap.add_argument("--min-episodes", type=int, default=10)
    ap.add_argument("--algorithm", default="ca-vdn")
    opts = ap.parse_args()

    import jax

    from coadapt.config.bridge import make_trainer
    from coadapt.config.load import load_config
    from coadapt.learn.chunk import run_chunk
    from coadapt.runtime import jax_cache

    jax_cache.enable()
    print(f"backend: {jax.default_backend()}, {opts.algorithm}, paper preset, single-threaded XLA")
    print("| seeds | episodes timed | ms per seed-episode | seed-episodes/s | vs 1 seed |")
    print("| --- | --- | --- | --- | --- |")
    first = None
    for seeds in opts.seeds:
        episodes = max(opts.min_episodes, opts.seed_episodes // seeds)
        config = load_config(
            preset="paper", overrides=[f"seeds={seeds}", f"run.chunk_episodes={episodes}"]
        )
        trainer = make_trainer(config, opts.algorithm)
        state = trainer.init_batch(config.seed_list)
        state, m = run_chunk(trainer, state, 0, episodes)  # compile + warm-up
        jax.block_until_ready(m)
        start = time.perf_counter()
        state, m = run_chunk(trainer, state, episodes, episodes)
        jax.block_until_ready(m)
        ms = 1000 * (time.perf_counter() - start) / (seeds * episodes)
        first = first or ms
        print(
            f"| {seeds} | {episodes} | {ms:.2f} | {1000 / ms:.0f} | {first / ms:.2f}x |", flush=True
        )


if __name__ == "__main__":
    main()
