"""A run's metrics: in memory (:class:`Results`: arrays per algorithm, shaped (episodes, seeds,
...)) and as the long-format table of ``metrics.parquet``, one row per (algorithm, seed,
episode, agent)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from coadapt.agents import agent_ids, agent_label
from coadapt.config.model import ExperimentConfig


@dataclass
class AlgorithmResult:
    """Per-episode metrics of one algorithm: arrays shaped (episodes, seeds, ...)."""

    algorithm: str
    seeds: list[int]
    metrics: dict[str, np.ndarray]


@dataclass
class Results:
    config: ExperimentConfig
    algorithms: dict[str, AlgorithmResult] = field(default_factory=dict)
    wall_seconds: float = 0.0

    def to_frame(self) -> pd.DataFrame:
        return results_frame(self)


def merge_results(
    config: ExperimentConfig, parts: list[tuple[str, list[int], dict[str, np.ndarray]]]
) -> Results:
    """``(algorithm, seeds, metrics)`` of every shard as one :class:`Results`, seed order kept
    as given (metrics are ``(episodes, seeds, ...)``, joined on the seed axis)."""
    results = Results(config=config)
    for algorithm in dict.fromkeys(a for a, _, _ in parts):
        mine = [(s, m) for a, s, m in parts if a == algorithm]
        merged = {k: np.concatenate([m[k] for _, m in mine], axis=1) for k in mine[0][1]}
        results.algorithms[algorithm] = AlgorithmResult(
            algorithm, [seed for s, _ in mine for seed in s], merged
        )
    return results


COLUMNS = [
    "algorithm",
    "seed",
    "episode",
    "agent",
    "label",
    "train_reward",
    "test_reward",
    "epsilon",
    "episode_length",
    "team_reward",
    "relational_team_reward",
    "loss",
    "malfunctioning",
    "trigger_fired",
    "trigger_named",
    "trigger_acted",
    "trigger_drop",
    "relation_row",
]


def algorithm_frame(
    algorithm: str, seeds: list[int], metrics: dict[str, np.ndarray]
) -> pd.DataFrame:
    """Flatten arrays shaped (episodes, seeds[, agents]) into the long format."""
    train = metrics["train_reward"]
    n_episodes, n_seeds, n_agents = train.shape
    ep, sd, ag = np.meshgrid(
        np.arange(n_episodes), np.arange(n_seeds), np.arange(n_agents), indexing="ij"
    )

    def per_agent(key: str) -> np.ndarray:
        return metrics[key].reshape(-1)

    def per_episode(key: str) -> np.ndarray:
        return np.repeat(metrics[key].reshape(-1), n_agents)

    ids = np.array(agent_ids(n_agents))
    labels = np.array([agent_label(k) for k in range(n_agents)])
    rows = metrics["relation_weights"].reshape(-1, n_agents)  # (E*S*n, n): row i of W
    frame = pd.DataFrame(
        {
            "algorithm": algorithm,
            "seed": np.asarray(seeds)[sd.reshape(-1)],
            "episode": ep.reshape(-1),
            "agent": ids[ag.reshape(-1)],
            "label": labels[ag.reshape(-1)],
            "train_reward": per_agent("train_reward"),
            "test_reward": per_agent("test_reward"),
            "epsilon": per_episode("epsilon"),
            "episode_length": per_episode("episode_length"),
            "team_reward": per_episode("team_reward"),
            "relational_team_reward": per_episode("relational_team_reward"),
            "loss": per_episode("loss"),
            "malfunctioning": per_agent("malfunctioning"),
            "trigger_fired": per_episode("trigger_fired"),
            "trigger_named": per_agent("trigger_named"),
            "trigger_acted": per_agent("trigger_acted"),
            "trigger_drop": per_agent("trigger_drop"),
            "relation_row": list(rows.astype(np.float32)),
        }
    )
    return frame[COLUMNS]


def results_frame(results: Results) -> pd.DataFrame:
    frames = [algorithm_frame(a, r.seeds, r.metrics) for a, r in results.algorithms.items()]
    return pd.concat(frames, ignore_index=True)
