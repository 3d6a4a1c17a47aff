"""The malfunction trigger, run as the trainer runs it: inside a jitted ``lax.scan``."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.adapt import MalfunctionTrigger, TriggerState, detection_events
from coadapt.config.load import load_config
from coadapt.errors import CoadaptError, ConfigError

N = 4
# A narrower, more sensitive detector than the shipped defaults, so the synthetic series stay
# short; every test here is about the mechanism, not the default numbers.
DEFAULT = MalfunctionTrigger(window=50, reference_window=200, threshold=10.0)


def healthy_returns(seed: int, episodes: int, std: float = 3.0) -> np.ndarray:
    """Converged agents earning about +6 per episode with exploration noise."""
    rng = np.random.default_rng(seed)
    return rng.normal(6.0, std, (episodes, N)).astype(np.float32)


def with_drop(returns: np.ndarray, agent: int, start: int, level: float, seed: int) -> np.ndarray:
    """From ``start`` on, ``agent`` earns about ``level`` (an immobile agent: about -20)."""
    out = returns.copy()
    rng = np.random.default_rng(seed + 1000)
    out[start:, agent] = rng.normal(level, 3.0, len(out) - start)
    return out


def scan_trigger(
    trigger: MalfunctionTrigger,
    returns: jax.Array,
    armed: jax.Array | None = None,
    oracle_fire: jax.Array | None = None,
    oracle_agents: jax.Array | None = None,
) -> tuple[TriggerState, jax.Array, jax.Array, jax.Array]:
    """Feed ``returns`` (T, n) episode by episode; -> (final state, fired, agents, counts)."""
    steps, n = returns.shape
    armed = jnp.ones(steps, bool) if armed is None else armed
    oracle_fire = jnp.zeros(steps, bool) if oracle_fire is None else oracle_fire
    oracle_agents = jnp.zeros((steps, n), bool) if oracle_agents is None else oracle_agents

    def body(state, inputs):  # type: ignore[no-untyped-def]
        ret, episode, arm, fire, hit = inputs
        state, firing = trigger.update(state, ret, episode, arm, fire, hit)
        return state, (firing.fired, firing.named, state.count)

    episodes = jnp.arange(steps, dtype=jnp.int32)
    xs = (returns, episodes, armed, oracle_fire, oracle_agents)
    state, (fired, agents, counts) = jax.lax.scan(body, trigger.init(n), xs)
    return state, fired, agents, counts


run = jax.jit(scan_trigger, static_argnums=0)


def firings(fired: jax.Array) -> list[int]:
    return [int(t) for t in np.nonzero(np.asarray(fired))[0]]


@pytest.mark.slow
def test_detects_a_drop_in_the_right_agent_within_the_window() -> None:
    returns = with_drop(healthy_returns(0, 3000), agent=3, start=1000, level=-20.0, seed=0)
    state, fired, agents, counts = run(DEFAULT, jnp.asarray(returns))
    times = firings(fired)
    assert len(times) == 1
    delay = times[0] - 1000
    assert 0 <= delay < DEFAULT.window
    # A drop of about 26 fires once about threshold / 26 of the window has dropped.
    assert abs(delay + 1 - math.ceil(DEFAULT.window * DEFAULT.threshold / 26.0)) <= 4
    np.testing.assert_array_equal(agents[times[0]], [False, False, False, True])
    assert not np.asarray(agents)[np.arange(3000) != times[0]].any()
    assert int(state.detections) == 1
    assert int(state.last_episode) == times[0]
    np.testing.assert_array_equal(state.last_agents, [False, False, False, True])
    # The ring is emptied on firing and collects again from the next episode.
    assert int(counts[times[0]]) == 0 and int(counts[times[0] + 1]) == 1


@pytest.mark.slow
def test_names_every_agent_whose_return_drops() -> None:
    # Agents 1 and 2 break down together; agent 1's larger drop crosses the threshold first.
    returns = with_drop(healthy_returns(1, 1500), agent=1, start=800, level=-25.0, seed=1)
    returns = with_drop(returns, agent=2, start=800, level=-20.0, seed=2)
    _, fired, agents, _ = run(DEFAULT, jnp.asarray(returns))
    times = firings(fired)
    assert len(times) == 1 and 800 <= times[0] < 850
    np.testing.assert_array_equal(agents[times[0]], [False, True, True, False])
    # Naming at the full threshold names only the agent that crossed it at that episode.
    strict = dataclasses.replace(DEFAULT, name_fraction=1.0)
    _, fired, agents, _ = run(strict, jnp.asarray(returns))
    assert firings(fired) == times
    np.testing.assert_array_equal(agents[times[0]], [False, True, False, False])


@pytest.mark.slow
def test_silent_on_stationary_noise_with_rare_outliers() -> None:
    returns = healthy_returns(2, 20_000)
    state, fired, _, _ = run(DEFAULT, jnp.asarray(returns))
    assert not bool(fired.any()) and int(state.detections) == 0
    rng = np.random.default_rng(3)
    outliers = rng.random(returns.shape) < 0.002  # an occasional disastrous episode
    assert outliers.sum() > 100
    spiky = np.where(outliers, -100.0, returns).astype(np.float32)
    _, fired, _, _ = run(DEFAULT, jnp.asarray(spiky))
    assert not bool(fired.any())


def test_a_small_drop_does_not_fire() -> None:
    returns = healthy_returns(4, 3000)
    returns[1000:, 3] -= 3.0
    _, fired, _, _ = run(DEFAULT, jnp.asarray(returns))
    assert not bool(fired.any())
    # The same sequence with a malfunction-sized drop does fire: the test above can fail.
    returns[1000:, 3] -= 12.0
    _, fired, _, _ = run(DEFAULT, jnp.asarray(returns))
    assert firings(fired) and 1000 <= firings(fired)[0] < 1050


def test_a_drop_of_exactly_the_threshold_does_not_fire() -> None:
    """Integer rewards make a drop of exactly the threshold possible; the test is strict."""
    trigger = MalfunctionTrigger(window=2, reference_window=4, threshold=10.0)
    for drop, fires in ((10.0, False), (10.5, True)):
        returns = np.full((trigger.buffer_length, N), 6.0, np.float32)
        returns[trigger.reference_window :, 3] -= drop
        _, fired, _, _ = run(trigger, jnp.asarray(returns))
        assert firings(fired) == ([trigger.buffer_length - 1] if fires else []), drop


def square_wave(
    amplitude: float, drop: float, episodes: int = 1000, start: int = 500
) -> np.ndarray:
    """Returns 6 +- amplitude alternating (exact std), lowered by ``drop`` from ``start``."""
    wave = 6.0 + amplitude * (-1.0) ** np.arange(episodes)
    wave[start:] -= drop
    return np.repeat(wave[:, None], N, axis=1).astype(np.float32)


@pytest.mark.slow
def test_the_standard_error_test_suppresses_drops_within_the_noise() -> None:
    # A drop of 12 passes the threshold of 10; with returns of std 30 it is only
    # 12 / (30 / sqrt(50)) = 2.8 standard errors, below z = 4.
    noisy = jnp.asarray(square_wave(amplitude=30.0, drop=12.0))
    _, fired, _, _ = run(DEFAULT, noisy)
    assert not bool(fired.any())
    _, fired, _, _ = run(dataclasses.replace(DEFAULT, z=0.0), noisy)
    assert firings(fired) and 500 <= firings(fired)[0] < 550
    _, fired, _, _ = run(DEFAULT, jnp.asarray(square_wave(amplitude=3.0, drop=12.0)))
    assert firings(fired) and 500 <= firings(fired)[0] < 550


@pytest.mark.slow
def test_never_fires_unarmed_and_collects_only_while_armed() -> None:
    returns = jnp.asarray(with_drop(healthy_returns(5, 3000), 3, 1000, -20.0, seed=5))
    state, fired, _, counts = run(DEFAULT, returns, armed=jnp.zeros(3000, bool))
    assert not bool(fired.any()) and int(counts.max()) == 0
    # Armed from episode 900 only: the buffer is full at 900 + 250 - 1, not before.
    armed = jnp.arange(3000) >= 900
    _, fired, _, counts = run(DEFAULT, returns, armed=armed)
    assert int(counts[899]) == 0 and int(counts[1000]) == 101
    assert firings(fired)[0] == 900 + DEFAULT.buffer_length - 1
    # An exploration reset (armed False) empties the ring: a one-episode blip at 850 means
    # a full buffer, and so a detection, only 250 episodes after 851.
    armed = jnp.arange(3000) != 850
    _, fired, _, counts = run(DEFAULT, returns, armed=armed)
    assert int(counts[849]) == DEFAULT.buffer_length and int(counts[850]) == 0
    assert firings(fired)[0] == 851 + DEFAULT.buffer_length - 1


def test_rearming_after_a_firing_allows_a_second_detection() -> None:
    """The trainer's loop: a firing resets exploration, so the trigger is unarmed a while."""
    returns = with_drop(healthy_returns(6, 5000), agent=3, start=1000, level=-20.0, seed=6)
    returns = with_drop(returns, agent=1, start=3000, level=-22.0, seed=7)
    reset_episodes = 400
    trigger = dataclasses.replace(DEFAULT, rearm="clock")

    def body(state, inputs):  # type: ignore[no-untyped-def]
        ret, episode = inputs
        armed = (state.last_episode < 0) | (episode - state.last_episode > reset_episodes)
        state, firing = trigger.update(
            state, ret, episode, armed, jnp.bool_(False), jnp.zeros(N, bool)
        )
        return state, (firing.fired, firing.named)

    scan = jax.jit(lambda xs: jax.lax.scan(body, trigger.init(N), xs))
    state, (fired, agents) = scan((jnp.asarray(returns), jnp.arange(5000, dtype=jnp.int32)))
    times = firings(fired)
    assert len(times) == 2
    assert 1000 <= times[0] < 1050 and 3000 <= times[1] < 3050
    np.testing.assert_array_equal(agents[times[0]], [False, False, False, True])
    np.testing.assert_array_equal(agents[times[1]], [False, True, False, False])
    assert int(state.detections) == 2 and int(state.last_episode) == times[1]


@pytest.mark.slow
def test_oracle_fires_exactly_at_the_schedule_and_off_never_fires() -> None:
    steps = 4000
    returns = jnp.asarray(with_drop(healthy_returns(8, steps), 0, 2000, -20.0, seed=8))
    schedule = {1000: [3], 3000: [1, 2]}
    oracle_fire = np.zeros(steps, bool)
    oracle_agents = np.zeros((steps, N), bool)
    for episode, hit in schedule.items():
        oracle_fire[episode] = True
        oracle_agents[episode, hit] = True
    # The schedule's agent rows outside firing episodes must not leak into the output.
    oracle_agents[10, 0] = True
    oracle = dataclasses.replace(DEFAULT, mode="oracle")
    state, fired, agents, _ = run(
        oracle,
        returns,
        armed=jnp.zeros(steps, bool),
        oracle_fire=jnp.asarray(oracle_fire),
        oracle_agents=jnp.asarray(oracle_agents),
    )
    assert firings(fired) == [1000, 3000]
    expected = oracle_agents.copy()
    expected[10] = False
    np.testing.assert_array_equal(agents, expected)
    assert int(state.detections) == 2 and int(state.last_episode) == 3000
    np.testing.assert_array_equal(state.last_agents, [False, True, True, False])

    off = dataclasses.replace(DEFAULT, mode="off")
    state, fired, agents, _ = run(
        off, returns, oracle_fire=jnp.asarray(oracle_fire), oracle_agents=jnp.asarray(oracle_agents)
    )
    assert not bool(fired.any()) and not bool(agents.any())
    assert int(state.detections) == 0 and int(state.last_episode) == -1
    # The detector itself does see the drop in this sequence.
    _, fired, _, _ = run(DEFAULT, returns)
    assert firings(fired) and 2000 <= firings(fired)[0] < 2050


@pytest.mark.slow
def test_vmap_over_seeds() -> None:
    steps = 2500
    drops = [(800, 3), (1000, 0), (1300, 2), (1800, 3)]
    batch = np.stack(
        [
            with_drop(healthy_returns(10 + s, steps), agent, start, -20.0, seed=10 + s)
            for s, (start, agent) in enumerate(drops)
        ]
    )
    batched = jax.jit(jax.vmap(lambda r: scan_trigger(DEFAULT, r)))
    state, fired, agents, _ = batched(jnp.asarray(batch))
    assert state.buffer.shape == (4, DEFAULT.buffer_length, N)
    first = []
    for s, (start, agent) in enumerate(drops):
        times = firings(fired[s])
        assert len(times) == 1 and start <= times[0] < start + DEFAULT.window
        assert firings(agents[s, times[0]]) == [agent]
        first.append(times[0])
        # Each batch member matches its own unbatched run.
        _, single, _, _ = run(DEFAULT, jnp.asarray(batch[s]))
        assert firings(single) == times
    assert len(set(first)) == 4


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "auto"}, "mode: Input should be 'detect', 'oracle' or 'off'"),
        ({"window": 0}, "window: Input should be greater than or equal to 1"),
        ({"window": 2.5}, "window: expected a whole number, got 2.5"),
        ({"reference_window": 1}, "reference_window: Input should be greater than or equal to 2"),
        ({"threshold": -1.0}, "threshold: Input should be greater than or equal to 0"),
        ({"z": float("nan")}, "z: expected a finite number, got nan"),
        ({"name_fraction": 0.0}, "name_fraction: Input should be greater than 0"),
        ({"name_fraction": 1.5}, "name_fraction: Input should be less than or equal to 1"),
        ({"rearm": "never"}, "rearm: Input should be 'clock', 'per-agent' or 'converged'"),
    ],
)
def test_invalid_settings_raise(kwargs: dict, message: str) -> None:  # type: ignore[type-arg]
    """A trigger built without a config is checked by the config's section, the one check."""
    with pytest.raises(CoadaptError) as info:
        dataclasses.replace(DEFAULT, **kwargs)
    assert str(info.value).startswith("malfunction trigger: ")
    assert message in str(info.value)
    config_key = next(iter(kwargs))
    with pytest.raises(ConfigError) as from_config:
        load_config(preset="tiny", overrides=[f"trigger.{config_key}={kwargs[config_key]!r}"])
    assert f"config: trigger.{config_key}: " in str(from_config.value)


def test_the_smallest_allowed_settings_are_accepted() -> None:
    trigger = MalfunctionTrigger(window=1, reference_window=2, threshold=0, z=0)
    assert trigger.buffer_length == 3
    assert trigger.init(1).buffer.shape == (3, 1)


def test_init_state_shapes_and_validation() -> None:
    trigger = MalfunctionTrigger(window=5, reference_window=7, threshold=10.0)
    state = trigger.init(3)
    assert state.buffer.shape == (12, 3) and state.buffer.dtype == jnp.float32
    assert state.count.dtype == jnp.int32 and int(state.last_episode) == -1
    assert state.last_agents.shape == (3,) and state.last_agents.dtype == jnp.bool_
    with pytest.raises(CoadaptError, match="n_agents must be >= 1"):
        trigger.init(0)


@pytest.mark.slow
def test_drop_statistics_follow_the_ring_order() -> None:
    trigger = MalfunctionTrigger(window=2, reference_window=3, threshold=10.0)
    state = trigger.init(1)
    update = jax.jit(trigger.update)
    # Seven samples into a ring of five: the last five are 3, 4, 5, 6, 7 (slots wrap around).
    for value in range(1, 8):
        state, _ = update(
            state, jnp.array([float(value)]), jnp.int32(value), True, False, jnp.zeros(1, bool)
        )
    ref_mean, ref_std, rec_mean = trigger.drop_statistics(state)
    np.testing.assert_allclose(ref_mean, [4.0])
    np.testing.assert_allclose(ref_std, [1.0])
    np.testing.assert_allclose(rec_mean, [6.5])


def test_detection_events_classification() -> None:
    steps = 4000
    fired = np.zeros(steps, bool)
    agents = np.zeros((steps, N), bool)
    for episode, hit in [(500, [3]), (1019, [3]), (1500, [0]), (2000, [3]), (3010, [1, 3])]:
        fired[episode] = True
        agents[episode, hit] = True
    scheduled = [(3000, {"agent_1"}), (1000, {3})]
    events = detection_events(fired, agents, scheduled)
    assert [e["episode"] for e in events] == [500, 1019, 1500, 2000, 3010]
    assert [e["kind"] for e in events] == [
        "false_alarm",
        "detection",
        "false_alarm",
        "detection",
        "detection",
    ]
    assert events[0]["delay"] is None and events[0]["scheduled_episode"] is None
    assert events[1]["delay"] == 19 and events[1]["agents_match"] and not events[1]["repeat"]
    assert events[1]["scheduled_agents"] == [3] and events[1]["agents"] == [3]
    assert events[3]["repeat"] and events[3]["delay"] == 1000
    assert events[4]["scheduled_episode"] == 3000 and events[4]["delay"] == 10
    assert not events[4]["agents_match"] and events[4]["agents"] == [1, 3]
    # Episode numbers for subsampled rows.
    events = detection_events(
        fired[::10], agents[::10], [(1000, {3})], episodes=np.arange(0, steps, 10)
    )
    assert [(e["episode"], e["kind"]) for e in events] == [
        (500, "false_alarm"),
        (1500, "false_alarm"),
        (2000, "detection"),
        (3010, "detection"),
    ]
    assert detection_events(np.zeros(5, bool), np.zeros((5, N), bool), [(1, {0})]) == []
    with pytest.raises(CoadaptError, match="need fired"):
        detection_events(fired, agents[:10], scheduled)


def test_a_firing_at_the_scheduled_episode_is_a_detection_with_no_delay() -> None:
    """The oracle fires at the malfunction's own episode; that is not a false alarm."""
    fired = np.zeros(20, bool)
    agents = np.zeros((20, N), bool)
    fired[10] = agents[10, 3] = True
    (event,) = detection_events(fired, agents, [(10, {3})])
    assert event["kind"] == "detection" and event["delay"] == 0 and event["agents_match"]


@pytest.mark.slow
def test_detects_an_immobile_agent_in_the_paper_grid_world() -> None:
    """Converged team (each agent takes its nearest corner) with epsilon 0.05; at episode 450
    the green agent becomes immobile, as in the paper's experiment."""
    from coadapt.env import core

    targets = jnp.array([[0, 0], [0, 3], [3, 0], [3, 3]])

    def act(key: jax.Array, positions: jax.Array) -> jax.Array:
        dr, dc = (targets - positions).T
        greedy = jnp.where(
            dr < 0, 0, jnp.where(dr > 0, 1, jnp.where(dc < 0, 2, jnp.where(dc > 0, 3, 4)))
        )
        k_flip, k_act = jax.random.split(key)
        explore = jax.random.uniform(k_flip, (N,)) < 0.05
        return jnp.where(explore, jax.random.randint(k_act, (N,), 0, 5), greedy)

    def episode_return(key: jax.Array, params: core.EnvParams) -> jax.Array:
        _, state = core.reset(key, params)

        def step(carry, k):  # type: ignore[no-untyped-def]
            state, done, total = carry
            k_act, k_env = jax.random.split(k)
            _, state, rewards, term, trunc, _ = core.step(
                k_env, state, act(k_act, state.positions), params
            )
            return (state, done | term | trunc, total + jnp.where(done, 0.0, rewards)), None

        carry = (state, jnp.bool_(False), jnp.zeros(N))
        (_, _, total), _ = jax.lax.scan(step, carry, jax.random.split(key, params.max_steps))
        return total

    returns_of = jax.jit(jax.vmap(episode_return, in_axes=(0, None)))
    # Two halves of one shape, so the episode function compiles once.
    keys = jax.random.split(jax.random.key(0), 900).reshape(2, 450)
    healthy = returns_of(keys[0], core.make_params())
    broken = returns_of(keys[1], core.make_params(malfunctions={"agent_3": "immobile"}))
    returns = jnp.concatenate([healthy, broken])
    assert float(broken[:, 3].mean()) < -20.0 < 5.0 < float(healthy.mean())
    _, fired, agents, _ = run(DEFAULT, returns)
    times = firings(fired)
    assert len(times) == 1 and 450 <= times[0] < 450 + DEFAULT.window
    assert firings(agents[times[0]]) == [3]


def test_the_trigger_defaults_are_the_configs() -> None:
    import dataclasses

    from coadapt.adapt.trigger import TriggerConfig

    fields = {f.name: f for f in dataclasses.fields(MalfunctionTrigger)}
    config = TriggerConfig()
    for name in ("window", "reference_window", "threshold"):
        assert fields[name].default is dataclasses.MISSING, name
    defaulted = {n for n, f in fields.items() if f.default is not dataclasses.MISSING}
    assert defaulted == {
        "z",
        "name_fraction",
        "mode",
        "rearm",
        "converge_delta",
        "converge_lambda",
        "confirm_episodes",
    }
    for name in defaulted:
        assert fields[name].default == getattr(config, name), name


@pytest.mark.slow
def test_the_shipped_defaults_fire_after_the_delay_the_docs_predict() -> None:
    """docs/adaptation.md's table for the defaults (100/300/12; studies/trigger_delays.py):
    a drop of 26 fires about ceil(window * threshold / 26) - 1 = 46 episodes after it starts,
    and a drop of 11, below the threshold, never fires."""
    from coadapt.adapt.trigger import TriggerConfig

    config = TriggerConfig()
    shipped = MalfunctionTrigger(
        window=config.window, reference_window=config.reference_window, threshold=config.threshold
    )
    start = 2 * shipped.buffer_length
    predicted = math.ceil(shipped.window * shipped.threshold / 26.0) - 1
    for seed in range(2):
        returns = healthy_returns(seed, start + 2 * shipped.window)
        dropped = returns.copy()
        dropped[start:, 3] -= 26.0
        times = firings(run(shipped, jnp.asarray(dropped))[1])
        assert len(times) == 1 and abs(times[0] - start - predicted) <= 4, (times, predicted)
        returns[start:, 3] -= 11.0
        assert not bool(run(shipped, jnp.asarray(returns))[1].any())


# -- acting on a firing: the re-arming rules -------------------------------------------------

RESET_EPISODES = 300  # the trainer's exploration reset, as the trigger sees it: unarmed a while


def act_like_the_trainer(
    trigger: MalfunctionTrigger, returns: np.ndarray, ca: bool = True
) -> tuple[TriggerState, dict[str, np.ndarray]]:
    """Run ``trigger`` as the trainer does: a firing that acts disarms it for
    ``RESET_EPISODES`` (exploration decays again) and adds its agents to the supported set,
    whose other agents become supporters under CA. Returns the final state and, per episode,
    ``fired, named, acted, acts, supported, adapting``."""
    steps, n = returns.shape

    def body(carry, inputs):  # type: ignore[no-untyped-def]
        state, supported, reset_at = carry
        ret, episode = inputs
        count = supported.astype(jnp.int32)
        supporters = ca & (count.sum() - count > 0)
        armed = episode - reset_at > RESET_EPISODES
        state, firing = trigger.update(
            state, ret, episode, armed, False, jnp.zeros(n, bool), supported, supporters
        )
        supported = supported | firing.acted
        reset_at = jnp.where(firing.acts, episode, reset_at)
        out = {
            "fired": firing.fired,
            "named": firing.named,
            "acted": firing.acted,
            "acts": firing.acts,
            "supported": supported,
            "adapting": state.adapting,
        }
        return (state, supported, reset_at), out

    init = (trigger.init(n), jnp.zeros(n, bool), jnp.int32(-RESET_EPISODES - 1))
    xs = (jnp.asarray(returns, jnp.float32), jnp.arange(steps, dtype=jnp.int32))
    (state, _, _), out = jax.jit(lambda xs: jax.lax.scan(body, init, xs))(xs)
    return state, {k: np.asarray(v) for k, v in out.items()}


def relearning_dip(returns: np.ndarray, agents: list[int], start: int, seed: int) -> np.ndarray:
    """Healthy agents that, while learning to help, lose about 15 for 400 episodes from
    ``start``, then recover (the re-learning dips of docs/adaptation.md)."""
    out = returns.copy()
    rng = np.random.default_rng(seed + 2000)
    out[start : start + 400, agents] = rng.normal(6.0 - 15.0, 3.0, (400, len(agents)))
    return out


def test_the_clock_rule_acts_on_every_firing_healthy_agents_included() -> None:
    returns = with_drop(healthy_returns(20, 4000), agent=3, start=1000, level=-20.0, seed=20)
    returns = relearning_dip(returns, [1], start=1900, seed=20)
    _, out = act_like_the_trainer(dataclasses.replace(DEFAULT, rearm="clock"), returns)
    times = firings(out["fired"])
    assert len(times) == 2 and 1000 <= times[0] < 1050 and 1900 <= times[1] < 1950
    assert firings(out["acted"][times[1]]) == [1]  # a healthy supporter gains support
    np.testing.assert_array_equal(out["supported"][-1], [False, True, False, True])


@pytest.mark.slow
def test_per_agent_a_firing_on_supporters_only_is_logged_and_changes_nothing() -> None:
    returns = with_drop(healthy_returns(20, 4000), agent=3, start=1000, level=-20.0, seed=20)
    returns = relearning_dip(returns, [1], start=1900, seed=20)
    trigger = dataclasses.replace(DEFAULT, rearm="per-agent")
    _, out = act_like_the_trainer(trigger, returns)
    times = firings(out["fired"])
    # The same two firings as the clock rule: the second names the supporter agent_1...
    assert len(times) == 2 and 1900 <= times[1] < 1950
    assert firings(out["named"][times[1]]) == [1]
    # ... and acts on nobody: no exploration reset, no support for it.
    assert not out["acted"][times[1]].any() and not bool(out["acts"][times[1]])
    assert bool(out["acts"][times[0]])
    np.testing.assert_array_equal(out["supported"][-1], [False, False, False, True])
    # Without CA nobody is a supporter, so the same firing acts (a base learner's reset).
    _, base = act_like_the_trainer(trigger, returns, ca=False)
    assert firings(base["acts"]) == times


def test_per_agent_an_agent_acted_on_is_never_named_again() -> None:
    returns = with_drop(healthy_returns(21, 4000), agent=3, start=1000, level=-20.0, seed=21)
    # Green drops once more, deeper, long after its detection.
    returns[2500:, 3] -= 30.0
    trigger = dataclasses.replace(DEFAULT, rearm="per-agent")
    _, out = act_like_the_trainer(trigger, returns)
    assert len(firings(out["fired"])) == 1
    # The clock rule names it again.
    _, clock = act_like_the_trainer(dataclasses.replace(DEFAULT, rearm="clock"), returns)
    assert len(firings(clock["fired"])) == 2


@pytest.mark.slow
def test_converged_is_silent_while_adapting_and_acts_on_a_later_drop_once_it_persists() -> None:
    """Green breaks at 1000. Red then dips for 400 episodes at 1900 (re-learning), loses its
    policy for 600 episodes at 3500 (a transient the team recovers from), and breaks for real
    at 6000: only the detection and the persistent drop act."""
    returns = with_drop(healthy_returns(22, 10_000), agent=3, start=1000, level=-20.0, seed=22)
    returns = relearning_dip(returns, [1], start=1900, seed=22)
    rng = np.random.default_rng(25)
    returns[3500:4100, 1] = rng.normal(-20.0, 3.0, 600)
    returns = with_drop(returns, agent=1, start=6000, level=-22.0, seed=23)
    trigger = dataclasses.replace(DEFAULT, rearm="converged", confirm_episodes=1000)
    state, out = act_like_the_trainer(trigger, returns)
    times, acting = firings(out["fired"]), firings(out["acts"])
    assert len(acting) == 2, (times, acting)
    detection = acting[0]
    assert 1000 <= detection < 1050 and firings(out["acted"][detection]) == [3]
    # Silent from the detection until a full buffer of stationary returns after the reset.
    adapting = out["adapting"]
    settled = detection + RESET_EPISODES + trigger.buffer_length
    assert adapting[detection] and adapting[settled - 1] and not adapting[1850]
    assert not any(detection < t < 1900 for t in times)
    # The dip, the transient and the real drop each fire, acting on nobody ...
    dip, transient, real = (
        next(t for t in times if lo <= t < lo + 100) for lo in (1900, 3500, 6000)
    )
    assert not out["acts"][[dip, transient, real]].any()
    # ... and the real drop acts 1000 episodes later, because it persisted.
    assert acting[1] == real + 1000 and firings(out["acted"][acting[1]]) == [1]
    np.testing.assert_array_equal(out["supported"][-1], [False, True, False, True])
    assert int(state.detections) == len(times)
    # The clock rule acts on the dip and on the transient; converged without its
    # confirmation (confirm_episodes = 0) acts on the dip, once re-armed.
    _, clock = act_like_the_trainer(dataclasses.replace(DEFAULT, rearm="clock"), returns)
    assert {dip, transient} <= set(firings(clock["acts"]))
    _, eager = act_like_the_trainer(dataclasses.replace(trigger, confirm_episodes=0), returns)
    assert dip in firings(eager["acts"])


def test_page_hinkley_alarms_on_a_rise_and_a_fall_and_is_quiet_on_noise() -> None:
    trigger = dataclasses.replace(DEFAULT, rearm="converged")

    def quiet_run(returns: np.ndarray) -> np.ndarray:
        def body(state, ret):  # type: ignore[no-untyped-def]
            fields, alarm = trigger._page_hinkley(state, ret, jnp.bool_(True))
            return dataclasses.replace(state, **fields), alarm

        _, alarms = jax.jit(lambda r: jax.lax.scan(body, trigger.init(N), r))(
            jnp.asarray(returns, jnp.float32)
        )
        return np.asarray(alarms)

    noise = healthy_returns(24, 5000)
    assert not quiet_run(noise).any()
    for shift in (+8.0, -8.0):
        shifted = noise.copy()
        shifted[2000:, 2] += shift
        alarms = np.nonzero(quiet_run(shifted))[0]
        assert alarms.size and 2000 <= alarms[0] < 2100, (shift, alarms[:3])
