"""Output folders on disk: the one guard of ``--out`` (``--resume``, ``--force``) for runs and
sweeps, and the resume point a run's checkpoints give."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from coadapt.errors import CoadaptError
from coadapt.experiment.checkpoints import (
    check_fingerprint,
    config_fingerprint,
    existing_shards,
    load_checkpoint,
)
from coadapt.experiment.config import ExperimentConfig
from coadapt.experiment.outputs import OUTPUT_DIRS, OUTPUT_FILES
from coadapt.experiment.provenance import config_differences, read_run_config
from coadapt.experiment.shards import shard_seeds, worker_count


def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def clear_outputs(out: Path) -> None:
    """--force: remove what a run writes (never anything else in the folder)."""
    for name in OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    for name in OUTPUT_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


@dataclass(frozen=True)
class FolderKind:
    """What an ``--out`` folder holds: a ``run`` (``config.toml``) or a ``sweep``
    (``index.json``); ``clear`` removes what it writes (``--force``), None where there is no
    ``--force``."""

    what: str
    marker: str
    clear: Callable[[Path], None] | None = None


RUN_FOLDER = FolderKind("run", "config.toml", clear_outputs)


def guard_out_dir(out: Path, kind: FolderKind, *, resume: bool, force: bool = False) -> bool:
    """The one guard of an ``--out`` folder (a run's or a sweep's): never write into a folder
    of something else, never replace a result without ``--force``. Returns True when ``out``
    holds a ``kind`` to resume; the caller then checks that it is the same one."""
    if resume and force:
        raise CoadaptError(
            f"--resume and --force exclude each other: continue the {kind.what} or replace it"
        )
    if out.exists() and not out.is_dir():
        raise CoadaptError(f"--out {str(out)!r} is a file; give a folder")
    if not _is_nonempty_dir(out):
        return False
    if force and kind.clear is not None:
        kind.clear(out)
        return False
    replace = ", --force to start over (its results are replaced)" if kind.clear else ""
    if not resume:
        raise CoadaptError(
            f"output folder {str(out)!r} is not empty; add --resume to continue the {kind.what} "
            f"in it{replace}, or choose another --out"
        )
    if not (out / kind.marker).is_file():
        raise CoadaptError(
            f"{str(out)!r} is not empty but holds no coadapt {kind.what} (no {kind.marker}); "
            "choose another --out"
            + (f", or --force to write a {kind.what} into it" if kind.clear else "")
        )
    return True


def check_out_dir(out: Path, config: ExperimentConfig, resume: bool, force: bool) -> None:
    """:func:`guard_out_dir` for a run folder; a run being resumed must be of ``config``."""
    if not guard_out_dir(out, RUN_FOLDER, resume=resume, force=force):
        return
    previous = read_run_config(out)
    if config_fingerprint(previous) != config_fingerprint(config):
        changes = config_differences(previous, config)
        shown = "; ".join(changes[:3]) + (
            f"; and {len(changes) - 3} more" if len(changes) > 3 else ""
        )
        raise CoadaptError(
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
            raise CoadaptError(
                f"the checkpoints in {str(root)!r} do not split the seeds {seeds[0]}..{seeds[-1]} "
                "into shards of one run; use --force to start over"
            )
    fingerprint = config_fingerprint(config)
    done: dict[tuple[str, tuple[int, ...]], int] = {}
    for algorithm, shards in found.items():
        for path in shards.values():
            meta, _, _ = load_checkpoint(path, with_metrics=False)  # refuses a corrupt file clearly
            check_fingerprint(meta, fingerprint, path)
            done[(algorithm, tuple(meta["seeds"]))] = int(meta["episodes_done"])
    return workers, done


def effective_workers(config: ExperimentConfig, workers: int | None) -> int:
    """What :func:`coadapt.experiment.shards.train` would use for ``workers``."""
    if workers is not None and workers < 1:
        raise CoadaptError(f"--workers must be at least 1, got {workers}")
    return worker_count(
        workers if workers is not None else config.run.workers, len(config.seed_list)
    )
