"""Where one trainer episode spends its time, op by op: XLA's own profile.

Runs ``--episodes`` episodes of the compiled chunk program (all seeds in one process,
single-threaded XLA) under JAX's profiler, and sums the time of every executed XLA op
(fusions, dots, copies; not the loops and branches that contain them) by the part of
Algorithm 1 it belongs to: the trainer's named scopes (``acting``, ``replay_add``,
``update/replay_sample``, ``update/td_loss`` split into its forward and backward passes,
``update/adam``, ``target_sync``, ``greedy_test``; ``other`` is the trigger, the relational
network, the metrics and the chunk loop). Then the most expensive single ops.

    python benchmarks/profile_ops.py [--preset paper] [--algorithm ca-vdn] [--seeds 10]
                                     [--episodes 5] [--top 12]

The profiler records every op it runs (thousands per episode), so keep ``--episodes`` small:
past its buffer it drops events. The episode time it prints is measured without it.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)

import jax  # noqa: E402

from coadapt.config.bridge import make_trainer  # noqa: E402
from coadapt.config.load import load_config  # noqa: E402
from coadapt.learn.chunk import chunk_hlo, run_chunk  # noqa: E402

#: The trainer's named scopes (``coadapt.learn.trainer``), innermost first.
SCOPES = (
    "update/replay_sample",
    "update/td_loss",
    "update/adam",
    "acting",
    "replay_add",
    "update",
    "target_sync",
    "greedy_test",
)
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = \S+ ([\w\-]+)\(.*?op_name=\"([^\"]*)\"")
_CONTROL = {"while", "conditional", "call"}


def _bare(component: str) -> str:
    """``vmap(update)`` -> ``update``: a name-stack entry without JAX's transformations."""
    while (match := re.fullmatch(r"[\w.]+\((.*)\)", component)) is not None:
        component = match.group(1)
    return component


def scope_of(op_name: str) -> str:
    """The trainer scope an op's metadata names (``update/td_loss/backward`` for the TD
    loss's gradient: JAX names it ``transpose(jvp(...))``)."""
    parts = [_bare(p) for p in op_name.split("/")]
    found = "other"
    for scope in SCOPES:
        rest = iter(parts)  # the scope's names in order, with JAX's own names between them
        if all(name in rest for name in scope.split("/")):
            found = scope
            break
    if found == "update/td_loss":
        found += "/backward" if "transpose(" in op_name else "/forward"
    return found


def leaf_ops(hlo: str) -> dict[str, tuple[str, str]]:
    """Instruction name -> (opcode, op_name) of every op that runs as one thunk."""
    ops = {}
    for line in hlo.splitlines():
        match = _INSTRUCTION.match(line)
        if match and match.group(2) not in _CONTROL:
            ops[match.group(1)] = (match.group(2), match.group(3))
    return ops


def traced_durations(run) -> tuple[dict[str, float], dict[str, int], float]:
    """Microseconds and calls per traced event name, and the wall seconds, of ``run()``."""
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        start = time.perf_counter()
        jax.block_until_ready(run())
        wall = time.perf_counter() - start
        jax.profiler.stop_trace()
        (path,) = glob.glob(os.path.join(folder, "**", "perfetto_trace.json.gz"), recursive=True)
        with gzip.open(path) as handle:
            trace = json.load(handle)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    total: dict[str, float] = collections.Counter()
    calls: dict[str, int] = collections.Counter()
    for event in events:
        if event.get("ph") == "X":
            total[event["name"]] += float(event.get("dur", 0.0))
            calls[event["name"]] += 1
    return total, calls, wall


def profile_ops(preset: str, algorithm: str, seeds: int, episodes: int) -> dict:
    """Per-episode milliseconds by scope and by op, for ``episodes`` episodes after a warm-up
    of as many (so the replay memory holds data and the greedy test has run)."""
    config = load_config(preset=preset)
    trainer = make_trainer(config, algorithm)
    state = trainer.init_batch(list(range(seeds)))
    ops = leaf_ops(chunk_hlo(trainer, state))
    state, _ = run_chunk(trainer, state, 0, episodes)
    holder = {"state": state, "start": episodes}

    def run():  # the next ``episodes`` episodes of the same training
        holder["state"], metrics = run_chunk(trainer, holder["state"], holder["start"], episodes)
        holder["start"] += episodes
        return metrics

    start = time.perf_counter()
    jax.block_until_ready(run())
    wall = time.perf_counter() - start
    traced_durations(run)  # the profiler's own first start is slow: not measured
    total, calls, _ = traced_durations(run)
    by_scope: dict[str, float] = collections.Counter()
    by_op = []
    for name, (opcode, op_name) in ops.items():
        if name in total:
            ms = total[name] / 1e3 / episodes
            by_scope[scope_of(op_name)] += ms
            by_op.append((ms, name, opcode, op_name, calls[name] / episodes))
    by_op.sort(reverse=True)
    return {"wall_ms": wall * 1e3 / episodes, "by_scope": dict(by_scope), "by_op": by_op}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--algorithm", default="ca-vdn")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--top", type=int, default=12)
    args = ap.parse_args()
    result = profile_ops(args.preset, args.algorithm, args.seeds, args.episodes)
    ops_ms = sum(result["by_scope"].values())
    print(
        f"{args.algorithm}, {args.preset} preset, {args.seeds} seeds, single-threaded XLA: "
        f"{result['wall_ms']:.2f} ms per episode, {ops_ms:.2f} ms of it in XLA ops"
    )
    print("by part of Algorithm 1 (ms per episode):")
    for scope, ms in sorted(result["by_scope"].items(), key=lambda item: -item[1]):
        print(f"  {scope:28s} {ms:8.3f} ms  ({ms / ops_ms:6.1%})")
    print(f"the {args.top} most expensive ops (ms per episode, calls per episode):")
    for ms, name, _opcode, op_name, per_episode in result["by_op"][: args.top]:
        where = "/".join(op_name.split("/")[-3:])
        print(f"  {ms:8.3f} ms  x{per_episode:5.1f}  {name:26s} {scope_of(op_name):24s} {where}")


if __name__ == "__main__":
    main()
