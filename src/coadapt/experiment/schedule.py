"""A config's malfunction schedule on the host: the bridge from an experiment config to
:class:`coadapt.env.malfunctions.HostSchedule`, where the schedule's meaning lives."""

from __future__ import annotations

from typing import TYPE_CHECKING

from coadapt.experiment.config import ExperimentConfig

if TYPE_CHECKING:
    from coadapt.env.malfunctions import HostSchedule


def host_schedule(config: ExperimentConfig) -> HostSchedule:
    """The config's ``[[malfunctions]]`` over its training episodes, read on the host."""
    # Imported here: env.malfunctions imports JAX, which the CLI loads only when it must.
    from coadapt.env.layouts import get_layout
    from coadapt.env.malfunctions import HostSchedule

    n_agents = get_layout(config.env.layout).n_agents
    return HostSchedule.of(config.malfunctions, n_agents, config.episodes)
