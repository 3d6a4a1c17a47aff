"""The small config the learner tests share (a plain module: conftest.py holds fixtures only)."""

from coadapt.config.load import load_config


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
        # The presets' Adam eps of 3 is chosen for the paper's 2x128 networks over thousands
        # of episodes (docs/stability.md); this 2x32 net with 2 updates per episode learns
        # within the tests' 60 episodes at 1. Recorded numbers in tests/learn assume it.
        "learning.adam_eps=1.0",
    ]
    return load_config(preset="paper", overrides=base + list(overrides))
