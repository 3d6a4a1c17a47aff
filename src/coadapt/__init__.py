"""coadapt: Collaborative Adaptation for resilient cooperative multi-agent RL, in JAX.

Imports stay lazy so that ``import coadapt`` does not start JAX (worker processes set their
XLA flags first).
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["__version__", "train"]


def train(config: Any, **kwargs: Any) -> Any:
    """Run Algorithm 1 for every seed of ``config``; see :func:`coadapt.experiment.runner.train`."""
    from coadapt.experiment.runner import train as _train

    return _train(config, **kwargs)
