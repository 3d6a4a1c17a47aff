"""Files: atomic writers (bytes, text, npz, parquet, GIF) with the mode a plain ``open`` gives.

Every writer goes through :func:`atomic_write_bytes`: a temp file in the target's folder, then
``os.replace``. A reader never sees a half-written file, a failure leaves the old file (or
none) and no temp file behind, and the new file gets ``0666 & ~umask`` like ``open(..., "w")``.
Kept by hand: ``atomicwrites``, the library for it, is archived, and ``tempfile`` alone gives a
0600 file.
"""

from __future__ import annotations

import errno
import io
import json
import os
import re
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from coadapt.errors import UserError

if TYPE_CHECKING:
    import pandas as pd


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _current_umask()

#: :func:`atomic_write`'s temp files: ``.<target's name>.<mkstemp's 8 characters>.tmp``.
TEMP_FILE = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.tmp$")
#: The lock file of a run or sweep folder (``store.manifest.RunLock`` holds it).
LOCK_FILE = ".coadapt.lock"


def folder_holder(folder: str | os.PathLike[str]) -> int | None:
    """The PID in ``folder``'s lock file where that process still runs (the run or sweep
    training into the folder, most likely; a reused PID reads the same), else None. For the
    wording of a refusal: it only reads, and never takes the lock, which would refuse a run
    starting at that moment."""
    try:
        pid = int((Path(folder) / LOCK_FILE).read_text().strip())
    except (OSError, UnicodeError, ValueError):
        return None
    if pid <= 0 or pid == os.getpid():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return pid  # running, as another user
    except OSError:
        return None
    return pid


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any], *, exclusive: bool = False
) -> Path:
    """Call ``write(handle)`` on a temp file beside ``path``, then move it into place.

    ``exclusive``: only if ``path`` does not exist yet (``FileExistsError`` otherwise, and
    nothing is written): the file is linked into place, which fails on an existing name."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.is_dir() and not target.is_symlink():  # named now, not as the temp file later
        raise IsADirectoryError(errno.EISDIR, "Is a directory", str(target))
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:  # name the file the caller asked for, not the temp file
        raise type(exc)(exc.errno, exc.strerror, str(target)) from None
    try:
        # mkstemp creates the file 0600; give it the mode a plain open() would have.
        os.chmod(tmp_name, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        if exclusive:
            os.link(tmp_name, target)
            os.unlink(tmp_name)
        else:
            os.replace(tmp_name, target)
    except BaseException as exc:
        # Never leave the temp file behind, whatever went wrong.
        Path(tmp_name).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno is not None and exc.filename in (None, tmp_name):
            # A write, flush or fsync names no file (a full disk, a file-size limit), and a
            # failed rename names the temp file: name the file the caller asked for.
            raise type(exc)(exc.errno, exc.strerror, str(target)) from None
        raise
    return target


def remove_temp_files(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete the temp files under ``folder`` (recursively) that a writer stopped mid-write
    left there: SIGTERM or SIGKILL give it no time to clean up. Only for a folder the caller
    holds (a run's, under its lock), where no write is in flight. Returns what it deleted."""
    removed = []
    for root, _, files in os.walk(folder):
        for name in files:
            if TEMP_FILE.match(name):
                path = Path(root) / name
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see the module doc)."""
    return atomic_write(path, lambda handle: handle.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_npz(
    path: str | os.PathLike[str], arrays: Mapping[str, np.ndarray], *, exclusive: bool = False
) -> Path:
    """An uncompressed ``.npz`` of ``arrays``, atomically (``exclusive``: see atomic_write)."""
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
    data = buffer.getvalue()
    return atomic_write(path, lambda handle: handle.write(data), exclusive=exclusive)


def write_npz_with_meta(
    path: str | os.PathLike[str],
    meta: Mapping[str, Any],
    arrays: Mapping[str, np.ndarray],
    *,
    exclusive: bool = False,
) -> Path:
    """``arrays`` plus ``meta`` as a JSON string under the key ``meta``, atomically."""
    arrays = {"meta": np.array(json.dumps(dict(meta), sort_keys=True)), **arrays}
    return write_npz(path, arrays, exclusive=exclusive)


def write_parquet(path: str | os.PathLike[str], frame: pd.DataFrame) -> Path:
    """``frame`` as Parquet (pyarrow, no index), atomically."""
    return atomic_write(
        path, lambda handle: frame.to_parquet(handle, engine="pyarrow", index=False)
    )


def write_gif(frames: Sequence[np.ndarray], path: str | os.PathLike[str], fps: int = 3) -> Path:
    """``frames`` (RGB uint8 arrays) as a looping animated GIF at ``path``, atomically."""
    from PIL import Image  # here: a worker writes no GIF, so it never loads Pillow

    if len(frames) == 0:
        raise UserError("write_gif needs at least one frame; render some states first")
    if fps <= 0:
        raise UserError(f"fps must be a positive number of frames per second, got {fps}")
    images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
    return atomic_write(
        path,
        lambda handle: images[0].save(
            handle,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=max(1, round(1000 / fps)),
            loop=0,
        ),
    )


__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "write_gif",
    "write_npz",
    "write_npz_with_meta",
    "write_parquet",
]
