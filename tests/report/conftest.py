"""Synthetic metrics in the trainer's long format, shaped like the paper's Figs. 2-3.

Before the malfunction every algorithm learns from about -95 to a plateau near 5.5 per agent.
At the malfunction the green agent (agent_3) stops moving: plain algorithms fall to about -60
and stay there; ``ca-`` algorithms fall, then recover to about 9.5 within ``recovery`` episodes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd
import pytest

LABELS = ("blue", "red", "orange", "green", "purple", "brown")
TEST_INTERVAL = 50


def expected_curve(
    algorithm: str, episodes: np.ndarray, malfunction_episode: int, recovery: int
) -> np.ndarray:
    """The noiseless per-agent reward the synthetic runs fluctuate around."""
    learning = -95.0 + 100.5 * (1.0 - np.exp(-episodes / (0.1 * malfunction_episode)))
    after = episodes >= malfunction_episode
    since = np.clip(episodes - malfunction_episode, 0, None)
    if algorithm.startswith("ca-"):
        post = -40.0 + 49.5 * np.clip(since / recovery, 0.0, 1.0)
    else:
        post = np.full(episodes.shape, -60.0)
    return np.where(after, post, learning)


def synthetic_metrics(
    *,
    algorithms: Sequence[str] = ("vdn", "ca-vdn"),
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    n_episodes: int = 2000,
    malfunction_episode: int = 1000,
    recovery: int = 200,
    n_agents: int = 4,
    train_noise: float = 8.0,
    test_noise: float = 1.0,
    rng_seed: int = 0,
) -> pd.DataFrame:
    rng = np.random.default_rng(rng_seed)
    episodes = np.arange(n_episodes)
    frames = []
    for algorithm in algorithms:
        base = expected_curve(algorithm, episodes.astype(float), malfunction_episode, recovery)
        for seed in seeds:
            train = base[:, None] + rng.normal(0.0, train_noise, (n_episodes, n_agents))
            test = base[:, None] + rng.normal(0.0, test_noise, (n_episodes, n_agents))
            test[episodes % TEST_INTERVAL != 0] = np.nan
            team = train.sum(axis=1)
            epsilon = np.clip(1.0 - episodes / malfunction_episode, 0.05, 1.0)
            epsilon = np.where(
                episodes >= malfunction_episode,
                np.clip(1.0 - (episodes - malfunction_episode) / malfunction_episode, 0.05, 1.0),
                epsilon,
            )
            for k in range(n_agents):
                malfunctioning = (episodes >= malfunction_episode) & (k == n_agents - 1)
                fired = episodes == malfunction_episode + 20
                frames.append(
                    pd.DataFrame(
                        {
                            "algorithm": algorithm,
                            "seed": seed,
                            "episode": episodes,
                            "agent": f"agent_{k}",
                            "label": LABELS[k],
                            "train_reward": train[:, k],
                            "test_reward": test[:, k],
                            "epsilon": epsilon,
                            "episode_length": 20,
                            "team_reward": team,
                            "relational_team_reward": team,
                            "malfunctioning": malfunctioning,
                            "trigger_fired": fired,
                            "trigger_named": fired & (k == n_agents - 1),
                            "trigger_acted": fired & (k == n_agents - 1),
                            "trigger_drop": np.nan,
                            "relation_row": [[float(j == k) for j in range(n_agents)]] * n_episodes,
                        }
                    )
                )
    return pd.concat(frames, ignore_index=True)


@pytest.fixture(scope="session")
def make_metrics() -> Callable[..., pd.DataFrame]:
    """Factory: ``make_metrics(algorithms=..., seeds=..., n_episodes=..., ...)``."""
    return synthetic_metrics


@pytest.fixture(scope="session")
def metrics() -> pd.DataFrame:
    """Five seeds of VDN and CA-VDN, 2000 episodes, malfunction at episode 1000."""
    return synthetic_metrics()


@pytest.fixture(scope="session")
def detections() -> pd.DataFrame:
    """Trigger firings of 4 seeds per algorithm: a true detection each, some false alarms."""
    rows = []
    for algorithm, offset in (("vdn", 30), ("ca-vdn", 20)):
        for seed in range(4):
            episode = 1000 + offset + 10 * seed
            rows.append((algorithm, seed, episode, ["green"], "detection", episode - 1000))
            if seed % 2 == 0:
                rows.append(
                    (algorithm, seed, 200 + 50 * seed, ["red", "blue"], "false_alarm", np.nan)
                )
    return pd.DataFrame(rows, columns=["algorithm", "seed", "episode", "agents", "kind", "delay"])
