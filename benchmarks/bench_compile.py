"""Compile cost of a run, cold and with the persistent compilation cache warm.

Runs the same small ``coadapt reproduce`` twice, each in a fresh process, with an empty cache
folder first; prints for each the wall time, the number of XLA programs compiled (cache
misses), those loaded from the cache, and the seconds spent compiling or loading.

    python benchmarks/bench_compile.py [--preset quick] [--episodes 300] [--seeds 2]

A run has one chunk program per (algorithm shape, chunk length): the second run should
compile nothing of note.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from coadapt.runtime.jobs import SINGLE_THREAD_XLA


def child(args: list[str]) -> None:
    """One run in this process, with JAX's compile events counted."""
    from jax import monitoring

    totals = {"compile_seconds": 0.0, "compiles": 0, "big_compiles": 0}
    totals.update(cache_hits=0, load_seconds=0.0)
    hit = [False]  # a cache hit is reported just before its (load) duration

    def on_duration(event: str, seconds: float, **_: object) -> None:
        if event != "/jax/core/compile/backend_compile_duration":
            return
        if hit[0]:
            hit[0] = False
            totals["cache_hits"] += 1
            totals["load_seconds"] += seconds
            return
        totals["compile_seconds"] += seconds
        totals["compiles"] += 1
        totals["big_compiles"] += seconds > 0.5

    def on_event(event: str, **_: object) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            hit[0] = True

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    from coadapt.cli import app

    try:
        from coadapt.runtime import jax_cache
    except ImportError:  # a version before the cache (for a before/after comparison)
        pass
    else:
        jax_cache.enable()
    start = time.perf_counter()
    try:
        app(args, standalone_mode=False)
    finally:
        totals["wall_seconds"] = time.perf_counter() - start
        print("RESULT " + json.dumps(totals), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--child", nargs=argparse.REMAINDER)
    opts = ap.parse_args()
    if opts.child is not None:
        child(opts.child)
        return
    with tempfile.TemporaryDirectory(prefix="coadapt-bench-compile-") as tmp:
        env = dict(os.environ, COADAPT_COMPILE_CACHE=os.path.join(tmp, "cache"))
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        env.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
        env.setdefault("JAX_PLATFORMS", "cpu")
        for label in ("cold cache", "warm cache"):
            out = os.path.join(tmp, f"run-{label.split()[0]}")
            run = [
                "reproduce", "--preset", opts.preset, "--episodes", str(opts.episodes),
                "--malfunction-at", str(opts.episodes // 3), "--seeds", str(opts.seeds),
                "--workers", "1", "--out", out,
            ]  # fmt: skip
            proc = subprocess.run(
                [sys.executable, __file__, "--child", *run],
                env=env, capture_output=True, text=True, check=False,
            )  # fmt: skip
            line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
            if proc.returncode != 0 or not line:
                sys.exit(f"{label}: the run failed:\n{proc.stderr[-3000:]}")
            r = json.loads(line[-1][7:])
            print(
                f"{label}: wall {r['wall_seconds']:.1f} s; compiled {r['compiles']} programs in "
                f"{r['compile_seconds']:.1f} s ({r['big_compiles']} took over 0.5 s); loaded "
                f"{r['cache_hits']} from the cache in {r['load_seconds']:.1f} s"
            )


if __name__ == "__main__":
    main()
