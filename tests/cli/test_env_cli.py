"""``coadapt env show | demo | solve``: output, the --json schema and one-line errors."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt import cli
from coadapt.env import core
from coadapt.relations import parse_relations
from coadapt.solver import instance as solver_instance
from tests.helpers import assert_refused

TINY = "0.*/*.1"  # a 2x3 grid, rows separated by '/'
_step = jax.jit(core.step)


def run_cli(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str
) -> tuple[int, str, str]:
    """Run ``coadapt ARGS`` in-process through :func:`coadapt.cli.main`: (status, out, err)."""
    monkeypatch.setattr(sys, "argv", ["coadapt", *args])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    captured = capsys.readouterr()
    code = exit_info.value.code
    return (0 if code is None else int(code)), captured.out, captured.err


def untimed(text: str) -> str:
    return re.sub(r"[0-9.]+ s\)", "s)", text)


def test_solve_json_schema_on_the_paper_layout(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out, err = run_cli(monkeypatch, capsys, "env", "solve", "--json")
    assert status == 0, err
    data = json.loads(out)  # exactly one JSON object: nothing else on stdout
    assert set(data) == {"team_return", "agent_returns", "length", "plan"}
    assert list(data["agent_returns"]) == ["agent_0", "agent_1", "agent_2", "agent_3"]
    assert data["agent_returns"] == {f"agent_{k}": 6.0 for k in range(4)}
    assert data["team_return"] == 24.0
    assert data["length"] == len(data["plan"]) == 2
    assert all(len(joint) == 4 and all(0 <= a <= 4 for a in joint) for joint in data["plan"])


@pytest.mark.slow
def test_solve_json_plan_replays_to_its_returns(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ("env", "solve", "--layout", TINY, "--max-steps", "3", "-m", "agent_1:immobile")
    status, out, err = run_cli(monkeypatch, capsys, *args, "--json")
    assert status == 0, err
    data = json.loads(out)
    params = core.make_params("0.*\n*.1", max_steps=3, malfunctions={"agent_1": "immobile"})
    key = jax.random.PRNGKey(0)
    _, state = core.reset(key, params)
    total = np.zeros(2)
    for joint in data["plan"]:
        _, state, rewards, *_ = _step(key, state, jnp.asarray(joint, jnp.int32), params)
        total += np.asarray(rewards)
    assert data["agent_returns"] == {"agent_0": total[0], "agent_1": total[1]}
    assert data["team_return"] == pytest.approx(total.sum())


def test_solve_weights_change_the_objective(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ("env", "solve", "--layout", "0*1/2*3", "--max-steps", "4", "--json")
    status, out, _ = run_cli(monkeypatch, capsys, *base)
    plain = json.loads(out)
    status_w, out_w, err_w = run_cli(monkeypatch, capsys, *base, "--weights", "support:agent_3")
    assert status == status_w == 0, err_w
    supported = json.loads(out_w)
    # Here the plain optimum (team 20) leaves agent_3 at 10; the supported objective counts
    # agent_3's reward once per agent, so the solver gives it both resources instead.
    assert supported["plan"] != plain["plan"]
    assert supported["agent_returns"]["agent_3"] > plain["agent_returns"]["agent_3"]
    assert supported["team_return"] < plain["team_return"]
    weights = parse_relations("support:agent_3", 4).weights

    def objective(result: dict) -> float:
        rewards = np.array([result["agent_returns"][f"agent_{j}"] for j in range(4)])
        return float((weights @ rewards).sum())

    assert objective(supported) > objective(plain)


@pytest.mark.slow
def test_solve_prints_frames_and_returns(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ("env", "solve", "--layout", TINY, "-m", "1:one-way:left")
    status, out, err = run_cli(monkeypatch, capsys, *args)
    assert status == 0, err
    assert "malfunctions: agent_1 one-way:left; weights: self" in out
    assert "0.*\n*.1\nstep 0/25" in out  # the first frame is the layout
    assert "-- actions: agent_0 " in out
    assert "agent_0 (blue): " in out and "agent_1 (red): " in out
    assert "Team return " in out and "length " in out


def big_layout(size: int = 50) -> str:
    """A size x size layout as '/'-separated rows: four agents in the middle, resources in the
    corners, out of reach in 25 steps (the search must go through every level)."""
    rows = [["."] * size for _ in range(size)]
    for r, c in ((0, 0), (0, size - 1), (size - 1, 0), (size - 1, size - 1)):
        rows[r][c] = "*"
    middle = size // 2
    for k, (r, c) in enumerate(
        [(middle - 1, middle - 1), (middle - 1, middle), (middle, middle - 1), (middle, middle)]
    ):
        rows[r][c] = str(k)
    return "/".join("".join(row) for row in rows)


@pytest.mark.slow
def test_solve_refuses_within_its_time_budget(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's case, shortened: a 50x50 grid with four agents and a 3 s budget."""
    from tests.solver.test_solver import TIME_SLACK, warm_up

    layout = big_layout()
    warm_up(core.make_params(layout.replace("/", "\n")))  # building and compiling, not timed
    began = time.perf_counter()
    args = ("env", "solve", "--layout", layout, "--max-seconds", "3")
    status, out, err = run_cli(monkeypatch, capsys, *args)
    elapsed = time.perf_counter() - began
    assert status == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("coadapt: error: the exact solver hit its time budget (3 s budget")
    assert lines[0].endswith("raise max_seconds (--max-seconds)")
    assert elapsed <= 3 * 1.1 + TIME_SLACK, elapsed


def test_solve_progress_names_the_phase_and_the_budget(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(solver_instance, "PROGRESS_EVERY", 0.0)  # report at every check
    status, out, err = run_cli(monkeypatch, capsys, "env", "solve", "--layout", TINY, "--json")
    assert status == 0, err
    json.loads(out)  # progress goes to stderr only
    lines = err.strip().splitlines()
    line = r"(building|compiling|searching|replaying): \d+ states expanded in \d+ s"
    # The default budgets are stated: 2,000,000 states and 120 s.
    assert lines and all(
        re.fullmatch(line + r" \(budget 2000000 states, 120 s\)", text) for text in lines
    ), err
    assert {"building", "searching", "replaying"} <= {text.split(":")[0] for text in lines}
    status, _, err = run_cli(
        monkeypatch, capsys, "env", "solve", "--layout", TINY, "--max-seconds", "inf",
        "--max-states", "100000", "--json",
    )  # fmt: skip
    assert status == 0, err
    assert "(budget 100000 states, inf s)" in err


def test_show_prints_the_layout(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out, _ = run_cli(monkeypatch, capsys, "env", "show")
    assert status == 0
    assert out.startswith("*..*\n.01.\n.23.\n*..*\nstep 0/25")


@pytest.mark.slow
def test_demo_runs_on_a_small_layout(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out, err = run_cli(monkeypatch, capsys, "env", "demo", "--layout", TINY, "--seed", "3")
    assert status == 0, err
    assert "A uniformly random rollout (seed 3)" in out
    assert "Exact optimum, no malfunction: team return" in out
    assert "Exact optimum, agent_1 immobile: team return" in out
    # Seeded: the same seed prints the same thing (but for the timings).
    again = run_cli(monkeypatch, capsys, "env", "demo", "--layout", TINY, "--seed", "3")[1]
    assert untimed(again) == untimed(out)
    other = run_cli(monkeypatch, capsys, "env", "demo", "--layout", TINY, "--seed", "4")[1]
    assert "A uniformly random rollout (seed 4)" in other


@pytest.mark.parametrize(
    "args, message",
    [
        (["--layout", "nope"], "unknown layout"),
        (["--malfunction", "agent_3"], "bad --malfunction"),
        (["--malfunction", "agent_3:broken"], "unknown malfunction"),
        (["--malfunction", "agent_9:immobile"], "unknown agent id 'agent_9'"),
        (["--malfunction", "agent_3:erratic:0.3"], "erratic"),
        (["--weights", "support:agent_7"], "agent_7"),
        (["--weights", "friends"], "unknown relational network"),
        (["--max-steps", "0"], "max_steps"),
        (["--max-seconds", "0"], "--max-seconds must be a positive number, got 0"),
        (["--max-seconds", "nan"], "--max-seconds must be a positive number, got nan"),
        (["--max-states", "0"], "--max-states must be at least 1, got 0"),
    ],
)
def test_bad_input_is_one_line_and_status_2(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    message: str,
) -> None:
    status, out, err = run_cli(monkeypatch, capsys, "env", "solve", *args)
    assert status == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("coadapt: error: ")
    assert message in lines[0]


@pytest.mark.slow
def test_bad_input_through_the_real_entry_point() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "coadapt", "env", "solve", "-m", "agent_3:erratic:0.5"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1
    assert "erratic" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (("reproduce", "--seeds", "two"), ("'--seeds'", "'coadapt reproduce --help'")),
        (("reproduce", "--seedz", "3"), ("--seedz", "--seeds")),
        (("nosuch",), ("'nosuch'", "'coadapt --help'")),
        (("evaluate",), ("Missing argument", "'coadapt evaluate --help'")),
        (("env", "demo", "--seed"), ("'--seed' requires an argument",)),
    ],
)
def test_usage_errors_are_one_line_naming_the_help(
    args: tuple[str, ...],
    needles: tuple[str, ...],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    status, out, err = run_cli(monkeypatch, capsys, *args)
    assert_refused(status, err, *needles)
    assert out == ""


def test_help_and_a_bare_command_still_print_the_help(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, out, _ = run_cli(monkeypatch, capsys, "env", "--help")
    assert status == 0 and "demo" in out and "solve" in out
    status, out, err = run_cli(monkeypatch, capsys)
    assert status == 2 and "reproduce" in out + err
    # Without rich (TYPER_USE_RICH=0), too: click's plain help.
    plain = subprocess.run(
        [sys.executable, "-m", "coadapt"],
        env={**os.environ, "TYPER_USE_RICH": "0"}, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert plain.returncode == 2 and "reproduce" in plain.stdout + plain.stderr


@pytest.mark.parametrize("seed", ["-1", str(2**32), "99999999999999999999"])
def test_demo_refuses_a_seed_out_of_range(
    seed: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    status, _, err = run_cli(monkeypatch, capsys, "env", "demo", "--seed", seed)
    assert_refused(status, err, "--seed must be between 0 and 4294967295")


def test_ctrl_c_exits_130_with_one_line_saying_how_to_go_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from coadapt.experiment import run

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "run_experiment", interrupted)
    status, _, err = run_cli(
        monkeypatch, capsys, "train", "--preset", "tiny", "--out", str(tmp_path / "run")
    )
    assert status == 130
    assert err.strip().splitlines() == [
        "coadapt: interrupted; a run or sweep continues from its checkpoints with --resume"
    ]
