"""Standard interfaces over the functional core: a PettingZoo ``ParallelEnv`` (and its AEC
view), and a Gymnasium multi-agent ``Env`` in the form EPyMARL's ``gymma`` wrapper loads.

Both hold an :class:`~coadapt.env.core.EnvState` and call one jitted
:func:`coadapt.env.core.step`, shared by every instance in the process (params travel as an
argument, so a new instance, layout of the same shape or malfunction never recompiles).

EPyMARL: ``env_args.key="coadapt:coadapt/GridWorld-Paper-v0"`` (the ``coadapt:`` prefix makes
gymnasium import coadapt, which registers the ids) and ``env_args.time_limit=25``, the env's
``max_steps``. The full command line is in docs/interop.md.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

import coadapt
from coadapt.env import core, render, rules
from coadapt.errors import UserError

#: ``human`` prints the text frame (:func:`render.render_text`) to stdout on every reset and
#: step, so a team evaluated by another library (EPyMARL's ``evaluate=True``) can be watched.
RENDER_MODES = ("ansi", "rgb_array", "human")
ENV_NAME = "coadapt_gridworld_v0"

#: Gymnasium ids with their constructor kwargs, registered on ``import coadapt``.
GYM_IDS = coadapt.GYM_IDS

#: Keys of the Gymnasium env's ``info`` on the step that ends an episode, and only there:
#: EPyMARL reads the last step's ``info`` once per episode, a per-step logger never sees them.
EPISODE_INFO_KEYS = ("episode_limit", "episode_resources_consumed")


def _step_and_pack(
    key: jax.Array, state: core.EnvState, actions: jax.Array, params: core.EnvParams
) -> tuple[jax.Array, core.EnvState, jax.Array]:
    """One core step with a fresh subkey; everything the wrappers read comes back packed.

    The packed float32 vector is ``obs, rewards, terminated, truncated, positions (row, col per
    agent), on_resource, consumed, resources_left, effective_actions``: one device-to-host
    transfer per step instead of nine (all entries are small integers or the obs itself, so
    float32 holds them exactly).
    """
    key, step_key = jax.random.split(key)
    obs, state, rewards, terminated, truncated, info = core.step(step_key, state, actions, params)
    f32 = jnp.float32
    packed = jnp.concatenate(
        [
            obs.astype(f32),
            rewards.astype(f32),
            jnp.stack([terminated, truncated]).astype(f32),
            info["positions"].reshape(-1).astype(f32),
            info["on_resource"].astype(f32),
            info["consumed"].astype(f32),
            info["resources_left"].reshape(1).astype(f32),
            info["effective_actions"].astype(f32),
        ]
    )
    return key, state, packed


class _Unpacked(NamedTuple):
    obs: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool
    positions: list[tuple[int, int]]
    on_resource: list[bool]
    consumed: list[int]
    resources_left: int
    effective_actions: list[int]


def _unpack(packed: np.ndarray, obs_dim: int, n: int) -> _Unpacked:
    """The inverse of the packing in :func:`_step_and_pack`."""
    obs, rest = packed[:obs_dim], packed[obs_dim:]
    ints = rest[n:].astype(np.int64).tolist()
    cells = ints[2 : 2 + 2 * n]
    return _Unpacked(
        obs=obs,
        rewards=rest[:n],
        terminated=bool(ints[0]),
        truncated=bool(ints[1]),
        positions=[(cells[2 * k], cells[2 * k + 1]) for k in range(n)],
        on_resource=[bool(x) for x in ints[2 + 2 * n : 2 + 3 * n]],
        consumed=ints[2 + 3 * n : 2 + 4 * n],
        resources_left=ints[2 + 4 * n],
        effective_actions=ints[3 + 4 * n : 3 + 5 * n],
    )


_jit_step = jax.jit(_step_and_pack)


@jax.jit
def _jit_reset(
    key: jax.Array, params: core.EnvParams
) -> tuple[jax.Array, jax.Array, core.EnvState]:
    key, reset_key = jax.random.split(key)
    obs, state = core.reset(reset_key, params)
    return key, obs, state


def _seed_key(seed: int | None) -> jax.Array:
    """A PRNG key from ``seed`` (a non-negative integer, as Gymnasium's), or from fresh OS
    entropy when ``seed`` is ``None``. A key holds 32 bits of seed: the bits above them are
    folded in, so that seeds ``s`` and ``s + 2**32`` differ (a seed below 2**32 keeps its key)."""
    if seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    value = core.integer_value(seed)
    if value is None or value < 0:
        raise UserError(f"seed must be a non-negative integer or None, got {seed!r}")
    key = jax.random.key(value & 0xFFFFFFFF)
    high = value >> 32
    while high:
        key = jax.random.fold_in(key, high & 0xFFFFFFFF)
        high >>= 32
    return key


def _check_action(agent: Any, action: Any) -> int:
    """An action as a Python int in 0..4, or a CoadaptError naming the agent and the value."""
    value = core.integer_value(action)
    if value is None or not 0 <= value < rules.N_ACTIONS:
        raise UserError(
            f"action {action!r} for {agent} is not valid; "
            "use an integer 0 up, 1 down, 2 left, 3 right or 4 idle"
        )
    return value


class _GridWorldCore:
    """The state, key and jitted step that both interfaces share."""

    def __init__(
        self,
        layout: str = "paper",
        max_steps: int | None = None,
        malfunctions: Mapping[str, str] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise UserError(
                f"unknown render_mode {render_mode!r}; use None, 'ansi', 'rgb_array' or 'human'"
            )
        self.render_mode = render_mode
        self.params = core.make_params(layout, max_steps=max_steps, malfunctions=malfunctions)
        self.n_agents = self.params.n_agents
        self._key = _seed_key(0)
        self._seeded = False
        self._state: core.EnvState | None = None
        self._over = False  # the episode has ended: the next step needs a reset
        self._obs: np.ndarray | None = None
        self._positions: list[tuple[int, int]] = []
        self._resource_cells = {
            (int(r), int(c)) for r, c in np.asarray(self.params.resources).tolist()
        }

    def set_malfunctions(self, malfunctions: Mapping[str, str] | None) -> None:
        """Change the malfunction assignment (e.g. mid-training, as in the paper), no recompile."""
        self.params = self.params.with_malfunctions(
            core.malfunctions_from(malfunctions, self.n_agents)
        )

    def _reset_core(self, seed: int | None) -> np.ndarray:
        if seed is not None or not self._seeded:
            self._key = _seed_key(seed)
            self._seeded = True
        self._key, obs, self._state = _jit_reset(self._key, self.params)
        self._over = False
        obs, positions = jax.device_get((obs, self._state.positions))
        self._obs = obs
        self._positions = [(int(r), int(c)) for r, c in positions.tolist()]
        self._render_human()
        return self._obs

    def _step_core(self, joint: list[int]) -> _Unpacked:
        if self._state is None:
            raise UserError("step() before reset(); call reset() first")
        self._key, self._state, packed = _jit_step(
            self._key, self._state, np.asarray(joint, np.int32), self.params
        )
        out = _unpack(np.asarray(packed), self.params.obs_dim, self.n_agents)
        self._obs, self._positions = out.obs, out.positions
        self._over = bool(out.terminated or out.truncated)
        self._render_human()
        return out

    def _render_human(self) -> None:
        if self.render_mode == "human" and self._state is not None:
            print(render.render_text(self.params, self._state), flush=True)

    def state(self) -> np.ndarray:
        """The global state for mixers: the same flat vector as every agent's observation."""
        if self._obs is None:
            raise UserError("state() before reset(); call reset() first")
        return self._obs.copy()

    @property
    def env_state(self) -> core.EnvState:
        """The core's :class:`~coadapt.env.core.EnvState` (positions, consumed, time)."""
        if self._state is None:
            raise UserError("no episode yet; call reset() first")
        return self._state

    def positions(self) -> list[tuple[int, int]]:
        """Each agent's ``(row, col)``, as Python ints."""
        if self._state is None:
            raise UserError("no episode yet; call reset() first")
        return list(self._positions)

    def render(self) -> str | np.ndarray | None:
        """``ansi``: :func:`render.render_text`; ``rgb_array``: :func:`render.render_rgb`;
        ``human``: ``None``, the frame was already printed by ``reset`` or ``step``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; nothing to render")
            return None
        if self.render_mode == "human":
            return None
        if self.render_mode == "ansi":
            return render.render_text(self.params, self.env_state)
        return render.render_rgb(self.params, self.env_state)

    def close(self) -> None:
        pass


class GridWorldParallelEnv(_GridWorldCore, ParallelEnv):
    """The grid world as a PettingZoo ``ParallelEnv``.

    Every agent observes the same flat vector (:func:`coadapt.env.core.observe`) and
    ``state()`` returns it too. ``infos[agent]`` holds ``position`` (row, col), ``on_resource``,
    ``resources_left``, ``consumed`` (resources it consumed this step) and ``effective_action``.
    All agents end together (every resource consumed, or ``max_steps``), after which
    ``agents`` is empty until ``reset``.
    """

    metadata = {
        "name": ENV_NAME,
        "render_modes": list(RENDER_MODES),
        "render_fps": 3,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        layout: str = "paper",
        max_steps: int | None = None,
        malfunctions: Mapping[str, str] | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(layout, max_steps, malfunctions, render_mode)
        self.possible_agents = core.agent_ids(self.n_agents)
        self.agents: list[str] = []
        # The API test requires the same space object on every call.
        box = spaces.Box(0.0, 1.0, (self.params.obs_dim,), np.float32)
        self.observation_spaces = {
            a: spaces.Box(0.0, 1.0, box.shape, np.float32) for a in self.possible_agents
        }
        self.action_spaces: dict[str, spaces.Discrete] = {
            a: spaces.Discrete(rules.N_ACTIONS) for a in self.possible_agents
        }
        self.state_space = box

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    def _infos(self, out: _Unpacked | None) -> dict[str, dict[str, Any]]:
        positions = self._positions
        if out is None:
            # At reset: nothing consumed or done yet.
            on_resource = [p in self._resource_cells for p in positions]
            left = self.params.n_resources
            consumed = [0] * self.n_agents
            effective = [rules.IDLE] * self.n_agents
        else:
            on_resource, left = out.on_resource, out.resources_left
            consumed, effective = out.consumed, out.effective_actions
        return {
            agent: {
                "position": positions[k],
                "on_resource": on_resource[k],
                "resources_left": left,
                "consumed": consumed[k],
                "effective_action": effective[k],
            }
            for k, agent in enumerate(self.possible_agents)
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start an episode; ``seed`` seeds the key that drives the erratic malfunction."""
        del options
        obs = self._reset_core(seed)
        self.agents = list(self.possible_agents)
        return {a: obs.copy() for a in self.agents}, self._infos(None)

    def step(
        self, actions: Mapping[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """One joint step; ``actions`` maps every live agent to an action 0..4."""
        if not self.agents:
            raise UserError("the episode is over (or never started); call reset() first")
        if not isinstance(actions, Mapping):
            raise UserError(
                f"actions must be a dict of agent to action, e.g. {{'{self.agents[0]}': 4, ...}}; "
                f"got {type(actions).__name__}"
            )
        for agent in actions:
            if agent not in self.possible_agents:
                raise UserError(
                    f"unknown agent id {agent!r}; use {', '.join(self.possible_agents)}"
                )
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise UserError(
                f"no action for {', '.join(missing)}; give an action 0..4 for every live agent"
            )
        joint = [_check_action(a, actions[a]) for a in self.possible_agents]
        out = self._step_core(joint)
        agents = self.possible_agents
        result = (
            {a: out.obs.copy() for a in agents},
            {a: float(out.rewards[k]) for k, a in enumerate(agents)},
            dict.fromkeys(agents, out.terminated),
            dict.fromkeys(agents, out.truncated),
            self._infos(out),
        )
        if out.terminated or out.truncated:
            self.agents = []
        return result


def parallel_env(
    layout: str = "paper",
    max_steps: int | None = None,
    malfunctions: Mapping[str, str] | None = None,
    render_mode: str | None = None,
) -> GridWorldParallelEnv:
    """A PettingZoo ``ParallelEnv``: ``layout`` is a preset name or a text layout,
    ``malfunctions`` maps agent ids to ``immobile``, ``one-way:<dir>`` or ``erratic:<p>``."""
    return GridWorldParallelEnv(
        layout=layout, max_steps=max_steps, malfunctions=malfunctions, render_mode=render_mode
    )


def aec_env(
    layout: str = "paper",
    max_steps: int | None = None,
    malfunctions: Mapping[str, str] | None = None,
    render_mode: str | None = None,
) -> AECEnv:
    """The same world as a PettingZoo ``AECEnv``: agents choose in turn, and the joint step runs
    once the last live agent has chosen (PettingZoo's own ``parallel_to_aec``, which passes
    ``api_test`` on this env; the moves are simultaneous, as in the paper)."""
    return parallel_to_aec(parallel_env(layout, max_steps, malfunctions, render_mode))


class GridWorldGymEnv(_GridWorldCore, gymnasium.Env):
    """The grid world as one Gymnasium env over all agents, as EPyMARL's ``gymma`` expects.

    ``action_space`` is a ``Tuple`` of ``Discrete(5)``, ``observation_space`` a ``Tuple`` of
    ``Box``; ``step(actions)`` returns ``(obs tuple, rewards list, terminated, truncated,
    info)``. ``info`` holds numbers only, as EPyMARL adds them up: ``resources_left`` on every
    step and, on the step that ends the episode only, ``episode_limit`` (``True`` on truncation,
    so EPyMARL bootstraps there as our trainer does) and ``episode_resources_consumed``.

    :meth:`get_state` is the global state, once (``state_space``, ``2 n + R`` values).
    Deliberately no ``state_size``: gymma's own ``get_state`` always concatenates the
    observations, and a ``state_size`` that disagrees with it breaks its replay buffer.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 3}

    def __init__(
        self,
        layout: str = "paper",
        max_steps: int | None = None,
        malfunctions: Mapping[str, str] | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(layout, max_steps, malfunctions, render_mode)
        box = spaces.Box(0.0, 1.0, (self.params.obs_dim,), np.float32)
        self.observation_space = spaces.Tuple(
            [spaces.Box(0.0, 1.0, box.shape, np.float32) for _ in range(self.n_agents)]
        )
        self.action_space = spaces.Tuple(
            [spaces.Discrete(rules.N_ACTIONS) for _ in range(self.n_agents)]
        )
        self.agent_ids = core.agent_ids(self.n_agents)
        self.state_space = spaces.Box(0.0, 1.0, box.shape, np.float32)

    def get_state(self) -> np.ndarray:
        """The global state for mixers, once (the same vector as every agent's observation)."""
        return self.state()

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Old-style seeding (gymma calls it): the next ``reset`` starts from this seed."""
        self._key = _seed_key(seed)
        self._seeded = True
        super().reset(seed=seed)
        return [seed]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[tuple[np.ndarray, ...], dict[str, Any]]:
        del options
        super().reset(seed=seed)
        obs = self._reset_core(seed)
        info = {"resources_left": self.params.n_resources}
        return tuple(obs.copy() for _ in range(self.n_agents)), info

    def step(  # type: ignore[override]
        self, actions: Sequence[Any]
    ) -> tuple[tuple[np.ndarray, ...], list[float], bool, bool, dict[str, Any]]:
        if self._state is not None and self._over:
            raise UserError("the episode is over; call reset() to start the next one")
        if isinstance(actions, Mapping):  # its keys would be read as the actions
            raise UserError(
                f"actions must be a sequence of {self.n_agents} actions, one per agent in "
                "order, not a mapping"
            )
        try:
            values = list(actions)
        except TypeError:
            raise UserError(
                f"actions must be a sequence of {self.n_agents} actions, one per agent"
            ) from None
        if len(values) != self.n_agents:
            raise UserError(
                f"got {len(values)} actions for {self.n_agents} agents; give one per agent"
            )
        joint = [_check_action(self.agent_ids[k], a) for k, a in enumerate(values)]
        out = self._step_core(joint)
        info: dict[str, Any] = {"resources_left": out.resources_left}
        if out.terminated or out.truncated:
            # Every episode starts with all resources unconsumed.
            info["episode_resources_consumed"] = self.params.n_resources - out.resources_left
            info["episode_limit"] = out.truncated
        observations = tuple(out.obs.copy() for _ in range(self.n_agents))
        return observations, out.rewards.tolist(), out.terminated, out.truncated, info


def register_envs() -> None:
    """Register :data:`GYM_IDS` with gymnasium; calling it again does nothing.

    ``import coadapt`` already does this; the call stays for code written against it."""
    coadapt.register_gym_envs()


register_envs()
