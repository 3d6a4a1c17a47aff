"""Helpers of the tests (plain functions and shared constants; the fixtures are in conftest.py)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from coadapt.cli import main

#: A run small enough to train in seconds: one algorithm, 2 seeds, 40 episodes in chunks of
#: 20 that also end at the malfunction (20, 30, 40), all from one compiled program.
SMALL_RUN = [
    "episodes=40",
    "seeds=2",
    "algorithms=['ca-vdn']",
    "network.hidden=[16]",
    "learning.buffer_size=200",
    "learning.updates_per_episode=2",
    "exploration.decay_episodes=10",
    "evaluation.test_every=10",
    "trigger.mode='oracle'",
    "malfunctions=[{agent='agent_3', type='immobile', episode=30}]",
    "run.chunk_episodes=20",
]


def coadapt(*args: str | Path, env: dict, timeout: float = 900) -> subprocess.CompletedProcess:
    """``python -m coadapt ARGS`` in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "coadapt", *map(str, args)],
        env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def run_main(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str | Path
) -> tuple[int, str, str]:
    """The CLI's ``main()`` in-process: (exit status, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["coadapt", *map(str, args)])
    with pytest.raises(SystemExit) as exit_info:
        main()
    captured = capsys.readouterr()
    code = exit_info.value.code
    return (code if isinstance(code, int) else 1), captured.out, captured.err


def assert_refused(code: int, err: str, *needles: str) -> None:
    """Exit status 2 and one stderr line, no traceback, that names the problem."""
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("coadapt: error: ")
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (Linux ``/proc``): a zombie, ended but not yet reaped
    by whichever process adopted it, counts as ended."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def ended_within(pids: list[int], seconds: float) -> bool:
    """Whether every process in ``pids`` has ended within ``seconds``: a process whose pipes
    have closed may still be tearing down for a few milliseconds before ``/proc`` says so."""
    deadline = time.monotonic() + seconds
    while any(process_alive(pid) for pid in pids):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def exit_at_once(*_: object) -> None:
    """A process initializer that ends its process before it serves anything (a manager
    killed as it starts)."""
    import os

    os._exit(1)


def assert_optimum_unknown(config: object, reason: str) -> dict:
    """``config``'s exact optimum is past the solver's budget: the run's note names ``reason``,
    there are no optimal returns, and Table I gets an unknown row for both phases."""
    from coadapt.evaluation import optimum

    note = optimum.solver_note(config)  # type: ignore[arg-type]
    assert note is not None and reason in note
    assert optimum.optimal_returns(config) is None  # type: ignore[arg-type]
    rows = optimum.unknown_optimum(config)  # type: ignore[arg-type]
    assert rows is not None and set(rows) == {"before", "after"}
    return rows
