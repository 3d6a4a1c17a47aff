"""What a run folder's own files are (its manifest), and the one lock of a run folder.

``manifest.json`` lists, relative to the folder, every file a run writes or is about to write
(config, outputs, figures, checkpoints, snapshots). ``--force`` deletes only those (and the
temp files of their atomic writes), and refuses a folder holding anything else: a folder that
merely looks like a run (a ``config.toml``, a ``figures/``) keeps the user's files.

``.coadapt.lock`` carries an advisory ``flock`` held by the process that trains into the folder
for the whole run; a second writer is refused with the holder's PID. The kernel drops the lock
when the holder exits, however it exits (``kill -9`` included), so a stale lock never blocks a
``--resume``.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import json
import os
import re
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from coadapt.errors import RunFolderError
from coadapt.io import atomic_write_text

MANIFEST = "manifest.json"
LOCK = ".coadapt.lock"
_KIND = "coadapt run manifest"
# io.atomic_write's temp files: ".<name>.<8 random characters>.tmp" beside the target.
_TEMP = re.compile(r"^\.(?P<name>.+)\.[A-Za-z0-9_]{8}\.tmp$")


def read_manifest(out: Path) -> set[str] | None:
    """The files ``out``'s manifest lists (relative POSIX paths), or None without one."""
    path = out / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("kind") != _KIND:
        return None
    files = data.get("files")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    return {f for f in files if _inside(f)}


def _inside(name: str) -> bool:
    parts = Path(name).parts
    return bool(parts) and not Path(name).is_absolute() and ".." not in parts


def record(out: Path, paths: Iterable[Path]) -> None:
    """Add ``paths`` (inside ``out``) to its manifest, atomically. Only the driver calls it."""
    listed = read_manifest(out) or set()
    listed |= {p.relative_to(out).as_posix() for p in paths}
    text = json.dumps({"kind": _KIND, "files": sorted(listed)}, indent=1)
    atomic_write_text(out / MANIFEST, text + "\n")


def foreign_file(out: Path, listed: set[str]) -> str | None:
    """The first entry under ``out`` (sorted) that is not the run's own, or None: a file (or
    link) the manifest does not list, or a folder that holds none of the run's files (a
    folder of the user's, even an empty one). A folder that cannot be read is refused: what
    it holds cannot be checked."""
    own = listed | {MANIFEST, LOCK}
    folders = _run_folders(listed)
    foreign: list[str] = []
    folders_found: list[str] = []

    def unreadable(exc: OSError) -> None:
        name = Path(exc.filename).relative_to(out).as_posix() if exc.filename else str(out)
        raise RunFolderError(
            f"--force: cannot read {name!r} in {str(out)!r} ({exc.strerror or exc}), so what it "
            "holds cannot be checked; --force deletes only a run's own files: fix its "
            "permissions, move it away or choose another --out"
        )

    for root, dirs, files in os.walk(out, onerror=unreadable):
        here = Path(root)
        links = [d for d in dirs if (here / d).is_symlink()]  # not followed: checked as files
        dirs[:] = [d for d in dirs if d not in links]
        for name in dirs:
            rel = (here / name).relative_to(out).as_posix()
            if rel not in folders:
                folders_found.append(rel + "/")
        for name in [*files, *links]:
            path = here / name
            if _owned(out, path, own):
                continue
            temp = _TEMP.match(name)
            if temp and _owned(out, path.parent / temp.group("name"), own):
                continue  # a write of coadapt's own cut short (kill -9)
            foreign.append(path.relative_to(out).as_posix())
    # A file of the user's is the more useful name; a folder only when it holds none.
    return min(foreign) if foreign else (min(folders_found) if folders_found else None)


def _run_folders(listed: set[str]) -> set[str]:
    """The folders that hold the listed files (``figures``, ``checkpoints/vdn``, ...)."""
    return {p.as_posix() for name in listed for p in Path(name).parents if p != Path(".")}


def _owned(out: Path, path: Path, own: set[str]) -> bool:
    """Whether ``path`` is listed, or is a chunk-metrics file of a listed checkpoint (their
    starts depend on where runs were cut and resumed, so the manifest lists the checkpoint)."""
    from coadapt.experiment.checkpoints import metrics_chunk_owner

    if path.relative_to(out).as_posix() in own:
        return True
    owner = metrics_chunk_owner(path)
    return owner is not None and owner.relative_to(out).as_posix() in own


def clear_run(out: Path, dry: bool = False) -> None:
    """``--force``: delete the files of the run in ``out``; refuse if anything else is there.
    ``dry``: only check that it may."""
    listed = read_manifest(out)
    if listed is None:
        raise RunFolderError(
            f"--force: {str(out)!r} has no {MANIFEST}, so nothing in it is known to be a run's "
            "own; --force deletes nothing there. Choose another --out (or empty it yourself)"
        )
    foreign = foreign_file(out, listed)
    if foreign is not None:
        raise RunFolderError(
            f"--force: {str(out)!r} holds {foreign!r}, which no coadapt run wrote; --force "
            "deletes only a run's own files: move it away or choose another --out"
        )
    folders = {out / name for name in _run_folders(listed)}
    # Deleting needs write access to each folder: checked for all of them first, so that a
    # refusal leaves the old run whole rather than half deleted.
    stuck = sorted(f for f in [out, *folders] if f.is_dir() and not os.access(f, os.W_OK | os.X_OK))
    if stuck:
        raise RunFolderError(
            f"--force: cannot delete files in {str(stuck[0])!r} (permission denied); fix its "
            "permissions or choose another --out"
        )
    if dry:
        return
    files = [p for p in out.rglob("*") if not (p.is_dir() and not p.is_symlink())]
    # What marks the folder as a run goes last: if a deletion still fails, the folder is
    # still a run, and --force can be given again.
    last = {out / MANIFEST, out / "config.toml", out / LOCK}
    for path in sorted(files, key=lambda p: (p in last, str(p))):
        if path.name != LOCK:
            path.unlink(missing_ok=True)
    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        if folder.is_dir() and not any(folder.iterdir()):  # only files of the run were in it
            folder.rmdir()


@dataclass(frozen=True)
class CreatedPaths:
    """What :func:`lock_run_folder` made: the folders (deepest first) and the lock file."""

    folders: tuple[Path, ...]
    lock_file: bool


def lock_run_folder(out: Path) -> tuple[RunLock, CreatedPaths]:
    """Create ``out`` (and its missing parents) if needed and take its lock; returns the lock
    and what was created, for :func:`undo_created`. Refused with the holder's PID while
    another process holds it."""
    missing = []
    folder = out
    while not os.path.lexists(folder) and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except BaseException:
        undo_created(out, CreatedPaths(tuple(missing), False))  # the parents it did make
        raise
    created = CreatedPaths(tuple(missing), not os.path.lexists(out / LOCK))
    lock = RunLock(out)
    try:
        lock.acquire()
    except BaseException:
        # Never the lock file: unheld, it may be another process's, created since the check.
        undo_created(out, dataclasses.replace(created, lock_file=False))
        raise
    return lock, created


def undo_created(out: Path, created: CreatedPaths, lock: RunLock | None = None) -> None:
    """Remove what :func:`lock_run_folder` created, for a run refused before writing (its lock
    still held): the lock file, then each folder it made, deepest first, while it is empty.
    A lock file that was there before gets back what ``lock`` overwrote (the last holder's PID,
    and its times)."""
    if created.lock_file:
        (out / LOCK).unlink(missing_ok=True)
    elif lock is not None:
        lock.restore_previous()
    for folder in created.folders:
        try:
            folder.rmdir()
        except FileNotFoundError:
            continue  # never made (a mkdir that failed part-way)
        except OSError:
            return  # something else landed in it meanwhile: keep it, and its parents


class RunLock:
    """The advisory lock of a run folder (``flock`` on ``.coadapt.lock``), held until
    :meth:`release` or the process exits."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOCK
        self.handle: IO[str] | None = None
        #: What the file held before this lock wrote its PID, and its (atime, mtime) in ns.
        self.previous: tuple[bytes, tuple[int, int]] | None = None

    def acquire(self) -> RunLock:
        # A lock file unlinked (a refused run's undo) between our open and our flock is no lock:
        # whoever opens the path next gets a new file. So check that the locked file is still
        # the one at the path, and start over if not.
        for _ in range(100):
            handle = self._lock_once()
            if handle is None:
                continue
            self.handle = handle
            return self
        raise RunFolderError(
            f"{str(self.path)!r} keeps being replaced by another process; stop it, or choose "
            "another --out"
        )

    def _lock_once(self) -> IO[str] | None:
        try:
            # Never through a symbolic link: the PID written below would land in its target.
            # 0o666 less the umask, as every other file of the run.
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            if exc.errno == errno.EISDIR:
                raise RunFolderError(
                    f"{str(self.path)!r} is a folder, not a file; remove it (coadapt keeps its "
                    "lock in that file) or choose another --out"
                ) from None
            if exc.errno == errno.ELOOP:
                raise RunFolderError(
                    f"{str(self.path)!r} is a symbolic link; remove it (coadapt keeps its lock "
                    "in that file) or choose another --out"
                ) from None
            raise
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise RunFolderError(
                f"{str(self.path)!r} is not a regular file; remove it (coadapt keeps its lock "
                "in that file) or choose another --out"
            )
        handle = os.fdopen(fd, "r+", encoding="utf-8")  # noqa: SIM115 - held for the run
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            handle.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise RunFolderError(
                    f"{str(self.path.parent)!r} is in use by another coadapt process (PID "
                    f"{holder}); wait for it to finish or stop it, or choose another --out"
                ) from None
            raise
        try:
            current = os.lstat(self.path).st_ino
        except FileNotFoundError:
            current = None
        if current != os.fstat(handle.fileno()).st_ino:
            handle.close()  # the lock of an unlinked file: try the path again
            return None
        # As bytes: what a hand-edited lock file holds need not be text.
        status = os.fstat(handle.fileno())
        held = os.pread(handle.fileno(), status.st_size, 0)
        self.previous = (held, (status.st_atime_ns, status.st_mtime_ns))
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        return handle

    def restore_previous(self) -> None:
        """Put back what the file held before :meth:`acquire` (a refused run writes nothing)."""
        if self.handle is None or self.previous is None:
            return
        held, times = self.previous
        fd = self.handle.fileno()  # the PID was flushed: nothing is left in the handle's buffer
        os.ftruncate(fd, 0)
        os.pwrite(fd, held, 0)
        os.utime(fd, ns=times)

    def release(self) -> None:
        if self.handle is not None:
            fcntl.flock(self.handle.fileno(), fcntl.LOCK_UN)
            self.handle.close()
            self.handle = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
