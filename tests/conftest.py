"""Shared test setup: headless matplotlib, single-threaded deterministic XLA, one compile.

JAX's persistent compilation cache lives in a temporary folder for the session (set before
JAX is imported, and handed to every CLI subprocess), so each trainer is compiled once per
session, whichever process asks first. The session fixtures here (``cli_env``, ``tiny_run``)
are shared by the CLI and the experiment tests.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from coadapt.runtime.jobs import SINGLE_THREAD_XLA

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("XLA_FLAGS", SINGLE_THREAD_XLA)
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One cache folder per session: pytest-xdist's workers inherit the controller's.
_OWNS_CACHE = "COADAPT_TEST_JAX_CACHE" not in os.environ
if _OWNS_CACHE:
    os.environ["COADAPT_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="coadapt-jax-cache-")
_CACHE = Path(os.environ["COADAPT_TEST_JAX_CACHE"])
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Unbounded here: bounded (coadapt's default, tests/experiment/test_jax_cache.py), JAX scans
# every entry under a lock on each write, and the session's one cache gathers every test's
# programs, many more than a user's folder.
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", "-1")
# Solved weighted optima (experiment/optimum.py) in the session's folder, not the user's.
_OPTIMA = _CACHE.with_name(_CACHE.name + "-optima")
os.environ.setdefault("COADAPT_OPTIMA_CACHE", str(_OPTIMA))


def pytest_unconfigure(config: pytest.Config) -> None:
    if _OWNS_CACHE:
        shutil.rmtree(_CACHE, ignore_errors=True)
        shutil.rmtree(_OPTIMA, ignore_errors=True)


# Under pytest-xdist (``make test``'s ``-n 2 --dist loadgroup``), the tests that share one of
# these trained runs go to one worker, so that each run is trained once per session. The Ray
# tests join the sweep's group: one of them compares Ray's sweep with ``local_run``, and all
# of them share one Ray instance.
_TRAINING_FIXTURES = {
    "tiny_run": "tiny_run",
    # tiny_run's command with loggers (tests/experiment/test_tracking.py): a module fixture,
    # so without a group each worker that runs one of its tests trains it again.
    "tracked_run": "tiny_run",
    "fault_run": "fault_run",
    "one_process": "one_process",
    "local_run": "sweep",
    "ray_instance": "sweep",
}


#: The learner tests' session fixture (tests/learn/conftest.py) that ``learn_run`` and every
#: other shared run build on: in-process trainers and runs that several tests read; in one
#: worker, each is compiled and trained once, not once per worker. Not end to end, so they
#: stay in the inner loop.
_SHARED_LEARNER_FIXTURE = "trainer"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        names = getattr(item, "fixturenames", ())
        group = next((g for name, g in _TRAINING_FIXTURES.items() if name in names), None)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
            # A trained run (a CLI subprocess or a sweep) is end to end: not the inner loop.
            item.add_marker(pytest.mark.slow)
        elif _SHARED_LEARNER_FIXTURE in names:
            item.add_marker(pytest.mark.xdist_group("learner"))


@pytest.fixture(scope="session")
def cli_env() -> dict:
    """Environment of a CLI subprocess: CPU, headless, single-threaded XLA, the shared cache."""
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        MPLBACKEND="Agg",
        XLA_FLAGS=SINGLE_THREAD_XLA,
        JAX_COMPILATION_CACHE_DIR=os.environ["JAX_COMPILATION_CACHE_DIR"],
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        PYTHONWARNINGS="ignore",
    )
    return env


@pytest.fixture(scope="session")
def tiny_run(cli_env: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished `coadapt reproduce --preset tiny --workers 2` run folder (one per session)."""
    from tests.helpers import coadapt

    out = tmp_path_factory.mktemp("tiny") / "run"
    result = coadapt("reproduce", "--preset", "tiny", "--out", out, "--workers", "2", env=cli_env)
    assert result.returncode == 0, result.stderr[-4000:]
    assert "Table I" in result.stdout
    return out
