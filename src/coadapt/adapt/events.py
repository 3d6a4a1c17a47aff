"""Firings classified against the malfunction schedule, on the host (docs/adaptation.md).

The trigger (``coadapt.adapt.trigger``) decides on device what a firing does; this module
reads its logged firings afterwards and says which were detections and which false alarms.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from coadapt.env.core import agent_index
from coadapt.errors import UserError

__all__ = ["detection_events"]


def detection_events(
    fired: np.ndarray,
    agents: np.ndarray,
    scheduled: Sequence[tuple[int, Iterable[int | str]]],
    episodes: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """Classify each firing of one run against the malfunction schedule (host side).

    ``fired`` is ``(T,)`` bool and ``agents`` ``(T, n)`` bool, one row per episode; row ``t``
    is episode ``t`` unless ``episodes`` gives the episode numbers. ``scheduled`` lists
    ``(episode, agents)`` malfunctions, which persist once they start.

    A firing is a **detection** when it names at least one agent that is malfunctioning by
    then; it is attributed to the latest scheduled malfunction (at or before it) that hits a
    named agent, with ``delay = episode - scheduled_episode`` and ``agents_match`` (the named
    set equals that malfunction's set). ``repeat`` marks a detection of a malfunction that an
    earlier firing already detected. Any other firing (before every scheduled malfunction,
    or naming only healthy agents) is a **false_alarm**. Returns one dict per firing, in
    episode order, with keys ``episode, agents, kind, scheduled_episode, scheduled_agents,
    delay, agents_match, repeat`` (the ``scheduled_*``/``delay`` keys are None for false
    alarms).
    """
    fired = np.asarray(fired, bool)
    agents = np.asarray(agents, bool)
    if fired.ndim != 1 or agents.ndim != 2 or agents.shape[0] != fired.shape[0]:
        raise UserError(
            f"detection_events: need fired (T,) and agents (T, n), got {fired.shape} and "
            f"{agents.shape}"
        )
    n = agents.shape[1]
    if episodes is None:
        episode_numbers = np.arange(fired.shape[0])
    else:
        episode_numbers = np.asarray(episodes)
        if episode_numbers.shape != fired.shape:
            raise UserError(
                f"detection_events: episodes has shape {episode_numbers.shape}, "
                f"fired has {fired.shape}; give one episode number per row"
            )
    schedule = sorted(
        ((int(e), frozenset(agent_index(a, n) for a in hit)) for e, hit in scheduled),
        key=lambda item: item[0],
    )
    detected: set[int] = set()  # indices into `schedule` already detected
    events: list[dict[str, Any]] = []
    for t in np.nonzero(fired)[0]:
        episode = int(episode_numbers[t])
        named = frozenset(int(k) for k in np.nonzero(agents[t])[0])
        match = None
        for index in range(len(schedule) - 1, -1, -1):
            start, hit = schedule[index]
            if start <= episode and hit & named:
                match = index
                break
        event: dict[str, Any] = {"episode": episode, "agents": sorted(named)}
        if match is None:
            event.update(
                kind="false_alarm",
                scheduled_episode=None,
                scheduled_agents=None,
                delay=None,
                agents_match=False,
                repeat=False,
            )
        else:
            start, hit = schedule[match]
            event.update(
                kind="detection",
                scheduled_episode=start,
                scheduled_agents=sorted(hit),
                delay=episode - start,
                agents_match=named == hit,
                repeat=match in detected,
            )
            detected.add(match)
        events.append(event)
    return events
