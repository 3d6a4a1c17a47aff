"""The shared prefix (experiment/prefix.py): a CA- shard that resumes from its base's fork ends
bit for bit where training it separately ends."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from coadapt.experiment.run import train
from coadapt.runtime.prefix import fork_order, identical_start
from coadapt.store.checkpoints import load_params_snapshot, snapshot_path
from tests.learn.configs import tiny_config

# A trigger that fires soon after it arms (episode 20 + settle 2 + 7 to fill its buffer), at
# an episode that is no chunk boundary: the fork is then the start of that chunk.
TOUCHY = [
    "trigger.mode='detect'",
    "trigger.window=3",
    "trigger.reference_window=4",
    "trigger.threshold=0.01",
    "trigger.z=0.0",
    "trigger.settle_episodes=2",
]


def _forked_and_alone(config, tmp_path: Path):
    """``(events, shared run, CA- alone)``: the pair in one process with checkpoints (the CA-
    shard resumes from the fork), and the CA- variant trained on its own."""
    events: list[dict] = []
    shared = train(config, workers=1, checkpoint_dir=tmp_path / "pair", progress=events.append)
    alone = train(config, workers=1, checkpoint_dir=tmp_path / "alone", algorithms=["ca-vdn"])
    return events, shared, alone


def _first_chunk_start(events: list[dict], algorithm: str) -> int:
    return min(e["episodes_done"] - e["advanced"] for e in events if e["algorithm"] == algorithm)


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize(
    ("overrides", "fork_at"),
    [
        ([], 30),  # the oracle fires at the malfunction (episode 30, a chunk boundary)
        (TOUCHY, None),  # detect fires mid-chunk, at some seed's own episode
        (["trigger.mode='off'"], 60),  # nothing fires: the CA- run is the base run
    ],
    ids=["oracle", "detect", "off"],
)
def test_a_forked_ca_shard_equals_one_trained_alone(tmp_path, overrides, fork_at):
    config = tiny_config(*overrides)
    events, shared, alone = _forked_and_alone(config, tmp_path)
    fired = shared.algorithms["vdn"].metrics["trigger_fired"]  # (episodes, seeds)
    first = int(np.flatnonzero(fired.any(axis=1))[0]) if fired.any() else config.episodes
    start = _first_chunk_start(events, "ca-vdn") if fork_at != 60 else None
    if fork_at is None:  # the boundary at or before the first firing of any seed
        bounds = [0, 25, 30, 55, 60]
        assert 0 < first < 60 and first not in bounds, first
        fork_at = max(b for b in bounds if b <= first)
    if start is not None:
        assert start == fork_at  # the CA- shard trained only from the fork on
    else:
        assert not [e for e in events if e["algorithm"] == "ca-vdn"]  # nothing left to train
    _assert_same(shared.algorithms["ca-vdn"].metrics, alone.algorithms["ca-vdn"].metrics)
    # Before the fork the two algorithms are one run; after the first firing they differ.
    base = shared.algorithms["vdn"].metrics
    ca = shared.algorithms["ca-vdn"].metrics
    np.testing.assert_array_equal(base["train_reward"][:fork_at], ca["train_reward"][:fork_at])
    if first < config.episodes:
        assert not np.array_equal(base["relation_weights"], ca["relation_weights"])
    # The CA- policy "before" the malfunction (episode 30) matches, whoever wrote it.
    pair = tmp_path / "pair" / "ca-vdn" / "seeds-0-1.npz"
    own = tmp_path / "alone" / "ca-vdn" / "seeds-0-1.npz"
    meta, forked = load_params_snapshot(snapshot_path(pair, 30))
    _, trained = load_params_snapshot(snapshot_path(own, 30))
    assert meta["algorithm"] == "ca-vdn"
    for x, y in zip(forked, trained, strict=True):
        np.testing.assert_array_equal(x, y)


def test_no_fork_where_the_ca_network_changes_before_any_firing():
    # Support of no agent is the identity: a base network with a zero self-weight would be
    # changed by the CA update at the first episode, so nothing is shared.
    assert identical_start(np.eye(4, dtype=np.float32))
    assert identical_start(np.full((4, 4), 1.0, np.float32))
    assert not identical_start(np.zeros((4, 4), np.float32))


@dataclass(frozen=True)
class _Job:
    config_json: str
    algorithm: str
    seeds: tuple[int, ...]


def test_fork_order_queues_each_ca_job_a_pool_width_after_its_base():
    cfg = json.dumps({"a": 1})
    jobs = [_Job(cfg, a, s) for s in [(0, 1), (2, 3)] for a in ("vdn", "ca-vdn")]
    names = [(j.algorithm, j.seeds[0]) for j in fork_order(jobs, 2)]
    assert names == [("vdn", 0), ("vdn", 2), ("ca-vdn", 0), ("ca-vdn", 2)]
    one = [(j.algorithm, j.seeds[0]) for j in fork_order(jobs, 1)]
    assert one == [("vdn", 0), ("ca-vdn", 0), ("vdn", 2), ("ca-vdn", 2)]
    # Unpaired jobs (another config, or no base) keep their order.
    lone = [_Job(cfg, "ca-qmix", (0,)), _Job(json.dumps({}), "vdn", (0,))]
    assert fork_order(lone, 2) == lone
