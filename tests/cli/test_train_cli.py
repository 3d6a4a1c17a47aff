"""`coadapt train` (a run folder's config.toml runs again) and `coadapt config`."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest

from coadapt.config.presets import preset_text
from tests.helpers import assert_refused, coadapt, run_main


def test_train_resumes_a_finished_run_from_its_config_toml(
    tiny_run: Path, cli_env: dict, tmp_path: Path
) -> None:
    """`train --config DIR/config.toml --resume` on a finished copy of a run: the config loads
    back despite its provenance header, nothing is trained again, and the outputs are
    rewritten identically (what a second `make run` does)."""
    out = tmp_path / "copy"
    out.mkdir()
    shutil.copy(tiny_run / "config.toml", out / "config.toml")
    shutil.copytree(tiny_run / "checkpoints", out / "checkpoints")
    checkpoints = {p: p.read_bytes() for p in (out / "checkpoints").rglob("*.npz")}
    result = coadapt(
        "train", "--config", tiny_run / "config.toml", "--out", out, "--resume", env=cli_env
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "Table I" in result.stdout
    assert {p: p.read_bytes() for p in checkpoints} == checkpoints  # nothing trained again
    for name in ("table.csv", "table.md"):
        assert (out / name).read_text() == (tiny_run / name).read_text(), name

    def settings(path: Path) -> list[str]:  # config.toml without its comment header
        return [line for line in path.read_text().splitlines() if not line.startswith("#")]

    assert settings(out / "config.toml") == settings(tiny_run / "config.toml")
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "metrics.parquet").drop(columns="relation_row"),
        pd.read_parquet(tiny_run / "metrics.parquet").drop(columns="relation_row"),
    )
    for stem in ("curves-vdn-ca-vdn", "detections", "table"):
        assert (out / "figures" / f"{stem}.svg").read_bytes() == (
            tiny_run / "figures" / f"{stem}.svg"
        ).read_bytes()
    assert "resumed" in (out / "report.html").read_text()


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


def test_train_and_reproduce_hand_the_same_run_options_on(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """Both commands build one RunOptions from the same flags (nothing trains here), and its
    checks refuse a bad value for either command alike."""
    from coadapt.cli import reproduce_cmd
    from coadapt.cli.engine_options import RunOptions

    seen: list[RunOptions] = []
    monkeypatch.setattr(reproduce_cmd, "run_and_report", lambda c, out, o, **_: seen.append(o))
    flags = ["--out", str(tmp_path / "run"), "--resume", "--workers", "3", "--retries", "2"]
    flags += ["--max-retries", "5", "--connect-timeout", "7"]
    assert run_main(monkeypatch, capsys, "train", "--preset", "tiny", *flags)[0] == 0
    assert run_main(monkeypatch, capsys, "reproduce", "--preset", "tiny", *flags)[0] == 0
    expected = RunOptions(resume=True, workers=3, retries=2, max_retries=5, connect_timeout=7.0)
    assert seen == [expected, expected]
    for command in (["train", "--preset", "tiny"], ["reproduce", "--preset", "tiny"]):
        for bad, needle in (("--workers=0", "--workers must be at least 1"),
                            ("--retries=-1", "--retries must be at least 0")):  # fmt: skip
            code, _, err = run_main(monkeypatch, capsys, *command, bad, "--out", tmp_path / "x")
            assert_refused(code, err, needle)
    assert not (tmp_path / "x").exists()


def test_version_prints_the_installed_version(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from importlib import metadata

    import coadapt

    code, out, err = run_main(monkeypatch, capsys, "--version")
    assert code == 0, err
    assert (
        out.strip() == f"coadapt {metadata.version('coadapt')}" == f"coadapt {coadapt.__version__}"
    )


def test_config_validate_takes_a_preset_name_as_train_does(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = run_main(monkeypatch, capsys, "config", "validate", "quick")
    assert code == 0, err
    assert out.startswith("quick: valid (quick: vdn, ca-vdn; 4 seeds x 8000 episodes")
    code, _, err = run_main(
        monkeypatch, capsys, "config", "validate", "quick", "--set", "seeds=true"
    )
    assert_refused(code, err, "seeds")
