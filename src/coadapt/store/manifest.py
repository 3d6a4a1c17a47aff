"""What a run folder's own files are (its manifest), and the one lock of a run folder.

``manifest.json`` lists, relative to the folder, every file a run writes or is about to write
(config, outputs, figures, checkpoints, snapshots). ``--force`` deletes only those (and the
temp files of their atomic writes), and refuses a folder holding anything else: a folder that
merely looks like a run (a ``config.toml``, a ``figures/``) keeps the user's files.

``.coadapt.lock`` carries a ``filelock.FileLock`` (an advisory ``flock``) held by the process that
trains into the folder for the whole run, and holds that process's PID; a second writer is
refused with it. The kernel drops the lock when the holder exits, however it exits (``kill -9``
included), so a stale lock never blocks a ``--resume``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import filelock

from coadapt.errors import RunFolderError, os_error_message
from coadapt.io import LOCK_FILE, TEMP_FILE, atomic_write_text
from coadapt.store.checkpoints import metrics_chunk_owner

MANIFEST = "manifest.json"
LOCK = LOCK_FILE
_KIND = "coadapt run manifest"
# clear_run's staging folders (tempfile.mkdtemp: the prefix and 8 random characters), at the top
# of a run folder: the old run's entries between their move and their deletion. One left by a
# --force killed part way holds only entries of the run: the run's own, deleted by the next one.
STAGING_PREFIX = ".coadapt-clearing."
#: Folders whose names the manifest lists, owning all they hold: what a tracking backend
#: writes there (TensorBoard's event files, W&B's run folders) has names no run can predict.
TREES = ("tracking",)
_STAGING = re.compile(r"^\.coadapt-clearing\.[A-Za-z0-9_]{8}$")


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
    it holds cannot be checked. A staging folder of :func:`clear_run` at the top of ``out`` is
    the run's own (all it ever holds is entries of the run), and is not looked into."""
    own = listed | {MANIFEST, LOCK}
    folders = _run_folders(listed)
    trees = {name for name in listed if Path(name).name in TREES}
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
        if here == out:  # a staging folder of a --force killed part way: the run's own
            dirs[:] = [d for d in dirs if not _STAGING.match(d)]
        dirs[:] = [d for d in dirs if (here / d).relative_to(out).as_posix() not in trees]
        for name in dirs:
            rel = (here / name).relative_to(out).as_posix()
            if rel not in folders:
                folders_found.append(rel + "/")
        for name in [*files, *links]:
            path = here / name
            if _owned(out, path, own):
                continue
            temp = TEMP_FILE.match(name)
            if temp and _owned(out, path.parent / temp.group("name"), own):
                continue  # a write of coadapt's own cut short (kill -9)
            foreign.append(path.relative_to(out).as_posix())
    # A file of the user's is the more useful name; a folder only when it holds none.
    return min(foreign) if foreign else (min(folders_found) if folders_found else None)


def _run_folders(listed: set[str]) -> set[str]:
    """The folders that hold the listed files (``figures``, ``checkpoints/vdn``, ...), and the
    listed :data:`TREES`."""
    trees = {name for name in listed if Path(name).name in TREES}
    return trees | {p.as_posix() for name in listed for p in Path(name).parents if p != Path(".")}


def _owned(out: Path, path: Path, own: set[str]) -> bool:
    """Whether ``path`` is listed, or is a chunk-metrics file of a listed checkpoint (their
    starts depend on where runs were cut and resumed, so the manifest lists the checkpoint)."""
    rel = path.relative_to(out).as_posix()
    if rel in own:
        return True
    if any(Path(name).name in TREES and rel.startswith(name + "/") for name in own):
        return True
    owner = metrics_chunk_owner(path)
    return owner is not None and owner.relative_to(out).as_posix() in own


def clear_run(out: Path, dry: bool = False) -> None:
    """``--force``: delete the files of the run in ``out``; refuse if anything else is there.
    ``dry``: only check that it may.

    All or nothing: every entry of the run (its files, then its folders, deepest first) is first
    moved (``os.rename``, never a copy) into a new staging folder ``.coadapt-clearing.<random>``
    in ``out``, and only once all of them are there is that folder deleted. An entry that cannot
    be moved (an immutable file, another user's file in a sticky folder, ...) could not have
    been deleted either: every entry already moved goes back to its own path, and the refusal
    names that entry, the old run whole. ``manifest.json`` stays in place (whether it can be
    deleted is checked, see :func:`_try_replace`) and is deleted last, and the lock stays: a
    ``--force`` killed part way leaves a folder that is still the run, with its staging
    folder, which :func:`foreign_file` counts as the run's own and the next ``--force`` moves
    into its own staging folder and deletes with it (a ``--resume`` leaves it be)."""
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
    # Deleting needs write access to each folder: checked for all of them first, the most
    # common refusal named before anything is moved.
    stuck = sorted(f for f in [out, *folders] if f.is_dir() and not os.access(f, os.W_OK | os.X_OK))
    if stuck:
        raise RunFolderError(
            f"--force: cannot delete files in {str(stuck[0])!r} (permission denied); fix its "
            "permissions or choose another --out"
        )
    if dry:
        return
    files, run_dirs = _run_entries(out)
    try:
        stage = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out))
    except OSError as exc:
        raise RunFolderError(f"--force: {os_error_message(exc, str(out))}") from None
    _stage(out, stage, files, run_dirs)
    try:
        shutil.rmtree(stage)
    except OSError as exc:
        raise RunFolderError(
            f"--force: the old run's files were moved into {str(stage)!r} but it could not be "
            f"deleted ({_reason(exc)}); delete it yourself, or give --force again"
        ) from None
    try:
        (out / MANIFEST).unlink(missing_ok=True)  # last: until here the folder is still a run
    except OSError as exc:
        raise RunFolderError(
            f"--force: {os_error_message(exc, str(out / MANIFEST))}; then give --force again"
        ) from None


def _run_entries(out: Path) -> tuple[list[Path], list[Path]]:
    """What :func:`clear_run` moves away: first the staging folders a ``--force`` killed part
    way left (each whole: the run's own), then every file (or link) under ``out`` but the lock
    and the manifest, ``config.toml`` last (what marks the folder as a run: a ``--force``
    killed part way leaves a run); then every folder of the run, deepest first."""
    leftovers: list[Path] = []
    files: list[Path] = []
    found: list[Path] = []
    for root, dirs, names in os.walk(out):
        here = Path(root)
        links = [d for d in dirs if (here / d).is_symlink()]  # not followed: moved as files
        dirs[:] = [d for d in dirs if d not in links]
        if here == out:
            leftovers += sorted(here / d for d in dirs if _STAGING.match(d))
            dirs[:] = [d for d in dirs if not _STAGING.match(d)]
            names = [n for n in names if n not in (LOCK, MANIFEST)]
        files += [here / n for n in [*names, *links]]
        found += [here / d for d in dirs]
    files.sort(key=lambda p: (p == out / "config.toml", str(p)))
    found.sort(key=lambda p: (-len(p.parts), str(p)))
    return leftovers + files, found


def _stage(out: Path, stage: Path, files: list[Path], folders: list[Path]) -> None:
    """Move ``files``, then ``folders`` (each empty by then), into ``stage``, then check that
    the manifest can be deleted; if any of it fails, or the process is interrupted, put back
    every entry moved, remove ``stage`` and refuse, naming the entry."""
    moved: list[tuple[Path, Path]] = []
    manifest = out / MANIFEST
    is_folder = set(folders)
    # A refusal puts back their times too (each move changes them): the folder as it was.
    times: dict[Path, tuple[int, int]] = {}
    for folder in [out, *folders]:
        with contextlib.suppress(OSError):
            info = os.lstat(folder)
            times[folder] = (info.st_atime_ns, info.st_mtime_ns)
    try:
        for path in [*files, *folders]:
            if path in is_folder and os.listdir(path):
                # Something landed in it since the check: never moved away with the run.
                raise OSError(errno.ENOTEMPTY, os.strerror(errno.ENOTEMPTY), str(path))
            target = stage / str(len(moved))
            try:
                os.rename(path, target)
            except FileNotFoundError:
                if os.path.lexists(path):
                    raise
                continue  # gone meanwhile: nothing to delete
            moved.append((path, target))
        if os.path.lexists(manifest):
            _try_replace(manifest, stage / MANIFEST)
    except BaseException as exc:
        unmoved = _put_back(moved)
        if unmoved is not None:
            raise RunFolderError(
                f"--force: stopped ({_reason(exc)}), and {str(unmoved[0])!r} could not be moved "
                f"back from {str(unmoved[1])!r} ({_reason(unmoved[2])}): the old run's other "
                f"files are in {str(stage)!r}; move them back by hand, or give --force again "
                "once it can delete them"
            ) from None
        with contextlib.suppress(OSError):
            stage.rmdir()
        for folder, ns in times.items():
            with contextlib.suppress(OSError):
                os.utime(folder, ns=ns, follow_symlinks=False)
        if not isinstance(exc, OSError):
            raise  # an interrupt (Ctrl-C): the old run is whole again
        if exc.errno == errno.EXDEV:
            fix = f"it is on another file system than {str(out)!r}; move it away"
        elif exc.errno in (errno.EPERM, errno.EACCES, errno.EROFS):
            fix = "fix its permissions (or its immutable flag: chattr -i)"
        else:
            fix = "fix that"
        raise RunFolderError(
            f"--force: cannot delete {_failed(exc)!r} ({_reason(exc)}), so nothing was deleted: "
            f"{fix}, or choose another --out"
        ) from None


def _try_replace(manifest: Path, probe: Path) -> None:
    """Whether ``manifest`` can be deleted, without a moment in which the folder has none (a
    kill then would leave a folder that is no longer a run): a copy of it in ``probe`` replaces
    it, which the system refuses exactly where it refuses to delete it."""
    try:
        shutil.copy2(manifest, probe)
        os.replace(probe, manifest)
    except OSError as exc:
        with contextlib.suppress(OSError):
            probe.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(manifest)) from None
    except BaseException:
        with contextlib.suppress(OSError):
            probe.unlink(missing_ok=True)
        raise


def _put_back(moved: list[tuple[Path, Path]]) -> tuple[Path, Path, OSError] | None:
    """Move each entry back to its own path, the last moved first (a folder before what was
    in it); the first that could not be, or None."""
    for path, target in reversed(moved):
        try:
            os.rename(target, path)
        except OSError as exc:
            return path, target, exc
    return None


def _failed(exc: OSError) -> str:
    """The path a failed move names (its source: the entry that could not be moved)."""
    return os.fsdecode(exc.filename) if exc.filename is not None else "a file"


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        return exc.strerror or type(exc).__name__
    return type(exc).__name__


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
    """The advisory lock of a run folder (a ``filelock.FileLock`` on ``.coadapt.lock``, which
    holds the holder's PID), held until :meth:`release` or the process exits."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOCK
        #: What the file held before this lock wrote its PID, and its (atime, mtime) in ns.
        self.previous: tuple[bytes, tuple[int, int]] | None = None
        self._fd: int | None = None  # the lock's own descriptor (filelock's), while held
        # FileLock (flock), not SoftFileLock: the kernel drops it when its holder dies, where a
        # soft lock's marker file would outlive a kill -9 and block the --resume.
        self._lock = filelock.FileLock(
            self.path,
            blocking=False,  # a second writer is refused at once, never kept waiting
            thread_local=False,  # the process's lock, whichever thread releases it
            fallback_to_soft=False,  # no flock on this file system: refused, never a soft lock
            preserve_lock_file=True,  # the file stays on release: the last holder's PID
            on_acquired=self._claim,
        )

    def acquire(self) -> RunLock:
        # A lock file unlinked or replaced (a refused run's undo) between filelock's open and its
        # flock is no lock: whoever opens the path next gets another file. filelock reports an
        # unlinked one as not acquired, and :meth:`_claim` refuses a replaced one; either way the
        # path is tried again.
        for _ in range(100):
            before = _identity(self.path)
            try:
                self._lock.acquire()
            except _Replaced:
                continue
            except filelock.Timeout:
                after = _identity(self.path)
                if after is None or after != before:
                    continue  # the file it tried is gone: not held by anyone
                raise RunFolderError(
                    f"{str(self.path.parent)!r} is in use by another coadapt process (PID "
                    f"{self._holder()}); wait for it to finish or stop it, or choose another --out"
                ) from None
            except OSError as exc:
                if exc.errno == errno.EISDIR:
                    raise RunFolderError(
                        f"{str(self.path)!r} is a folder, not a file; remove it (coadapt keeps "
                        "its lock in that file) or choose another --out"
                    ) from None
                if exc.errno == errno.ELOOP:  # filelock opens it with O_NOFOLLOW
                    raise RunFolderError(
                        f"{str(self.path)!r} is a symbolic link; remove it (coadapt keeps its "
                        "lock in that file) or choose another --out"
                    ) from None
                raise
            return self
        raise RunFolderError(
            f"{str(self.path)!r} keeps being replaced by another process; stop it, or choose "
            "another --out"
        )

    def _claim(self, fd: int) -> None:
        """filelock's ``on_acquired``, with the locked descriptor: check that it is the regular
        file at the path, keep what it held, and write this process's PID in its place. Raising
        makes filelock release the lock again."""
        status = os.fstat(fd)
        if not stat.S_ISREG(status.st_mode):
            raise RunFolderError(
                f"{str(self.path)!r} is not a regular file; remove it (coadapt keeps its lock "
                "in that file) or choose another --out"
            )
        try:
            current = os.lstat(self.path)
        except FileNotFoundError:
            raise _Replaced from None
        if not os.path.samestat(current, status):
            raise _Replaced
        # As bytes: what a hand-edited lock file holds need not be text.
        held = os.pread(fd, status.st_size, 0)
        self.previous = (held, (status.st_atime_ns, status.st_mtime_ns))
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def _holder(self) -> str:
        """The PID the holder wrote in the lock file, for a refusal ("unknown" without one)."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError:
            return "unknown"
        try:
            text = os.read(fd, 4096).decode("utf-8", errors="replace")
        except OSError:
            text = ""
        finally:
            os.close(fd)
        return text.strip() or "unknown"

    def restore_previous(self) -> None:
        """Put back what the file held before :meth:`acquire` (a refused run writes nothing)."""
        if self._fd is None or self.previous is None or not self._lock.is_locked:
            return
        held, times = self.previous
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, held, 0)
        os.utime(self._fd, ns=times)

    def release(self) -> None:
        self._fd = None  # filelock's: closed by the release
        if self._lock.is_locked:
            self._lock.release(force=True)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class _Replaced(Exception):
    """The locked file is no longer the one at the lock's path: try the path again."""


def _identity(path: Path) -> tuple[int, int] | None:
    """The (device, inode) of the file at ``path`` (not followed), or None without one."""
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return None
    return info.st_dev, info.st_ino
