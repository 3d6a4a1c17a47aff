"""The run report's items (per-seed panels, the trigger's drop, loss and epsilon, the GIFs,
definitions, the command) and ``coadapt report RUN_DIR``, which rebuilds it from the folder."""

from __future__ import annotations

import base64
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coadapt.adapt.trigger import MalfunctionTrigger, TriggerConfig
from coadapt.evaluation.drops import ring_drops, sliding_drops, trigger_drops
from tests.helpers import assert_refused, run_main


def _sections(html: str) -> list[str]:
    return [re.sub(r"&#x27;", "'", h) for h in re.findall(r"<h2[^>]*>([^<]*)", html)]


def test_the_recomputed_drop_is_the_reference_mean_less_the_recent_mean() -> None:
    """Independent recomputation: at episode t the drop is the mean of the ``reference_window``
    returns before the last ``window`` ones, less the mean of the last ``window``."""
    trigger = MalfunctionTrigger.of(TriggerConfig(mode="oracle", window=3, reference_window=5))
    returns = np.random.default_rng(7).normal(size=(20, 2)).astype(np.float32)
    returns[12:, 1] -= 10.0  # a malfunction of agent 1 at episode 12
    frame = pd.DataFrame(
        [
            {
                "algorithm": "ca-vdn",
                "seed": 0,
                "episode": t,
                "agent": f"agent_{i}",
                "label": label,
                "train_reward": float(returns[t, i]),
            }  # fmt: skip
            for t in range(20)
            for i, label in enumerate(["blue", "red"])
        ]
    )
    drops = trigger_drops(frame, trigger)
    wide = drops.pivot(index="episode", columns="label", values="drop")[["blue", "red"]]
    length = trigger.buffer_length
    expected = np.full((20, 2), np.nan)
    for t in range(length - 1, 20):
        ring = returns[t - length + 1 : t + 1]
        expected[t] = ring[: -trigger.window].mean(0) - ring[-trigger.window :].mean(0)
    np.testing.assert_allclose(wide.to_numpy(), expected, rtol=1e-5, atol=1e-5)
    assert wide["red"].iloc[14] > 5 > abs(wide["blue"].iloc[14])  # the broken agent's drop
    # More rings than one batch: the padding of the last batch changes nothing.
    many = np.random.default_rng(8).normal(size=(700, 1)).astype(np.float32)
    again = sliding_drops(ring_drops(trigger), length, many)
    t = 650
    ring = many[t - length + 1 : t + 1]
    assert again[t, 0] == pytest.approx(ring[:-3].mean() - ring[-3:].mean(), abs=1e-5)


def test_a_runs_report_shows_what_a_researcher_looks_for(tiny_run: Path) -> None:
    html = (tiny_run / "report.html").read_text()
    sections = _sections(html)
    for title in (
        "Greedy test return per seed",
        "The trigger's windowed drop",
        "Loss and exploration",
        "A greedy episode before and after the malfunction",
        "Run",
    ):
        assert title in sections, sections
    # Both episode GIFs, embedded as GIFs (no link out of the page).
    gifs = re.findall(r'src="data:image/gif;base64,([^"]+)"', html)
    assert len(gifs) == 2
    assert all(base64.b64decode(g).startswith(b"GIF8") for g in gifs)
    for name in ("seeds", "trigger-drop", "training"):
        assert (tiny_run / "figures" / f"{name}.png").is_file()
    # The metrics' definitions sit beside them, and the command that made the run heads "Run".
    for term in ("drop_depth", "post_auc", "episodes_to_recovery"):
        assert re.search(rf"<dt>{term}</dt><dd>[^<]{{20,}}</dd>", html), term
    assert "coadapt reproduce --preset tiny --out" in html
    assert "--workers 2" in html


def test_coadapt_report_rebuilds_a_runs_report_and_writes_nothing_else(
    tiny_run: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    copy = tmp_path / "run"
    shutil.copytree(tiny_run, copy)
    (copy / "report.html").unlink()
    before = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    code, out, err = run_main(monkeypatch, capsys, "report", copy)
    assert code == 0, err
    assert out.strip() == str(copy / "report.html")
    after = {p: p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    assert set(after) == set(before) | {copy / "report.html"}
    assert all(after[p] == data for p, data in before.items())
    rebuilt = (copy / "report.html").read_text()
    assert _sections(rebuilt) == _sections((tiny_run / "report.html").read_text())
    assert "rebuilt by `coadapt report`" in rebuilt
    assert "coadapt reproduce --preset tiny" in rebuilt  # the command, read from config.toml
    # --out elsewhere: written there, the run's own report left alone.
    other = tmp_path / "elsewhere.html"
    code, out, err = run_main(monkeypatch, capsys, "report", copy, "--out", other)
    assert code == 0, err
    assert other.is_file() and (copy / "report.html").read_text() == rebuilt


def test_coadapt_report_refuses_a_folder_that_holds_no_run_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "mine.txt").write_text("mine")
    code, _, err = run_main(monkeypatch, capsys, "report", tmp_path)
    assert_refused(code, err, "holds neither a sweep", "finished run", "--out")
    assert [p.name for p in tmp_path.iterdir()] == ["mine.txt"]
