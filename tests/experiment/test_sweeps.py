"""Sweep files (expansion, errors), the local engine, the index, and resume after SIGKILL."""

from __future__ import annotations

import json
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

from coadapt.cli.engine_options import make_engine
from coadapt.errors import CoadaptError, RunFolderError
from coadapt.experiment.sweep import load_sweep, parse_sweep, read_index, run_sweep
from coadapt.experiment.sweep.spec import shorten_cell_id
from coadapt.experiment.sweep.store import INDEX_COLUMNS
from coadapt.runtime.engines import LocalEngine
from coadapt.runtime.ray_engine import import_ray
from coadapt.store.checkpoints import config_fingerprint, load_shard_result
from coadapt.store.manifest import LOCK, RunLock
from tests.helpers import assert_refused

REPO = Path(__file__).resolve().parents[2]


def expand(text: str):
    return parse_sweep(text, source="test.toml")


# ----- expansion -----------------------------------------------------------------------------
def test_tiny_sweep_expands_into_cells_and_shards(tiny_sweep_file):
    sweep = expand(tiny_sweep_file.read_text())
    assert [c.cell_id for c in sweep.cells] == ["one-fail", "two-fail"]
    assert [s.shard_id for s in sweep.shards] == [
        "one-fail/vdn/seeds-0-1",
        "one-fail/ca-vdn/seeds-0-1",
        "two-fail/vdn/seeds-0-1",
        "two-fail/ca-vdn/seeds-0-1",
    ]
    one, two = (c.config for c in sweep.cells)
    assert [(m.agent, m.type, m.episode) for m in one.malfunctions] == [
        ("agent_3", "immobile", 100)
    ]
    # count = 2 from agent_2: agent_2 then agent_3, staggered by 50 episodes.
    assert [(m.agent, m.episode) for m in two.malfunctions] == [("agent_2", 100), ("agent_3", 150)]
    assert one.algorithms == ("vdn", "ca-vdn")
    assert one.network.hidden == (32, 32) and one.learning.lr == 1e-3  # base on the preset
    assert sweep.seed_episodes == 4 * 2 * 200


def test_grid_is_a_cartesian_product_with_scenarios():
    text = """
    [base]
    episodes = 100
    malfunction.episode = 50
    [grid]
    algorithms = ["qmix", "ca-qmix"]
    "trigger.mode" = ["detect", "oracle"]
    learning.lr = [0.001, 0.0003]
    [[scenarios]]
    name = "wide"
    env.layout = "wide6"
    [[scenarios]]
    name = "paper"
    """
    sweep = expand(text)
    assert len(sweep.cells) == 2 * 2 * 2
    assert len(sweep.shards) == 8 * 2
    first = sweep.cells[0]
    assert first.cell_id == "wide__trigger.mode=detect__learning.lr=0.001"
    assert first.overrides == {
        "env.layout": "wide6",
        "trigger.mode": "detect",
        "learning.lr": 0.001,
    }
    assert first.config.env.layout == "wide6" and first.config.episodes == 100
    assert {c.config.learning.lr for c in sweep.cells} == {0.001, 0.0003}
    assert len({c.cell_id for c in sweep.cells}) == 8
    # Different cells have different fingerprints (different results).
    assert len({config_fingerprint(c.config) for c in sweep.cells}) == 8


def test_cell_names_are_safe_folder_names():
    text = """
    [grid]
    "malfunction.type" = ["erratic:0.3"]
    "network.hidden" = [[64, 64]]
    "env.resource_reward" = [-1.0, 1.0]
    """
    names = [c.cell_id for c in expand(text).cells]
    assert names == [
        "type=erratic_0.3__network.hidden=64+64__env.resource_reward=-1.0",
        "type=erratic_0.3__network.hidden=64+64__env.resource_reward=1.0",
    ]


def test_long_cell_names_are_shortened_to_one_folder_name_and_kept_apart():
    # Four keys make names of 101 to 125 bytes: each was refused (a folder name part holds 100
    # bytes), so the sweep could not run at all.
    text = """
    [base]
    preset = "tiny"
    [grid]
    "learning.lr" = [0.0005, 0.00051]
    "learning.gamma" = [0.99]
    "learning.target_update_every" = [200]
    "exploration.decay_episodes" = [100, 1000]
    """
    names = [c.cell_id for c in expand(text).cells]
    assert all(n.startswith("learning.lr=0.0005") and len(n.encode()) == 96 for n in names)
    assert len(set(names)) == 4
    assert all(c.config.name.endswith(c.cell_id) for c in expand(text).cells)
    # A name that fits is never touched (a sweep's folders stay where they were).
    assert shorten_cell_id("x" * 100) == "x" * 100
    assert shorten_cell_id("é" * 60).startswith("é" * 43 + "-")  # whole characters only


def test_seeds_per_shard_splits_the_seed_axis():
    text = """
    [sweep]
    seeds_per_shard = 3
    [base]
    seeds = 7
    seed_offset = 10
    [grid]
    algorithms = ["iql"]
    """
    sweep = expand(text)
    assert [s.seeds for s in sweep.shards] == [(10, 11, 12), (13, 14, 15), (16,)]


def test_malfunction_shorthands():
    text = """
    [base]
    env.layout = "six-agents"
    [grid]
    "malfunction.agent" = ["agent_5", ["agent_0", "agent_4"]]
    [[scenarios]]
    name = "at-once"
    malfunction.type = "one-way:up"
    malfunction.episode = 300
    [[scenarios]]
    name = "apart"
    malfunction.episode = 300
    malfunction.stagger = 100
    """
    sweep = expand(text)
    got = {
        c.cell_id: [(m.agent, m.type, m.episode) for m in c.config.malfunctions]
        for c in sweep.cells
    }
    assert got["at-once__agent=agent_5"] == [("agent_5", "one-way:up", 300)]
    assert got["at-once__agent=agent_0+agent_4"] == [
        ("agent_0", "one-way:up", 300),
        ("agent_4", "one-way:up", 300),
    ]
    # The base preset's malfunction type stays; the second agent fails 100 episodes later.
    assert got["apart__agent=agent_0+agent_4"] == [
        ("agent_0", "immobile", 300),
        ("agent_4", "immobile", 400),
    ]


def test_count_wraps_around_the_agents():
    text = """
    [grid]
    "malfunction.agent" = ["agent_3"]
    "malfunction.count" = [2]
    """
    (cell,) = expand(text).cells
    assert [m.agent for m in cell.config.malfunctions] == ["agent_3", "agent_0"]


def test_explicit_malfunction_lists_in_the_grid():
    text = """
    [grid]
    malfunctions = [
      [{agent = "agent_0", type = "immobile", episode = 10}],
      [{agent = "agent_1", type = "erratic:0.5", episode = 10}, {agent = "agent_2", episode = 20}],
    ]
    """
    cells = expand(text).cells
    assert [c.cell_id for c in cells] == ["malfunctions=v1", "malfunctions=v2"]
    assert [m.type for m in cells[1].config.malfunctions] == ["erratic:0.5", "immobile"]


def test_shipped_sweeps():
    smoke = load_sweep("smoke")
    assert len({s.algorithm for s in smoke.shards}) == 2 and len(smoke.cells) == 2
    assert all(len(s.seeds) == 2 for s in smoke.shards) and len(smoke.shards) == 4
    study = load_sweep("study")
    assert len(study.cells) == 3 * 4 * 2
    assert {s.algorithm for s in study.shards} == {"vdn", "ca-vdn", "qmix", "ca-qmix"}
    assert all(c.config.episodes == 25_000 and c.config.seeds == 10 for c in study.cells)
    failing = {tuple(m.agent for m in c.config.malfunctions) for c in study.cells}
    assert failing == {("agent_0",), ("agent_1",), ("agent_2",), ("agent_3",),
                       ("agent_0", "agent_1"), ("agent_1", "agent_2"), ("agent_2", "agent_3"),
                       ("agent_3", "agent_0")}  # fmt: skip
    kinds = {c.config.malfunctions[0].type for c in study.cells}
    assert kinds == {"immobile", "one-way:up", "erratic:0.3"}
    assert all(m.episode == 5000 for c in study.cells for m in c.config.malfunctions)


def test_the_adaptation_study_pairs_each_learner_with_its_ca_variant_after_convergence():
    """docs/adaptation.md, "Where CA helps": eight VDN cells with the malfunction at 5,000 and
    two QMIX cells (Adam eps 30) with it at 10,000, after QMIX converges; 5 seeds each, the
    1.6 million seed-episodes whose measured cost fits the 2-hour budget."""
    study = load_sweep("adaptation")
    pairs = {c.cell_id: tuple(c.config.algorithms) for c in study.cells}
    qmix = {cell for cell, algs in pairs.items() if algs == ("qmix", "ca-qmix")}
    assert qmix == {"qmix-green-immobile", "qmix-blue-immobile"}
    assert all(algs == ("vdn", "ca-vdn") for cell, algs in pairs.items() if cell not in qmix)
    assert len(pairs) == 10 and study.seed_episodes == 1_600_000
    for cell in study.cells:
        first = min(m.episode for m in cell.config.malfunctions)
        late = cell.cell_id in qmix
        assert (first, cell.config.episodes) == ((10_000, 20_000) if late else (5_000, 15_000))
        assert cell.config.learning.adam_eps == (30.0 if late else 3.0)
        assert cell.config.seeds == 5
        # QMIX's trigger arms at 9,000, once it holds the optimum (docs/stability.md, section
        # 4: 98-100% of greedy tests in 8,000-9,999); VDN's at the presets' 2,000.
        arms = cell.config.exploration.decay_episodes + cell.config.trigger.settle_episodes
        assert arms == (9_000 if late else 2_000)


@pytest.mark.parametrize("name", ["adaptation", "adaptation-qmix", "ca-rules"])
def test_a_shipped_detect_cell_fills_the_triggers_window_before_the_first_malfunction(name):
    """The paper's premise, that a malfunction strikes a team that has converged: in every cell
    of the shipped CA studies the trigger is armed (exploration at its floor plus
    ``settle_episodes``) and its ring full before the first scheduled malfunction."""
    for cell in load_sweep(name).cells:
        c = cell.config
        assert c.trigger.mode == "detect" and c.exploration.unit == "episodes"
        ready = (
            c.exploration.decay_episodes
            + c.trigger.settle_episodes
            + c.trigger.reference_window
            + c.trigger.window
        )
        assert ready < min(m.episode for m in c.malfunctions), (name, cell.cell_id, ready)


# ----- errors --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[grids]\na = [1]", "unknown table 'grids'"),
        ("[sweep]\nworkers = 2\n[grid]\nseeds = [1]", "[sweep] key 'workers'"),
        ('[grid]\n"learning.lrr" = [1]', "'learning.lrr'"),
        ("[grid]\nfoo = [1]", "'foo'"),
        ('[grid]\n"learning" = [1]', "learning is a section"),
        ('[grid]\n"learning.lr" = 0.1', "expected a list"),
        ('[grid]\n"learning.lr" = []', "empty list"),
        ("[grid]\n", "[grid] is empty"),
        ("[base]\nepisodes = 10", "nothing to sweep"),
        ('[grid]\n"learning.lr" = [-1.0]', "learning.lr"),
        ('[grid]\nalgorithms = ["vdn", "dqn"]', "unknown algorithm 'dqn'"),
        ('[grid]\n"malfunction.count" = [5]', "malfunction.count"),
        ('[grid]\n"malfunction.when" = [5]', "malfunction.when"),
        ('[grid]\n"env.layout" = ["nowhere"]', "unknown layout 'nowhere'"),
        ('[grid]\n"trigger.mode" = ["a", "a"]', "lists a value twice"),
        ("[grid]\nx = [1]\n[[scenarios]]\nname = 'a'\n", "'x'"),
        ("[[scenarios]]\nname = 'a'\n[[scenarios]]\nname = 'a'", "two scenarios are named 'a'"),
        ("[[scenarios]]\nepisodes = 3", "give it a name"),
        ("[grid]\nepisodes = [10]\n[[scenarios]]\nname = 'a'\nepisodes = 5", "both [grid] and"),
        ('[base]\npreset = "nope"\n[grid]\nseeds = [1]', "unknown preset 'nope'"),
        ("[grid\n", "not valid TOML"),
    ],
)
def test_malformed_sweeps_get_one_line_errors(text, needle):
    with pytest.raises(CoadaptError) as info:
        expand(text)
    message = str(info.value)
    assert needle in message
    assert "\n" not in message


def run_cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    from coadapt.cli import main

    monkeypatch.setattr(sys, "argv", ["coadapt", *args])
    with pytest.raises(SystemExit) as info:
        main()
    captured = capsys.readouterr()
    return int(info.value.code or 0), captured.out, captured.err


def test_cli_refuses_a_malformed_sweep_and_starts_nothing(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[grid]\n"learning.lrr" = [0.1]\n')
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "sweep", str(bad), "--out", str(out))
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("coadapt: error: ") and "learning.lrr" in err
    assert not out.exists()


def test_cli_unknown_sweep_name(monkeypatch, capsys, tmp_path):
    code, _, err = run_cli(
        monkeypatch, capsys, "sweep", "no-such-sweep", "--out", str(tmp_path / "o")
    )
    assert code == 2 and "smoke" in err and "study" in err
    code, _, err = run_cli(monkeypatch, capsys, "sweep", "", "--out", str(tmp_path / "o"))
    assert_refused(code, err, "the sweep is empty", "smoke")


def test_cli_dry_run_lists_cells(monkeypatch, capsys):
    code, out, _ = run_cli(monkeypatch, capsys, "sweep", "study", "--dry-run")
    assert code == 0
    assert out.splitlines()[0] == "study: 24 cells, 96 shards, 24,000,000 seed-episodes"
    assert len(out.splitlines()) == 25


def test_cli_dry_run_checks_every_option_and_the_out_folder(tmp_path, monkeypatch, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    cases = [
        (("--engine", "foo"), "'foo' is not one of 'local', 'ray'"),
        (("--gpus-per-shard", "-5"), "--gpus-per-shard must be"),
        (("--connect-timeout", "-1"), "--connect-timeout must be"),
        (("--address", "x"), "--address needs --engine ray"),
        (("--out", str(a_file)), "is a file"),
        (("--engine", "ray", "--keep-checkpoints"), "--keep-checkpoints needs --engine local"),
    ]
    for extra, needle in cases:
        code, _, err = run_cli(monkeypatch, capsys, "sweep", "smoke", "--dry-run", *extra)
        assert_refused(code, err, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_options_an_engine_cannot_honour_are_refused_by_the_library_too(tmp_path, tiny_sweep_file):
    from coadapt.experiment.run import run_experiment
    from coadapt.runtime.ray_engine import RayEngine

    sweep = expand(tiny_sweep_file.read_text())
    with pytest.raises(CoadaptError, match="--keep-checkpoints needs --engine local"):
        run_sweep(sweep, tmp_path / "s", RayEngine(), keep_checkpoints=True)
    with pytest.raises(CoadaptError, match="--retries is the local engine's; on --engine ray"):
        run_experiment(sweep.cells[0].config, tmp_path / "r", engine=RayEngine(), retries=1)
    assert list(tmp_path.iterdir()) == []  # neither started nor wrote anything


def test_missing_ray_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(CoadaptError, match=r"pip install 'coadapt\[ray\]'"):
        import_ray()


def test_address_needs_the_ray_engine():
    with pytest.raises(CoadaptError, match="--address needs --engine ray"):
        make_engine("local", address="auto")
    with pytest.raises(CoadaptError, match="unknown engine 'spark'"):
        make_engine("spark")


# ----- the local engine ----------------------------------------------------------------------
def shard_arrays(root: Path) -> dict[str, dict[str, np.ndarray]]:
    index = read_index(root)
    return {s["shard"]: load_shard_result(root / s["result"])[1] for s in index["shards"]}


def assert_same_results(a: Path, b: Path) -> None:
    left, right = shard_arrays(a), shard_arrays(b)
    assert sorted(left) == sorted(right)
    for shard in left:
        assert sorted(left[shard]) == sorted(right[shard])
        for key in left[shard]:
            np.testing.assert_array_equal(
                left[shard][key], right[shard][key], err_msg=f"{shard} {key}"
            )
    for cell in ("one-fail", "two-fail"):
        pd.testing.assert_frame_equal(
            pd.read_parquet(a / cell / "metrics.parquet"),
            pd.read_parquet(b / cell / "metrics.parquet"),
        )


def test_local_run_lands_every_shard_once_with_outputs(local_run):
    index = read_index(local_run)
    ids = [s["shard"] for s in index["shards"]]
    assert len(ids) == len(set(ids)) == 4
    assert all(s["status"] == "done" and s["seconds"] > 0 for s in index["shards"])
    assert all(0 < s["cpu_seconds"] for s in index["shards"])
    assert all(c["status"] == "done" for c in index["cells"])
    rows = pd.read_csv(local_run / "index.csv")
    assert tuple(rows.columns) == INDEX_COLUMNS
    assert sorted(rows["shard"]) == sorted(ids) and set(rows["status"]) == {"done"}
    assert json.loads(rows.loc[rows["cell"] == "two-fail", "overrides"].iloc[0]) == {
        "malfunction.agent": "agent_2",
        "malfunction.count": 2,
        "malfunction.stagger": 50,
    }
    for cell in ("one-fail", "two-fail"):
        folder = local_run / cell
        for name in ("config.toml", "metrics.parquet", "table.csv", "table.md", "report.html"):
            assert (folder / name).is_file(), f"{cell}/{name}"
        # The training state is dropped once the shard landed; no temp files stay behind.
        assert not list(folder.rglob("seeds-*-?.npz"))
        assert not [p for p in local_run.rglob("*") if ".tmp" in p.name]
    # A cell's metrics are its shards' arrays, merged along the seed axis.
    arrays = shard_arrays(local_run)
    frame = pd.read_parquet(local_run / "one-fail" / "metrics.parquet")
    vdn = frame[frame["algorithm"] == "vdn"].sort_values(["episode", "seed", "agent"])
    expected = arrays["one-fail/vdn/seeds-0-1"]["train_reward"]  # (episodes, seeds, agents)
    np.testing.assert_array_equal(vdn["train_reward"].to_numpy(), expected.reshape(-1))
    assert expected.shape == (200, 2, 4)
    # The scheduled malfunctions reached the trainer: agent_2 from 100, agent_3 from 150.
    two = arrays["two-fail/ca-vdn/seeds-0-1"]["malfunctioning"]
    assert not two[:100].any() and two[100:, :, 2].all() and not two[100:150, :, 3].any()
    assert two[150:, :, 3].all()


def test_resume_of_a_finished_sweep_runs_nothing(local_run, tmp_path, tiny_sweep_file):
    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("shards/*.npz")}
    summary = run_sweep(load_sweep(tiny_sweep_file), copy, LocalEngine(2), resume=True)
    assert (summary.shards_skipped, summary.shards_run, summary.cells_written) == (4, 0, 0)
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("shards/*.npz")} == before


def test_an_existing_sweep_folder_needs_resume_and_the_same_file(
    local_run, tmp_path, tiny_sweep_file
):
    text = tiny_sweep_file.read_text()
    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)
    with pytest.raises(
        CoadaptError, match=r"not empty: it holds a sweep; add --resume to continue"
    ):
        run_sweep(expand(text), copy, LocalEngine(1))
    changed = expand(text.replace("episodes = 200", "episodes = 250"))
    with pytest.raises(CoadaptError, match="different sweep file"):
        run_sweep(changed, copy, LocalEngine(1), resume=True)


def test_the_out_guard_refuses_what_is_not_a_sweep_folder(tmp_path, tiny_sweep_file):
    """The run folders' guard (rundir.guard_out_dir), for sweeps: nothing is written."""
    sweep = expand(tiny_sweep_file.read_text())
    (tmp_path / "notes.txt").write_text("mine")
    # Neither a fresh sweep nor --resume is advised for a folder of other files.
    for resume in (False, True):
        with pytest.raises(CoadaptError, match=r"holds no coadapt sweep \(no index.json\)") as info:
            run_sweep(sweep, tmp_path, LocalEngine(1), resume=resume)
        assert "--resume" not in str(info.value)
    with pytest.raises(CoadaptError, match="is a file; give a folder"):
        run_sweep(sweep, tmp_path / "notes.txt", LocalEngine(1))
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_a_second_sweep_writer_is_refused_with_the_holders_pid(
    local_run, tmp_path, tiny_sweep_file
):
    """The run folders' lock, for sweeps: a sweep folder held by another writer (here a lock
    this process holds) is refused, fresh or resumed, and nothing is written."""
    sweep = expand(tiny_sweep_file.read_text())
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)

    def files() -> dict[Path, bytes]:  # but the lock file, which holds its holder's PID
        return {p: p.read_bytes() for p in copy.rglob("*") if p.is_file() and p.name != LOCK}

    before = files()
    for root, resume in ((fresh, False), (copy, True)):
        with RunLock(root), pytest.raises(RunFolderError, match=rf"in use .*PID {os.getpid()}"):
            run_sweep(sweep, root, LocalEngine(1), resume=resume)
    assert [p.name for p in fresh.iterdir()] == [LOCK]  # the holder's lock file only
    assert files() == before
    # Released, the folder is the sweep's again: nothing is left to run.
    summary = run_sweep(sweep, copy, LocalEngine(1), resume=True)
    assert (summary.shards_skipped, summary.shards_run) == (4, 0)


def test_resume_after_sigkill_matches_an_uninterrupted_run(local_run, tiny_sweep_file, tmp_path):
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    command = [sys.executable, "-m", "coadapt", "sweep", str(tiny_sweep_file), "--out", str(out),
               "--workers", "2", "--no-report"]  # fmt: skip
    process = subprocess.Popen(
        command, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        # Kill the whole process group (driver and workers) once the first shard has landed.
        deadline = time.monotonic() + 900  # generous: a loaded machine
        while time.monotonic() < deadline and process.poll() is None:
            index = out / "index.json"
            if index.is_file() and any(
                s["status"] == "done" for s in json.loads(index.read_text())["shards"]
            ):
                break
            time.sleep(0.2)
        assert process.poll() is None, "the sweep ended before it could be killed"
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    landed = {s["shard"] for s in read_index(out)["shards"] if s["status"] == "done"}
    # A second shard can land (its file written atomically) after the index was read and
    # before the kill, so the index may name fewer shards than the files on disk; --resume
    # skips every shard whose file exists.
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("shards/*.npz")}
    assert 1 <= len(landed) <= len(stamps) < 4

    summary = run_sweep(load_sweep(tiny_sweep_file), out, LocalEngine(2), resume=True)
    assert summary.shards_skipped == len(stamps) and summary.shards_run == 4 - len(stamps)
    index = read_index(out)
    ids = [s["shard"] for s in index["shards"]]
    assert len(ids) == len(set(ids)) == 4 and all(s["status"] == "done" for s in index["shards"])
    # The shards that had landed were neither rerun nor rewritten.
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert_same_results(local_run, out)


def test_resume_refuses_a_shard_result_of_another_config(local_run, tmp_path, tiny_sweep_file):
    from coadapt.store.checkpoints import save_shard_result

    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)
    sweep = load_sweep(tiny_sweep_file)
    path = copy / sweep.shards[0].result_path
    meta, metrics = load_shard_result(path)
    save_shard_result(path, {**meta, "fingerprint": "0" * 16}, metrics)
    with pytest.raises(CoadaptError, match=r"shard result .* belongs to another config"):
        run_sweep(sweep, copy, LocalEngine(1), resume=True)
    save_shard_result(path, {**meta, "algorithm": "qmix"}, metrics)
    with pytest.raises(CoadaptError, match="belongs to another config"):
        run_sweep(sweep, copy, LocalEngine(1), resume=True)


def test_report_never_overwrites_a_file_of_the_users_and_checks_the_index(
    local_run, tmp_path, monkeypatch, capsys
):
    mine = tmp_path / "notes.txt"
    mine.write_text("my notes")
    code, _, err = run_cli(monkeypatch, capsys, "report", str(local_run), "--out", str(mine))
    assert_refused(code, err, "exists", "--force")
    assert mine.read_text() == "my notes"
    code, out, err = run_cli(
        monkeypatch, capsys, "report", str(local_run), "--out", str(mine), "--force"
    )
    assert code == 0, err
    assert mine.read_text().startswith("<!DOCTYPE html>")
    dangling = tmp_path / "dangling.html"  # a link to nowhere is the user's too
    dangling.symlink_to(tmp_path / "nowhere" / "x.html")
    code, _, err = run_cli(monkeypatch, capsys, "report", str(local_run), "--out", str(dangling))
    assert_refused(code, err, "exists", "--force")
    bad_cells = ('{"cells": [{"status": "done"}]}', '{"cells": [{"cell": "../elsewhere"}]}')
    for text in ("[]", "5", '{"cells": 5}', *bad_cells):
        fake = tmp_path / "fake"
        fake.mkdir(exist_ok=True)
        (fake / "index.json").write_text(text)
        code, _, err = run_cli(monkeypatch, capsys, "report", str(fake))
        assert_refused(code, err, "is not a coadapt sweep index")
    (fake / "index.json").write_bytes(b"\xff\xfe\x00")
    code, _, err = run_cli(monkeypatch, capsys, "report", str(fake))
    assert_refused(code, err, "index.json", "not UTF-8", "another --out")
    # A field of the wrong kind in a real sweep's index: one line too.
    edited = tmp_path / "edited"
    shutil.copytree(local_run, edited)
    index = json.loads((edited / "index.json").read_text())
    index["seed_episodes"] = "many"
    (edited / "index.json").write_text(json.dumps(index))
    code, _, err = run_cli(monkeypatch, capsys, "report", str(edited))
    assert_refused(code, err, "index.json", "seed_episodes", "another --out")


def folder_state(root: Path) -> dict[str, tuple[bytes | None, int]]:
    """Every entry under ``root`` (the lock file too): its bytes (files) and mtime."""
    return {
        str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
        for p in [root, *root.rglob("*")]
    }


def test_outputs_whole_notices_a_missing_or_unreadable_output(local_run, tmp_path, tiny_sweep_file):
    from coadapt.experiment.sweep.runner import outputs_whole

    sweep = load_sweep(tiny_sweep_file)
    cell = sweep.cell("one-fail")
    damages = {
        "config.toml": lambda p: p.write_text("[unclosed"),
        "analysis.json": lambda p: p.write_text("{"),
        "metrics.parquet": lambda p: p.write_bytes(p.read_bytes()[:200]),
        "table.md": lambda p: p.unlink(),
        "report.html": lambda p: p.unlink(),
        "figures/detections.svg": lambda p: p.unlink(),
    }
    assert outputs_whole(local_run / "one-fail", cell)
    for name, damage in damages.items():
        copy = tmp_path / name.replace("/", "-")
        shutil.copytree(local_run / "one-fail", copy)
        assert outputs_whole(copy, cell)
        damage(copy / name)
        assert not outputs_whole(copy, cell), name


@pytest.mark.parametrize(
    ("damage", "needle"),
    [
        (lambda cell: (cell / "config.toml").unlink(), "config.toml' is unreadable"),
        (lambda cell: (cell / "analysis.json").write_text("{"), "is not a coadapt analysis"),
    ],
    ids=["config-missing", "analysis-corrupt"],
)
def test_resume_rewrites_a_damaged_cell_from_its_shards(
    damage, needle, local_run, tmp_path, tiny_sweep_file, monkeypatch, capsys
):
    """The fix `coadapt report` gives for a damaged cell (rerun the sweep with --resume) works:
    the cell's outputs are written again from its landed shards, nothing is retrained."""
    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)
    damage(copy / "one-fail")
    code, _, err = run_cli(monkeypatch, capsys, "report", str(copy))
    assert_refused(code, err, "one-fail", needle, "rerun the sweep with --resume")
    shards = {p: p.stat().st_mtime_ns for p in copy.rglob("shards/*.npz")}
    untouched = {p: p.stat().st_mtime_ns for p in (copy / "two-fail").rglob("*")}
    code, _, err = run_cli(
        monkeypatch, capsys, "sweep", str(tiny_sweep_file), "--out", str(copy), "--resume"
    )
    assert code == 0, err
    assert "cell one-fail: outputs written" in err and "4 already landed, 0 run" in err
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("shards/*.npz")} == shards
    assert {p: p.stat().st_mtime_ns for p in (copy / "two-fail").rglob("*")} == untouched
    pd.testing.assert_frame_equal(
        pd.read_parquet(copy / "one-fail" / "metrics.parquet"),
        pd.read_parquet(local_run / "one-fail" / "metrics.parquet"),
    )
    assert json.loads((copy / "one-fail" / "analysis.json").read_text()) == json.loads(
        (local_run / "one-fail" / "analysis.json").read_text()
    )
    assert read_index(copy)["cells"] == read_index(local_run)["cells"]
    code, out, err = run_cli(monkeypatch, capsys, "report", str(copy))
    assert code == 0, err
    assert out.strip() == str(copy / "report.html")


def test_a_refused_resume_is_one_line_and_leaves_the_folder_as_it_was(
    local_run, tmp_path, tiny_sweep_file, monkeypatch, capsys
):
    """A damaged or foreign shard result refuses --resume before anything is printed or
    written: the lock file keeps its bytes (the last holder's PID) and its mtime."""
    from coadapt.store.checkpoints import save_shard_result

    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)
    sweep = load_sweep(tiny_sweep_file)
    path = copy / "one-fail" / "shards" / "vdn-seeds-0-1.npz"
    good = path.read_bytes()
    path.write_bytes(good[:500])  # a truncated result
    os.utime(copy / LOCK, ns=(10**18, 10**18))
    (copy / LOCK).write_bytes(b"4242\n")
    os.utime(copy / LOCK, ns=(10**18, 10**18))
    before = folder_state(copy)
    code, out, err = run_cli(
        monkeypatch, capsys, "sweep", str(tiny_sweep_file), "--out", str(copy), "--resume"
    )
    assert_refused(code, err, "vdn-seeds-0-1.npz", "unreadable", "delete it")
    assert out == ""
    assert folder_state(copy) == before
    with pytest.raises(CoadaptError, match="unreadable"):
        run_sweep(sweep, copy, LocalEngine(1), resume=True)
    assert folder_state(copy) == before
    # Another config's result, intact: refused the same way.
    path.write_bytes(good)
    meta, metrics = load_shard_result(path)
    save_shard_result(path, {**meta, "fingerprint": "0" * 16}, metrics)
    before = folder_state(copy)
    code, _, err = run_cli(
        monkeypatch, capsys, "sweep", str(tiny_sweep_file), "--out", str(copy), "--resume"
    )
    assert_refused(code, err, "belongs to another config")
    assert folder_state(copy) == before
    assert (copy / LOCK).read_bytes() == b"4242\n"


def test_report_refuses_a_folder_where_report_html_goes(
    local_run, tmp_path, tiny_sweep_file, monkeypatch, capsys
):
    copy = tmp_path / "copy"
    shutil.copytree(local_run, copy)
    (copy / "report.html").unlink(missing_ok=True)  # the library's sweep writes none
    (copy / "report.html").mkdir()
    (copy / "report.html" / "mine.txt").write_text("mine")
    before = folder_state(copy)
    code, out, err = run_cli(monkeypatch, capsys, "report", str(copy))
    assert_refused(code, err, "report.html' is a folder", "remove or rename it", "--out FILE")
    assert out == "" and folder_state(copy) == before
    # So is a sweep that would end by writing it, before it runs anything.
    code, _, err = run_cli(
        monkeypatch, capsys, "sweep", str(tiny_sweep_file), "--out", str(copy), "--resume"
    )
    assert_refused(code, err, "report.html' is a folder", "--no-report")
    assert folder_state(copy) == before
    # The fixes the messages give work.
    code, out, err = run_cli(
        monkeypatch, capsys, "report", str(copy), "--out", str(tmp_path / "r.html")
    )
    assert code == 0, err
    assert (tmp_path / "r.html").read_text().startswith("<!DOCTYPE html>")
    code, _, err = run_cli(
        monkeypatch, capsys, "sweep", str(tiny_sweep_file), "--out", str(copy), "--resume",
        "--no-report",
    )  # fmt: skip
    assert code == 0, err
    assert (copy / "report.html" / "mine.txt").read_text() == "mine"
    # A cell's own report.html as a folder: refused before anything is written, too.
    cell_report = copy / "one-fail" / "report.html"
    cell_report.unlink()
    cell_report.mkdir()
    before = folder_state(copy)
    code, out, err = run_cli(
        monkeypatch, capsys, "sweep", str(tiny_sweep_file), "--out", str(copy), "--resume",
        "--no-report",
    )  # fmt: skip
    assert_refused(code, err, "one-fail/report.html' is a folder", "--resume")
    assert out == "" and folder_state(copy) == before
