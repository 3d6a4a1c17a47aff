"""The small config the learner tests share (a plain module: conftest.py holds fixtures only)."""

from coadapt.experiment.config import load_config


def tiny_config(*overrides: str):
    """A small, fast config on the paper layout (hidden sizes kept small to compile fast)."""
    base = [
        "episodes=60",
        "seeds=2",
        "network.hidden=[32, 32]",
        "learning.buffer_size=300",
        "learning.updates_per_episode=2",
        "learning.target_update_every=5",
        "exploration.decay_episodes=20",
        "evaluation.test_every=10",
        "trigger.mode='oracle'",
        "malfunctions=[{agent='agent_3', type='immobile', episode=30}]",
        "run.chunk_episodes=25",
    ]
    return load_config(preset="paper", overrides=base + list(overrides))
