"""What a config's malfunction schedule means on the host: its first malfunction during
training, the malfunctions in force at an episode, their description, whether they are random.

(The device form lives with the trainer; these are its host-side readings for the outputs.)
"""

from __future__ import annotations

from collections.abc import Mapping

from coadapt.agents import agent_index, agent_label
from coadapt.experiment.config import ExperimentConfig

#: Malfunction types that mean "healthy" (a schedule entry that breaks nothing).
_HEALTHY_TYPES = ("none", "healthy", "")


def _breaks(spec_type: str) -> bool:
    return spec_type.strip().lower() not in _HEALTHY_TYPES


def malfunction_episode(config: ExperimentConfig) -> int | None:
    """The first scheduled malfunction that happens during training (splits Table I), or None."""
    episodes = [
        m.episode for m in config.malfunctions if _breaks(m.type) and m.episode < config.episodes
    ]
    return min(episodes) if episodes else None


def malfunctions_in_force(config: ExperimentConfig, episode: int) -> dict[str, str]:
    """``{agent: type}`` at ``episode``, as the trainer's schedule applies them (a later entry
    for the same agent overrides an earlier one)."""
    n = n_agents(config)
    active: dict[str, str] = {}
    for spec in config.malfunctions:
        if spec.episode <= episode:
            name = f"agent_{agent_index(spec.agent, n)}"
            if _breaks(spec.type):
                active[name] = spec.type.strip().lower()
            else:
                active.pop(name, None)
    return active


def describe_malfunctions(active: Mapping[str, str]) -> str:
    """``{"agent_3": "immobile"}`` -> ``"agent_3 (green) immobile"``; ``"none"`` if empty."""

    if not active:
        return "none"
    return ", ".join(
        f"{agent} ({agent_label(int(agent.removeprefix('agent_')))}) {kind}"
        for agent, kind in active.items()
    )


def is_stochastic(active: Mapping[str, str]) -> bool:
    from coadapt.env import core, rules

    for kind in active.values():
        code, _, prob = core.parse_malfunction(kind)
        if code == rules.ERRATIC and prob > 0:
            return True
    return False


def scheduled_malfunctions(config: ExperimentConfig) -> list[tuple[int, list[int]]]:
    """``[(episode, [agent indices])]`` of every malfunction that breaks an agent during
    training: the schedule that ``adapt.trigger.detection_events`` attributes firings to."""
    n = n_agents(config)
    by_episode: dict[int, list[int]] = {}
    for spec in config.malfunctions:
        if _breaks(spec.type) and spec.episode < config.episodes:
            by_episode.setdefault(spec.episode, []).append(agent_index(spec.agent, n))
    return sorted(by_episode.items())


def n_agents(config: ExperimentConfig) -> int:
    from coadapt.env.layouts import get_layout

    return get_layout(config.env.layout).n_agents
