"""Hostile input and faults thrown at the CLI (issue 9): one line and exit 2 for every bad
input, nothing written by a refused run, nothing of the user's deleted, no hang.

Most cases are refused before any training, in-process through the CLI's own ``main()``; each
class also has a real subprocess case. The fault cases share one short training (2 worker
processes, 40 episodes): a second writer is refused while it holds its folder, a worker is
killed and ``--retries`` reruns its shard; a second run has every worker killed and must fail
in one line instead of waiting forever.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import coadapt
from coadapt.errors import CoadaptError, ConfigError, NonFiniteError, SolverBudgetError
from coadapt.experiment import manifest, optimum
from coadapt.experiment.config import load_config, preset_text
from coadapt.experiment.shards import check_finite
from coadapt.report.tables import TABLE_COLUMNS, _optimal_rows, format_table_one
from tests.helpers import assert_refused, run_main
from tests.helpers import coadapt as run_cli

#: 40 episodes of one algorithm, 2 seeds (one shard per worker), in chunks of 10.
SMALL = [
    "episodes=40",
    "seeds=2",
    "algorithms=['ca-vdn']",
    "network.hidden=[16]",
    "learning.buffer_size=200",
    "learning.updates_per_episode=2",
    "exploration.decay_episodes=10",
    "evaluation.test_every=10",
    "trigger.mode='oracle'",
    "malfunctions=[{agent='agent_3', type='immobile', episode=20}]",
    "run.chunk_episodes=10",
]
TWO_AT_ONCE = (
    "malfunctions=[{agent='agent_3', type='immobile', episode=100},"
    " {agent='agent_3', type='one-way:up', episode=100}]"
)


# ----- one validation: config validate and train agree ----------------------------------------
@pytest.mark.parametrize(
    ("override", "needles"),
    [
        ("seeds=true", ("seeds", "whole number", "True")),
        ("seeds=1e20", ("seeds", "whole number")),
        ("seeds=100000", ("seeds", "10000")),
        ("learning.lr=inf", ("learning.lr", "finite")),
        ("env.resource_reward=nan", ("env.resource_reward", "finite")),
        ("learning.lr='1e-3'", ("learning.lr", "expected a number")),
        ("network.share_parameters=1", ("network.share_parameters", "true or false")),
        ("episodes=100", ("malfunctions.0.episode", "not before the end of training")),
        ("exploration.eps_start=0.01", ("exploration.eps_end", "eps_start")),
        ("learning.buffer_size=3", ("learning.buffer_size", "one episode")),
        (TWO_AT_ONCE, ("malfunctions.1", "two malfunctions at episode 100")),
        ("algorithms=['vdn', 'VDN']", ("algorithms", "listed twice")),
        ("relations.before='bogus'", ("relations.before", "unknown relational network")),
        ("name='../../x'", ("name", "would leave the output folder")),
        ("name='/etc/x'", ("name", "would leave the output folder")),
        ("name='" + "n" * 300 + "'", ("name", "too long")),
    ],
)
def test_validate_and_train_refuse_the_same_configs(
    override: str,
    needles: tuple[str, ...],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = tmp_path / "exp.toml"
    path.write_text(preset_text("tiny"))
    code, _, err = run_main(monkeypatch, capsys, "config", "validate", path, "--set", override)
    assert_refused(code, err, *needles)
    out = tmp_path / "run"
    monkeypatch.chdir(tmp_path)  # a bad name must not escape runs/ either
    code, _, err = run_main(
        monkeypatch, capsys, "train", "--config", path, "--out", out, "--set", override
    )
    assert_refused(code, err, *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exp.toml"]  # nothing written


def test_a_refused_config_in_a_subprocess_is_one_line(cli_env: dict, tmp_path: Path) -> None:
    result = run_cli(
        "train", "--preset", "tiny", "--set", "seeds=1e20", "--out", tmp_path / "r", env=cli_env
    )
    assert_refused(result.returncode, result.stderr, "seeds", "whole number")
    assert not (tmp_path / "r").exists()


def test_python_api_raises_coadapt_errors() -> None:
    with pytest.raises(ConfigError, match="not NoneType"):
        coadapt.train(None)
    with pytest.raises(ConfigError, match=r"not str.*load_config\(preset='tiny'\)"):
        coadapt.train("tiny")
    with pytest.raises(ConfigError, match="seeds"):
        coadapt.train({"seeds": True})
    assert issubclass(ConfigError, CoadaptError)


# ----- files: every OSError and UnicodeError is one line -------------------------------------
def test_file_system_errors_are_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00\x81 seeds = 2\n\x00")
    folder = tmp_path / "folder"
    folder.mkdir()
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    cases = [
        (("config", "validate", binary), ("not UTF-8",)),
        (("train", "--config", binary), ("not UTF-8",)),
        (("config", "validate", folder), ("is a folder",)),
        (("train", "--config", folder), ("is a folder",)),
        (("env", "show", "--layout", folder), ("is a folder",)),
        (("env", "show", "--layout", binary), ("not UTF-8",)),
        (("train", "--preset", "tiny", "--out", a_file / "run"), ("is a file, not a folder",)),
        (("train", "--preset", "tiny", "--out", a_file), ("is a file",)),
        (("train", "--preset", "tiny", "--out", tmp_path / ("x" * 300)), ("too long",)),
        # A read-only file system, whoever runs the tests (chmod does not stop root).
        (("train", "--preset", "tiny", "--out", "/sys/coadapt-run"), ("/sys/coadapt-run",)),
    ]
    for args, needles in cases:
        code, _, err = run_main(monkeypatch, capsys, *args)
        assert_refused(code, err, *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "binary.toml", "folder"]


def test_a_binary_layout_in_a_subprocess_is_one_line(cli_env: dict, tmp_path: Path) -> None:
    layout = tmp_path / "layout.txt"
    layout.write_bytes(bytes(range(256)))
    result = run_cli("env", "show", "--layout", layout, env=cli_env)
    assert_refused(result.returncode, result.stderr, "not UTF-8")


def test_render_refuses_a_folder_or_an_unwritable_gif(
    tiny_run: Path, cli_env: dict, tmp_path: Path
) -> None:
    folder = tmp_path / "gifs"
    folder.mkdir()
    for extra in ((), ("--force",)):
        result = run_cli("render", tiny_run, "--gif", folder, *extra, env=cli_env)
        assert_refused(result.returncode, result.stderr, "is a folder")
    result = run_cli("render", tiny_run, "--gif", "/sys/coadapt.gif", env=cli_env)
    assert_refused(result.returncode, result.stderr, "/sys/coadapt.gif")
    assert list(folder.iterdir()) == []


# ----- --force deletes only what a run wrote ----------------------------------------------------
def test_force_never_deletes_the_users_files(cli_env: dict, tmp_path: Path) -> None:
    """The issue's case: a folder that looks like a run (config.toml, report.html, figures/,
    checkpoints/) but is the user's. Neither the refusal nor --force touches it."""
    mine = tmp_path / "mine"
    for name in ("config.toml", "report.html", "figures/plot.png", "checkpoints/notes.txt"):
        (mine / name).parent.mkdir(parents=True, exist_ok=True)
        (mine / name).write_text("mine")
    before = {p: p.read_text() for p in mine.rglob("*") if p.is_file()}
    result = run_cli("train", "--preset", "tiny", "--out", mine, env=cli_env)
    assert_refused(result.returncode, result.stderr, "holds a run", "--resume")
    assert "--force" not in result.stderr  # no manifest: nothing to advise deleting
    result = run_cli("train", "--preset", "tiny", "--out", mine, "--force", env=cli_env)
    assert_refused(result.returncode, result.stderr, "no manifest.json", "deletes nothing")
    # With a manifest (a real run's folder) and one file of the user's: refused, named.
    manifest.record(mine, [mine / "config.toml", mine / "report.html"])
    result = run_cli("train", "--preset", "tiny", "--out", mine, "--force", env=cli_env)
    assert_refused(result.returncode, result.stderr, "'checkpoints/notes.txt'")
    assert {p: p.read_text() for p in before} == before


def test_a_folder_of_other_files_is_never_advised_force(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    code, _, err = run_main(monkeypatch, capsys, "train", "--preset", "tiny", "--out", tmp_path)
    assert_refused(code, err, "holds no coadapt run")
    assert "--force" not in err


# ----- a damaged checkpoint, a non-finite loss, the solver's budget ---------------------------
def test_a_damaged_checkpoint_is_refused_on_resume(
    tiny_run: Path, cli_env: dict, tmp_path: Path
) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_run, copy)
    checkpoint = sorted((copy / "checkpoints").rglob("seeds-*-*.npz"))[0]
    data = checkpoint.read_bytes()
    checkpoint.write_bytes(data[: len(data) // 2])
    result = run_cli("reproduce", "--preset", "tiny", "--out", copy, "--resume", env=cli_env)
    assert_refused(result.returncode, result.stderr, "corrupt or unreadable", checkpoint.name)
    assert checkpoint.read_bytes() == data[: len(data) // 2]  # left as it was


def test_the_numerical_guard_names_algorithm_seed_and_episode() -> None:
    loss = np.zeros((10, 3), np.float32)
    loss[4, 2] = np.nan
    params = [np.zeros((3, 5), np.float32)]
    with pytest.raises(NonFiniteError, match=r"^vdn seed 7: the TD loss .* at episode 24; .*kept"):
        check_finite("vdn", [5, 6, 7], 20, {"loss": loss}, params)
    loss[4, 2] = 0.0
    params[0][1, 3] = np.inf
    with pytest.raises(NonFiniteError, match=r"seed 6: the network parameters .* first checkpoint"):
        check_finite("vdn", [5, 6, 7], 0, {"loss": loss}, params)
    params[0][1, 3] = 0.0
    check_finite("vdn", [5, 6, 7], 0, {"loss": loss}, params)  # all finite: nothing raised


def test_the_solver_budget_marks_the_optimum_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    from coadapt.env import core, solver

    params = core.make_params("paper", 25, None, 10.0, 1.0)
    with pytest.raises(SolverBudgetError, match="max_states=10"):
        solver.solve(params, max_states=10)
    with pytest.raises(SolverBudgetError, match="0.001 s budget"):
        solver.solve(params, max_seconds=0.001)
    config = load_config(preset="tiny", overrides=["env.max_steps=24"])  # a fresh instance
    monkeypatch.setattr(optimum, "MAX_STATES", 10)
    optimum._solve_cached.cache_clear()
    try:
        note = optimum.solver_note(config)
        assert note is not None and "max_states=10" in note
        assert optimum.optimal_returns(config) is None
        rows = optimum.unknown_optimum(config)
        assert rows is not None and set(rows) == {"before", "after"}
    finally:
        optimum._solve_cached.cache_clear()
        optimum._UNKNOWN.clear()
    labels = ["blue", "red", "orange", "green"]
    table = pd.concat(
        [
            pd.DataFrame(
                [("vdn", a, p, 1.0, 0.5, 1.5, 2) for p in ("before", "after") for a in labels],
                columns=list(TABLE_COLUMNS),
            ),
            _optimal_rows(rows, labels),
        ],
        ignore_index=True,
    )
    shown = format_table_one(table)
    optimal = shown[[c for c in shown.columns if "Optimal" in c]]
    assert optimal.size and (optimal == "unknown").all().all()


# ----- faults: a second writer, a killed worker, every worker killed ---------------------------
def _workers(pid: int) -> list[int]:
    """The worker processes of a run: its children that have loaded XLA (not the manager)."""
    found = []
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    for child in children:
        try:
            if "jaxlib" in Path(f"/proc/{child}/maps").read_text():
                found.append(int(child))
        except OSError:
            pass
    return found


def _start(out: Path, env: dict, *extra: str) -> subprocess.Popen[str]:
    args = ["train", "--preset", "paper", *(a for o in SMALL for a in ("--set", o))]
    return subprocess.Popen(
        [sys.executable, "-m", "coadapt", *args, "--out", str(out), "--workers", "2", *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_for(condition, process: subprocess.Popen[str], timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, process.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_faults_second_writer_killed_worker_and_retries(cli_env: dict, tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = _start(out, cli_env, "--retries", "1")
    try:
        lock = out / manifest.LOCK
        _wait_for(lambda: lock.is_file() and lock.read_text().strip() != "", first)
        # A second writer, even with --force, is refused while the first holds the folder.
        second = subprocess.run(
            [sys.executable, "-m", "coadapt", "train", "--preset", "paper",
             *(a for o in SMALL for a in ("--set", o)), "--out", str(out), "--force"],
            env=cli_env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert_refused(second.returncode, second.stderr, f"PID {first.pid}", "in use")
        # Kill one worker (what the out-of-memory killer does): --retries 1 reruns its shard.
        _wait_for(lambda: len(_workers(first.pid)) == 2, first)
        os.kill(_workers(first.pid)[0], signal.SIGKILL)
        _, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 0, err[-3000:]
    assert "was killed (SIGKILL" in err and "retrying the unfinished shards (1 of 1)" in err
    assert (out / "table.csv").is_file() and "Traceback" not in err
    assert manifest.foreign_file(out, manifest.read_manifest(out) or set()) is None


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_every_worker_killed_fails_in_one_line_without_hanging(
    cli_env: dict, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    run = _start(out, cli_env)
    try:
        _wait_for(lambda: len(_workers(run.pid)) == 2, run)
        for pid in _workers(run.pid):
            os.kill(pid, signal.SIGKILL)
        _, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 2, err[-3000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("coadapt: error: shard ca-vdn/seeds-") and "--resume" in last
    assert "was killed (SIGKILL" in last and "Traceback" not in err
