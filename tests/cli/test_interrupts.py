"""Ctrl-C stops a command: even when it lands in a garbage-collector callback (JAX has one,
where Python drops the exception), and with one line, not a worker's traceback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

#: SIGINT sent from inside a gc callback, so that Python's handler runs there.
IN_A_GC_CALLBACK = """
import gc, os, signal, sys, time
if sys.argv[1] == "install":
    from coadapt.cli import interrupts
    interrupts.install()
sent = []
def callback(phase, info):
    if phase == "start" and not sent:
        sent.append(1)
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):  # the handler runs here, inside the callback
            pass
gc.callbacks.append(callback)
try:
    gc.collect()
    time.sleep(0.5)  # the interrupt, raised again 50 ms after the callback, lands here
    print("ran on")
except KeyboardInterrupt:
    print("interrupted")
"""


#: SIGINT at its default, as a terminal's foreground job has it, then the command: a suite
#: started in the background (``nohup make test &``) ignores SIGINT, every child inherits
#: that, and coadapt then leaves it ignored (cli/interrupts.py). An exec, not a
#: ``preexec_fn``: forking a process that runs JAX's threads is unsafe.
AS_A_FOREGROUND_JOB = [
    sys.executable, "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])",
]  # fmt: skip


def test_an_interrupt_inside_a_gc_callback_still_stops_the_command() -> None:
    def run(mode: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [*AS_A_FOREGROUND_JOB, "-c", IN_A_GC_CALLBACK, mode],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip

    plain = run("plain")  # Python's own handler: the interrupt is dropped
    assert plain.stdout.strip() == "ran on" and "KeyboardInterrupt" in plain.stderr
    handled = run("install")
    assert handled.stdout.strip() == "interrupted", handled.stderr[-2000:]
    assert handled.stderr == ""


@pytest.mark.slow
def test_ctrl_c_mid_training_stops_in_one_line(cli_env: dict, tmp_path: Path) -> None:
    """SIGINT to the whole process group, as a terminal sends it: the driver stops its
    workers, prints one line and exits 130; the workers (which ignore it) print nothing."""
    out = tmp_path / "run"
    # tiny's compiled program (the episode count is data), but too long to end before the
    # interrupt, however slow the poll below is on a loaded machine.
    args = ["reproduce", "--preset", "tiny", "--set", "episodes=30000", "--out", str(out),
            "--workers", "2"]  # fmt: skip
    proc = subprocess.Popen(
        [*AS_A_FOREGROUND_JOB, "-m", "coadapt", *args], env=cli_env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        while not list((out / "checkpoints").glob("*/seeds-*.npz")):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
    assert proc.returncode == 130, err[-3000:]
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines[-1] == (
        "coadapt: interrupted; a run or sweep continues from its checkpoints with --resume"
    ), err[-3000:]
    # Before it, only the progress lines: no traceback from the driver or a worker.
    assert all(line.startswith(("tiny: ", "vdn: ", "ca-vdn: ")) for line in lines[:-1]), err
    assert not list(out.rglob("*.tmp"))


def test_main_puts_back_the_signal_handlers_it_replaced(monkeypatch, capsys) -> None:
    """``main`` may run inside another program (this test runner): it leaves the process's
    SIGINT and SIGALRM handlers as it found them."""
    import pytest

    from coadapt.cli import interrupts, main

    # Python's own handler to start from (a test runner's worker may have another).
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGALRM)
        seen = []
        monkeypatch.setattr(interrupts, "uninstall", lambda real=interrupts.uninstall: (
            seen.append(signal.getsignal(signal.SIGINT)), real()))  # fmt: skip
        monkeypatch.setattr(sys, "argv", ["coadapt", "cache", "info"])
        with pytest.raises(SystemExit) as info:
            main()
        assert info.value.code == 0, capsys.readouterr().err
        assert seen == [interrupts._interrupt]  # installed while the command ran
        assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGALRM)) == before
    finally:
        signal.signal(signal.SIGINT, outer)


def test_ctrl_c_during_an_extension_import_is_an_interrupt(monkeypatch, capsys) -> None:
    """Ctrl-C while numpy's C extension is being imported reaches the command as an
    ImportError raised from the KeyboardInterrupt: still one line and exit 130; any other
    ImportError is not."""
    import pytest

    from coadapt.cli import main
    from coadapt.runtime import jax_cache

    def interrupted_import() -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise ImportError("numpy._core.multiarray failed to import") from exc

    monkeypatch.setattr(jax_cache, "enable", interrupted_import)
    monkeypatch.setattr(sys, "argv", ["coadapt", "cache", "info"])
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 130
    assert capsys.readouterr().err == (
        "coadapt: interrupted; a run or sweep continues from its checkpoints with --resume\n"
    )

    def broken_import() -> None:
        raise ImportError("no module named nowhere")

    monkeypatch.setattr(jax_cache, "enable", broken_import)
    with pytest.raises(ImportError, match="nowhere"):
        main()
