"""The io layer: every writer is atomic, gives a plain open()'s mode, and leaves no temp file."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coadapt import io
from coadapt.store.checkpoints import load_checkpoint, save_checkpoint


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _plain_mode(tmp_path: Path) -> int:
    probe = tmp_path / "probe"
    probe.write_bytes(b"")
    mode = _mode(probe)
    probe.unlink()
    return mode


WRITERS = {
    "bytes": lambda p: io.atomic_write_bytes(p, b"abc"),
    "text": lambda p: io.atomic_write_text(p, "abc"),
    "npz": lambda p: io.write_npz_with_meta(p, {"a": 1}, {"x": np.arange(3)}),
    "parquet": lambda p: io.write_parquet(p, pd.DataFrame({"a": [1, 2]})),
    "gif": lambda p: io.write_gif([np.zeros((4, 4, 3), np.uint8)] * 2, p, fps=2),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_writers_give_the_mode_of_a_plain_open(kind: str, tmp_path: Path) -> None:
    path = WRITERS[kind](tmp_path / f"out.{kind}")
    assert path.stat().st_size > 0
    assert _mode(path) == _plain_mode(tmp_path)  # not mkstemp's 0600
    assert [p.name for p in tmp_path.iterdir()] == [f"out.{kind}"]


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp_file(
    kind: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / f"out.{kind}"
    path.write_bytes(b"old")

    def fail(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        WRITERS[kind](path)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_a_checkpoint_that_cannot_be_written_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The shard checkpoint (once ``runner._atomic_savez``) cleans up after a failure."""
    path = tmp_path / "vdn" / "seeds-0-1.npz"
    meta = {"fingerprint": "f", "n_leaves": 1, "seeds": [0, 1], "episodes_done": 5}
    save_checkpoint(path, meta, [np.ones(2)], {"loss": np.zeros(5)})
    assert load_checkpoint(path)[0] == meta

    def fail(*args: object, **kwargs: object) -> None:
        raise RuntimeError("interrupted")

    monkeypatch.setattr(np, "savez", fail)
    with pytest.raises(RuntimeError, match="interrupted"):
        save_checkpoint(path, {**meta, "episodes_done": 9}, [np.ones(2)], {})
    assert load_checkpoint(path)[0]["episodes_done"] == 5
    assert [p.name for p in path.parent.iterdir()] == [path.name]


def test_gif_refuses_bad_input_clearly(tmp_path: Path) -> None:
    from coadapt.errors import CoadaptError

    with pytest.raises(CoadaptError, match="at least one frame"):
        io.write_gif([], tmp_path / "a.gif")
    with pytest.raises(CoadaptError, match="fps"):
        io.write_gif([np.zeros((2, 2, 3), np.uint8)], tmp_path / "a.gif", fps=0)
    assert list(tmp_path.iterdir()) == []


def test_a_write_onto_a_folder_names_the_folder_not_a_temp_file(tmp_path: Path) -> None:
    from coadapt.io import atomic_write_text

    (tmp_path / "evaluation.csv").mkdir()
    with pytest.raises(IsADirectoryError) as info:
        atomic_write_text(tmp_path / "evaluation.csv", "x")
    assert info.value.filename == str(tmp_path / "evaluation.csv")
    assert [p.name for p in tmp_path.iterdir()] == ["evaluation.csv"]


FILE_SIZE_LIMIT = """
import resource, sys
from pathlib import Path
from coadapt import io
from coadapt.errors import os_error_message
target = Path(sys.argv[1]) / "metrics.npz"
target.write_bytes(b"old")
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    io.atomic_write_bytes(target, b"x" * 100_000)
except OSError as exc:
    print(exc.filename == str(target), target.read_bytes() == b"old")
    print(os_error_message(exc))
"""


def test_a_file_size_limit_names_the_file_and_the_fix(tmp_path: Path) -> None:
    """A real ``ulimit -f``: the failing write names no file; the error names the target (not
    the temp file), the message gives a fix, the old file stays and no temp file is left.
    (Python ignores SIGXFSZ, so the write fails with EFBIG.) Its own process: the limit
    applies to every later write."""
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, "-c", FILE_SIZE_LIMIT, str(tmp_path)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    named_and_kept, message = result.stdout.splitlines()
    assert named_and_kept == "True True"
    assert message.startswith(f"{str(tmp_path / 'metrics.npz')!r}: file too large")
    assert "ulimit -f" in message and "--resume" in message
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.npz"]


def test_a_full_disk_during_the_write_names_the_target(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import errno

    from coadapt.errors import os_error_message

    def full(handle: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")  # as write() raises it

    with pytest.raises(OSError) as info:
        io.atomic_write(tmp_path / "report.html", full)
    assert info.value.filename == str(tmp_path / "report.html")
    assert os_error_message(info.value) == (
        f"{str(tmp_path / 'report.html')!r}: the disk is full; free some space, then rerun "
        "(with --resume for a run)"
    )
    assert list(tmp_path.iterdir()) == []


def test_remove_temp_files_takes_only_the_writers_temp_files(tmp_path: Path) -> None:
    kept = [tmp_path / "seeds-0-1.npz", tmp_path / "notes.tmp", tmp_path / ".x.short.tmp"]
    for path in kept:
        path.write_bytes(b"")
    (tmp_path / "vdn").mkdir()
    torn = [tmp_path / ".seeds-0-1.npz.abc_1234.tmp", tmp_path / "vdn" / ".a.npz.zzzzzzzz.tmp"]
    for path in torn:
        path.write_bytes(b"half")
    assert sorted(io.remove_temp_files(tmp_path)) == sorted(torn)
    assert sorted(tmp_path.rglob("*")) == sorted([*kept, tmp_path / "vdn"])


def test_folder_holder_names_only_a_running_process(tmp_path: Path) -> None:
    import subprocess
    import sys

    assert io.folder_holder(tmp_path) is None  # no lock file
    lock = tmp_path / io.LOCK_FILE
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(f"{running.pid}\n")
        assert io.folder_holder(tmp_path) == running.pid
    finally:
        running.kill()
        running.wait()
    assert io.folder_holder(tmp_path) is None  # the last holder's PID, no longer running
    for text in ("", "unknown", f"{os.getpid()}\n", "-1"):
        lock.write_text(text)
        assert io.folder_holder(tmp_path) is None, text


def test_folder_holder_names_a_running_process_of_another_user(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Signalling another user's process is refused (EPERM): it runs, so it holds the folder."""
    import errno

    pid = os.getpid() + 1
    (tmp_path / io.LOCK_FILE).write_text(f"{pid}\n")

    def refused(target: int, signal: int) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "kill", refused)
    assert io.folder_holder(tmp_path) == pid


def test_an_exclusive_write_refuses_an_existing_file_and_keeps_it(tmp_path: Path) -> None:
    path = tmp_path / "seeds-0-1.npz"
    io.write_npz(path, {"x": np.arange(3)}, exclusive=True)  # a new name: written
    old = path.read_bytes()
    with pytest.raises(FileExistsError) as info:
        io.write_npz(path, {"x": np.zeros(5)}, exclusive=True)
    assert info.value.filename == str(path)
    assert path.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left
