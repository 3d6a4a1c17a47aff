"""The malfunction trigger (paper, section "Proposed Method").

"A mechanism -- malfunction trigger -- has been implemented to track individual agents'
rewards ... When the malfunction trigger observes a significant decrease in an individual
agent's reward over a certain number of episodes, it signals this ... indicating the presence
of malfunctioning agent(s)." On a firing the trainer resets exploration and, for the CA-
variants, switches the relational network to ``support(named agents)`` (Fig. 1c).

The trigger sees only each agent's per-episode *training* return (the epsilon-greedy
episodes). ``detect`` mode is a windowed drop detector per agent:

* While ``armed`` (the trainer's signal that exploration has decayed to its floor, i.e. the
  policy has "converged"), every episode's returns go into a ring buffer of the last
  ``L = reference_window + window`` episodes. When ``armed`` is False (before convergence, or
  after an exploration reset) nothing is collected and the buffer is emptied.
* Once the buffer is full, for each agent: the *reference* level ``ref`` is the mean of the
  older ``reference_window`` returns, ``s`` their sample standard deviation (ddof 1), and the
  *recent* level ``rec`` the mean of the newest ``window`` returns. The drop is
  ``d = ref - rec``.
* Agent ``k`` *passes* when ``d > threshold`` (absolute reward units) **and**
  ``d > z * s / sqrt(window)`` (``z`` standard errors of a ``window``-episode mean under the
  reference distribution). The first test sets the size of a drop that counts as a
  malfunction; the second keeps the trigger silent when an agent's returns are so noisy that
  such a drop in a ``window``-mean is not unusual.
* It fires when at least one agent passes. It names every agent that passes the same two
  tests with the threshold lowered to ``name_fraction * threshold`` (default one half): the
  agent that crosses first triggers the decision, and agents whose own drop, begun at the
  same time, is still partly outside the recent window are named with it (so two agents
  that break down together, with drops within a factor ``1 / name_fraction`` of each other,
  are named together). ``name_fraction = 1`` names only the agents that pass.
* After firing it empties the buffer, so it has to collect ``L`` fresh armed episodes before
  it can fire again (a later, separate malfunction is a separate detection).

A sustained drop of ``D > threshold`` starting at episode ``e`` (with a full buffer) fires at
about ``e + ceil(window * threshold / D) - 1``: never later than ``e + window - 1``, since by
then the recent window holds only post-drop returns. Drops smaller than ``threshold`` never
fire.

``oracle`` mode fires exactly when the trainer's ``oracle_fire`` is True (the scheduled
malfunction episodes), naming ``oracle_agents``; it ignores returns and ``armed``. ``off``
never fires. Every mode counts its firings in the state the same way.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from coadapt.env.core import agent_index
from coadapt.errors import CoadaptError
from coadapt.numerics import fixed_order_sum

__all__ = ["MODES", "MalfunctionTrigger", "TriggerState", "detection_events"]

MODES = ("detect", "oracle", "off")


@struct.dataclass
class TriggerState:
    """The trigger's carry: a pytree of arrays (batch it with ``jax.vmap``)."""

    buffer: jax.Array  # (reference_window + window, n) float32 ring of armed returns
    count: jax.Array  # () int32, valid samples (saturates at buffer length)
    ptr: jax.Array  # () int32, the ring slot the next sample goes to
    detections: jax.Array  # () int32, how many times it fired
    last_episode: jax.Array  # () int32, episode of the last firing, -1 if none
    last_agents: jax.Array  # (n,) bool, agents named at the last firing


@dataclass(frozen=True, kw_only=True)
class MalfunctionTrigger:
    """Decides *that* a malfunction happened and *which* agents it hit (module docstring).

    ``mode`` is static (a Python string): changing it recompiles. The other fields are
    Python numbers baked into the traced computation. The shipped defaults are
    ``coadapt.experiment.config.TriggerConfig``'s (``make_trainer`` builds this from it).
    """

    # The config model (``TriggerConfig``) is the home of the defaults: the sizes and the
    # threshold have none here, and the other defaults equal the config's (a test checks).
    window: int
    reference_window: int
    threshold: float
    z: float = 4.0
    name_fraction: float = 0.5
    mode: str = "detect"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise CoadaptError(
                f"malfunction trigger: unknown mode {self.mode!r}; use detect, oracle or off"
            )
        # The reference needs two samples for a standard deviation.
        sizes = (("window", self.window, 1), ("reference_window", self.reference_window, 2))
        for name, value, least in sizes:
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise CoadaptError(
                    f"malfunction trigger: {name} must be an integer >= {least}, got {value!r}"
                )
        for name, number in (("threshold", self.threshold), ("z", self.z)):
            if (
                isinstance(number, bool)
                or not isinstance(number, (int, float))
                or not math.isfinite(number)
                or number < 0
            ):
                raise CoadaptError(
                    f"malfunction trigger: {name} must be a finite number >= 0, got {number!r}"
                )
        fraction = self.name_fraction
        if (
            isinstance(fraction, bool)
            or not isinstance(fraction, (int, float))
            or not 0 < fraction <= 1
        ):
            raise CoadaptError(
                f"malfunction trigger: name_fraction must lie in (0, 1], got {fraction!r}"
            )

    @property
    def buffer_length(self) -> int:
        return self.reference_window + self.window

    def init(self, n_agents: int) -> TriggerState:
        """An empty state for ``n_agents`` agents."""
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise CoadaptError(f"malfunction trigger: n_agents must be >= 1, got {n_agents!r}")
        return TriggerState(
            buffer=jnp.zeros((self.buffer_length, n_agents), jnp.float32),
            count=jnp.int32(0),
            ptr=jnp.int32(0),
            detections=jnp.int32(0),
            last_episode=jnp.int32(-1),
            last_agents=jnp.zeros(n_agents, bool),
        )

    def drop_statistics(self, state: TriggerState) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(reference mean, reference std, recent mean)`` per agent, from the ring buffer.

        Meaningful only when the buffer is full (``state.count == buffer_length``).
        """
        length = self.buffer_length
        # Age 0 is the newest sample, which sits just before the write pointer.
        age = (state.ptr - 1 - jnp.arange(length, dtype=jnp.int32)) % length
        recent = (age < self.window)[:, None]
        values = state.buffer
        rec_mean = fixed_order_sum(jnp.where(recent, values, 0.0)) / self.window
        ref_mean = fixed_order_sum(jnp.where(recent, 0.0, values)) / self.reference_window
        ref_var = fixed_order_sum(jnp.where(recent, 0.0, (values - ref_mean) ** 2)) / (
            self.reference_window - 1
        )
        return ref_mean, jnp.sqrt(ref_var), rec_mean

    def flagged(self, state: TriggerState) -> tuple[jax.Array, jax.Array]:
        """``(passes, named)``, each ``(n,)`` bool: agents whose drop passes both tests at the
        full and at the naming threshold (all False unless the buffer is full)."""
        ref_mean, ref_std, rec_mean = self.drop_statistics(state)
        drop = ref_mean - rec_mean
        stderr = ref_std / math.sqrt(self.window)
        significant = (state.count >= self.buffer_length) & (drop > self.z * stderr)
        passes = significant & (drop > self.threshold)
        named = significant & (drop > self.name_fraction * self.threshold)
        return passes, named

    def update(
        self,
        state: TriggerState,
        agent_returns: jax.Array,
        episode: jax.Array,
        armed: jax.Array,
        oracle_fire: jax.Array,
        oracle_agents: jax.Array,
    ) -> tuple[TriggerState, jax.Array, jax.Array]:
        """Feed one episode's ``(n,)`` returns -> ``(new_state, fired: () bool, agents: (n,) bool)``.

        ``oracle_fire``/``oracle_agents`` come from the malfunction schedule (True at a
        scheduled malfunction episode, with the agents it hits); only ``oracle`` mode reads
        them. ``armed`` is only read by ``detect`` mode.
        """
        returns = jnp.asarray(agent_returns, jnp.float32)
        n = state.last_agents.shape[-1]
        if self.mode == "detect":
            armed = jnp.asarray(armed, bool)
            length = self.buffer_length
            written = state.buffer.at[state.ptr].set(returns)
            collected = dataclasses.replace(
                state,
                buffer=jnp.where(armed, written, state.buffer),
                count=jnp.where(armed, jnp.minimum(state.count + 1, length), 0).astype(jnp.int32),
                ptr=jnp.where(armed, (state.ptr + 1) % length, 0).astype(jnp.int32),
            )
            passes, named = self.flagged(collected)
            fired = passes.any()
            agents = named & fired
            # Empty the ring after a firing so the next decision rests on fresh samples only.
            collected = dataclasses.replace(
                collected,
                count=jnp.where(fired, 0, collected.count).astype(jnp.int32),
                ptr=jnp.where(fired, 0, collected.ptr).astype(jnp.int32),
            )
        elif self.mode == "oracle":
            fired = jnp.asarray(oracle_fire, bool)
            agents = jnp.asarray(oracle_agents, bool) & fired
            collected = state
        else:
            fired = jnp.zeros((), bool)
            agents = jnp.zeros(n, bool)
            collected = state
        new_state = dataclasses.replace(
            collected,
            detections=(collected.detections + fired.astype(jnp.int32)).astype(jnp.int32),
            last_episode=jnp.where(fired, jnp.asarray(episode, jnp.int32), collected.last_episode),
            last_agents=jnp.where(fired, agents, collected.last_agents),
        )
        return new_state, fired, agents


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
        raise CoadaptError(
            f"detection_events: need fired (T,) and agents (T, n), got {fired.shape} and "
            f"{agents.shape}"
        )
    n = agents.shape[1]
    if episodes is None:
        episode_numbers = np.arange(fired.shape[0])
    else:
        episode_numbers = np.asarray(episodes)
        if episode_numbers.shape != fired.shape:
            raise CoadaptError(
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
