"""`coadapt train` (a run folder's config.toml runs again) and `coadapt config`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coadapt.experiment.config import preset_text
from coadapt.experiment.metrics import COLUMNS

from . import test_reproduce_cli as reproduce_tests
from .test_reproduce_cli import assert_refused, coadapt, run_main

# The session fixtures of the reproduce tests (one tiny run for the whole session).
cli_env = reproduce_tests.cli_env
tiny_run = reproduce_tests.tiny_run


def test_train_reruns_a_run_folders_config(tiny_run: Path, cli_env: dict, tmp_path: Path) -> None:
    """config.toml loads back with its provenance header and gives the same results (VDN only
    here: an algorithm's runs do not depend on which others the config lists)."""
    out = tmp_path / "again"
    result = coadapt(
        "train", "--config", tiny_run / "config.toml", "--set", 'algorithms=["vdn"]',
        "--set", "name='again'", "--out", out, "--workers", "2", env=cli_env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-4000:]
    assert "Table I" in result.stdout
    for name in ("config.toml", "metrics.parquet", "table.csv", "table.md", "report.html"):
        assert (out / name).is_file(), name
    assert (out / "figures" / "curves-vdn.png").is_file()  # no CA partner: one panel
    again = pd.read_parquet(out / "metrics.parquet")
    first = pd.read_parquet(tiny_run / "metrics.parquet")
    first = first[first["algorithm"] == "vdn"].reset_index(drop=True)
    columns = [c for c in COLUMNS if c != "relation_row"]
    pd.testing.assert_frame_equal(again[columns], first[columns])
    np.testing.assert_array_equal(
        np.stack(again["relation_row"].to_numpy()), np.stack(first["relation_row"].to_numpy())
    )
    assert 'name = "again"' in (out / "config.toml").read_text()


def test_config_show_prints_the_shipped_preset(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in ("paper", "quick", "tiny"):
        code, out, err = run_main(monkeypatch, capsys, "config", "show", name)
        assert code == 0, err
        assert out == preset_text(name)
    code, out, _ = run_main(monkeypatch, capsys, "config", "list")
    assert code == 0 and {line.split()[0] for line in out.splitlines()} >= {"paper", "quick"}
    code, _, err = run_main(monkeypatch, capsys, "config", "show", "nope")
    assert_refused(code, err, "unknown preset 'nope'")


def test_config_validate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "exp.toml"
    path.write_text(preset_text("quick"))
    code, out, err = run_main(monkeypatch, capsys, "config", "validate", path)
    assert code == 0, err
    assert "valid" in out and "4 seeds x 8000 episodes" in out
    code, _, err = run_main(
        monkeypatch, capsys, "config", "validate", path, "--set", "learning.lr=-1"
    )
    assert_refused(code, err, "learning.lr")
    path.write_text("seeds = [")
    code, _, err = run_main(monkeypatch, capsys, "config", "validate", path)
    assert_refused(code, err, "not valid TOML")


@pytest.mark.parametrize(
    ("extra", "needles"),
    [
        (("--set", "learning.lrr=3e-4"), ("learning.lrr", "unknown key")),
        (("--set", "seeds"), ("--set 'seeds'", "key=value")),
        (("--set", "algorithms=['vdn', 'dqn']"), ("unknown algorithm 'dqn'",)),
        (("--preset", "paper"), ("exactly one of --config", "--preset")),
        (("--workers", "0"), ("--workers",)),
    ],
)
def test_train_refuses_bad_input_in_one_line(
    extra: tuple[str, ...],
    needles: tuple[str, ...],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    config = tmp_path / "exp.toml"
    config.write_text(preset_text("tiny"))
    out = tmp_path / "run"
    code, _, err = run_main(monkeypatch, capsys, "train", "--config", config, "--out", out, *extra)
    assert_refused(code, err, *needles)
    assert not out.exists()


def test_train_needs_a_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run_main(monkeypatch, capsys, "train", "--out", tmp_path / "run")
    assert_refused(code, err, "--config")
    code, _, err = run_main(monkeypatch, capsys, "train", "--config", tmp_path / "missing.toml")
    assert_refused(code, err, "does not exist")
