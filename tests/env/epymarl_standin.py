"""EPyMARL's conventions for a Gymnasium env, restated as plain functions (EPyMARL is no package).

What its ``envs/gymma.py`` and its episode runner do with the env, as documented in its README
and visible in its source, written here from those conventions so that tests need no EPyMARL:

- gymma makes the env with ``gymnasium.make(key, **other_env_args)``, wraps it in a
  ``TimeLimit(time_limit)``, sizes the episode buffer ``time_limit + 1``, seeds it through the
  env's old-style ``seed()``, sums the rewards when ``common_reward`` is on, builds the state
  by concatenating the observations, sizes it from the env's ``state_size`` attribute if there
  is one (else ``n_agents * obs``), and drops what ``render()`` returns;
- the runner stores a step as terminal when ``terminated or truncated`` differs from
  ``info.get("episode_limit", False)``, and adds the last step's ``info`` up over episodes,
  logging each key's sum divided by the number of episodes as ``<key>_mean``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
from gymnasium.spaces import flatdim


class GymmaStandIn:
    """gymma's handling of the env (see the module docstring)."""

    def __init__(
        self,
        key: str,
        time_limit: int,
        pretrained_wrapper: Any = None,
        seed: int = 0,
        common_reward: bool = True,
        reward_scalarisation: str = "sum",
        **kwargs: Any,
    ) -> None:
        assert pretrained_wrapper is None and reward_scalarisation == "sum"
        self._env = gymnasium.wrappers.TimeLimit(
            gymnasium.make(key, **kwargs), max_episode_steps=time_limit
        )
        self.n_agents = self._env.unwrapped.n_agents
        self.episode_limit = time_limit
        self.common_reward = common_reward
        self._obs: list[np.ndarray] = []
        self._env.unwrapped.seed(seed)

    def reset(self) -> tuple[list[np.ndarray], dict[str, Any]]:
        obs, info = self._env.reset()
        self._obs = list(obs)
        return self._obs, info

    def step(self, actions: Any) -> tuple[list[np.ndarray], Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._env.step([int(a) for a in actions])
        self._obs = list(obs)
        if self.common_reward:
            reward = float(sum(reward))
        return self._obs, reward, terminated, truncated, info

    def get_obs(self) -> list[np.ndarray]:
        return self._obs

    def get_obs_size(self) -> int:
        return flatdim(self._env.observation_space[0])

    def get_state(self) -> np.ndarray:
        return np.concatenate(self._obs, axis=0).astype(np.float32)

    def get_state_size(self) -> int:
        base = self._env.unwrapped
        if hasattr(base, "state_size"):
            return int(base.state_size)
        return self.n_agents * self.get_obs_size()

    def get_total_actions(self) -> int:
        return flatdim(self._env.action_space[0])

    def render(self) -> None:
        self._env.render()  # the return value is dropped

    def get_env_info(self) -> dict[str, int]:
        return {
            "state_shape": self.get_state_size(),
            "obs_shape": self.get_obs_size(),
            "n_actions": self.get_total_actions(),
            "n_agents": self.n_agents,
            "episode_limit": self.episode_limit,
        }


@dataclass
class Episode:
    """What the runner records of one episode."""

    stored_terminated: list[bool] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False

    @property
    def length(self) -> int:
        return len(self.stored_terminated)


def run_episode(
    env: GymmaStandIn, rng: np.random.Generator | None = None, render: bool = False
) -> Episode:
    """One episode as EPyMARL's episode runner drives it; random actions, or all idle."""
    env.reset()
    episode = Episode(states=[env.get_state()])
    done = False
    while not done:
        if rng is None:
            actions = [4] * env.n_agents
        else:
            actions = rng.integers(0, env.get_total_actions(), size=env.n_agents).tolist()
        _, _, terminated, truncated, info = env.step(actions)
        if render:
            env.render()
        done = terminated or truncated
        episode.stored_terminated.append(done != info.get("episode_limit", False))
        episode.states.append(env.get_state())
        episode.infos.append(info)
        episode.terminated, episode.truncated = terminated, truncated
    return episode


def logged_means(episodes: list[Episode]) -> dict[str, float]:
    """The runner's ``<key>_mean`` stats: last-step infos added up, over the episode count."""
    stats: dict[str, float] = {}
    for episode in episodes:
        last = episode.infos[-1]
        stats = {k: stats.get(k, 0) + last.get(k, 0) for k in set(stats) | set(last)}
    return {f"{k}_mean": v / len(episodes) for k, v in stats.items()}
