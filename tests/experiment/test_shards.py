"""The host side: shards across processes, chunked checkpoints, resume and refusals."""

import json

import numpy as np
import pytest

from coadapt.errors import CoadaptError
from coadapt.experiment.run import train
from coadapt.runtime.jobs import shard_seeds
from coadapt.runtime.worker import run_shard
from coadapt.store.checkpoints import (
    load_checkpoint,
    metrics_chunk_path,
    shard_checkpoint_path,
    snapshot_path,
)


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k == "loss":  # a batched mean: its last float bits depend on the reduction order
            np.testing.assert_allclose(a[k], b[k], rtol=1e-5)
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def one_process(small_config):
    return train(small_config(), workers=1)


def test_shards_are_contiguous_and_cover_every_seed():
    assert shard_seeds(list(range(10)), 3) == [[0, 1, 2], [3, 4, 5, 6], [7, 8, 9]]
    assert shard_seeds([4, 5], 8) == [[4], [5]]


def test_two_processes_give_the_one_process_result(one_process, small_config):
    events: list[dict] = []
    two = train(small_config(), workers=2, progress=events.append)
    # The worker processes' chunk events reach the driver (through the pool's manager queue).
    done = sorted((tuple(e["seeds"]), e["episodes_done"]) for e in events)
    # Chunks of 20 episodes, also ending at the malfunction episode 30.
    assert done == [((s,), d) for s in (0, 1) for d in (20, 30, 40)]
    a, b = one_process.algorithms["ca-vdn"], two.algorithms["ca-vdn"]
    assert a.seeds == b.seeds == [0, 1]
    assert a.metrics["train_reward"].shape == (40, 2, 4)
    _assert_same(a.metrics, b.metrics)


def test_resume_from_a_checkpoint_equals_an_uninterrupted_run(tmp_path, one_process, small_config):
    cfg = small_config()
    cfg_json = json.dumps(cfg.model_dump(mode="json"))
    ckpt = shard_checkpoint_path(tmp_path, "ca-vdn", [0, 1])
    # Stop after the first chunk, as a killed run would, then resume.
    run_shard(cfg_json, "ca-vdn", [0, 1], str(ckpt), False, stop_after_chunks=1)
    meta, _, partial = load_checkpoint(ckpt)
    assert meta["episodes_done"] == 20 and partial["train_reward"].shape[0] == 20
    # Killed again one chunk later: the metrics come back from the appended chunk files.
    run_shard(cfg_json, "ca-vdn", [0, 1], str(ckpt), True, stop_after_chunks=1)
    # That chunk ends at the malfunction episode, 30.
    assert load_checkpoint(ckpt)[2]["train_reward"].shape[0] == 30
    resumed = run_shard(cfg_json, "ca-vdn", [0, 1], str(ckpt), True)
    _assert_same(one_process.algorithms["ca-vdn"].metrics, resumed)
    _assert_same(one_process.algorithms["ca-vdn"].metrics, load_checkpoint(ckpt)[2])
    # Append-only: the checkpoint holds the state; each chunk's metrics are a file of their own.
    with np.load(ckpt) as data:
        assert not [k for k in data.files if k.startswith("metrics/")]
    assert metrics_chunk_path(ckpt, 30).exists()
    metrics_chunk_path(ckpt, 30).unlink()  # a lost chunk is refused, never silently skipped
    with pytest.raises(CoadaptError, match="corrupt"):
        load_checkpoint(ckpt)
    # The chunk that crosses the malfunction ends at it, and the policy there is kept.
    assert snapshot_path(ckpt, 30).exists()


def test_a_checkpoint_of_another_config_is_refused(tmp_path, small_config):
    ckpt = shard_checkpoint_path(tmp_path, "ca-vdn", [0, 1])
    cfg_json = json.dumps(small_config().model_dump(mode="json"))
    run_shard(cfg_json, "ca-vdn", [0, 1], str(ckpt), False, stop_after_chunks=1)
    other = json.dumps(small_config("learning.lr=0.01").model_dump(mode="json"))
    with pytest.raises(CoadaptError, match="another config"):
        run_shard(other, "ca-vdn", [0, 1], str(ckpt), True)


def test_a_corrupt_checkpoint_is_refused(tmp_path, small_config):
    ckpt = shard_checkpoint_path(tmp_path, "ca-vdn", [0, 1])
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"PK\x03\x04 truncated")
    cfg_json = json.dumps(small_config().model_dump(mode="json"))
    with pytest.raises(CoadaptError, match="corrupt"):
        run_shard(cfg_json, "ca-vdn", [0, 1], str(ckpt), True)


def test_a_pool_stopped_on_an_error_leaves_no_worker_running():
    # What the local engine does when the driver itself fails mid-run (an exception, Ctrl-C):
    # shutdown(wait=False) alone would leave this worker sleeping on, orphaned.
    import multiprocessing as mp
    import time
    from concurrent.futures import ProcessPoolExecutor

    from coadapt.runtime.engines import _stop_workers
    from tests.helpers import ended_within, process_alive

    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))
    pool.submit(time.sleep, 60)
    deadline = time.monotonic() + 60
    while not pool._processes and time.monotonic() < deadline:
        time.sleep(0.01)
    processes = list(pool._processes.values())
    pids = [p.pid for p in processes]
    assert pids and all(process_alive(pid) for pid in pids)
    _stop_workers(pool)
    pool.shutdown(wait=False, cancel_futures=True)
    # Read from /proc, not Process.is_alive: the pool's own thread may have reaped the worker.
    assert ended_within(pids, 2.0)


class _Exited:
    """A worker process as the local engine's tracker sees it, already ended."""

    def __init__(self, exitcode: int) -> None:
        self.exitcode = exitcode

    def join(self, timeout: float | None = None) -> None:
        pass


@pytest.mark.parametrize("heard", [True, False])
def test_a_killed_worker_is_named_even_before_it_reported_its_shard(monkeypatch, heard):
    import signal

    from coadapt.runtime import engines

    monkeypatch.setattr(engines.time, "sleep", lambda _: None)
    tracker = engines._Tracker(None)
    # PID 11 killed; PID 12 stopped by the pool (SIGTERM) once the pool broke.
    tracker.processes = {11: _Exited(-signal.SIGKILL), 12: _Exited(-signal.SIGTERM)}
    if heard:
        tracker.running = {11: "vdn/seeds-1", 12: "vdn/seeds-0"}
    jobs = [engines.ShardJob(f"vdn/seeds-{s}", "{}", "vdn", (s,)) for s in (0, 1)]
    first, other = tracker.lost(jobs)
    assert "(PID 11) " in first.error and "was killed (SIGKILL" in first.error
    assert "--resume" in first.error and "died" in other.error
    if heard:
        assert first.shard_id == "vdn/seeds-1" and "of shard vdn/seeds-1" in first.error
    else:  # killed before its started event arrived: which shard it ran is not known
        assert "while running one of the shards vdn/seeds-0, vdn/seeds-1" in first.error


_DRIVER = """
import multiprocessing as mp, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from coadapt.runtime.worker_events import exit_with_parent
if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"),
                               initializer=exit_with_parent, initargs=(os.getpid(),))
    pool.submit(time.sleep, 120)
    while not pool._processes:
        time.sleep(0.01)
    print(*pool._processes, flush=True)
    time.sleep(120)
"""


def test_a_driver_killed_with_sigkill_leaves_no_worker_behind(tmp_path):
    # The local engine's workers watch their driver (exit_with_parent): a run killed with
    # kill -9 must not leave them training, or waiting on its pipes, for good.
    import signal
    import subprocess
    import sys

    from tests.helpers import ended_within, process_alive

    script = tmp_path / "driver.py"
    script.write_text(_DRIVER)
    driver = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(driver.stdout.readline())
    assert process_alive(worker)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    assert ended_within([worker], 30.0), "the worker outlived its killed driver"


@pytest.mark.parametrize("death", ["as it starts", "before the queue"])
def test_a_manager_that_dies_leaves_the_run_without_progress(monkeypatch, death):
    """A progress manager that dies (here for real: its process ends in its initializer, as
    if killed while starting) costs the run its events, not the run itself."""
    from multiprocessing.managers import SyncManager

    from coadapt.runtime import worker_events
    from tests.helpers import exit_at_once

    if death == "as it starts":
        monkeypatch.setattr(worker_events, "exit_with_parent", exit_at_once)
    else:

        def dead_queue(self):
            raise EOFError

        monkeypatch.setattr(SyncManager, "Queue", dead_queue, raising=False)
    heard: list[dict] = []
    with worker_events.progress_queue(heard.append) as events:
        assert events is None
        worker_events.reporter(events)({"started": "vdn/seeds-0", "pid": 1})  # no error
    assert heard == []


def test_a_failed_shards_error_names_a_file_only_where_it_has_one() -> None:
    import errno

    from coadapt.runtime.engines import error_text

    big = OSError(errno.EFBIG, "File too large", "/runs/x/checkpoints/vdn/seeds-0-1.npz")
    assert error_text(big).startswith("'/runs/x/checkpoints/vdn/seeds-0-1.npz': file too large")
    assert error_text(BrokenPipeError(errno.EPIPE, "Broken pipe")) == (
        "BrokenPipeError: [Errno 32] Broken pipe"
    )
    assert error_text(OSError("the store refused it")) == "OSError: the store refused it"
    assert error_text(ValueError("first\nlast line")) == "ValueError: last line"
