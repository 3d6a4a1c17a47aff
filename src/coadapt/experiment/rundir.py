"""Output folders on disk: the one guard of ``--out`` (``--resume``, ``--force``) for runs and
sweeps, and the resume point a run's checkpoints give."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from coadapt.config.bridge import state_template
from coadapt.config.model import ExperimentConfig
from coadapt.errors import RunFolderError, UserError, os_error_message
from coadapt.pages.html import check_report_file
from coadapt.runtime.jobs import shard_name, shard_seeds, worker_count
from coadapt.store.checkpoints import (
    START_OVER,
    check_algorithm,
    check_fingerprint,
    check_leaves,
    config_fingerprint,
    existing_shards,
    load_checkpoint,
    read_meta,
)
from coadapt.store.manifest import LOCK, MANIFEST, clear_run, read_manifest
from coadapt.store.provenance import config_differences, read_run_config


def _is_nonempty_dir(path: Path) -> bool:
    # The lock file alone is left by a run refused under its lock: the folder is still empty.
    return path.is_dir() and any(p.name != LOCK for p in path.iterdir())


@dataclass(frozen=True)
class FolderKind:
    """What an ``--out`` folder holds: a ``run`` (``config.toml``) or a ``sweep``
    (``index.json``); ``clear`` removes what it wrote (``--force``), None where there is no
    ``--force``; ``clear(out, dry=True)`` only checks that it may)."""

    what: str
    marker: str
    clear: Callable[[Path, bool], None] | None = None


RUN_FOLDER = FolderKind("run", "config.toml", clear_run)


def guard_out_dir(
    out: Path, kind: FolderKind, *, resume: bool, force: bool = False, dry: bool = False
) -> bool:
    """The one guard of an ``--out`` folder (a run's or a sweep's): never write into a folder
    of something else, never replace a result without ``--force``, and ``--force`` deletes only
    the files a run's manifest lists. Returns True when ``out`` holds a ``kind`` to resume; the
    caller then checks that it is the same one. ``dry``: check only, delete nothing."""
    if resume and force:
        raise RunFolderError(
            f"--resume and --force exclude each other: continue the {kind.what} or replace it"
        )
    try:
        if out.exists() and not out.is_dir():
            raise RunFolderError(f"--out {str(out)!r} is a file; give a folder")
        if not _is_nonempty_dir(out):
            return False
    except OSError as exc:
        raise RunFolderError(f"--out: {os_error_message(exc, str(out))}") from None
    ours = (out / kind.marker).is_file()
    if force and kind.clear is not None:
        kind.clear(out, dry)
        return False
    if not ours:
        # A manifest without its marker: what a --force cut short leaves (the marker goes
        # before the manifest), which a --force finishes.
        finish = (
            f", or --force to finish deleting the run its {MANIFEST} lists (a --force cut short)"
            if kind.clear is not None and read_manifest(out) is not None
            else ""
        )
        raise RunFolderError(
            f"output folder {str(out)!r} is not empty and holds no coadapt {kind.what} (no "
            f"{kind.marker}); choose another --out, or an empty folder{finish}"
        )
    if not resume:
        # --force only where a manifest says which files are the run's own.
        replace = ", --force to replace it" if kind.clear and read_manifest(out) is not None else ""
        raise RunFolderError(
            f"output folder {str(out)!r} is not empty: it holds a {kind.what}; add --resume to "
            f"continue it"
            f"{replace}, or choose another --out"
        )
    return True


def check_out_dir(
    out: Path, config: ExperimentConfig, resume: bool, force: bool, *, dry: bool = False
) -> None:
    """:func:`guard_out_dir` for a run folder; a run being resumed must be of ``config``.
    ``dry``: check only (before the folder is locked), never delete."""
    if not guard_out_dir(out, RUN_FOLDER, resume=resume, force=force, dry=dry):
        return

    # Found before training, not when the outputs are written at its end.
    check_report_file(out / "report.html", "remove or rename it, then rerun with --resume")
    previous = read_run_config(out)
    if config_fingerprint(previous) != config_fingerprint(config):
        changes = config_differences(previous, config)
        shown = "; ".join(changes[:3]) + (
            f"; and {len(changes) - 3} more" if len(changes) > 3 else ""
        )
        raise RunFolderError(
            f"{str(out)!r} holds a run of another config ({shown}); resume with its options, "
            "use a new --out, or --force to start over"
        )


def resume_point(
    out: Path, config: ExperimentConfig, workers: int
) -> tuple[int, dict[tuple[str, tuple[int, ...]], int]]:
    """Validate the checkpoints of a run being resumed; returns (workers, episodes done per
    shard). Keeps the original seed sharding (one checkpoint per shard) whatever ``workers``."""
    root = out / "checkpoints"
    seeds = config.seed_list
    found = {a: existing_shards(root, a) for a in config.algorithms}
    ranges = {r for shards in found.values() for r in shards}
    if ranges:
        # The requested sharding if the checkpoints fit it, else the first one they fit.
        for k in [workers, *range(1, len(seeds) + 1)]:
            layout = {(s[0], s[-1]) for s in shard_seeds(seeds, k)}
            if ranges <= layout:
                workers = k
                break
        else:
            raise UserError(
                f"the checkpoints in {str(root)!r} do not split the seeds {seeds[0]}..{seeds[-1]} "
                "into shards of one run; use --force to start over"
            )

    fingerprint = config_fingerprint(config)
    done: dict[tuple[str, tuple[int, ...]], int] = {}
    for algorithm, shards in found.items():
        for (first, last), path in shards.items():
            meta = read_meta(path)  # refuses a corrupt file clearly
            check_fingerprint(meta, fingerprint, path)
            seeds = list(range(first, last + 1))
            restore = "restore it, or use --force to start over"
            if [int(s) for s in meta["seeds"]] != seeds:
                raise UserError(
                    f"checkpoint {str(path)!r} holds seeds {shard_name(meta['seeds'])}, not the "
                    f"seeds its name says: it was copied or renamed; {restore}"
                )
            check_algorithm(meta, algorithm, path, fix=restore)
            # Then all of it, metrics chunks included, and its shapes: a torn chunk or an
            # altered array is refused before anything starts (a finished shard's outputs are
            # rewritten from it), not by a worker or `evaluate` later.
            _, saved, _ = load_checkpoint(path)
            check_leaves(path, saved, state_template(config, algorithm, seeds)[1], fix=START_OVER)
            done[(algorithm, tuple(meta["seeds"]))] = int(meta["episodes_done"])
    return workers, done


def effective_workers(config: ExperimentConfig, workers: int | None) -> int:
    """The worker processes of a run of ``config`` (``train``'s and ``run_experiment``'s):
    ``workers`` (at least 1), else the config's ``run.workers`` (0: one per core)."""
    return worker_count(
        workers if workers is not None else (config.run.workers or None), len(config.seed_list)
    )
