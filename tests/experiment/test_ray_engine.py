"""The Ray engine on a local Ray instance: same results as the local engine, retries of a lost
worker, and a clear, quick error for a cluster that is not there."""

from __future__ import annotations

import functools
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from coadapt.errors import CoadaptError
from coadapt.experiment.sweep import (
    load_sweep,
    read_index,
    run_sweep,
)
from coadapt.runtime.engines import execute_shard
from coadapt.runtime.jobs import ShardJob, ShardOutcome
from coadapt.runtime.ray_engine import RayEngine, check_reachable
from coadapt.store.checkpoints import load_shard_result

pytest.importorskip("ray")
pytestmark = pytest.mark.ray

#: The shard whose worker dies on its first attempt.
VICTIM = "two-fail/vdn/seeds-0-1"


def crash_once_after_first_chunk(job: ShardJob, marker: str, victim: str) -> ShardOutcome:
    """The shard task, except that ``victim``'s first attempt kills its own worker process
    after the first chunk (as a lost node would); the marker file counts the attempts."""
    if job.shard_id != victim:
        return execute_shard(job)
    with open(marker, "a") as handle:
        handle.write(f"{os.getpid()}\n")
    attempt = len(Path(marker).read_text().splitlines())

    def report(event: dict) -> None:
        if attempt == 1:
            os._exit(1)

    return execute_shard(job, report=report)


@pytest.fixture(scope="module")
def ray_run(ray_instance, tiny_sweep_file, tmp_path_factory):
    # Ship this test module's task by value: Ray workers need not import the tests package.
    ray_instance.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    root = tmp_path_factory.mktemp("ray")
    marker = root / "attempts.txt"
    task = functools.partial(crash_once_after_first_chunk, marker=str(marker), victim=VICTIM)
    engine = RayEngine(max_retries=2, task=task)
    summary = run_sweep(load_sweep(tiny_sweep_file), root / "out", engine)
    return root / "out", marker, summary


def test_ray_results_equal_the_local_engine(ray_run, local_run):
    out, _, summary = ray_run
    assert summary.shards_failed == [] and summary.shards_run == 4
    local, remote = read_index(local_run), read_index(out)
    assert [s["shard"] for s in local["shards"]] == [s["shard"] for s in remote["shards"]]
    assert remote["engine"] == "ray"
    for entry in local["shards"]:
        _, a = load_shard_result(local_run / entry["result"])
        _, b = load_shard_result(out / entry["result"])
        assert sorted(a) == sorted(b)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{entry['shard']} {key}")
    # Ray tasks do not share the driver's disk: no checkpoints were written under --out.
    assert not list(out.rglob("checkpoints"))


def test_a_lost_worker_is_retried_and_its_shard_lands_once(ray_run):
    out, marker, _ = ray_run
    pids = marker.read_text().split()
    assert len(pids) == 2 and pids[0] != pids[1]  # two attempts, in two worker processes
    entries = [s for s in read_index(out)["shards"] if s["shard"] == VICTIM]
    assert len(entries) == 1 and entries[0]["status"] == "done"
    results = list(out.glob("two-fail/shards/vdn-*.npz"))
    assert [p.name for p in results] == ["vdn-seeds-0-1.npz"]
    meta, metrics = load_shard_result(results[0])
    assert meta["shard"] == VICTIM and metrics["train_reward"].shape == (200, 2, 4)


def closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_an_unreachable_cluster_fails_fast_and_starts_nothing(scheme, tiny_sweep_file, tmp_path):
    address = f"{scheme}127.0.0.1:{closed_port()}"
    out = tmp_path / "out"
    start = time.monotonic()
    with pytest.raises(CoadaptError) as info:
        run_sweep(load_sweep(tiny_sweep_file), out, RayEngine(address, connect_timeout=2.0))
    assert time.monotonic() - start < 10
    message = str(info.value)
    assert "\n" not in message and "cannot reach the Ray cluster" in message and address in message
    assert not out.exists()


@pytest.mark.parametrize("command", ["sweep", "reproduce", "train"])
def test_the_cli_reports_an_unreachable_cluster_in_one_line(
    command, tiny_sweep_file, tmp_path, monkeypatch, capsys
):
    from coadapt.cli import main

    address = f"127.0.0.1:{closed_port()}"
    what = [str(tiny_sweep_file)] if command == "sweep" else ["--preset", "tiny"]
    empty = tmp_path / "empty"
    empty.mkdir()
    # A new folder below new parents, and an existing empty folder: the refusal leaves neither
    # a folder nor a lock file behind.
    for out in (tmp_path / "new" / "parents" / "out", empty):
        monkeypatch.setattr(
            sys, "argv",
            ["coadapt", command, *what, "--out", str(out), "--engine", "ray",
             "--address", address, "--connect-timeout", "1"],
        )  # fmt: skip
        with pytest.raises(SystemExit) as info:
            main()
        err = capsys.readouterr().err
        assert info.value.code == 2
        assert err.startswith("coadapt: error: cannot reach the Ray cluster")
        assert err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]
    assert list(empty.iterdir()) == []
    if command == "sweep":
        return  # sweeps have no --force
    # --force with a bad address: refused before the old run is deleted.
    from coadapt.store import manifest

    old = tmp_path / "old"
    old.mkdir()
    (old / "config.toml").write_text("old run")
    manifest.record(old, [old / "config.toml"])
    monkeypatch.setattr(
        sys, "argv",
        ["coadapt", command, *what, "--out", str(old), "--force", "--engine", "ray",
         "--address", address, "--connect-timeout", "1"],
    )  # fmt: skip
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 2 and "cannot reach" in capsys.readouterr().err
    assert (old / "config.toml").read_text() == "old run"


def test_a_silent_host_times_out_within_the_connect_timeout(monkeypatch):
    def never_answers(address, timeout):
        time.sleep(min(timeout, 0.2))
        raise TimeoutError("timed out")

    monkeypatch.setattr(socket, "create_connection", never_answers)
    with pytest.raises(CoadaptError, match=r"timed out, waited up to 0\.2 s"):
        check_reachable("10.0.0.1:6379", 0.2)


def test_auto_without_a_cluster_says_how_to_start_one(monkeypatch):
    import ray._private.services as services

    def nothing_running(address, temp_dir=None):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(services, "canonicalize_bootstrap_address", nothing_running)
    with pytest.raises(CoadaptError, match="ray start --head"):
        check_reachable("auto", 1.0)


# ----- coadapt reproduce --engine ray: a run folder is a one-cell sweep on any engine ---------
def test_a_run_folder_on_ray_equals_the_local_run(ray_instance, small_config, tmp_path):
    """The same run folder from Ray tasks (checkpoints returned to the driver, no shared disk)
    as from the local engine: the same metrics and checkpoints, so evaluate/render work."""
    import pandas as pd

    from coadapt.experiment.run import run_experiment
    from coadapt.store.checkpoints import load_checkpoint, snapshot_path

    config = small_config()
    local = run_experiment(config, tmp_path / "local", workers=2, show_progress=False)
    ray = run_experiment(
        config, tmp_path / "ray", workers=2, show_progress=False, engine=RayEngine(workers=2)
    )
    a = pd.read_parquet(local / "metrics.parquet").drop(columns=["loss", "relation_row"])
    b = pd.read_parquet(ray / "metrics.parquet").drop(columns=["loss", "relation_row"])
    pd.testing.assert_frame_equal(a, b)
    for seed in config.seed_list:
        path = ray / "checkpoints" / "ca-vdn" / f"seeds-{seed}-{seed}.npz"
        assert load_checkpoint(path)[0]["episodes_done"] == config.episodes
        assert snapshot_path(path, 30).is_file()
    assert "ray" in (ray / "report.html").read_text()
    assert not list(ray.rglob("*.tmp"))


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        ({"num_gpus": float("nan")}, "--gpus-per-shard"),
        ({"num_gpus": float("inf")}, "--gpus-per-shard"),
        ({"num_gpus": 1.5}, "whole number"),
        ({"num_gpus": -1.0}, "--gpus-per-shard"),
        ({"connect_timeout": float("nan")}, "--connect-timeout"),
        ({"connect_timeout": -1.0}, "--connect-timeout"),
        ({"connect_timeout": float("inf")}, "--connect-timeout"),
    ],
)
def test_engine_options_out_of_range_are_refused_before_anything_starts(options, needle):
    with pytest.raises(CoadaptError, match=needle):
        RayEngine("127.0.0.1:1", **options)


def test_more_gpus_per_shard_than_the_cluster_has_is_refused_not_queued_forever(ray_instance):
    from coadapt.cli.engine_options import make_engine

    gpus = ray_instance.cluster_resources().get("GPU", 0.0)
    engine = RayEngine(num_gpus=1.0 if gpus < 1 else gpus + 1)
    with pytest.raises(CoadaptError, match="more GPUs than this machine has"):
        engine.start()
    assert ray_instance.is_initialized()  # the test's own instance is left running
    with pytest.raises(CoadaptError, match="--gpus-per-shard needs --engine ray"):
        make_engine("local", num_gpus=1.0)


def test_gpus_per_shard_on_the_local_engine_is_refused_by_every_command(
    tmp_path, monkeypatch, capsys
):
    from tests.helpers import assert_refused, run_main

    for command in ("train", "reproduce"):
        out = tmp_path / command
        code, _, err = run_main(
            monkeypatch, capsys, command, "--preset", "tiny", "--out", out, "--gpus-per-shard", "1"
        )
        assert_refused(code, err, "--gpus-per-shard needs --engine ray")
        # Values no engine could take are named on the local engine too.
        for option, value in (("--connect-timeout", "nan"), ("--max-retries", "-5")):
            code, _, err = run_main(
                monkeypatch, capsys, command, "--preset", "tiny", "--out", out, option, value
            )
            assert_refused(code, err, option)
        assert not out.exists()
