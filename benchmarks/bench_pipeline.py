"""The whole pipeline's marginal episodes against the learning-compute floor.

The paper's shape scaled down: VDN and CA-VDN, 10 seeds, 2 worker processes, agent_3
immobile from one fifth of the run, the oracle trigger (so that the shared prefix forks at
the malfunction, where the paper's detection forks it at paper length), chunks of 50.
``coadapt.train`` runs it at two lengths (``--short`` and ``--long`` episodes, after a
warm-up that fills the compile cache), and the difference is the marginal cost of
``long - short`` episodes: compiles, start-up and the last chunk's I/O cancel.

The floor is the same updates on random data (``bench_trainer.time_floor``): ``long - short``
episodes x 10 seeds in each of 2 single-threaded processes side by side (2 algorithms x 10
seeds over 2 workers). ``--floor-network flax`` times it with ``flax.linen.Dense`` layers,
the network before coadapt's own dense layer (the issue's "today's floor"); ``coadapt`` with
today's network.

    python benchmarks/bench_pipeline.py [--short 500] [--long 1500] [--workers 2]

Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

SINGLE = SINGLE_THREAD_XLA


def _floor_worker(seeds: int, episodes: int, network: str) -> None:
    """One floor process: prints its seconds."""
    os.environ["XLA_FLAGS"] = SINGLE
    sys.path.insert(0, str(Path(__file__).parent))
    import flax.linen as nn

    from bench_trainer import time_floor
    from coadapt.config.bridge import make_trainer
    from coadapt.config.load import load_config
    from coadapt.learn import networks

    if network == "flax":
        networks.Dense = nn.Dense  # type: ignore[misc, assignment]
    trainer = make_trainer(load_config(preset="paper"), "vdn")
    print(json.dumps({"seconds": time_floor(trainer, seeds, episodes)}))


def floor(seeds: int, episodes: int, processes: int, network: str) -> float:
    """Wall seconds of ``processes`` floor processes run side by side (the slowest)."""
    command = [sys.executable, __file__, "--floor-worker", str(seeds), str(episodes), network]
    runs = [subprocess.Popen(command, stdout=subprocess.PIPE, text=True) for _ in range(processes)]
    return max(json.loads(run.communicate()[0].splitlines()[-1])["seconds"] for run in runs)


def pipeline(episodes: int, workers: int, folder: Path) -> float:
    """Wall seconds of ``coadapt.train`` on the scaled paper shape (checkpoints on, so that the
    shared prefix forks)."""
    from coadapt.config.load import load_config
    from coadapt.experiment.run import train

    config = load_config(
        preset="paper",
        overrides=[
            f"episodes={episodes}",
            f"malfunctions=[{{agent='agent_3', type='immobile', episode={episodes // 5}}}]",
            "trigger.mode='oracle'",
            "run.chunk_episodes=50",
        ],
    )
    start = time.perf_counter()
    train(config, workers=workers, checkpoint_dir=folder)
    return time.perf_counter() - start


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--floor-worker":
        _floor_worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", type=int, default=500)
    ap.add_argument("--long", type=int, default=1500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--floor-network", choices=["flax", "coadapt"], nargs="+",
                    default=["flax", "coadapt"])  # fmt: skip
    args = ap.parse_args()
    marginal = args.long - args.short
    with tempfile.TemporaryDirectory(prefix="coadapt-bench-") as tmp:
        pipeline(100, args.workers, Path(tmp) / "warm-up")  # the compile cache, filled
        short = pipeline(args.short, args.workers, Path(tmp) / "short")
        long = pipeline(args.long, args.workers, Path(tmp) / "long")
    seeds_per_process = 10 * 2 // args.workers
    print(
        f"pipeline (vdn + ca-vdn, 10 seeds, {args.workers} workers, malfunction at 1/5, "
        f"oracle fork): {args.short} episodes {short:.1f} s, {args.long} episodes {long:.1f} s; "
        f"marginal {marginal} episodes {long - short:.1f} s"
    )
    for network in args.floor_network:
        seconds = floor(seeds_per_process, marginal, args.workers, network)
        print(
            f"floor ({network} dense layers; {args.workers} processes x {seeds_per_process} "
            f"seeds x {marginal} episodes of updates on random data): {seconds:.1f} s; "
            f"pipeline marginal / floor: {(long - short) / seconds:.2f}"
        )


if __name__ == "__main__":
    main()
