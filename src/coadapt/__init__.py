"""coadapt: Collaborative Adaptation for resilient cooperative multi-agent RL, in JAX.

The public API: ``load_config`` (a config from a preset or a file), ``train`` (results in
memory), ``reproduce`` (a run folder, as ``coadapt reproduce``/``train`` write it), ``load_sweep``
and ``sweep`` (a sweep folder), and the grid world (``env``, ``parallel_env``, the Gymnasium
ids).

Imports stay lazy so that ``import coadapt`` does not start JAX (worker processes set their
XLA flags first). Importing it also registers the grid world's Gymnasium ids, so
``gymnasium.make("coadapt:coadapt/GridWorld-Paper-v0")`` works from any library (EPyMARL's
``env_args.key``) without importing gymnasium here (see :data:`GYM_IDS`).
"""

from __future__ import annotations

import importlib
import sys
import warnings
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence
    from importlib.machinery import ModuleSpec
    from types import ModuleType

__version__ = "0.3.0"

__all__ = ["GYM_IDS", "__version__", "register_gym_envs"]

#: Gymnasium ids of the grid world and their constructor kwargs (docs/interop.md).
GYM_IDS: dict[str, dict[str, Any]] = {
    "coadapt/GridWorld-v0": {},
    # The paper's world before the malfunction (section "Environment", Fig. 1a).
    "coadapt/GridWorld-Paper-v0": {"layout": "paper", "max_steps": 25},
    # ... and after it: the green agent (agent_3) can no longer move (section "Results").
    "coadapt/GridWorld-Paper-Immobile-v0": {
        "layout": "paper",
        "max_steps": 25,
        "malfunctions": {"agent_3": "immobile"},
    },
}


def register_gym_envs() -> None:
    """Register :data:`GYM_IDS` with gymnasium (imports it); calling it again does nothing."""
    import gymnasium

    for env_id, kwargs in GYM_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            # A string, so registering imports neither JAX nor the wrappers.
            entry_point="coadapt.env.wrappers:GridWorldGymEnv",
            kwargs=dict(kwargs),
            # The passive checker expects one scalar reward; this env returns one per agent.
            disable_env_checker=True,
        )


class _AfterImport:
    """Runs ``callback`` once, right after the module ``name`` has been imported.

    Gymnasium 1.x has no plugin entry points, and importing it here would cost every
    ``import coadapt`` (the CLI, worker processes) about 0.2 s of numpy and gymnasium. So the
    ids are registered when gymnasium itself is imported, before or after coadapt. (A plain
    class: a meta path finder needs only ``find_spec``, and ``importlib.abc`` costs an import.)
    """

    def __init__(self, name: str, callback: Callable[[], None]) -> None:
        self.name = name
        self.callback = callback

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> ModuleSpec | None:
        if fullname != self.name:
            return None
        spec = None
        for finder in list(sys.meta_path):
            find = getattr(finder, "find_spec", None)
            if finder is self or find is None:
                continue
            spec = find(fullname, path, target)
            if spec is not None:
                break
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return None  # let the import system report it as usual
        loader: Any = spec.loader
        exec_module = loader.exec_module

        def exec_then_call(module: ModuleType) -> None:
            del loader.exec_module  # back to the class's own method
            exec_module(module)
            self.remove()
            try:
                self.callback()
            except Exception as exc:  # never break the user's own ``import gymnasium``
                warnings.warn(f"coadapt could not register its Gymnasium ids: {exc}", stacklevel=2)

        # Shadows the method on this one loader instance only; the loader class is untouched.
        loader.exec_module = exec_then_call
        return spec

    def remove(self) -> None:
        if self in sys.meta_path:
            sys.meta_path.remove(self)


def _register_when_gymnasium_loads() -> None:
    if "gymnasium" in sys.modules:
        register_gym_envs()
    elif not any(isinstance(f, _AfterImport) and f.name == "gymnasium" for f in sys.meta_path):
        # First, so that the path finders do not load gymnasium before the hook sees it.
        sys.meta_path.insert(0, _AfterImport("gymnasium", register_gym_envs))


_register_when_gymnasium_loads()


#: The public API, imported on first use so that ``import coadapt`` starts no JAX: each name's
#: module and attribute (None: the module itself).
_LAZY: dict[str, tuple[str, str | None]] = {
    "train": ("coadapt.experiment.run", "train"),
    "reproduce": ("coadapt.experiment.run", "run_experiment"),
    "sweep": ("coadapt.experiment.sweep.runner", "run_sweep"),
    "load_sweep": ("coadapt.experiment.sweep.spec", "load_sweep"),
    "load_config": ("coadapt.config.load", "load_config"),
    "ExperimentConfig": ("coadapt.config.model", "ExperimentConfig"),
    "env": ("coadapt.env", None),
    "parallel_env": ("coadapt.env.wrappers", "parallel_env"),
}
__all__ += sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'coadapt' has no attribute {name!r}")
    module, attribute = _LAZY[name]
    found = importlib.import_module(module)
    return found if attribute is None else getattr(found, attribute)


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
