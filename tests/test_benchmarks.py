"""The GPU script runs here too (a CPU, the tiny preset, few episodes): it prints what it
promises. Speed itself is measured by the benchmarks, never asserted."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_script_runs_on_a_cpu_and_prints_rates_projection_and_memory(cli_env):
    env = dict(cli_env, PYTHON=sys.executable)
    # 50 episodes: the tiny preset's own chunk length, so the session's compile is reused.
    result = subprocess.run(
        [str(ROOT / "benchmarks" / "gpu.sh"), "--preset", "tiny", "--episodes", "50", "--seeds", "2"],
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
