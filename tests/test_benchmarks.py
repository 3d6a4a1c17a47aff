"""The GPU script runs here too (a CPU, the tiny preset, few episodes): it prints what it
promises. Speed itself is measured by the benchmarks, never asserted."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_script_runs_on_a_cpu_and_prints_rates_projection_and_memory(cli_env):
    env = dict(cli_env, PYTHON=sys.executable)
    # 50 episodes of 1 seed: the tiny preset's own chunk length and the tiny run's shard
    # shape, so the session compiles that program once for both.
    result = subprocess.run(
        [str(ROOT / "benchmarks" / "gpu.sh"), "--preset", "tiny", "--episodes", "50", "--seeds", "1"],
        env=env, capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    out = result.stdout
    assert "backend: cpu" in out
    for algorithm in ("vdn", "ca-vdn"):
        assert re.search(rf"{algorithm}:\s+[\d.]+ episodes/s", out), out
    projected = re.search(r"one process\): ([\d.]+) min; with the shared prefix ([\d.]+) min", out)
    assert projected and float(projected.group(2)) < float(projected.group(1)), out
    assert re.search(r"peak memory \(host RSS\): [1-9]\d* MiB", out), out


def _benchmark(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_op_profile_names_each_part_of_algorithm_one():
    profile_ops = _benchmark("profile_ops")
    assert profile_ops.scope_of("jit(chunk)/while/body/vmap(acting)/while/body/add") == "acting"
    assert (
        profile_ops.scope_of("jit(chunk)/vmap(update)/while/transpose(jvp(td_loss))/QNetwork/dot")
        == "update/td_loss/backward"
    )
    assert profile_ops.scope_of("jit(chunk)/vmap(update)/while/adam/add") == "update/adam"
    assert profile_ops.scope_of("jit(chunk)/while/body/select_n") == "other"

    # One seed: the tiny run's shard shape, so the session's compile is reused.
    from coadapt.config.load import load_config

    updates = load_config(preset="tiny").learning.updates_per_episode
    result = profile_ops.profile_ops("tiny", "ca-vdn", seeds=1, episodes=3)
    scopes = result["by_scope"]
    for part in ("acting", "update/td_loss/forward", "update/td_loss/backward", "update/adam"):
        assert scopes.get(part, 0.0) > 0.0, scopes
    # The TD loss's ops run at most once per update (XLA hoists some out of the loop), and
    # the trace holds every call of those that run in it.
    calls = [n for *_, op_name, n in result["by_op"] if "td_loss" in op_name]
    assert max(calls) == updates, calls
    assert result["wall_ms"] > 0.0


def test_episode_profile_reads_a_finished_runs_shard_checkpoint(tiny_run, tmp_path):
    """``profile_episode.py --checkpoint``: the trained state, checked as ``--resume`` checks
    it, and refused for a checkpoint of another run's config."""
    import shutil

    import jax
    import pytest

    from coadapt.errors import CoadaptError
    from coadapt.store.checkpoints import load_checkpoint
    from coadapt.store.provenance import read_run_config

    profile_episode = _benchmark("profile_episode")
    path = tiny_run / "checkpoints" / "ca-vdn" / "seeds-1-1.npz"
    trainer, state, done = profile_episode.trained_state(path)
    meta, leaves, _ = load_checkpoint(path)
    assert done == meta["episodes_done"] == read_run_config(tiny_run).episodes
    assert [int(s) for s in meta["seeds"]] == [1] and state.key.shape[0] == 1
    for restored, saved in zip(jax.tree_util.tree_leaves(state), leaves, strict=True):
        np.testing.assert_array_equal(np.asarray(restored), saved)

    other = tmp_path / "other"
    shutil.copytree(tiny_run / "checkpoints", other / "checkpoints")
    text = (tiny_run / "config.toml").read_text()
    assert "lr = 0.001" in text
    (other / "config.toml").write_text(text.replace("lr = 0.001", "lr = 0.002", 1))
    with pytest.raises(CoadaptError, match="shard checkpoint of"):
        profile_episode.trained_state(other / "checkpoints" / "ca-vdn" / path.name)
