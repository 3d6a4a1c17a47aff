"""The suite compiles at XLA's lowest optimisation level (tests/conftest.py), which changes the
bits of every result. The properties that an optimising compiler could break are checked here
again at the level users run: a seed's bits do not depend on the chunks nor on the seeds
batched with it (XLA's fusions round a reduce by the batch around it)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
AT_FULL_OPTIMISATION = [
    "tests/learn/test_trainer.py::test_same_seed_is_identical_with_or_without_chunking_or_batching",
    "tests/learn/test_trainer.py::test_a_seed_trains_to_the_same_bits_in_a_batch_of_two_or_eight_seeds",
]


@pytest.mark.slow
def test_bit_identity_holds_at_the_optimisation_level_users_run() -> None:
    env = dict(os.environ, JAX_DISABLE_MOST_OPTIMIZATIONS="0")
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *AT_FULL_OPTIMISATION],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-4000:]
    # -q on top of the project's own -q: one line of progress, a dot per passed test.
    assert done.stdout.split()[0] == "." * len(AT_FULL_OPTIMISATION), done.stdout
