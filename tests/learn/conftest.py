"""Session fixtures of the learner tests: trainers and runs built once, shared by modules."""

from __future__ import annotations

import numpy as np
import pytest

from coadapt.experiment.config import make_trainer

from .configs import tiny_config


@pytest.fixture(scope="session")
def ca_vdn_45() -> dict:
    """45 episodes of ca-vdn on ``tiny_config()`` for seeds 0 and 1, in one chunk."""
    tr = make_trainer(tiny_config(), "ca-vdn")
    _, metrics = tr.run_chunk(tr.init_batch([0, 1]), 0, 45)
    return {k: np.asarray(v) for k, v in metrics.items()}
