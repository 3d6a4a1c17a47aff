"""The command line's conventions (issue 23): no value metavar on a flag, listed choices,
did-you-mean on an unknown key, ``--set``/``--json`` on a sweep, ``--json`` results, colour on
a terminal only, a Table I that fits the terminal, and progress that says what it is doing."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import pytest
from rich.console import Console

from coadapt.cli import build_command, env_cmd, reproduce_cmd
from coadapt.config.load import load_config
from coadapt.config.presets import preset_names, preset_summary, shipped_sweep_names
from coadapt.runtime import progress
from tests.helpers import assert_refused, run_main

COMMANDS = [
    ["train"], ["reproduce"], ["evaluate"], ["render"], ["sweep"], ["report"],
    ["config", "list"], ["config", "validate"], ["env", "show"], ["env", "solve"],
]  # fmt: skip


def _help(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], *args: str) -> str:
    monkeypatch.setenv("COLUMNS", "200")
    code, out, err = run_main(monkeypatch, capsys, *args, "--help")
    assert code == 0, err
    return out


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_no_flag_shows_a_value_metavar(
    command: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    text = _help(monkeypatch, capsys, *command)
    assert "<bool>" not in text
    assert re.search(r"--help\s+Show this message", text)


def test_every_flag_of_the_tree_has_an_empty_metavar() -> None:
    def walk(command: object) -> list[object]:
        found = [p for p in command.params if getattr(p, "is_flag", False)]  # type: ignore[attr-defined]
        for sub in getattr(command, "commands", {}).values():
            found += walk(sub)
        return found

    flags = walk(build_command())
    assert len(flags) > 10
    assert all(flag.metavar == "" for flag in flags)  # type: ignore[attr-defined]


def test_choices_and_presets_are_listed(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    train = _help(monkeypatch, capsys, "train")
    assert "<local|ray>" in train
    assert "<csv|tensorboard|wandb|mlflow>" in train
    reproduce = " ".join(_help(monkeypatch, capsys, "reproduce").split())
    for name in preset_names():
        assert name in reproduce
    sweep = " ".join(_help(monkeypatch, capsys, "sweep").split())
    for name in shipped_sweep_names():
        assert name in sweep
    assert "<before|after>" in _help(monkeypatch, capsys, "render")


def test_a_bad_choice_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run_main(monkeypatch, capsys, "train", "--preset", "tiny", "--engine", "foo")
    assert_refused(code, err, "'foo' is not one of 'local', 'ray'")
    assert "Value error" not in err
    code, _, err = run_main(monkeypatch, capsys, "train", "--preset", "tiny", "--logger", "tb")
    assert_refused(code, err, "'tb' is not one of")


@pytest.mark.parametrize(
    ("override", "suggestion"),
    [
        ("learning.lrr=1", "did you mean learning.lr?"),
        ("learnin.lr=1", "did you mean learning?"),
        ("trigger.windw=3", "did you mean trigger.window?"),
        ('malfunctions=[{agent="agent_3",episod=4}]', "did you mean malfunctions.0.episode?"),
    ],
)
def test_an_unknown_key_gets_the_nearest_known_key(
    override: str,
    suggestion: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, _, err = run_main(monkeypatch, capsys, "config", "validate", "quick", "--set", override)
    assert_refused(code, err, "unknown key", suggestion)


def test_an_unknown_key_far_from_any_lists_the_tables_keys(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run_main(
        monkeypatch, capsys, "config", "validate", "quick", "--set", "learning.zzz=1"
    )
    assert_refused(code, err, "unknown key", "this table's keys: lr, adam_eps")


def test_config_list_aligns_whole_sentences(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    code, out, _ = run_main(monkeypatch, capsys, "config", "list")
    assert code == 0
    column = max(map(len, preset_names())) + 2
    lines = out.splitlines()
    assert all(len(line) <= 100 for line in lines)
    starts = [line for line in lines if not line.startswith(" ")]
    assert [line.split()[0] for line in starts] == preset_names()
    assert all(line[column - 1] == " " and line[column] != " " for line in lines)
    joined = " ".join(line[column:] for line in lines)
    for name in preset_names():
        summary = preset_summary(name)
        assert summary.endswith(".") and summary in joined


def _dry_run(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp: Path, *extra: str
) -> dict:
    code, out, err = run_main(
        monkeypatch, capsys, "sweep", "smoke", "--dry-run", "--json", "--out", tmp / "s", *extra
    )
    assert code == 0, err
    return json.loads(out)


def test_sweep_dry_run_json_and_set(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    plain = _dry_run(monkeypatch, capsys, tmp_path)
    assert plain["name"] == "smoke"
    assert plain["shards"] == sum(len(c["shards"]) for c in plain["cells"])
    assert plain["seed_episodes"] == sum(
        len(s["seeds"]) * c["episodes"] for c in plain["cells"] for s in c["shards"]
    )
    changed = _dry_run(monkeypatch, capsys, tmp_path, "--set", "episodes=400")
    assert {c["episodes"] for c in changed["cells"]} == {400}
    # The scenarios still set what they vary.
    assert [c["overrides"] for c in changed["cells"]] == [c["overrides"] for c in plain["cells"]]
    assert not (tmp_path / "s").exists()  # a dry run writes nothing


def test_sweep_refuses_a_bad_set_and_json_without_dry_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "s"
    code, _, err = run_main(
        monkeypatch, capsys, "sweep", "smoke", "--dry-run", "--out", out, "--set", "learning.lrr=1"
    )
    assert_refused(code, err, "--set key 'learning.lrr'", "lr")
    code, _, err = run_main(monkeypatch, capsys, "sweep", "smoke", "--json", "--out", out)
    assert_refused(code, err, "add --dry-run")
    assert not out.exists()


def test_colour_only_on_a_terminal_and_never_under_no_color(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setattr("sys.stdout.isatty", lambda: True)
    assert env_cmd.use_color(None) is True
    assert env_cmd.use_color(False) is False
    monkeypatch.setenv("NO_COLOR", "1")
    assert env_cmd.use_color(None) is False
    assert env_cmd.use_color(True) is True  # asked for explicitly
    monkeypatch.delenv("NO_COLOR")
    monkeypatch.setattr("sys.stdout.isatty", lambda: False)
    assert env_cmd.use_color(None) is False


def test_table_one_splits_by_phase_where_it_does_not_fit() -> None:
    import pandas as pd

    cells = ["-7.00 ± 0.00", "19.00 ± 0.00"]
    frame = pd.DataFrame(
        {f"{phase}: {alg}": cells for phase in ("Before", "After")
         for alg in ("VDN", "CA-VDN", "Optimal")},
        index=pd.Index(["Green", "Team"], name="Agent"),
    )  # fmt: skip
    wide = Console(file=io.StringIO(), width=200)
    assert len(reproduce_cmd.fitting_tables(frame, "Table I", wide)) == 1
    narrow = Console(file=io.StringIO(), width=80)
    tables = reproduce_cmd.fitting_tables(frame, "Table I", narrow)
    assert len(tables) == 2
    narrow.print(*tables)
    text = narrow.file.getvalue()  # type: ignore[attr-defined]
    assert all(len(line) <= 80 for line in text.splitlines())
    assert "before the malfunction" in text and "After the malfunction" in text


def _event(algorithm: str, seeds: list[int], done: int) -> dict:
    return {"algorithm": algorithm, "seeds": seeds, "episodes_done": done, "episodes_total": 1000,
            "advanced": 100, "team_test_reward": 1.0}  # fmt: skip


def test_progress_says_compiling_and_counts_no_forked_prefix_as_speed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    config = load_config(preset="tiny", overrides=["episodes=1000", "malfunctions=[]"])
    clock = iter([10.0, 11.0, 12.0, 13.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    console = Console(file=io.StringIO(), width=200, force_terminal=True, color_system=None)
    display = progress.ProgressDisplay(config, [[0], [1]], console=console)
    with display:
        assert display.progress.tasks[1].fields["speed"] == "compiling…"
        display(_event("ca-vdn", [0], 100))  # t=10: the first chunk, no rate yet
        display(_event("ca-vdn", [1], 600))  # t=11: forked from a 500-episode prefix
        assert display.progress.tasks[1].fields["speed"] == "– ep/s"
        display(_event("ca-vdn", [0], 300))  # t=12: shard 0 trained 200 more in 2 s
        # Seed-weighted: (200 + 0) / 2 = 100 episodes in 2 s, not the fork's 500.
        assert display.progress.tasks[1].fields["speed"].startswith("50 ep/s")
        assert display.progress.tasks[0].fields["speed"] == "compiling…"


def test_sweep_progress_prints_a_line_per_shard_with_the_time_left(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = iter([0.0, 100.0, 300.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    console = Console(file=io.StringIO(), width=200)  # a log file: no bar
    display = progress.SweepProgress(3, console=console)
    with display:
        for done, left in ((1, 2000), (2, 1000)):
            display({"event": "landed", "shard": f"c/vdn/s{done}", "seconds": 9.0, "host": None,
                     "done": done, "total": 3, "seed_episodes": 1000,
                     "seed_episodes_left": left})  # fmt: skip
    lines = console.file.getvalue().splitlines()  # type: ignore[attr-defined]
    # 100 s for 1000 seed-episodes, 2000 left: 200 s; then 300 s for 2000, 1000 left: 150 s.
    assert lines == ["[1/3] c/vdn/s1: 9.0 s; 0:03:20 left", "[2/3] c/vdn/s2: 9.0 s; 0:02:30 left"]


def test_reproduce_json_summary_is_the_runs_analysis(
    tiny_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from coadapt.report.analysis import read_analysis

    reproduce_cmd.print_json_summary(tiny_run)
    result = json.loads(capsys.readouterr().out)
    analysis = read_analysis(tiny_run)
    assert result["out"] == str(tiny_run)
    assert len(result["table"]) == len(analysis.table)
    assert [v["claim"] for v in result["verdicts"]] == [v.claim for v in analysis.verdicts]
    row = analysis.table.iloc[0]
    assert result["table"][0]["mean"] == pytest.approx(float(row["mean"]))


def test_evaluate_json(
    tiny_run: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
) -> None:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    code, out, err = run_main(monkeypatch, capsys, "evaluate", run, "--episodes", "1", "--json")
    assert code == 0, err
    result = json.loads(out)
    rows = result["evaluation"]
    assert {r["algorithm"] for r in rows} == {"vdn", "ca-vdn"}
    assert all(r["n"] == 2 for r in rows)  # the tiny preset's two seeds
