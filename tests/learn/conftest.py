"""Session fixtures of the learner tests: each trainer is built, and each run trained, once.

Compilation dominates these tests (one XLA compile per trainer, seed-batch size and chunk
length), so the tests share runs through :func:`learn_run` and trainers through
:func:`trainer`: a run asked for twice, by any module, is computed once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from coadapt.config.bridge import make_trainer
from coadapt.learn.chunk import run_chunk

from .configs import tiny_config


@pytest.fixture(scope="session")
def trainer() -> Callable[..., Any]:
    """``trainer(algorithm, *overrides)``: the trainer of ``tiny_config(*overrides)``, one per
    session (its jitted chunks are then compiled once per seed-batch size and length)."""
    built: dict[tuple, Any] = {}

    def get(algorithm: str, *overrides: str) -> Any:
        key = (algorithm, overrides)
        if key not in built:
            built[key] = make_trainer(tiny_config(*overrides), algorithm)
        return built[key]

    return get


@pytest.fixture(scope="session")
def learn_run(trainer: Callable[..., Any]) -> Callable[..., tuple[Any, dict]]:
    """``learn_run(algorithm, seeds, episodes, *overrides)``: ``(final state, metrics)`` of one
    chunk of ``episodes`` episodes for the seed batch, metrics as numpy ``(episodes, seeds,
    ...)``; computed once per session."""
    runs: dict[tuple, tuple[Any, dict]] = {}

    def get(algorithm: str, seeds: tuple[int, ...], episodes: int, *overrides: str) -> Any:
        key = (algorithm, seeds, episodes, overrides)
        if key not in runs:
            tr = trainer(algorithm, *overrides)
            state, metrics = run_chunk(tr, tr.init_batch(list(seeds)), 0, episodes)
            runs[key] = (state, {k: np.asarray(v) for k, v in metrics.items()})
        return runs[key]

    return get


@pytest.fixture(scope="session")
def ca_vdn_45(learn_run: Callable[..., Any]) -> dict:
    """45 episodes of ca-vdn on ``tiny_config()`` for seeds 0 and 1, in one chunk."""
    return learn_run("ca-vdn", (0, 1), 45)[1]
