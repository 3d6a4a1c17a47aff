"""The files of a shard, and the one check that a file belongs to a config.

Three formats, all ``.npz`` with a JSON ``meta`` entry (written by :mod:`coadapt.io`):

* the shard checkpoint ``checkpoints/<algorithm>/seeds-<a>-<b>.npz``: the full training state
  (``state/<i>``), rewritten after every chunk, and the metrics so far: those of the episodes
  ``[0, s)`` inline (``metrics/<name>``: a fork, experiment/prefix.py, or a resumed shard's
  first save), then one appended file per chunk, ``seeds-<a>-<b>.metrics-<s>.npz`` for the
  episodes ``[s, e)``, chained up to ``meta["episodes_done"]`` (a chunk file is written before
  the checkpoint that counts it, so a kill never leaves a gap; later ones are ignored);
* its parameter snapshot ``seeds-<a>-<b>.params-ep<M>.npz`` at a malfunction episode ``M``
  (``params/<i>``): the policy "before" for ``evaluate`` and ``render``;
* a sweep's landed shard result ``<cell>/shards/<algorithm>-seeds-<a>-<b>.npz`` (metrics only).

Every ``meta`` holds the config's :func:`config_fingerprint`; :func:`check_fingerprint` is the
one place that compares it.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from coadapt.config.model import ExperimentConfig
from coadapt.errors import UserError
from coadapt.io import write_npz_with_meta

_SHARD_FILE = re.compile(r"^seeds-(\d+)-(\d+)\.npz$")
#: What to do about a checkpoint of another config, by default.
START_OVER = "use a new --out folder or --force to start over"


def config_fingerprint(config: ExperimentConfig) -> str:
    """A hash of everything that changes a result (the ``run`` section and name do not)."""
    data = config.model_dump(mode="json")
    data.pop("run", None)
    data.pop("name", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def check_fingerprint(
    meta: Mapping[str, Any],
    config: ExperimentConfig | str,
    path: Path,
    *,
    seeds: Sequence[int] | None = None,
    also: Mapping[str, Any] | None = None,
    what: str = "checkpoint",
    fix: str = START_OVER,
) -> None:
    """Refuse ``path`` unless its ``meta`` was written for ``config`` (and ``seeds``, and the
    values of ``also``, e.g. a sweep shard's cell and algorithm)."""
    expected = config if isinstance(config, str) else config_fingerprint(config)
    if (
        meta.get("fingerprint") != expected
        or (seeds is not None and [int(s) for s in meta.get("seeds", [])] != list(seeds))
        or any(meta.get(k) != v for k, v in (also or {}).items())
    ):
        raise UserError(f"{what} {str(path)!r} belongs to another config or seed set; {fix}")


def shard_checkpoint_path(root: Path, algorithm: str, seeds: Sequence[int]) -> Path:
    return root / algorithm / f"seeds-{seeds[0]}-{seeds[-1]}.npz"


def snapshot_path(checkpoint: Path, episode: int) -> Path:
    """Where the online parameters of a shard are kept at a malfunction episode."""
    return checkpoint.with_name(f"{checkpoint.stem}.params-ep{episode}.npz")


def existing_shards(checkpoints: Path, algorithm: str) -> dict[tuple[int, ...], Path]:
    """The shard checkpoint files of ``algorithm`` (``seeds-<a>-<b>.npz``), by seed range."""
    folder = checkpoints / algorithm
    out: dict[tuple[int, ...], Path] = {}
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            match = _SHARD_FILE.match(path.name)
            if match:
                out[(int(match.group(1)), int(match.group(2)))] = path
    return out


def _unreadable(path: Path, exc: BaseException, what: str, fix: str) -> UserError:
    if isinstance(exc, PermissionError):  # a sound file: never advise deleting it
        return UserError(
            f"{what} {str(path)!r} cannot be read (permission denied); fix its permissions"
        )
    return UserError(f"{what} {str(path)!r} is corrupt or unreadable ({type(exc).__name__}); {fix}")


def save_checkpoint(
    path: Path,
    meta: Mapping[str, Any],
    state_leaves: Sequence[np.ndarray],
    metrics: Mapping[str, np.ndarray],
    *,
    exclusive: bool = False,
) -> None:
    """The state and (``metrics``) the inline metrics of the episodes ``[0, s)``."""
    arrays = {f"state/{i}": leaf for i, leaf in enumerate(state_leaves)}
    arrays.update({f"metrics/{k}": v for k, v in metrics.items()})
    write_npz_with_meta(path, meta, arrays, exclusive=exclusive)


def metrics_chunk_path(checkpoint: Path, start: int) -> Path:
    """The appended metrics of the chunk that starts at episode ``start``."""
    return checkpoint.with_name(f"{checkpoint.stem}.metrics-{start}.npz")


_METRICS_CHUNK = re.compile(r"^(?P<stem>.+)\.metrics-\d+\.npz$")


def metrics_chunk_owner(path: Path) -> Path | None:
    """The checkpoint whose appended metrics ``path`` is (see :func:`metrics_chunk_path`),
    or None when ``path`` is no such file."""
    match = _METRICS_CHUNK.match(path.name)
    return None if match is None else path.with_name(f"{match['stem']}.npz")


def append_metrics(
    checkpoint: Path, start: int, end: int, metrics: Mapping[str, np.ndarray]
) -> None:
    """One chunk's metrics beside ``checkpoint`` (before the checkpoint that counts them)."""
    arrays = {f"metrics/{k}": np.asarray(v) for k, v in metrics.items()}
    write_npz_with_meta(metrics_chunk_path(checkpoint, start), {"start": start, "end": end}, arrays)


def remove_checkpoint(checkpoint: Path) -> None:
    """The checkpoint and its metrics chunks (its parameter snapshots stay)."""
    for path in checkpoint.parent.glob(f"{checkpoint.stem}.metrics-*.npz"):
        path.unlink(missing_ok=True)
    checkpoint.unlink(missing_ok=True)


def read_meta(path: Path) -> dict[str, Any]:
    """The ``meta`` of any of these files alone (nothing else is read)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return dict(json.loads(str(data["meta"])))
    except Exception as exc:
        raise _unreadable(path, exc, "checkpoint", "delete it or rerun with --force") from None


def load_checkpoint(
    path: Path, *, with_metrics: bool = True
) -> tuple[dict[str, Any], list[np.ndarray], dict[str, np.ndarray]]:
    """Read a shard checkpoint and (``with_metrics``) its metrics up to ``episodes_done``; a
    truncated or foreign file, or a missing chunk, is refused clearly."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            leaves = [data[f"state/{i}"] for i in range(int(meta["n_leaves"]))]
            parts = [{k[8:]: data[k] for k in data.files if k.startswith("metrics/")}]
        done = int(meta["episodes_done"]) if with_metrics else 0
        start = len(next(iter(parts[0].values()))) if parts[0] else 0
    except Exception as exc:
        raise _unreadable(path, exc, "checkpoint", "delete it or rerun with --force") from None
    while start < done:
        chunk = metrics_chunk_path(path, start)
        try:
            with np.load(chunk, allow_pickle=False) as data:
                end = int(json.loads(str(data["meta"]))["end"])
                if not start < end <= done:
                    raise ValueError(f"metrics chunk {start}-{end} does not fit {done}")
                parts.append({k[8:]: data[k] for k in data.files if k.startswith("metrics/")})
        except Exception as exc:
            # The checkpoint itself is sound: name the chunk, and do not advise deleting it.
            raise _unreadable(
                chunk,
                exc,
                f"metrics chunk of {path.name}",
                "the run's metrics so far are incomplete: train again with --force, or into "
                "another --out",
            ) from None
        start = end
    parts = [p for p in parts if p]
    try:
        metrics = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    except Exception as exc:
        raise _unreadable(path, exc, "checkpoint", "delete it or rerun with --force") from None
    return meta, leaves, metrics


def check_algorithm(meta: Mapping[str, Any], algorithm: str, path: Path, *, fix: str) -> None:
    """Refuse ``path`` unless it holds ``algorithm``: a base algorithm and its CA- variant share
    one config (so one fingerprint), and a checkpoint copied across their folders passes that."""
    if meta.get("algorithm") != algorithm:
        raise UserError(
            f"checkpoint {str(path)!r} holds {meta.get('algorithm')}, not {algorithm}: it was "
            f"copied or renamed; {fix}"
        )


def check_leaves(path: Path, saved: Sequence[np.ndarray], template: Any, *, fix: str) -> None:
    """Refuse ``path`` unless its leaves have ``template``'s count and shapes."""
    leaves = jax.tree_util.tree_leaves(template)
    if len(saved) != len(leaves) or any(
        a.shape != b.shape for a, b in zip(saved, leaves, strict=True)
    ):
        raise UserError(f"checkpoint {str(path)!r} does not match this trainer; {fix}")


def restore_state(
    path: Path,
    template: Any,
    config: ExperimentConfig | str,
    *,
    seeds: Sequence[int] | None = None,
    fix: str = START_OVER,
) -> tuple[dict[str, Any], Any, dict[str, np.ndarray]]:
    """``(meta, state, metrics)`` of a shard checkpoint, refused unless it was written for
    ``config`` (and ``seeds``) and its leaves have ``template``'s shapes (a trainer's state
    or its ``jax.eval_shape``)."""
    meta, saved, metrics = load_checkpoint(path)
    check_fingerprint(meta, config, path, seeds=seeds, fix=fix)
    check_leaves(path, saved, template, fix=fix)
    treedef = jax.tree_util.tree_structure(template)
    return (
        meta,
        jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in saved]),
        metrics,
    )


def save_params_snapshot(
    path: Path, meta: Mapping[str, Any], params: Sequence[np.ndarray], *, exclusive: bool = False
) -> None:
    arrays = {f"params/{i}": p for i, p in enumerate(params)}
    write_npz_with_meta(path, meta, arrays, exclusive=exclusive)


def load_params_snapshot(path: Path) -> tuple[dict[str, Any], list[np.ndarray]]:
    """``(meta, leaves)`` of :func:`snapshot_path`; unflatten with ``TrainState.params``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            n = sum(1 for k in data.files if k.startswith("params/"))
            return meta, [data[f"params/{i}"] for i in range(n)]
    except Exception as exc:
        raise _unreadable(path, exc, "checkpoint", "delete it or rerun with --force") from None


def is_params_snapshot(path: Path) -> bool:
    """Whether ``path`` is a parameter snapshot (else a shard checkpoint)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return "params/0" in data.files
    except Exception as exc:
        # Read for evaluate and render: a file given by hand may be anything.
        raise _unreadable(
            path, exc, "checkpoint", "give a checkpoint this run wrote, or train the run again"
        ) from None


def save_shard_result(
    path: Path, meta: Mapping[str, Any], metrics: Mapping[str, np.ndarray]
) -> None:
    """One shard's metrics and provenance, written atomically (temp file, then rename)."""
    write_npz_with_meta(path, meta, {f"metrics/{k}": np.asarray(v) for k, v in metrics.items()})


def load_shard_result(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            metrics = {k[8:]: data[k] for k in data.files if k.startswith("metrics/")}
    except Exception as exc:
        raise UserError(
            f"shard result {str(path)!r} is unreadable ({type(exc).__name__}); delete it and "
            "rerun with --resume to recompute that shard"
        ) from None
    return meta, metrics
