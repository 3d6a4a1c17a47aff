"""Shared fixtures of the sweep tests: a tiny sweep, its local run, and one Ray instance.

Compilation dominates (one XLA compile per program and process, unless JAX's persistent cache
already holds it), so the tiny sweep runs the tiny preset's one program, and the local run is
made once per session and shared by the local, resume and Ray tests.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from tests.helpers import SMALL_RUN

#: 2 algorithms x 2 scenarios x 2 seeds = 4 shards of 2 seeds, 200 episodes in chunks of 50:
#: the tiny preset's network, learning and trigger (the oracle), so that every shard runs
#: ``tiny_run``'s compiled program (the episode count and the schedule are data).
TINY_SWEEP = """
[sweep]
name = "tiny"
description = "the test suite's sweep"

[base]
preset = "tiny"
episodes = 200
malfunction.type = "immobile"
malfunction.episode = 100

[grid]
algorithms = ["vdn", "ca-vdn"]

[[scenarios]]
name = "one-fail"
malfunction.agent = "agent_3"

[[scenarios]]
name = "two-fail"
malfunction.agent = "agent_2"
malfunction.count = 2
malfunction.stagger = 50
"""


@pytest.fixture(scope="session")
def small_config():
    """Factory: the small run's config with extra overrides (``small_config("seeds=3")``)."""
    from coadapt.config.load import load_config

    return lambda *extra: load_config(preset="paper", overrides=SMALL_RUN + list(extra))


@pytest.fixture(scope="session")
def tiny_sweep_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sweep-file") / "tiny.toml"
    path.write_text(TINY_SWEEP)
    return path


@pytest.fixture(scope="session")
def local_run(tiny_sweep_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny sweep, uninterrupted, on the local engine with two worker processes."""
    from coadapt.experiment.sweep import load_sweep, run_sweep
    from coadapt.runtime.engines import LocalEngine

    out = tmp_path_factory.mktemp("local") / "out"
    summary = run_sweep(load_sweep(tiny_sweep_file), out, LocalEngine(workers=2))
    assert summary.shards_failed == []
    return out


@pytest.fixture(scope="session")
def ray_instance():
    """One local Ray instance (2 CPUs) for the whole test run."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        with warnings.catch_warnings():
            # JAX warns about any fork; Ray's daemons are fork+exec'd, which is safe.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
