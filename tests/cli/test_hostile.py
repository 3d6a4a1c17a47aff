"""Hostile input and faults thrown at the CLI: one line and exit 2 for every bad
input, nothing written by a refused run, nothing of the user's deleted, no hang.

The refusals run in-process through the CLI's own ``main()``; one test runs a few of them as
real ``python -m coadapt`` processes, side by side (the exit status, no traceback). The faults
share one training (``fault_run``: 2 worker processes, 1,000 episodes in 50 chunks: long
enough that a kill after the first checkpoint finds the run still going, even with a warm
compile cache on a fast machine, where 40 episodes once ended inside one 50 ms poll). A second
writer is refused while it holds its folder; every worker is killed and ``--retries 1`` reruns
the shards; one worker of the retry is killed and, no retry left, the run fails in one line
instead of waiting forever, leaving no worker behind. Its folder then serves the resume,
damaged-checkpoint and render cases. The numerical guard has one short in-process training
of its own.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import coadapt
from coadapt.cli import main
from coadapt.config.load import load_config
from coadapt.config.presets import preset_text
from coadapt.errors import (
    CoadaptError,
    ConfigError,
    NonFiniteError,
    RunError,
    RunFolderError,
    ShardFailed,
    SolverBudgetError,
    UserError,
)
from coadapt.evaluation import optimum
from coadapt.report.tables import TABLE_COLUMNS, _optimal_rows, format_table_one
from coadapt.runtime.worker import check_finite
from coadapt.store import manifest
from coadapt.store.checkpoints import load_checkpoint
from tests.helpers import (
    SMALL_RUN,
    assert_optimum_unknown,
    assert_refused,
    ended_within,
    run_main,
)

#: 40 episodes of one algorithm, 2 seeds (one shard per worker), in chunks of 20: SMALL_RUN
#: with VDN and the malfunction at episode 20, both data, so the same compiled program.
SMALL = [
    *SMALL_RUN,
    "algorithms=['vdn']",
    "malfunctions=[{agent='agent_3', type='immobile', episode=20}]",
]
SMALL_ARGS = ["--preset", "paper", *(a for o in SMALL for a in ("--set", o))]
#: The faulty training: as SMALL, but 1,000 episodes (see the module docstring).
FAULT_EPISODES = 1000
FAULT_ARGS = [*SMALL_ARGS, "--set", f"episodes={FAULT_EPISODES}"]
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
        ("relations.before=[[true, false, 1]]", ("relations.before", "unknown agent id True")),
        ("learning=1", ("learning", "expected a table of keys", "--set learning.KEY=VALUE")),
        ("seeds=" + "[" * 600 + "]" * 600, ("--set value", "nested too deeply")),
        ("relations.before=" + "[" * 300 + "]" * 300, ("nested too deeply",)),
        ("seeds=3\nnosuchkey=1", ("holds a line break", "one key=value per --set")),
        ("epi\nsodes=5", ("epi\\nsodes", "unknown key")),  # escaped: still one line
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


def test_python_api_raises_coadapt_errors() -> None:
    with pytest.raises(ConfigError, match="not NoneType"):
        coadapt.train(None)
    with pytest.raises(ConfigError, match=r"not str.*load_config\(preset='tiny'\)"):
        coadapt.train("tiny")
    with pytest.raises(ConfigError, match="seeds"):
        coadapt.train({"seeds": True})
    assert issubclass(ConfigError, CoadaptError)


def test_the_error_types_say_who_is_at_fault() -> None:
    """The user's errors (exit 2) and the run's (exit 1) are two branches of CoadaptError."""
    for user in (ConfigError, RunFolderError, SolverBudgetError):
        assert issubclass(user, UserError) and not issubclass(user, RunError), user
    for run in (ShardFailed, NonFiniteError):
        assert issubclass(run, RunError) and not issubclass(run, UserError), run
    assert issubclass(UserError, CoadaptError) and issubclass(RunError, CoadaptError)
    assert not issubclass(RunError, ValueError)  # a failed run is not a bad value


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
    deep = tmp_path / "deep.toml"  # 1.2 KB; Python's TOML parser recurses per level
    deep.write_text("relations.before = " + "[" * 600 + "]" * 600 + "\n")
    cases = [
        (("config", "validate", deep), ("deep.toml", "too deeply")),
        (("train", "--config", deep), ("deep.toml", "too deeply")),
        (("config", "validate", binary), ("not UTF-8",)),
        (("train", "--config", binary), ("not UTF-8",)),
        (("config", "validate", folder), ("is a folder",)),
        (("config", "validate", "/dev/null"), ("not a regular file",)),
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
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "a-file",
        "binary.toml",
        "deep.toml",
        "folder",
    ]


@pytest.mark.slow
def test_refusals_through_the_real_entry_point(cli_env: dict, tmp_path: Path) -> None:
    """``python -m coadapt`` itself: exit status 2, one line, no traceback, nothing written,
    for one case of each class (the processes run side by side)."""
    layout = tmp_path / "layout.txt"
    layout.write_bytes(bytes(range(256)))
    mine = _users_folder(tmp_path / "mine")
    cases = [
        (("train", "--preset", "tiny", "--set", "seeds=1e20", "--out", tmp_path / "r"),
         ("seeds", "whole number")),
        (("env", "show", "--layout", layout), ("not UTF-8",)),
        (("train", "--preset", "tiny", "--out", mine, "--force"), ("no manifest.json",)),
        (("train", "--preset", "tiny", "--out", tmp_path / "mine" / "report.html" / "x"),
         ("is a file, not a folder",)),
        # JAX's own variables: refused as it is imported (not as some config key's error), or
        # at its first op (a backend this machine lacks).
        (("train", "--preset", "tiny", "--out", tmp_path / "j"),
         ("JAX_COMPILATION_CACHE_MAX_SIZE='abc'", "unset it"),
         {"JAX_COMPILATION_CACHE_MAX_SIZE": "abc"}),
        (("env", "show"), ("JAX_ENABLE_X64='maybe'",), {"JAX_ENABLE_X64": "maybe"}),
        (("env", "show"), ("backend 'nope'", "set JAX_PLATFORMS to cpu"), {"JAX_PLATFORMS": "nope"}),
        # An empty path is not the current folder, and a line break is no part of a name.
        (("train", "--preset", "tiny", "--out", ""), ("'--out'", "is empty; give a path")),
        (("train", "--preset", "tiny", "--out", tmp_path / "a\nb"),
         ("holds a control character",)),
        (("evaluate", ""), ("is empty",)),
        (("env", "show", "--layout", ""), ("--layout is empty",)),
    ]  # fmt: skip
    processes = [
        subprocess.Popen(
            [sys.executable, "-m", "coadapt", *map(str, case[0])],
            env={**cli_env, **(case[2] if len(case) > 2 else {})},
            cwd=tmp_path,  # where an empty --out would land
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for case in cases
    ]
    for process, (_, needles, *_) in zip(processes, cases, strict=True):
        _, err = process.communicate(timeout=300)
        assert_refused(process.returncode, err, *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["layout.txt", "mine"]
    assert (mine / "report.html").read_text() == "mine"


def test_a_local_engine_option_on_ray_is_refused_not_ignored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    args = (
        "train",
        "--preset",
        "tiny",
        "--engine",
        "ray",
        "--retries",
        "2",
        "--out",
        tmp_path / "r",
    )
    code, _, err = run_main(monkeypatch, capsys, *args)
    assert_refused(code, err, "--retries is the local engine's", "--max-retries")
    assert list(tmp_path.iterdir()) == []


# ----- --force deletes only what a run wrote ----------------------------------------------------
def _users_folder(root: Path) -> Path:
    """A folder that looks like a run (config.toml, report.html, figures/, checkpoints/) but
    is the user's."""
    for name in ("config.toml", "report.html", "figures/plot.png", "checkpoints/notes.txt"):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text("mine")
    return root


def test_force_never_deletes_the_users_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's case: neither the refusal nor --force touches a folder of the user's."""
    mine = _users_folder(tmp_path / "mine")
    before = {p: p.read_text() for p in mine.rglob("*") if p.is_file()}
    train = ("train", "--preset", "tiny", "--out", mine)
    code, _, err = run_main(monkeypatch, capsys, *train)
    assert_refused(code, err, "holds a run", "--resume")
    assert "--force" not in err  # no manifest: nothing to advise deleting
    code, _, err = run_main(monkeypatch, capsys, *train, "--force")
    assert_refused(code, err, "no manifest.json", "deletes nothing")
    # With a manifest (a real run's folder) and one file of the user's: refused, named.
    manifest.record(mine, [mine / "config.toml", mine / "report.html"])
    code, _, err = run_main(monkeypatch, capsys, *train, "--force")
    assert_refused(code, err, "'checkpoints/notes.txt'")
    assert {p: p.read_text() for p in before} == before


def test_a_folder_of_other_files_is_never_advised_force(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    code, _, err = run_main(monkeypatch, capsys, "train", "--preset", "tiny", "--out", tmp_path)
    assert_refused(code, err, "holds no coadapt run")
    assert "--force" not in err


# ----- the numerical guard, the solver's budget ---------------------------------------------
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


#: One Adam step of lr 1e30 after episode 0 (its TD loss from the initial, finite network):
#: the parameters are then about 1e30, still finite (float32), so the checkpoint after episode
#: 0 is good; episode 1's Q-values overflow and its TD loss is not finite.
HUGE_LR = ["learning.lr=1e30", "learning.updates_per_episode=1", "run.chunk_episodes=1"]


@pytest.mark.slow
def test_a_non_finite_loss_stops_training_in_one_line_and_keeps_the_last_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    extra = [a for o in HUGE_LR for a in ("--set", o)]
    code, _, err = run_main(
        monkeypatch, capsys, "train", *SMALL_ARGS, *extra, "--out", out, "--workers", "1"
    )
    assert code == 1 and "Traceback" not in err, err  # the run's error, not the user's
    last = err.strip().splitlines()[-1]
    assert re.fullmatch(
        r"coadapt: error: vdn seed [01]: the TD loss became non-finite \(NaN or inf\) at episode "
        r"1; training stopped, the last good checkpoint \(episode 1\) is kept; lower "
        r"learning.lr or set learning.grad_clip_norm, then rerun with --force",
        last,
    ), last
    meta, _, metrics = load_checkpoint(out / "checkpoints" / "vdn" / "seeds-0-1.npz")
    assert meta["episodes_done"] == 1 and np.isfinite(metrics["loss"]).all()
    assert not (out / "table.csv").exists() and not (out / "report.html").exists()


@pytest.mark.slow
def test_the_solver_budget_marks_the_optimum_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    from coadapt import solver
    from coadapt.env import core

    params = core.make_params("paper", 25, None, 10.0, 1.0)
    with pytest.raises(SolverBudgetError, match="max_states=10"):
        solver.solve(params, max_states=10)
    with pytest.raises(SolverBudgetError, match="0.001 s budget"):
        solver.solve(params, max_seconds=0.001)
    config = load_config(preset="tiny", overrides=["env.max_steps=24"])  # a fresh instance
    monkeypatch.setattr(optimum, "MAX_STATES", 10)
    optimum._solve_cached.cache_clear()
    try:
        rows = assert_optimum_unknown(config, "max_states=10")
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


# ----- faults: a second writer, every worker killed, a killed worker, a damaged checkpoint ----
def _workers(pid: int) -> set[int]:
    """The worker processes of a run: its spawned children that have loaded XLA (not the
    manager). A child between its fork and its exec still maps the driver's own XLA: the
    spawn command line tells it apart (killing one such, the next manager, once made the run
    abort as it retried)."""
    found = set()
    children = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children += (task / "children").read_text().split()
        except OSError:
            pass
    for child in children:
        try:
            spawned = b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes()
            if spawned and "jaxlib" in Path(f"/proc/{child}/maps").read_text():
                found.add(int(child))
        except OSError:
            pass
    return found


def _wait_for(
    condition: Callable[[], object], process: subprocess.Popen[str], stderr: Path,
    timeout: float = 300,
) -> None:  # fmt: skip
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, stderr.read_text()[-3000:]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _main(*args: str | Path) -> tuple[int, str]:
    """The CLI's ``main()`` in this process (where no function-scoped fixture reaches): (exit
    status, stderr)."""
    argv, err = sys.argv, io.StringIO()
    sys.argv = ["coadapt", *map(str, args)]
    try:
        with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_info:
            main()
    finally:
        sys.argv = argv
    code = exit_info.value.code
    return (code if isinstance(code, int) else 1), err.getvalue()


@dataclass
class FaultRun:
    """What the shared faulty training saw (see the module docstring)."""

    out: Path
    pid: int
    second_writer: tuple[int, str]
    returncode: int
    stderr: str
    left_behind: set[int]  # worker PIDs still alive once the run had ended


@pytest.fixture(scope="module")
def fault_run(cli_env: dict, tmp_path_factory: pytest.TempPathFactory) -> FaultRun:
    if not Path("/proc/self/task").is_dir():
        pytest.skip("needs Linux /proc")
    out = tmp_path_factory.mktemp("faults") / "run"
    # stderr to a file, not a pipe: a worker left behind by a broken run would hold a pipe
    # open, and reading it would then wait forever instead of failing the test.
    stderr = out.with_name("stderr.txt")
    with stderr.open("w") as stderr_file:
        run = subprocess.Popen(
            [sys.executable, "-m", "coadapt", "train", *FAULT_ARGS, "--out", str(out),
             "--workers", "2", "--retries", "1"],
            env=cli_env, stdout=subprocess.DEVNULL, stderr=stderr_file, text=True,
        )  # fmt: skip
    try:
        lock = out / manifest.LOCK
        _wait_for(lambda: lock.is_file() and lock.read_text().strip() != "", run, stderr)
        # A second writer (this process), even with --force, is refused while the first holds
        # the folder.
        second = _main("train", *FAULT_ARGS, "--out", out, "--force")
        # Every worker killed once the first chunk's checkpoints have landed (so the retry
        # continues from them): --retries 1 reruns both shards in a fresh pool.
        first = out / "checkpoints" / "vdn" / "seeds-0-0.npz"
        _wait_for(lambda: first.is_file() and len(_workers(run.pid)) == 2, run, stderr)
        killed = _workers(run.pid)
        for pid in killed:
            os.kill(pid, signal.SIGKILL)
        # One worker of the retry killed: no retry is left, the run fails in one line.
        retry: set[int] = set()

        def retry_started() -> set[int]:
            retry.clear()
            retry.update(_workers(run.pid) - killed)
            return retry

        _wait_for(retry_started, run, stderr)
        with contextlib.suppress(ProcessLookupError):  # gone meanwhile: the asserts tell why
            os.kill(min(retry), signal.SIGKILL)
        run.wait(timeout=300)
        left_behind = {pid for pid in retry if not ended_within([pid], 2.0)}
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    return FaultRun(out, run.pid, second, run.returncode, stderr.read_text(), left_behind)


def test_a_second_writer_is_refused_with_the_holders_pid(fault_run: FaultRun) -> None:
    assert_refused(*fault_run.second_writer, f"PID {fault_run.pid}", "in use")


def test_every_worker_killed_is_retried_then_a_killed_worker_fails_in_one_line(
    fault_run: FaultRun,
) -> None:
    err = fault_run.stderr
    assert fault_run.returncode == 1, err[-3000:]  # the run's error, not the user's
    assert "was killed (SIGKILL" in err and "retrying the unfinished shards (1 of 1)" in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("coadapt: error: shard vdn/seeds-") and "--resume" in last
    assert "was killed (SIGKILL" in last and "Traceback" not in err
    assert not (fault_run.out / "table.csv").exists()
    assert not fault_run.left_behind, "the failed run left workers running"
    assert (
        manifest.foreign_file(fault_run.out, manifest.read_manifest(fault_run.out) or set()) is None
    )


def test_resume_after_a_dead_worker_finishes_the_run(
    fault_run: FaultRun,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "run"
    shutil.copytree(fault_run.out, out)
    code, stdout, err = run_main(
        monkeypatch, capsys, "train", *FAULT_ARGS, "--out", out, "--workers", "2", "--resume"
    )
    assert code == 0, err[-3000:]
    assert "Table I" in stdout and (out / "table.csv").is_file()
    for shard in ("seeds-0-0.npz", "seeds-1-1.npz"):
        meta = load_checkpoint(out / "checkpoints" / "vdn" / shard)[0]
        assert meta["episodes_done"] == FAULT_EPISODES
    assert manifest.foreign_file(out, manifest.read_manifest(out) or set()) is None


def test_a_damaged_checkpoint_is_refused_on_resume(
    fault_run: FaultRun,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(fault_run.out, copy)
    # Whichever shard got a checkpoint before the kills (the other may have none yet).
    shards = sorted((copy / "checkpoints" / "vdn").glob("seeds-*.npz"))
    checkpoint = next(p for p in shards if p.name.count(".") == 1)
    data = checkpoint.read_bytes()
    checkpoint.write_bytes(data[: len(data) // 2])
    code, _, err = run_main(
        monkeypatch, capsys, "train", *FAULT_ARGS, "--out", copy, "--workers", "2", "--resume"
    )
    assert_refused(code, err, "corrupt or unreadable", checkpoint.name)
    assert checkpoint.read_bytes() == data[: len(data) // 2]  # left as it was


def test_render_refuses_a_folder_as_the_gif(
    fault_run: FaultRun,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # (An unwritable --gif is an OSError at the write, after the episode is rendered: the
    # file-system cases above cover that path without a rendering.)
    folder = tmp_path / "gifs"
    folder.mkdir()
    for extra in ((), ("--force",)):
        code, _, err = run_main(
            monkeypatch, capsys, "render", fault_run.out, "--gif", folder, *extra
        )
        assert_refused(code, err, "is a folder")
    assert list(folder.iterdir()) == []
    # Not a .gif: refused, --force or not, so a run's own files are never overwritten.
    config = fault_run.out / "config.toml"
    before = config.read_bytes()
    for target in (config, tmp_path / "x.png"):
        code, _, err = run_main(
            monkeypatch, capsys, "render", fault_run.out, "--gif", target, "--force"
        )
        assert_refused(code, err, "does not end in .gif")
    assert config.read_bytes() == before and not (tmp_path / "x.png").exists()
