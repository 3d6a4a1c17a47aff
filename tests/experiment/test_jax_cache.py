"""The compile cache's folder, and `coadapt cache info|clear` (which removes only JAX's files)."""

from __future__ import annotations

from pathlib import Path

import pytest

from coadapt.runtime import jax_cache
from tests.helpers import assert_refused, coadapt


def test_the_cache_folder_follows_jax_then_coadapt_then_xdg(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv(jax_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jax_cache.cache_dir() == tmp_path / "xdg" / "coadapt" / "jax"
    monkeypatch.setenv(jax_cache.ENV, str(tmp_path / "mine"))
    assert jax_cache.cache_dir() == tmp_path / "mine"
    for off in ("off", "0", "OFF", "none"):
        monkeypatch.setenv(jax_cache.ENV, off)
        assert jax_cache.cache_dir() is None
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert jax_cache.cache_dir() == tmp_path / "jax"


@pytest.fixture
def cache_env(cli_env: dict, tmp_path: Path) -> dict:
    # JAX's own cache variables (the suite's folder, a user's bound) would win over coadapt's.
    env = {k: v for k, v in cli_env.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env[jax_cache.ENV] = str(tmp_path / "cache")
    return env


def test_cache_info_and_clear_remove_only_jax_entries(cache_env, tmp_path):
    folder = tmp_path / "cache"
    folder.mkdir()
    key = "jit_chunk-" + "ab" * 32  # JAX's names: the program, then a sha256
    (folder / f"{key}-cache").write_bytes(b"x" * 2048)
    (folder / f"{key}-atime").write_bytes(b"t")
    # The user's own files, even with JAX-like suffixes, are never counted, adopted or removed.
    mine = {"notes.txt", "browser-cache", "last-atime", "jit_x-abc-cache"}
    for name in mine:
        (folder / name).write_text("the user's own file")
    info = coadapt("cache", "info", env=cache_env)
    assert info.returncode == 0, info.stderr
    assert f"{folder}: 1 compiled programs" in info.stdout
    assert "(at most 2.0 GiB, least recently used evicted first)" in info.stdout
    unbounded = coadapt("cache", "info", env={**cache_env, "JAX_COMPILATION_CACHE_MAX_SIZE": "-1"})
    assert "(unbounded)" in unbounded.stdout
    cleared = coadapt("cache", "clear", env=cache_env)
    assert cleared.returncode == 0, cleared.stderr
    assert "removed 1 compiled programs" in cleared.stdout
    assert {p.name for p in folder.iterdir()} == mine
    for bad, needle in (("   ", "blank"), ("~nosuchuser_coadapt/x", "cannot be found")):
        refused = coadapt("cache", "clear", env={**cache_env, jax_cache.ENV: bad})
        assert_refused(refused.returncode, refused.stderr, needle, jax_cache.ENV)
    below_a_file = coadapt(
        "cache", "info", env={**cache_env, jax_cache.ENV: str(folder / "notes.txt")}
    )
    assert below_a_file.returncode == 0 and "is not a folder" in below_a_file.stdout
    nothing = coadapt("cache", "clear", env={**cache_env, jax_cache.ENV: str(folder / "notes.txt")})
    assert_refused(nothing.returncode, nothing.stderr, "nothing to clear", "is not a folder")


def test_a_refused_command_leaves_no_cache_folder(cache_env, tmp_path):
    # "A refused run writes nothing": no folder made up front, and no op run (so compiled and
    # cached) at import or while checking the input.
    folder = tmp_path / "cache"
    bad = coadapt("train", "--preset", "tiny", "--set", "episodes=0", "--out", tmp_path / "run",
                  env=cache_env)  # fmt: skip
    assert_refused(bad.returncode, bad.stderr, "episodes")
    assert not folder.exists() and not (tmp_path / "run").exists()
    info = coadapt("cache", "info", env=cache_env)
    assert info.returncode == 0 and "0 compiled programs (made at the first compile)" in info.stdout
    cleared = coadapt("cache", "clear", env=cache_env)
    assert cleared.returncode == 0 and "nothing to clear" in cleared.stdout
    assert not folder.exists()
    # (That JAX then makes the folder at its first compile: the next test, which starts
    # without one.)


def test_cache_off_says_so(cache_env):
    result = coadapt("cache", "clear", env={**cache_env, jax_cache.ENV: "off"})
    assert result.returncode == 0 and "off" in result.stdout


_COMPILE_ONE = """
import sys
if sys.argv[1] == "after":
    import jax
from coadapt.runtime import jax_cache
jax_cache.enable()
import jax
import jax.numpy as jnp
factor = float(sys.argv[2]) if len(sys.argv) > 2 else 3.0
jax.jit(lambda x: x * factor + 1)(jnp.arange(4.0)).block_until_ready()
print(jax.config.jax_compilation_cache_max_size)
"""


@pytest.mark.parametrize("jax_imported", ["before", "after"])
def test_the_cache_is_bounded_and_locked_and_jax_variables_win(jax_imported, cache_env, tmp_path):
    # Bounded, JAX evicts the least recently used entries past MAX_BYTES and locks each read
    # and write (its .lockfile, and an -atime file beside each entry); unbounded (the user's
    # -1 wins) it does neither. enable() runs before JAX is imported (the CLI) or after (a
    # shard in a worker).
    import subprocess
    import sys

    # First, unbounded, an entry without an -atime (as coadapt 0.1 wrote them): bounded, JAX
    # reads every entry's -atime before each write, so one such entry made every later write
    # fail (seen in this machine's own cache: 83 of 221 entries). enable() adopts it.
    folder = tmp_path / "cache"

    def compile_one(env: dict, factor: str) -> int:
        command = [sys.executable, "-c", _COMPILE_ONE, jax_imported, factor]
        run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        assert "Error writing persistent compilation cache" not in run.stderr
        return int(run.stdout.split()[-1])

    assert not folder.exists()  # made by JAX at its first compile, not by enable()
    assert compile_one({**cache_env, "JAX_COMPILATION_CACHE_MAX_SIZE": "-1"}, "3") == -1
    unbounded = {p.name for p in folder.glob("*-cache")}
    assert unbounded and not list(folder.glob("*-atime")) and not (folder / ".lockfile").exists()
    assert compile_one(cache_env, "5") == jax_cache.MAX_BYTES  # another program to write
    names = {p.name for p in folder.iterdir()}
    assert ".lockfile" in names
    entries = {n for n in names if n.endswith("-cache")}
    assert entries > unbounded  # the new program was written
    assert all(n.removesuffix("-cache") + "-atime" in names for n in entries)


def test_adopting_entries_keeps_their_age_and_touches_nothing_else(tmp_path):
    import os
    import zlib

    old, new = "jit_old-" + "0" * 64, "jit_new-" + "1" * 64
    (tmp_path / f"{old}-cache").write_bytes(zlib.compress(b"a program"))
    os.utime(tmp_path / f"{old}-cache", ns=(10**18, 10**18))
    (tmp_path / f"{new}-cache").write_bytes(zlib.compress(b"another"))
    (tmp_path / f"{new}-atime").write_bytes((7).to_bytes(8, "little"))
    (tmp_path / "notes.txt").write_text("the user's")
    (tmp_path / "browser-cache").write_text("the user's")
    assert jax_cache.adopt_unbounded_entries(tmp_path) == 1
    assert int.from_bytes((tmp_path / f"{old}-atime").read_bytes(), "little") == 10**18
    assert int.from_bytes((tmp_path / f"{new}-atime").read_bytes(), "little") == 7
    assert (tmp_path / "notes.txt").read_text() == "the user's"
    assert not (tmp_path / "browser-atime").exists()
    assert jax_cache.adopt_unbounded_entries(tmp_path) == 0


def test_a_torn_entry_is_deleted_not_adopted(tmp_path):
    """A write cut short (disk full, ``ulimit -f``, ``kill -9``) leaves JAX's entry torn and
    without its ``-atime``: deleted, so that the next compile writes it whole (JAX never
    rewrites an entry that exists). Whole entries, and any that has its ``-atime``, stay."""
    import zlib

    program = zlib.compress(bytes(range(256)) * 400)
    torn, whole, timed = ("jit_" + name + "-" + "2" * 64 for name in ("torn", "whole", "timed"))
    (tmp_path / f"{torn}-cache").write_bytes(program[: len(program) // 2])
    (tmp_path / f"{whole}-cache").write_bytes(program)
    (tmp_path / f"{timed}-cache").write_bytes(program[:10])
    (tmp_path / f"{timed}-atime").write_bytes((7).to_bytes(8, "little"))
    assert jax_cache.adopt_unbounded_entries(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != ".lockfile") == sorted(
        [f"{whole}-cache", f"{whole}-atime", f"{timed}-cache", f"{timed}-atime"]
    )


def test_a_torn_zstd_entry_is_seen_as_torn(tmp_path):
    """Where JAX compresses with zstd (the ``zstandard`` package installed): an unfinished
    frame is torn, a whole one is not."""
    zstandard = pytest.importorskip("zstandard")
    program = zstandard.ZstdCompressor().compress(bytes(range(256)) * 400)
    for name, data, torn in (("whole", program, False), ("half", program[:200], True)):
        (tmp_path / name).write_bytes(data)
        assert jax_cache._torn(tmp_path / name) is torn, name
