"""Trainer speed against the learning-compute floor, measured side by side in one run.

The floor is the same number of gradient updates (n agents x batch b through the agent MLPs,
with Adam, the same TD loss) on random data: no environment, acting, replay writes, tests or
trigger. Prints the ratio trainer / floor, episodes per second for several seed counts, and the
projected wall time of the paper's protocol (2 algorithms x 10 seeds x 25,000 episodes).

    python benchmarks/bench_trainer.py [--episodes 200] [--seeds 1 10 20] [--workers 2]

Run it on an otherwise idle machine; each configuration is timed after a warm-up chunk.
"""

from __future__ import annotations

import argparse
import os
import time

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.config.load import load_config  # noqa: E402
from coadapt.learn.chunk import run_chunk  # noqa: E402
from coadapt.learn.trainer import Trainer  # noqa: E402


def time_trainer(trainer: Trainer, seeds: int, episodes: int) -> float:
    state = trainer.init_batch(list(range(seeds)))
    state, m = run_chunk(trainer, state, 0, episodes)  # compile + warm-up
    jax.block_until_ready(m)
    start = time.perf_counter()
    state, m = run_chunk(trainer, state, episodes, episodes)
    jax.block_until_ready(m)
    return time.perf_counter() - start


def time_floor(trainer: Trainer, seeds: int, episodes: int) -> float:
    """The same ``episodes * m`` Adam updates per seed on random batches."""
    s = trainer.spec

    def updates(params, opt_state, key):
        def one(carry, k):
            params, opt_state = carry
            k1, k2, k3, k4 = jax.random.split(k, 4)
            batch = {
                "obs": jax.random.uniform(k1, (s.learning.batch_size, s.obs_dim)),
                "next_obs": jax.random.uniform(k2, (s.learning.batch_size, s.obs_dim)),
                "actions": jax.random.randint(k3, (s.learning.batch_size, s.n_agents), 0, 5),
                "rewards": jax.random.normal(k4, (s.learning.batch_size, s.n_agents)),
                "terminated": jnp.zeros((s.learning.batch_size,), bool),
            }
            grads = jax.grad(trainer.td_loss)(params, params, batch, trainer.base_weights)
            upd, opt_state = trainer.optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, upd), opt_state), None

        (params, opt_state), _ = jax.lax.scan(
            one,
            (params, opt_state),
            jax.random.split(key, episodes * s.learning.updates_per_episode),
        )
        return params, opt_state

    run = jax.jit(jax.vmap(updates))
    state = trainer.init_batch(list(range(seeds)))
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    jax.block_until_ready(run(state.params, state.opt_state, keys))
    start = time.perf_counter()
    jax.block_until_ready(run(state.params, state.opt_state, keys))
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 10, 20])
    ap.add_argument("--algorithm", default="ca-vdn")
    ap.add_argument(
        "--cores",
        type=int,
        default=os.cpu_count() or 1,
        help="processes the projection assumes (one single-threaded shard per core)",
    )
    args = ap.parse_args()
    config = load_config(preset="paper")
    trainer = make_trainer(config, args.algorithm)
    print(f"backend: {jax.default_backend()}, devices: {jax.devices()}")
    print(f"algorithm: {args.algorithm}, {args.episodes} episodes per timing, single-threaded XLA")
    ratio_seeds = 10 if 10 in args.seeds else args.seeds[0]
    rates = {}
    for seeds in args.seeds:
        t = time_trainer(trainer, seeds, args.episodes)
        rates[seeds] = seeds * args.episodes / t
        print(
            f"  trainer, {seeds:3d} seeds: {args.episodes / t:8.1f} episodes/s "
            f"({rates[seeds]:8.1f} seed-episodes/s)"
        )
    floor = time_floor(trainer, ratio_seeds, args.episodes)
    full = time_trainer(trainer, ratio_seeds, args.episodes)
    print(
        f"floor ({ratio_seeds} seeds, same updates on random data): {floor:.3f} s; "
        f"trainer: {full:.3f} s"
    )
    print(f"ratio trainer / floor: {full / floor:.3f}  (target <= 1.25)")
    per_core = 5 if 5 in rates else ratio_seeds
    rate = rates.get(per_core, rates[ratio_seeds])
    total = 2 * 10 * 25_000
    proj = total / (rate * args.cores)
    print(
        f"projected paper protocol (2 algorithms x 10 seeds x 25,000 episodes) on "
        f"{args.cores} single-threaded process(es): {proj / 60:.1f} min"
    )


if __name__ == "__main__":
    main()
