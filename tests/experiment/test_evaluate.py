"""The rendered episode of a seed is its evaluation episode 0, also under a random malfunction."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from coadapt.config.bridge import make_trainer
from coadapt.config.load import load_config
from coadapt.evaluation.evaluate import evaluate_policies, render_episode
from coadapt.evaluation.policies import load_policies
from coadapt.store.checkpoints import config_fingerprint, save_checkpoint, shard_checkpoint_path
from coadapt.store.provenance import config_text

ERRATIC = load_config(
    preset="tiny",
    overrides=[
        "episodes=20",
        "seeds=2",
        "algorithms=['vdn']",
        "malfunctions=[{agent='agent_3', type='erratic:0.5', episode=10}]",
    ],
)


def _finished_run(out: Path) -> None:
    """A run folder whose checkpoint holds the initial parameters, marked as trained."""
    out.mkdir()
    (out / "config.toml").write_text(config_text(ERRATIC))
    seeds = ERRATIC.seed_list
    state = make_trainer(ERRATIC, "vdn").init_batch(seeds)
    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
    meta = {
        "fingerprint": config_fingerprint(ERRATIC),
        "algorithm": "vdn",
        "seeds": seeds,
        "episodes_done": ERRATIC.episodes,
        "n_leaves": len(leaves),
    }
    save_checkpoint(shard_checkpoint_path(out / "checkpoints", "vdn", seeds), meta, leaves, {})


def test_render_shows_evaluation_episode_zero_under_an_erratic_malfunction(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _finished_run(out)
    policies = load_policies(out, "vdn", "after")
    returns = evaluate_policies(ERRATIC, policies, episodes=1)
    for seed in ERRATIC.seed_list:
        rendering = render_episode(out, "vdn", seed, "after", tmp_path / f"seed{seed}.gif")
        assert "erratic" in rendering.malfunctions
        np.testing.assert_array_equal(list(rendering.returns.values()), returns[("vdn", seed)][0])
    # The same parameters under other episode keys play other episodes (the erratic agent's
    # draws), so the match above is not a coincidence.
    relabelled = [dataclasses.replace(p, seeds=[s + 2 for s in p.seeds]) for p in policies]
    others = evaluate_policies(ERRATIC, relabelled, episodes=1)
    assert any(
        not np.array_equal(returns[("vdn", s)], others[("vdn", s + 2)]) for s in ERRATIC.seed_list
    )


def test_a_folder_still_training_is_named_with_its_pid_not_sent_to_resume(tmp_path: Path) -> None:
    """evaluate, render and the sweep report on a folder that is still being trained: wait for
    the holder, since the --resume the message would otherwise advise is refused while it runs."""
    import subprocess
    import sys

    import pytest

    from coadapt.errors import CoadaptError
    from coadapt.io import LOCK_FILE
    from coadapt.pages.sweep_report import write_sweep_report

    config = load_config(preset="tiny")
    (tmp_path / "config.toml").write_text(config_text(config))
    with pytest.raises(CoadaptError, match=r"no checkpoints of vdn yet; train it first"):
        load_policies(tmp_path, "vdn", when="after")
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / LOCK_FILE).write_text(f"{running.pid}\n")
        with pytest.raises(CoadaptError, match=rf"being trained \(PID {running.pid}\): wait"):
            load_policies(tmp_path, "vdn", when="after")
        index = {"cells": [{"cell": "a", "status": "pending"}], "shards": []}
        with pytest.raises(CoadaptError, match=rf"still running \(PID {running.pid}\): wait"):
            write_sweep_report(tmp_path, index)
    finally:
        running.kill()
        running.wait()
    with pytest.raises(CoadaptError, match=r"has finished yet; run `coadapt sweep \.\.\. --resume"):
        write_sweep_report(tmp_path, index)
