"""JAX's persistent compilation cache for runs and sweeps, in a per-user folder.

Compiling the trainer costs 10-20 CPU-seconds per process; with the cache a second run of the
same shapes (any episode count, malfunction schedule or seed set) loads the compiled program
from disk instead. The folder is, in order:

* ``JAX_COMPILATION_CACHE_DIR`` when it is set (JAX's own variable; the test suite uses it);
* ``COADAPT_COMPILE_CACHE``: a folder, or ``off`` (also ``0``, ``none``, ``false``) to disable
  the cache (set but blank, it is refused);
* otherwise ``$XDG_CACHE_HOME/coadapt/jax`` (``~/.cache/coadapt/jax``).

``coadapt cache info`` shows it, ``coadapt cache clear`` empties it. Entries are keyed by JAX on
the program, the JAX/XLA version, the device and the XLA flags, so a stale entry is never used.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import zlib
from pathlib import Path

from coadapt.errors import UserError

#: Environment variable: a cache folder, or one of OFF to disable the cache.
ENV = "COADAPT_COMPILE_CACHE"
OFF = ("off", "0", "none", "false", "no")
#: Programs that compile faster than this are not written. Zero: also JAX's small eager ops
#: (a hundred or so per run, each a few milliseconds to load), so a repeated run compiles
#: nothing at all.
MIN_COMPILE_SECONDS = 0.0
#: The cache's bound in bytes (JAX's ``jax_compilation_cache_max_size``): past it, the least
#: recently used entries are evicted. Bounded, JAX also takes a file lock around each read and
#: write. Unbounded, it takes none: two workers that finish compiling one program together
#: write one file at once, with different bytes (a serialised program differs from process to
#: process), and a torn entry is never rewritten, so every later run would warn and recompile.
MAX_BYTES = 2 * 1024**3


def cache_dir() -> Path | None:
    """The folder this process uses, or None when the cache is disabled."""
    jax_own = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if jax_own:
        return Path(jax_own)
    raw = os.environ.get(ENV)
    chosen = (raw or "").strip()
    if chosen.lower() in OFF:
        return None
    if raw is not None and not chosen:
        # Read as unset, a blank value would point `cache clear` at the default folder.
        raise UserError(f"{ENV} is set but blank; set it to a folder or to off, or unset it")
    try:
        if chosen:
            return Path(chosen).expanduser()
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    except RuntimeError as exc:  # "~nosuchuser/...", or no home directory at all
        raise UserError(
            f"the compile cache folder cannot be found ({exc}); set {ENV} to a folder or to off"
        ) from None
    return Path(base) / "coadapt" / "jax"


def enable() -> Path | None:
    """Point JAX at :func:`cache_dir` (before the first compile it should cover).

    Before JAX is imported this sets JAX's environment variables, which worker processes
    spawned later inherit; after, it updates JAX's config."""
    folder = cache_dir()
    if folder is None or not creatable(folder):
        return None  # an unwritable home: run without the cache rather than fail
    # JAX's own variables, where the user set them, win.
    defaults = {
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": MIN_COMPILE_SECONDS,
        "JAX_COMPILATION_CACHE_MAX_SIZE": MAX_BYTES,
    }
    unset = {name: value for name, value in defaults.items() if name not in os.environ}
    if _is_bounded():
        adopt_unbounded_entries(folder)
    if "jax" not in sys.modules:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
        os.environ.update({name: str(value) for name, value in unset.items()})
        return folder
    import jax  # here: JAX is already imported, so this costs nothing

    jax.config.update("jax_compilation_cache_dir", str(folder))
    for name, value in unset.items():
        jax.config.update(name.lower(), value)
    return folder


def creatable(folder: Path) -> bool:
    """Whether JAX can write ``folder`` or create it at its first compile. Nothing is made
    here: a command refused before any work leaves no cache folder behind."""
    probe = folder
    while not probe.exists():
        if probe.parent == probe:
            return False
        probe = probe.parent
    return probe.is_dir() and os.access(probe, os.W_OK | os.X_OK)


#: The file names of JAX's cache entries: ``<program>-<sha256>-cache`` and its ``-atime``.
#: Nothing else in the folder is touched (it may be one the user named).
_ENTRY = re.compile(r"^.+-[0-9a-f]{64}-(cache|atime)$")


def _is_bounded() -> bool:
    try:
        return int(os.environ.get("JAX_COMPILATION_CACHE_MAX_SIZE", str(MAX_BYTES))) >= 0
    except ValueError:
        return False  # JAX itself refuses such a value


def adopt_unbounded_entries(folder: Path) -> int:
    """Give each entry written without a bound (no ``-atime`` file: by coadapt 0.1, or under
    ``JAX_COMPILATION_CACHE_MAX_SIZE=-1``) an access time, its file's modification time.

    Bounded, JAX reads every entry's ``-atime`` before each write, and one missing file makes
    every write fail (a warning, and the program is compiled again on every run). Under JAX's
    own lock; returns how many entries were adopted.

    JAX writes an entry in place, then its ``-atime``: a write cut short (a full disk, a
    file-size limit, ``kill -9``) leaves a torn entry with no ``-atime``, which JAX would
    never rewrite (every run would warn and compile that program again). Such an entry is
    deleted here instead of adopted, so the next compile writes it whole. Kept by hand: JAX
    has no API to check or repair its cache, so this reads its files' documented layout."""

    def unadopted() -> list[tuple[Path, Path]]:
        pairs = [(e, e.with_name(e.name.removesuffix("-cache") + "-atime")) for e in entries]
        return [(entry, atime) for entry, atime in pairs if not atime.exists()]

    try:
        entries = [e for e in folder.glob("*-cache") if _ENTRY.match(e.name)]
        if not unadopted():  # the usual case: no lock taken, no lock file made
            return 0
        import filelock  # here: only when an entry needs adopting (rare)

        adopted = 0
        with filelock.FileLock(str(folder / ".lockfile"), timeout=10):
            for entry, atime in unadopted():
                with contextlib.suppress(FileNotFoundError):  # evicted meanwhile
                    if _torn(entry):
                        entry.unlink()
                        continue
                    atime.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
                    adopted += 1
        return adopted
    except OSError:  # filelock.Timeout included: JAX will warn about what it cannot write
        return 0


_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def _torn(entry: Path) -> bool:
    """Whether ``entry``'s compressed stream (JAX's: zstd where a zstd module is installed,
    else zlib) ends before its end marker. An entry in a format not known here is kept."""
    data = entry.read_bytes()
    if data.startswith(_ZSTD_MAGIC):
        return _zstd_torn(data)
    stream = zlib.decompressobj()
    try:
        stream.decompress(data)
    except zlib.error:
        return True
    return not stream.eof


def _zstd_torn(data: bytes) -> bool:
    """As JAX picks its zstd: Python's own (3.14+), else the ``zstandard`` package; with
    neither, JAX could not have written ``data``, and it is kept."""
    try:
        from compression import zstd  # type: ignore[import-not-found]
    except ImportError:
        zstd = None
    if zstd is not None:
        try:
            zstd.decompress(data)  # one-shot: an unfinished frame is an error
        except zstd.ZstdError:
            return True
        return False
    try:
        import zstandard  # type: ignore[import-not-found]
    except ImportError:
        return False
    stream = zstandard.ZstdDecompressor().decompressobj()
    try:
        stream.decompress(data)  # streaming: an unfinished frame is no error, only not at eof
    except zstandard.ZstdError:
        return True
    return not stream.eof


def _entries(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    return [p for p in folder.iterdir() if _ENTRY.match(p.name) and p.is_file()]


def bound() -> str:
    """The cache's bound, in words: JAX's ``JAX_COMPILATION_CACHE_MAX_SIZE`` where the user set
    it, else :data:`MAX_BYTES`."""
    raw = os.environ.get("JAX_COMPILATION_CACHE_MAX_SIZE", str(MAX_BYTES)).strip()
    try:
        limit = int(raw)
    except ValueError:
        return f"bound {raw!r} (JAX_COMPILATION_CACHE_MAX_SIZE)"
    if limit < 0:
        return "unbounded"
    return f"at most {limit / 2**30:.1f} GiB, least recently used evicted first"


def usage(folder: Path) -> tuple[int, int]:
    """``(compiled programs, bytes)`` in ``folder``."""
    files = _entries(folder)
    return sum(p.name.endswith("-cache") for p in files), sum(p.stat().st_size for p in files)


def clear(folder: Path) -> int:
    """Remove JAX's entries from ``folder`` and nothing else (the folder may be one the user
    named); returns how many compiled programs were removed."""
    files = _entries(folder)
    for path in files:
        path.unlink(missing_ok=True)
    return sum(p.name.endswith("-cache") for p in files)
