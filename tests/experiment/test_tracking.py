"""Live tracking (`--logger`): what each backend receives, read back with its own reader."""

from __future__ import annotations

import csv
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from coadapt.runtime.tracking import ShardTracker, chunk_points
from coadapt.store.manifest import clear_run, foreign_file, read_manifest
from tests.helpers import assert_refused, coadapt, run_main


@pytest.fixture(scope="module")
def tracked_run(cli_env: dict, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`tiny_run`'s command with CSV and TensorBoard tracking (the same compiled programs)."""
    out = tmp_path_factory.mktemp("tracked") / "run"
    result = coadapt(
        "reproduce", "--preset", "tiny", "--out", out, "--workers", "2",
        "--logger", "csv", "--logger", "tensorboard", env=cli_env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-4000:]
    assert "--logger" not in result.stderr  # no backend was dropped
    return out


def _csv_rows(run: Path, algorithm: str) -> list[dict[str, str]]:
    rows = []
    for path in sorted((run / "tracking" / algorithm).glob("*.csv")):
        with path.open(newline="") as f:
            rows += list(csv.DictReader(f))
    return rows


def test_tracking_changes_no_result(tracked_run: Path, tiny_run: Path) -> None:
    pd.testing.assert_frame_equal(
        pd.read_parquet(tracked_run / "metrics.parquet").drop(columns="relation_row"),
        pd.read_parquet(tiny_run / "metrics.parquet").drop(columns="relation_row"),
    )


def test_the_csv_holds_every_greedy_test_as_metrics_parquet_does(tracked_run: Path) -> None:
    frame = pd.read_parquet(tracked_run / "metrics.parquet")
    tests = frame.dropna(subset=["test_reward"])
    for algorithm in ("vdn", "ca-vdn"):  # ca-vdn forks from vdn: its prefix is logged too
        expected = (
            tests[tests.algorithm == algorithm].groupby(["seed", "episode"])["test_reward"].sum()
        )
        rows = _csv_rows(tracked_run, algorithm)
        got = pd.Series(
            [float(r["test/team"]) for r in rows],
            index=pd.MultiIndex.from_tuples(
                [(int(r["seed"]), int(r["episode"])) for r in rows], names=["seed", "episode"]
            ),
        ).sort_index()
        assert list(got.index) == list(expected.index), algorithm
        np.testing.assert_allclose(got.to_numpy(), expected.to_numpy(), rtol=1e-6)
        epsilon = frame[(frame.algorithm == algorithm) & (frame.agent == frame.agent.iloc[0])]
        epsilon = epsilon.set_index(["seed", "episode"])["epsilon"]
        for r in rows[:5]:
            assert float(r["train/epsilon"]) == pytest.approx(
                float(epsilon[(int(r["seed"]), int(r["episode"]))])
            )


def test_tensorboard_reads_the_same_points(tracked_run: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    rows = [r for r in _csv_rows(tracked_run, "ca-vdn") if r["seed"] == "1"]
    events = EventAccumulator(str(tracked_run / "tracking" / "tensorboard" / "ca-vdn" / "seed-1"))
    events.Reload()
    scalars = events.Scalars("test/team")
    assert [s.step for s in scalars] == [int(r["episode"]) for r in rows]
    np.testing.assert_allclose(
        [s.value for s in scalars], [float(r["test/team"]) for r in rows], rtol=1e-6
    )
    assert {"train/loss", "train/epsilon", "train/green", "trigger/firings", "test/green"} <= set(
        events.Tags()["scalars"]
    )


def test_the_tracking_folder_is_the_runs_own(tracked_run: Path, tmp_path: Path) -> None:
    """`--force` may delete it whole (its file names are the backends'), nothing else."""
    assert "tracking" in (read_manifest(tracked_run) or set())
    out = tmp_path / "copy"
    shutil.copytree(tracked_run, out)
    listed = read_manifest(out) or set()
    assert foreign_file(out, listed) is None
    (out / "notes.txt").write_text("mine")
    assert foreign_file(out, listed) == "notes.txt"
    (out / "notes.txt").unlink()
    clear_run(out)
    assert not (out / "tracking").exists() and not (out / "config.toml").exists()


def _host(run: Path) -> dict[str, np.ndarray]:
    """A chunk's metrics as a worker holds them: the first chunk file of a checkpoint."""
    path = sorted((run / "checkpoints" / "vdn").glob("seeds-*.metrics-0.npz"))[0]
    with np.load(path) as data:
        return {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith("metrics/")}


def test_mlflow_receives_the_points(
    tracked_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mlflow.tracking import MlflowClient

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # the default: the run's sqlite
    host = _host(tracked_run)
    n_seeds = host["test_reward"].shape[1]
    tracker = ShardTracker(("mlflow",), tmp_path, "vdn", [7, 8][:n_seeds], 0, {"name": "t"}, 4)
    tracker.log_chunk(host, 0)
    tracker.close()
    assert "mlflow" in tracker.backends  # not dropped
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    (experiment,) = [e for e in client.search_experiments() if e.name == "t"]
    runs = client.search_runs([experiment.experiment_id])
    assert sorted(r.data.tags["seed"] for r in runs) == ["7", "8"][:n_seeds]
    run = next(r for r in runs if r.data.tags["seed"] == "7")
    history = client.get_metric_history(run.info.run_id, "test/team")
    expected = [(e, v["test/team"]) for s, e, v in chunk_points(host, 0) if s == 0]
    assert [m.step for m in history] == [e for e, _ in expected]
    np.testing.assert_allclose([m.value for m in history], [v for _, v in expected], rtol=1e-6)
    assert run.info.status == "FINISHED"


def test_wandb_gets_one_run_per_seed_with_episode_steps(
    tracked_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """wandb 0.32 has no reader of its offline files, so the calls are recorded (a stand-in
    module) and a real offline run is only checked to finish without being dropped."""
    host = _host(tracked_run)
    calls: list[tuple] = []

    class Run:
        def __init__(self, **kwargs: object) -> None:
            calls.append(("init", kwargs))

        def log(self, values: dict, step: int) -> None:
            calls.append(("log", step, values["test/team"] if "test/team" in values else None))

        def finish(self) -> None:
            calls.append(("finish",))

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=lambda **k: Run(**k)))
    tracker = ShardTracker(("wandb",), tmp_path / "t", "vdn", [3, 4], 0, {"name": "x"}, 4)
    tracker.log_chunk(host, 0)
    tracker.close()
    inits = [c[1] for c in calls if c[0] == "init"]
    assert [i["config"]["seed"] for i in inits] == [3, 4]
    assert len({i["id"] for i in inits}) == 2 and all(i["resume"] == "allow" for i in inits)
    steps = [c[1] for c in calls if c[0] == "log"]
    assert steps == [e for _, e, _ in chunk_points(host, 0)]
    assert sum(c[0] == "finish" for c in calls) == 2
    monkeypatch.undo()

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    real = ShardTracker(("wandb",), tmp_path / "real", "vdn", [0], 0, {"name": "x"}, 4)
    real.log_chunk({k: v[:, :1] for k, v in host.items()}, 0)
    real.close()
    assert "wandb" in real.backends
    assert list((tmp_path / "real" / "wandb").glob("offline-run-*/run-*.wandb"))


def test_a_backend_that_fails_is_dropped_and_training_goes_on(
    tracked_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tracker = ShardTracker(("csv", "tensorboard"), tmp_path, "vdn", [0, 1], 0, {}, 4)
    path = tracker.backends["csv"].path
    path.unlink()
    path.mkdir()  # appending to it fails, whoever runs the tests
    tracker.log_chunk(_host(tracked_run), 0)
    tracker.close()
    assert list(tracker.backends) == ["tensorboard"]
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("coadapt: --logger csv stopped for vdn seeds 0-1") and "goes on" in line


def test_bad_loggers_are_refused_before_anything_is_written(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    code, _, err = run_main(
        monkeypatch, capsys, "train", "--preset", "tiny", "--out", out, "--logger", "tensorbord"
    )
    assert_refused(code, err, "--logger", "'tensorbord' is not one of", "tensorboard")
    import importlib.util

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "mlflow" else real_find_spec(n, *a)
    )
    code, _, err = run_main(
        monkeypatch, capsys, "reproduce", "--preset", "tiny", "--out", out, "--logger", "mlflow"
    )
    assert_refused(code, err, "--logger mlflow needs the mlflow package", "coadapt[tracking]")
    monkeypatch.undo()
    for name in ("WANDB_MODE", "WANDB_API_KEY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc: not logged in
    monkeypatch.setenv("NETRC", str(tmp_path / "none"))
    code, _, err = run_main(
        monkeypatch, capsys, "sweep", "smoke", "--out", out, "--logger", "wandb"
    )
    assert_refused(code, err, "not logged in to W&B", "WANDB_MODE=offline")
    assert not out.exists()


def test_tensorboard_reads_the_points_while_the_run_is_in_progress(tmp_path: Path) -> None:
    """After each chunk, before the next one trains, the events so far are on disk."""
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from coadapt.config.load import load_config
    from coadapt.runtime.worker import run_shard

    config = load_config(preset="tiny", overrides=["run.loggers=['tensorboard']"])
    checkpoint = tmp_path / "run" / "checkpoints" / "vdn" / "seeds-0-1.npz"
    checkpoint.parent.mkdir(parents=True)
    seen: list[tuple[int, list[int]]] = []

    def after_chunk(event: dict) -> None:
        folder = tmp_path / "run" / "tracking" / "tensorboard" / "vdn" / "seed-1"
        events = EventAccumulator(str(folder))
        events.Reload()
        seen.append((event["episodes_done"], [s.step for s in events.Scalars("test/team")]))

    run_shard(json.dumps(config.model_dump(mode="json")), "vdn", [0, 1], str(checkpoint),
              False, report=after_chunk)  # fmt: skip
    test_every, chunk = config.evaluation.test_every, config.run.chunk_episodes
    assert [done for done, _ in seen] == list(range(chunk, config.episodes + 1, chunk))
    for done, steps in seen:  # each chunk's points readable before the next chunk trains
        assert steps == list(range(0, done, test_every))
