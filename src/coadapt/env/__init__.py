"""The multi-robot grid world: a pure JAX core plus standard interfaces around it."""

from coadapt.env.core import (
    EnvParams,
    EnvState,
    Malfunctions,
    agent_ids,
    make_params,
    malfunctions_from,
    observe,
    parse_malfunction,
    reset,
    step,
)
from coadapt.env.layouts import PRESETS, Layout, get_layout, parse_layout

__all__ = [
    "EnvParams",
    "EnvState",
    "Layout",
    "Malfunctions",
    "PRESETS",
    "agent_ids",
    "get_layout",
    "make_params",
    "malfunctions_from",
    "observe",
    "parallel_env",
    "parse_layout",
    "parse_malfunction",
    "reset",
    "step",
]


def parallel_env(*args, **kwargs):  # type: ignore[no-untyped-def]
    """A PettingZoo ``ParallelEnv`` over the core (see :mod:`coadapt.env.wrappers`)."""
    from coadapt.env.wrappers import parallel_env as _parallel_env

    return _parallel_env(*args, **kwargs)
