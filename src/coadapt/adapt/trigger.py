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

**Acting on a firing** (``rearm``). The paper switches Fig. 1(b) to 1(c) *once*, toward the
malfunctioning agent, and assumes a malfunction strikes after convergence. A firing *acts*
(the trainer resets exploration and, for the CA- variants, adds support edges toward the
``acted`` agents) according to the re-arming rule:

* ``clock`` (v0.2): every firing acts on every agent it names; the trigger re-arms as soon as
  the trainer's ``armed`` clock allows (exploration decayed plus ``settle_episodes``).
* ``per-agent``: an agent already acted on is never named again, and a firing acts only on
  the newly named agents that are not *supporters* (agents with a support edge toward an
  agent acted on, ``supporters``). A firing with no such agent changes nothing: it is logged
  (``fired``, ``named``) and, like any firing, empties the buffer.
* ``converged``: after a firing that acts, the trigger stays silent until the team has
  converged again: every agent's returns, collected while ``armed``, pass a two-sided
  Page-Hinkley test (below) without an alarm for ``buffer_length`` episodes in a row, so the
  whole ring then holds stationary returns. Agents already acted on are never named again.
  Once the team has re-converged, a drop of any other agent, a supporter included, may be a
  new malfunction, but a converged team can also lose a policy for a while and find it again
  (docs/adaptation.md measured such dips lasting up to about 1,500 episodes). So a firing after
  the first action is *pending*: it changes nothing, and ``confirm_episodes`` later the
  trigger fires again and acts on those of its agents whose recent mean is still more than
  ``threshold`` below their reference at the pending firing (a malfunction persists).

The Page-Hinkley test (Page 1954; Hinkley 1971), per agent ``k``, restarted after every alarm
and whenever ``armed`` is False: with ``m`` the running mean of the returns since the restart,
``U_t = sum (x - m - delta)`` and ``D_t = sum (m - x - delta)``, it alarms when ``U_t - min U``
or ``D_t - min D`` exceeds ``converge_lambda`` (a rise or a fall of the mean by more than
``delta`` per episode, accumulated). Re-learning after an exploration reset raises the returns
and re-learning dips lower them; both alarm, so neither re-arms the trigger.

``oracle`` mode fires exactly when the trainer's ``oracle_fire`` is True (the scheduled
malfunction episodes), naming ``oracle_agents``, and always acts; it ignores returns, ``armed``
and ``rearm``. ``off`` never fires. Every mode counts its firings in the state the same way.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
from flax import struct
from pydantic import Field, ValidationError

from coadapt.errors import UserError
from coadapt.numerics import fixed_order_sum
from coadapt.sections import Section, format_error

__all__ = [
    "MODES",
    "REARM_RULES",
    "Firing",
    "MalfunctionTrigger",
    "TriggerConfig",
    "TriggerState",
]

Mode = Literal["detect", "oracle", "off"]
#: How a firing acts and when the trigger re-arms (module docstring, "Acting on a firing").
Rearm = Literal["clock", "per-agent", "converged"]
MODES: tuple[str, ...] = get_args(Mode)
REARM_RULES: tuple[str, ...] = get_args(Rearm)


class TriggerConfig(Section):
    """The config's ``[trigger]`` section: :class:`MalfunctionTrigger`'s settings (all but
    ``settle_episodes``, which the trainer reads), the one home of their defaults and bounds.
    Wider than a 50/200 detector, which raised a false alarm on learning noise in a pilot
    (2 seeds, VDN, malfunction at 2,000; docs/adaptation.md)."""

    mode: Mode = "detect"
    window: int = Field(default=100, ge=1)
    reference_window: int = Field(default=300, ge=2)
    threshold: float = Field(default=12.0, ge=0.0)
    z: float = Field(default=4.0, ge=0.0)
    name_fraction: float = Field(default=0.5, gt=0.0, le=1.0)
    # Episodes after epsilon reaches its floor before the trigger arms ("after converging").
    settle_episodes: int = Field(default=500, ge=0)
    # Not in the paper, which switches the network once: how a firing acts and when the
    # trigger re-arms (clock: v0.2; docs/adaptation.md measures the three).
    rearm: Rearm = "converged"
    # The two-sided Page-Hinkley test of ``converged``: a drift allowance per episode and the
    # alarm threshold, in reward units (docs/adaptation.md).
    converge_delta: float = Field(default=1.0, ge=0.0)
    converge_lambda: float = Field(default=100.0, ge=0.0)
    # ``converged``: how long a later drop must persist before the trigger acts on it.
    confirm_episodes: int = Field(default=2000, ge=0)


#: The defaults of :class:`MalfunctionTrigger`'s settings: the section's.
_DEFAULTS = TriggerConfig()


@struct.dataclass
class TriggerState:
    """The trigger's carry: a pytree of arrays (batch it with ``jax.vmap``)."""

    buffer: jax.Array  # (reference_window + window, n) float32 ring of armed returns
    count: jax.Array  # () int32, valid samples (saturates at buffer length)
    ptr: jax.Array  # () int32, the ring slot the next sample goes to
    detections: jax.Array  # () int32, how many times it fired
    last_episode: jax.Array  # () int32, episode of the last firing, -1 if none
    last_agents: jax.Array  # (n,) bool, agents named at the last firing
    # ``converged`` only: adapting since a firing acted, until the team has re-converged.
    adapting: jax.Array  # () bool
    quiet: jax.Array  # () int32, armed episodes in a row without a Page-Hinkley alarm
    ph_count: jax.Array  # () int32, samples since the Page-Hinkley test last restarted
    ph_mean: jax.Array  # (n,) float32, their running mean
    ph_rise: jax.Array  # (n,) float32, U_t (a rise of the mean)
    ph_rise_min: jax.Array  # (n,) float32, min U
    ph_fall: jax.Array  # (n,) float32, D_t (a fall of the mean)
    ph_fall_min: jax.Array  # (n,) float32, min D
    # ``converged`` only: a later firing's drop, waiting to be confirmed by its persistence.
    pending: jax.Array  # (n,) bool, the agents it named
    pending_ref: jax.Array  # (n,) float32, their reference means at that firing
    pending_at: jax.Array  # () int32, its episode


@struct.dataclass
class Firing:
    """What one episode's :meth:`MalfunctionTrigger.update` decided."""

    fired: jax.Array  # () bool: the detector fired (logged, whether or not it acts)
    named: jax.Array  # (n,) bool: the agents it names (all False unless fired)
    acted: jax.Array  # (n,) bool: the named agents it acts on (support goes to these)
    acts: jax.Array  # () bool: the firing acts (the trainer resets exploration)
    drop: jax.Array  # (n,) float32: reference minus recent mean, NaN until the ring is full


@dataclass(frozen=True, kw_only=True)
class MalfunctionTrigger:
    """Decides *that* a malfunction happened, *which* agents it hit, and whether to act
    (module docstring).

    ``mode`` and ``rearm`` are static (Python strings): changing them recompiles. The other
    fields are Python numbers baked into the traced computation. Their defaults and bounds are
    :class:`TriggerConfig`'s, checked by it (:meth:`of` builds a trigger from that section).
    """

    # The sizes and the threshold have no default here; the others are the section's.
    window: int
    reference_window: int
    threshold: float
    z: float = _DEFAULTS.z
    name_fraction: float = _DEFAULTS.name_fraction
    mode: str = _DEFAULTS.mode
    rearm: str = _DEFAULTS.rearm
    converge_delta: float = _DEFAULTS.converge_delta
    converge_lambda: float = _DEFAULTS.converge_lambda
    confirm_episodes: int = _DEFAULTS.confirm_episodes

    def __post_init__(self) -> None:
        # The one check of these values, the config section's: a trigger built without a
        # config is checked the same way.
        settings = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        try:
            TriggerConfig.model_validate(settings)
        except ValidationError as exc:
            raise UserError(format_error(exc, "malfunction trigger")) from None

    @classmethod
    def of(cls, config: TriggerConfig) -> MalfunctionTrigger:
        """The trigger of a config's ``[trigger]`` section."""
        return cls(**config.model_dump(exclude={"settle_episodes"}))

    @property
    def buffer_length(self) -> int:
        return self.reference_window + self.window

    def init(self, n_agents: int) -> TriggerState:
        """An empty state for ``n_agents`` agents."""
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise UserError(f"malfunction trigger: n_agents must be >= 1, got {n_agents!r}")
        zeros = jnp.zeros(n_agents, jnp.float32)
        return TriggerState(
            buffer=jnp.zeros((self.buffer_length, n_agents), jnp.float32),
            count=jnp.int32(0),
            ptr=jnp.int32(0),
            detections=jnp.int32(0),
            last_episode=jnp.int32(-1),
            last_agents=jnp.zeros(n_agents, bool),
            adapting=jnp.bool_(False),
            quiet=jnp.int32(0),
            ph_count=jnp.int32(0),
            ph_mean=zeros,
            ph_rise=zeros,
            ph_rise_min=zeros,
            ph_fall=zeros,
            ph_fall_min=zeros,
            pending=jnp.zeros(n_agents, bool),
            pending_ref=zeros,
            pending_at=jnp.int32(-1),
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
        passes, named, _ = self._tests(state)
        return passes, named

    def _tests(self, state: TriggerState) -> tuple[jax.Array, jax.Array, jax.Array]:
        ref_mean, ref_std, rec_mean = self.drop_statistics(state)
        drop = ref_mean - rec_mean
        stderr = ref_std / math.sqrt(self.window)
        full = state.count >= self.buffer_length
        significant = full & (drop > self.z * stderr)
        passes = significant & (drop > self.threshold)
        named = significant & (drop > self.name_fraction * self.threshold)
        return passes, named, jnp.where(full, drop, jnp.nan)

    def _page_hinkley(self, state: TriggerState, returns: jax.Array, armed: jax.Array) -> Any:
        """One armed sample into the two-sided Page-Hinkley test (module docstring):
        ``(its new fields, alarm: () bool)``; unarmed, the test restarts."""
        # A count of 0 means a restart: the sums start again from this sample.
        fresh = state.ph_count == 0
        count = state.ph_count + 1
        mean = jnp.where(fresh, 0.0, state.ph_mean)
        mean = mean + (returns - mean) / count
        rise = jnp.where(fresh, 0.0, state.ph_rise) + returns - mean - self.converge_delta
        fall = jnp.where(fresh, 0.0, state.ph_fall) + mean - returns - self.converge_delta
        rise_min = jnp.minimum(jnp.where(fresh, 0.0, state.ph_rise_min), rise)
        fall_min = jnp.minimum(jnp.where(fresh, 0.0, state.ph_fall_min), fall)
        alarm = (
            armed
            & (
                (rise - rise_min > self.converge_lambda) | (fall - fall_min > self.converge_lambda)
            ).any()
        )
        restart = alarm | ~armed
        fields = {
            "ph_count": jnp.where(restart, 0, count).astype(jnp.int32),
            "ph_mean": mean,
            "ph_rise": rise,
            "ph_rise_min": rise_min,
            "ph_fall": fall,
            "ph_fall_min": fall_min,
            "quiet": jnp.where(restart, 0, state.quiet + 1).astype(jnp.int32),
        }
        return fields, alarm

    def _converged(
        self,
        state: TriggerState,
        returns: jax.Array,
        episode: jax.Array,
        armed: jax.Array,
        passes: jax.Array,
        named: jax.Array,
        eligible: jax.Array,
        supported: jax.Array,
    ) -> tuple[TriggerState, jax.Array, jax.Array, jax.Array]:
        """The ``converged`` rule (module docstring): ``(state, fired, named, acted)``."""
        fields, _ = self._page_hinkley(state, returns, armed)
        settled = state.adapting & (fields["quiet"] >= self.buffer_length)
        adapting = state.adapting & ~settled
        state = dataclasses.replace(state, adapting=adapting, **fields)
        # A drop that a firing left pending: confirmed if it persists `confirm_episodes`.
        pending = state.pending
        ref_mean, _, rec_mean = self.drop_statistics(state)
        due = (
            pending.any()
            & (episode - state.pending_at >= self.confirm_episodes)
            & (state.count >= self.window)
        )
        confirmed = pending & due & (rec_mean < state.pending_ref - self.threshold)
        # New firings: not while adapting, nor while a drop waits for its confirmation.
        eligible = eligible & ~adapting & ~pending.any()
        first = (passes & eligible).any()
        named_now = named & eligible & first
        # The first action acts at once (the paper's detection); a later one waits.
        tentative = first & supported.any() & (self.confirm_episodes > 0)
        acted = jnp.where(tentative, False, named_now) | confirmed
        fired = first | confirmed.any()
        named = named_now | confirmed
        state = dataclasses.replace(
            state,
            pending=jnp.where(due, False, pending) | (named_now & tentative),
            pending_ref=jnp.where(tentative, ref_mean, state.pending_ref),
            pending_at=jnp.where(tentative, episode, state.pending_at).astype(jnp.int32),
        )
        return state, fired, named, acted

    def update(
        self,
        state: TriggerState,
        agent_returns: jax.Array,
        episode: jax.Array,
        armed: jax.Array,
        oracle_fire: jax.Array,
        oracle_agents: jax.Array,
        supported: jax.Array | None = None,
        supporters: jax.Array | None = None,
    ) -> tuple[TriggerState, Firing]:
        """Feed one episode's ``(n,)`` returns -> ``(new_state, Firing)``.

        ``oracle_fire``/``oracle_agents`` come from the malfunction schedule (True at a
        scheduled malfunction episode, with the agents it hits); only ``oracle`` mode reads
        them. ``armed`` is only read by ``detect`` mode. ``supported`` (agents already acted
        on) and ``supporters`` (agents with a support edge toward one of them), both ``(n,)``
        bool, default to none; the ``clock`` rule reads neither.
        """
        returns = jnp.asarray(agent_returns, jnp.float32)
        n = state.last_agents.shape[-1]
        supported = jnp.zeros(n, bool) if supported is None else jnp.asarray(supported, bool)
        supporters = jnp.zeros(n, bool) if supporters is None else jnp.asarray(supporters, bool)
        drop = jnp.full(n, jnp.nan, jnp.float32)
        collected = state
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
            passes, named, drop = self._tests(collected)
            if self.rearm == "clock":
                fired = passes.any()
                named = named & fired
                acted = named
                acts = fired
            else:
                # An agent already acted on is never named again.
                eligible = ~supported
                if self.rearm == "converged":
                    collected, fired, named, acted = self._converged(
                        collected, returns, episode, armed, passes, named, eligible, supported
                    )
                else:  # per-agent
                    fired = (passes & eligible).any()
                    named = named & eligible & fired
                    acted = named & ~supporters
                acts = acted.any()
                if self.rearm == "converged":
                    # A firing that acts starts an adaptation: silent until re-converged.
                    collected = dataclasses.replace(
                        collected,
                        adapting=collected.adapting | acts,
                        quiet=jnp.where(acts, 0, collected.quiet).astype(jnp.int32),
                        ph_count=jnp.where(acts, 0, collected.ph_count).astype(jnp.int32),
                    )
            # Empty the ring after a firing so the next decision rests on fresh samples only.
            collected = dataclasses.replace(
                collected,
                count=jnp.where(fired, 0, collected.count).astype(jnp.int32),
                ptr=jnp.where(fired, 0, collected.ptr).astype(jnp.int32),
            )
        elif self.mode == "oracle":
            fired = jnp.asarray(oracle_fire, bool)
            named = jnp.asarray(oracle_agents, bool) & fired
            acted = named
            acts = fired
        else:
            fired = jnp.zeros((), bool)
            named = jnp.zeros(n, bool)
            acted = named
            acts = fired
        new_state = dataclasses.replace(
            collected,
            detections=(collected.detections + fired.astype(jnp.int32)).astype(jnp.int32),
            last_episode=jnp.where(fired, jnp.asarray(episode, jnp.int32), collected.last_episode),
            last_agents=jnp.where(fired, named, collected.last_agents),
        )
        return new_state, Firing(fired=fired, named=named, acted=acted, acts=acts, drop=drop)
