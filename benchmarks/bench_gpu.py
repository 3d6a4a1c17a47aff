"""Every seed of both algorithms in one process: episodes/s, the projected paper protocol, and
the peak memory (run through ``benchmarks/gpu.sh``).

Each algorithm trains ``--episodes`` episodes after one warm-up chunk (which pays the
compile); VDN and CA-VDN share one compiled program. The projection is the paper protocol
(2 algorithms x 25,000 episodes, the 10 seeds of each batched in this one process), without
and with the shared prefix (the CA- run forks at the malfunction, episode 5,000, at the
earliest).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

FULL = 25_000
MALFUNCTION = 5_000


def peak_memory_mib() -> tuple[str, float]:
    import jax

    device = jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return f"{device.platform} device", stats["peak_bytes_in_use"] / 2**20
    # CPU: the process's peak resident set (KiB on Linux).
    return "host RSS", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=None, help="timed episodes per algorithm")
    ap.add_argument("--algorithms", nargs="+", default=["vdn", "ca-vdn"])
    opts = ap.parse_args()

    import jax

    from coadapt.config.bridge import make_trainer
    from coadapt.config.load import load_config
    from coadapt.learn.chunk import run_chunk
    from coadapt.runtime import jax_cache

    jax_cache.enable()
    backend = jax.default_backend()
    episodes = opts.episodes or (2_000 if backend != "cpu" else 40)
    chunk = min(episodes, 500)
    config = load_config(
        preset=opts.preset, overrides=[f"seeds={opts.seeds}", f"run.chunk_episodes={chunk}"]
    )
    print(f"backend: {backend} ({jax.devices()[0].device_kind}), preset {opts.preset}, "
          f"{opts.seeds} seeds x {len(opts.algorithms)} algorithms in one process, "
          f"{episodes} timed episodes each after a warm-up chunk of {chunk}")  # fmt: skip
    rates = {}
    for algorithm in opts.algorithms:
        trainer = make_trainer(config, algorithm)
        state = trainer.init_batch(config.seed_list)
        began = time.perf_counter()
        state, metrics = run_chunk(trainer, state, 0, chunk)  # compile (or cache load) + warm-up
        jax.block_until_ready(metrics)
        warm = time.perf_counter() - began
        began = time.perf_counter()
        state, metrics = run_chunk(trainer, state, chunk, episodes)
        jax.block_until_ready(metrics)
        seconds = time.perf_counter() - began
        rates[algorithm] = episodes / seconds
        print(f"  {algorithm:>7}: {rates[algorithm]:8.1f} episodes/s "
              f"({rates[algorithm] * opts.seeds:9.1f} seed-episodes/s); "
              f"first chunk incl. compile {warm:.1f} s")  # fmt: skip
    rate = len(rates) / sum(1 / r for r in rates.values())  # the harmonic mean
    alone = len(rates) * FULL / rate
    shared = (FULL + (len(rates) - 1) * (FULL - MALFUNCTION)) / rate
    where, mib = peak_memory_mib()
    print(f"projected paper protocol ({len(rates)} x {opts.seeds} seeds x {FULL:,} episodes, "
          f"one process): {alone / 60:.2f} min; with the shared prefix {shared / 60:.2f} min")  # fmt: skip
    print(f"peak memory ({where}): {mib:.0f} MiB")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
