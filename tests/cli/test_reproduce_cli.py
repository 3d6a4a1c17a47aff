"""`coadapt reproduce`, `evaluate` and `render` end to end on the tiny preset.

One run of the tiny preset (2 seeds, 300 episodes, 2 worker processes) is shared by the whole
session (:func:`tiny_run`); the resume test kills a second run with SIGKILL and checks that
``--resume`` ends with the same metrics. Training runs in subprocesses (the real CLI) with a
persistent JAX compilation cache in pytest's cache folder, so only the first session pays for
compiling the trainer.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from PIL import Image, ImageSequence

from coadapt.config.load import load_config
from coadapt.report.tables import TABLE_COLUMNS
from coadapt.store import checkpoints
from coadapt.store.metrics import COLUMNS
from tests.helpers import assert_refused, coadapt, run_main

LABELS = ["blue", "red", "orange", "green"]
TINY = load_config(preset="tiny")
MALFUNCTION = TINY.malfunctions[0].episode


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# ----- the outputs -------------------------------------------------------------------------
def test_reproduce_writes_every_output(tiny_run: Path) -> None:
    for name in ("config.toml", "metrics.parquet", "table.csv", "table.md", "report.html"):
        assert (tiny_run / name).is_file(), name
    for stem in ("curves-vdn-ca-vdn", "detections", "table"):
        for suffix in ("png", "svg"):
            assert (tiny_run / "figures" / f"{stem}.{suffix}").stat().st_size > 1000
    for algorithm in TINY.algorithms:
        for seed in TINY.seed_list:  # two workers: one shard per seed
            ckpt = tiny_run / "checkpoints" / algorithm / f"seeds-{seed}-{seed}.npz"
            meta, _, metrics = checkpoints.load_checkpoint(ckpt)
            assert meta["episodes_done"] == TINY.episodes
            assert metrics["train_reward"].shape == (TINY.episodes, 1, 4)
            snap = checkpoints.snapshot_path(ckpt, MALFUNCTION)
            assert checkpoints.load_params_snapshot(snap)[0]["episodes_done"] == MALFUNCTION
    leftovers = [p for p in tiny_run.rglob("*") if ".tmp" in p.name]
    assert leftovers == []


def test_metrics_parquet_is_long_format(tiny_run: Path) -> None:
    frame = pd.read_parquet(tiny_run / "metrics.parquet")
    assert list(frame.columns) == COLUMNS
    assert len(frame) == 2 * TINY.seeds * TINY.episodes * 4
    keys = frame[["algorithm", "seed", "episode", "agent"]]
    assert not keys.duplicated().any()
    assert set(frame["label"]) == set(LABELS)
    tested = frame.loc[frame["test_reward"].notna(), "episode"]
    assert set(tested) == set(range(0, TINY.episodes, TINY.evaluation.test_every))
    green = frame[frame["label"] == "green"]
    assert (green["malfunctioning"] == (green["episode"] >= MALFUNCTION)).all()
    # The oracle trigger fires exactly at the malfunction and names the green agent.
    fired = frame[frame["trigger_fired"]]
    assert set(fired["episode"]) == {MALFUNCTION}
    assert set(fired.loc[fired["trigger_named"], "label"]) == {"green"}


def test_table_csv_is_table_one_with_the_optimum(tiny_run: Path) -> None:
    table = pd.read_csv(tiny_run / "table.csv")
    assert tuple(table.columns) == TABLE_COLUMNS
    assert set(table["algorithm"]) == {"vdn", "ca-vdn", "optimal"}
    assert set(table["agent"]) == {*LABELS, "team"}
    assert set(table["phase"]) == {"before", "after"}
    assert len(table) == 3 * 2 * 5
    learned = table[table["algorithm"] != "optimal"]
    assert (learned["n"] == TINY.seeds).all()
    assert (learned["ci95_low"] <= learned["mean"]).all()
    assert (learned["mean"] <= learned["ci95_high"]).all()
    optimal = table[table["algorithm"] == "optimal"].set_index(["phase", "agent"])["mean"]
    for phase in ("before", "after"):
        assert optimal[(phase, "team")] == pytest.approx(sum(optimal[(phase, a)] for a in LABELS))
    # A malfunction only restricts the team: the optimum cannot rise.
    assert optimal[("after", "team")] <= optimal[("before", "team")]

    # W = 10: each run's last ten test points before the malfunction, then of training.
    frame = pd.read_parquet(tiny_run / "metrics.parquet")
    tests = frame[frame["test_reward"].notna()]
    team = tests.groupby(["algorithm", "seed", "episode"])["test_reward"].sum().reset_index()
    for phase, mask in (
        ("before", team["episode"] < MALFUNCTION),
        ("after", team["episode"] >= MALFUNCTION),
    ):
        per_run = team[mask].sort_values("episode").groupby(["algorithm", "seed"]).tail(10)
        means = per_run.groupby("algorithm")["test_reward"].mean()
        for algorithm, value in means.items():
            row = table[
                (table["algorithm"] == algorithm)
                & (table["agent"] == "team")
                & (table["phase"] == phase)
            ]
            assert float(row["mean"].iloc[0]) == pytest.approx(value)
    markdown = (tiny_run / "table.md").read_text()
    assert "W = 10" in markdown and "Published Table I" in markdown


def test_config_toml_round_trips_with_provenance(tiny_run: Path) -> None:
    text = (tiny_run / "config.toml").read_text()
    assert text.startswith("# coadapt experiment config")
    assert "# provenance: coadapt " in text
    assert f"# fingerprint: {checkpoints.config_fingerprint(TINY)}" in text
    assert load_config(tiny_run / "config.toml") == TINY


def test_figures_render_and_report_embeds_them(tiny_run: Path) -> None:
    import base64

    figures = tiny_run / "figures"
    for stem in ("curves-vdn-ca-vdn", "detections", "table"):
        with Image.open(figures / f"{stem}.png") as image:
            assert image.format == "PNG" and min(image.size) > 200
    curves_svg = (figures / "curves-vdn-ca-vdn.svg").read_text()
    for gid in ("relations", "malfunction", "test:green", "optimum:green:after"):
        assert f'id="{gid}' in curves_svg, gid

    report = (tiny_run / "report.html").read_text()
    for stem in ("curves-vdn-ca-vdn", "table"):
        encoded = base64.b64encode((figures / f"{stem}.png").read_bytes()).decode()
        assert encoded in report, stem
    assert report.count("data:image/png;base64,") >= 3  # curves, bars, detections
    assert "http://" not in report and "https://" not in report  # self-contained
    for text in (
        "Does it match the paper?",
        "Detection delays",
        "cannot rise",
        "run time",
        "tiny",  # the config is in the page
    ):
        assert text in report, text


# ----- evaluate and render -----------------------------------------------------------------
def test_evaluate_writes_per_agent_intervals(
    tiny_run: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run_main(monkeypatch, capsys, "evaluate", tiny_run, "--episodes", "3")
    assert code == 0, err
    assert "deterministic" in out
    frame = pd.read_csv(tiny_run / "evaluation.csv")
    assert set(frame["algorithm"]) == set(TINY.algorithms)
    assert set(frame["agent"]) == {*LABELS, "team"}
    assert (frame["n"] == TINY.seeds).all() and (frame["episodes"] == 3).all()
    assert (frame["checkpoint_episode"] == TINY.episodes).all()
    assert frame["deterministic"].all()
    assert set(frame["malfunctions"]) == {"agent_3 (green) immobile"}
    for _, part in frame.groupby("algorithm"):
        by_agent = part.set_index("agent")["mean"]
        assert by_agent["team"] == pytest.approx(by_agent[LABELS].sum())

    # The intervals, recomputed from each seed's checkpoint evaluated alone: Student-t over
    # the 2 seeds' means.
    per_seed = []
    for seed in range(TINY.seeds):
        final = tiny_run / "checkpoints" / "vdn" / f"seeds-{seed}-{seed}.npz"
        code, _, err = run_main(
            monkeypatch, capsys, "evaluate", tiny_run, "--episodes", "3", "--checkpoint", final
        )
        assert code == 0, err
        alone = pd.read_csv(tiny_run / "evaluation.csv").set_index("agent")
        assert (alone["n"] == 1).all() and alone["ci95_low"].isna().all()
        per_seed.append(alone["mean"])
    both = frame[frame["algorithm"] == "vdn"].set_index("agent")
    values = pd.concat(per_seed, axis=1).loc[both.index].to_numpy()
    half = scipy.stats.t.ppf(0.975, df=1) * values.std(axis=1, ddof=1) / np.sqrt(2)
    np.testing.assert_allclose(both["mean"], values.mean(axis=1))
    np.testing.assert_allclose(both["ci95_low"], values.mean(axis=1) - half)
    np.testing.assert_allclose(both["ci95_high"], values.mean(axis=1) + half)

    # Episodes outside 1..MAX_EVALUATION_EPISODES (one batch in memory) are refused, and the
    # last evaluation stays as it was.
    before = (tiny_run / "evaluation.csv").read_bytes()
    for bad in ("0", "10001", "99999999999999999999"):
        code, _, err = run_main(monkeypatch, capsys, "evaluate", tiny_run, "--episodes", bad)
        assert_refused(code, err, "--episodes must be between 1 and 10,000")
    # A file that is no policy is named as such; nobody is told to delete it.
    for wrong, needle in (
        (tiny_run / "config.toml", "is not a checkpoint"),
        (tiny_run / "checkpoints" / "vdn" / "seeds-0-0.metrics-0.npz", "chunk of a shard's"),
    ):
        code, _, err = run_main(monkeypatch, capsys, "evaluate", tiny_run, "--checkpoint", wrong)
        assert_refused(code, err, needle)
        assert "delete" not in err
    assert (tiny_run / "evaluation.csv").read_bytes() == before

    # The snapshot at the malfunction episode is evaluated in the healthy world.
    snap = checkpoints.snapshot_path(
        tiny_run / "checkpoints" / "vdn" / "seeds-0-0.npz", MALFUNCTION
    )
    code, out, err = run_main(
        monkeypatch, capsys, "evaluate", tiny_run, "--episodes", "3", "--checkpoint", snap
    )
    assert code == 0, err
    frame = pd.read_csv(tiny_run / "evaluation.csv")
    assert set(frame["algorithm"]) == {"vdn"} and (frame["n"] == 1).all()
    assert (frame["checkpoint_episode"] == MALFUNCTION).all()
    assert set(frame["malfunctions"]) == {"none"}


def test_render_writes_gifs_and_never_overwrites(
    tiny_run: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    for when in ("before", "after"):
        gif = tmp_path / f"{when}.gif"
        args = ("render", tiny_run, "--algorithm", "ca-vdn", "--seed", "1", "--when", when)
        code, out, err = run_main(monkeypatch, capsys, *args, "--gif", gif)
        assert code == 0, err
        match = re.search(r"(\d+) frames", out)
        assert match is not None, out
        frames = int(match.group(1))  # the start, then one per step
        assert 2 <= frames <= TINY.env.max_steps + 1
        with Image.open(gif) as image:  # GIF merges repeated frames, adding their durations
            duration = sum(frame.info["duration"] for frame in ImageSequence.Iterator(image))
        assert duration == pytest.approx(frames * 1000 / 3, rel=0.05)
        assert ("agent_3 (malfunctioning)" in out) == (when == "after")
        before = gif.read_bytes()
        code, _, err = run_main(monkeypatch, capsys, *args, "--gif", gif)
        assert_refused(code, err, "exists", "--force")
        assert gif.read_bytes() == before
        code, _, err = run_main(monkeypatch, capsys, *args, "--gif", gif, "--force")
        assert code == 0, err
    code, _, err = run_main(monkeypatch, capsys, "render", tiny_run, "--seed", "7")
    assert_refused(code, err, "seed 7")
    dangling = tmp_path / "dangling.gif"  # a link to nowhere is the user's too
    dangling.symlink_to(tmp_path / "nowhere" / "x.gif")
    code, _, err = run_main(monkeypatch, capsys, "render", tiny_run, "--gif", dangling)
    assert_refused(code, err, "exists", "--force")
    assert dangling.is_symlink()


# ----- resume after a real SIGKILL ---------------------------------------------------------
def test_resume_after_sigkill_matches_an_uninterrupted_run(
    tiny_run: Path, cli_env: dict, tmp_path: Path
) -> None:
    out = tmp_path / "killed"
    args = ["reproduce", "--preset", "tiny", "--out", str(out), "--workers", "2"]
    with open(tmp_path / "killed.log", "w") as log:
        # A session of its own: killpg reaches the worker processes too.
        proc = subprocess.Popen(
            [sys.executable, "-m", "coadapt", *args],
            env=cli_env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 600
            while not list((out / "checkpoints").glob("*/seeds-*.npz")):
                assert proc.poll() is None, (tmp_path / "killed.log").read_text()[-3000:]
                assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
                time.sleep(0.02)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "metrics.parquet").exists()  # it really died mid-run
    # What a worker killed mid-write leaves (whether this kill hit one is chance): the resume
    # removes it.
    torn = out / "checkpoints" / "vdn" / ".seeds-0-0.npz.k1ll3d_x.tmp"
    torn.write_bytes(b"half a checkpoint")

    resumed = coadapt(*args, "--resume", env=cli_env)
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert not list(out.rglob("*.tmp"))
    expected = pd.read_parquet(tiny_run / "metrics.parquet")
    actual = pd.read_parquet(out / "metrics.parquet")
    # The TD loss may differ in its last bits across seed batchings; everything else is exact.
    np.testing.assert_allclose(actual["loss"], expected["loss"], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(
        np.stack(actual["relation_row"].to_numpy()), np.stack(expected["relation_row"].to_numpy())
    )
    rest = [c for c in COLUMNS if c not in ("loss", "relation_row")]
    pd.testing.assert_frame_equal(actual[rest], expected[rest])
    pd.testing.assert_frame_equal(
        pd.read_csv(out / "table.csv"), pd.read_csv(tiny_run / "table.csv")
    )


# ----- refusals ------------------------------------------------------------------------------
def test_a_nonempty_folder_is_refused_and_left_alone(
    tiny_run: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    before = snapshot(tiny_run)
    code, _, err = run_main(monkeypatch, capsys, "reproduce", "--preset", "tiny", "--out", tiny_run)
    assert_refused(code, err, "not empty", "--resume", "--force")
    assert snapshot(tiny_run) == before


def _resumable_copy(tiny_run: Path, target: Path) -> Path:
    """config.toml and the checkpoints of the tiny run, i.e. what an interrupted run leaves."""
    target.mkdir()
    shutil.copy(tiny_run / "config.toml", target / "config.toml")
    shutil.copytree(tiny_run / "checkpoints", target / "checkpoints")
    return target


def _torn(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a write cut short


def _torn_checkpoint(out: Path) -> tuple[str, ...]:
    _torn(out / "checkpoints" / "ca-vdn" / "seeds-1-1.npz")
    return ("seeds-1-1.npz", "corrupt")


def _torn_chunk(out: Path) -> tuple[str, ...]:
    # Named itself, not its sound checkpoint (and nobody is told to delete that).
    _torn(out / "checkpoints" / "vdn" / "seeds-0-0.metrics-0.npz")
    return ("metrics chunk of seeds-0-0.npz", "seeds-0-0.metrics-0.npz", "--force")


def _copied_over(out: Path) -> tuple[str, ...]:
    folder = out / "checkpoints" / "vdn"
    shutil.copy(folder / "seeds-1-1.npz", folder / "seeds-0-0.npz")
    return ("seeds-0-0.npz", "holds seeds 1", "copied or renamed")


def _another_config(out: Path) -> tuple[str, ...]:
    ckpt = out / "checkpoints" / "vdn" / "seeds-0-0.npz"
    meta, leaves, metrics = checkpoints.load_checkpoint(ckpt)
    other = load_config(preset="tiny", overrides=["learning.lr=0.01"])
    meta["fingerprint"] = checkpoints.config_fingerprint(other)
    checkpoints.save_checkpoint(ckpt, meta, leaves, metrics)
    return ("seeds-0-0.npz", "another config")


def _another_algorithm(out: Path) -> tuple[str, ...]:
    # One config for both: the fingerprint and the seeds match, only the algorithm does not.
    shutil.copy(out / "checkpoints" / "ca-vdn" / "seeds-0-0.npz", out / "checkpoints" / "vdn")
    return ("vdn/seeds-0-0.npz", "holds ca-vdn, not vdn", "copied or renamed")


def _another_shape(out: Path) -> tuple[str, ...]:
    ckpt = out / "checkpoints" / "vdn" / "seeds-1-1.npz"
    meta, leaves, metrics = checkpoints.load_checkpoint(ckpt)
    widest = max(range(len(leaves)), key=lambda i: leaves[i].size)
    leaves[widest] = leaves[widest][..., :1]
    checkpoints.save_checkpoint(ckpt, meta, leaves, metrics)
    return ("seeds-1-1.npz", "does not match this trainer", "--force")


@pytest.mark.parametrize(
    "damage",
    [_torn_checkpoint, _torn_chunk, _copied_over, _another_config, _another_algorithm,
     _another_shape],
)  # fmt: skip
def test_a_damaged_run_is_refused_on_resume_before_anything_starts(
    damage: Any,
    tiny_run: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = _resumable_copy(tiny_run, tmp_path / "run")
    needles = damage(out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    resume = ("reproduce", "--preset", "tiny", "--out", out, "--resume")
    code, _, err = run_main(monkeypatch, capsys, *resume)
    assert_refused(code, err, *needles)
    assert "delete it" not in err or damage is _torn_checkpoint
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    if damage is _copied_over:  # evaluate would count seed 1 twice
        code, _, err = run_main(monkeypatch, capsys, "evaluate", out, "--episodes", "1")
        assert_refused(code, err, *needles)
        assert not (out / "evaluation.csv").exists()
    evaluated = {
        _another_algorithm: ("holds ca-vdn, not vdn", "restore it"),
        _another_shape: ("does not match this trainer", "restore it"),
    }
    if damage in evaluated:
        code, _, err = run_main(monkeypatch, capsys, "evaluate", out, "--episodes", "1")
        assert_refused(code, err, *evaluated[damage])
    if damage is _another_config:
        # Resuming with other options is refused from config.toml, naming what differs.
        code, _, err = run_main(monkeypatch, capsys, *resume, "--seeds", "3")
        assert_refused(code, err, "another config", "seeds: 2 -> 3")
        # An emptied config.toml is named, not blamed on a checkpoint.
        (out / "config.toml").write_text("")
        code, _, err = run_main(monkeypatch, capsys, "evaluate", out, "--episodes", "1")
        assert_refused(code, err, "config.toml' is empty", "restore")


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (("reproduce", "--preset", "nope"), ("unknown preset 'nope'", "paper")),
        (("reproduce", "--preset", "tiny", "--malfunction-at", "400"), ("--malfunction-at",)),
        (("reproduce", "--preset", "tiny", "--episodes", "100"), ("episode 150",)),
        (("reproduce", "--preset", "tiny", "--seeds", "0"), ("--seeds",)),
        (("reproduce", "--preset", "tiny", "--resume", "--force"), ("--resume", "--force")),
        (("evaluate", "/nonexistent/run"), ("no config.toml",)),
    ],
)
def test_bad_input_is_refused_in_one_line(
    args: tuple[str, ...],
    needles: tuple[str, ...],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    if args[0] == "reproduce" and "--out" not in args:
        args = (*args, "--out", str(tmp_path / "run"))
    if "--force" in args:
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / "keep.txt").write_text("mine")
    code, _, err = run_main(monkeypatch, capsys, *args)
    assert_refused(code, err, *needles)
    assert not (tmp_path / "run" / "config.toml").exists()


@pytest.mark.slow
def test_a_refusal_from_the_console_script_has_no_traceback(cli_env: dict, tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("not a run")
    # The installed entry point ([project.scripts]), not ``python -m coadapt``.
    script = Path(sys.executable).parent / "coadapt"
    result = subprocess.run(
        [script, "reproduce", "--preset", "tiny", "--out", tmp_path],
        env=cli_env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert_refused(result.returncode, result.stderr, "not empty")
    assert (tmp_path / "notes.txt").read_text() == "not a run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_reproduce_takes_set_after_its_own_options(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from coadapt.cli.reproduce_cmd import preset_config

    config = preset_config("tiny", seeds=3, overrides=["seeds=4", "learning.lr=0.002"])
    assert (config.seeds, config.learning.lr) == (4, 0.002)
    assert config.episodes == load_config(preset="tiny").episodes  # the rest is the preset's
    out = tmp_path / "run"
    code, _, err = run_main(
        monkeypatch, capsys, "reproduce", "--preset", "tiny", "--out", out,
        "--set", "learning.lrr=0.1",
    )  # fmt: skip
    assert_refused(code, err, "learning.lrr")
    assert not out.exists()  # a refused run writes nothing
