"""The Gymnasium env under EPyMARL's conventions (docs/interop.md, "EPyMARL"), as plain
functions of its outputs: see ``epymarl_standin`` for the conventions; no test needs EPyMARL."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import gymnasium
import numpy as np
import pytest

import coadapt
from coadapt.env import render, wrappers
from tests.env.epymarl_standin import GymmaStandIn, logged_means, run_episode

PAPER = "coadapt:coadapt/GridWorld-Paper-v0"


def _fresh_python(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a new interpreter, so nothing of coadapt or gymnasium is imported yet."""
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )


# --- 1. the id ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_prefixed_id_works_in_a_fresh_process_as_gymma_makes_it() -> None:
    done = _fresh_python(
        """
        import gymnasium
        env = gymnasium.make("coadapt:coadapt/GridWorld-Paper-Immobile-v0")
        print(type(env.unwrapped).__name__, env.unwrapped.params.max_steps)
        env = gymnasium.make("coadapt.env.wrappers:coadapt/GridWorld-v0", layout="wide6")
        print(env.unwrapped.params.width)
        """
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["GridWorldGymEnv", "25", "6"]


def test_bare_id_needs_coadapt_imported_first() -> None:
    # Why the docs insist on the prefix: nothing imports coadapt for gymnasium otherwise.
    done = _fresh_python(
        """
        import gymnasium
        try:
            gymnasium.make("coadapt/GridWorld-Paper-v0")
        except gymnasium.error.NamespaceNotFound as exc:
            print("refused:", exc)
        """
    )
    assert done.returncode == 0, done.stderr
    assert "refused: Namespace coadapt not found" in done.stdout


def test_import_coadapt_registers_without_importing_gymnasium_or_jax() -> None:
    done = _fresh_python(
        """
        import sys
        import coadapt
        print("gymnasium" in sys.modules, "jax" in sys.modules, "numpy" in sys.modules)
        import gymnasium  # after coadapt: the ids appear with gymnasium
        print(sorted(k for k in gymnasium.registry if k.startswith("coadapt/")))
        print(any(type(f).__name__ == "_AfterImport" for f in sys.meta_path))
        print("jax" in sys.modules)
        """
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "False False False"
    assert lines[1] == str(sorted(coadapt.GYM_IDS))
    assert lines[2] == "False"  # the hook removed itself
    assert lines[3] == "False"  # registering imported no JAX


@pytest.mark.slow
def test_ids_registered_before_gymnasium_was_imported_also_work() -> None:
    done = _fresh_python(
        """
        import coadapt, gymnasium
        env = gymnasium.make("coadapt/GridWorld-Paper-v0")
        print(env.reset(seed=0)[1])
        """
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "{'resources_left': 4}"


def test_gym_ids_are_the_package_registration() -> None:
    assert wrappers.GYM_IDS is coadapt.GYM_IDS
    for env_id in coadapt.GYM_IDS:
        assert gymnasium.registry[env_id].entry_point == "coadapt.env.wrappers:GridWorldGymEnv"


# --- 2. timeouts bootstrap -------------------------------------------------------------------


def test_a_timeout_is_stored_as_not_terminal() -> None:
    env = GymmaStandIn(PAPER, time_limit=25)
    episode = run_episode(env)  # all idle: nothing is consumed, the episode times out
    assert (episode.length, episode.truncated, episode.terminated) == (25, True, False)
    assert episode.infos[-1]["episode_limit"] is True
    assert episode.stored_terminated == [False] * 25


def test_consuming_every_resource_is_stored_as_terminal() -> None:
    # Two agents each one step left of a resource: both consume it on the first step.
    env = GymmaStandIn("coadapt:coadapt/GridWorld-v0", time_limit=5, layout="0*\n1*")
    env.reset()
    *_, terminated, truncated, info = env.step([3, 3])
    assert (terminated, truncated, info["episode_limit"]) == (True, False, False)
    assert ((terminated or truncated) != info.get("episode_limit", False)) is True


def test_termination_on_the_last_allowed_step_is_still_terminal() -> None:
    env = GymmaStandIn("coadapt:coadapt/GridWorld-v0", time_limit=2, layout="0.*", max_steps=2)
    env.reset()
    env.step([3])
    *_, terminated, truncated, info = env.step([3])
    # gymma's TimeLimit flags truncated too; episode_limit says what really happened.
    assert (terminated, truncated, info["episode_limit"]) == (True, True, False)
    assert ((terminated or truncated) != info.get("episode_limit", False)) is True


def test_episode_limit_never_appears_mid_episode() -> None:
    # EPyMARL would store a mid-episode step with episode_limit=True as terminal.
    rng = np.random.default_rng(3)
    env = GymmaStandIn(PAPER, time_limit=25)
    for _ in range(4):
        episode = run_episode(env, rng)
        assert all("episode_limit" not in info for info in episode.infos[:-1])
        assert episode.stored_terminated[:-1] == [False] * (episode.length - 1)


def test_a_time_limit_below_max_steps_loses_the_bootstrap() -> None:
    # Why the recipe says time_limit=25: gymma's own TimeLimit cuts without episode_limit.
    env = GymmaStandIn(PAPER, time_limit=10)
    episode = run_episode(env)
    assert episode.length == 10 and "episode_limit" not in episode.infos[-1]
    assert episode.stored_terminated[-1] is True


# --- 3. the state ----------------------------------------------------------------------------


def test_gymma_state_is_consistent_with_its_declared_size() -> None:
    env = GymmaStandIn(PAPER, time_limit=25)
    info = env.get_env_info()
    assert info == {
        "state_shape": 48,
        "obs_shape": 12,
        "n_actions": 5,
        "n_agents": 4,
        "episode_limit": 25,
    }
    episode = run_episode(env, np.random.default_rng(0))
    assert len(episode.states) <= info["episode_limit"] + 1  # fits gymma's buffer
    assert all(s.shape == (info["state_shape"],) for s in episode.states)


def test_the_env_gives_its_global_state_once() -> None:
    env = gymnasium.make(PAPER).unwrapped
    obs, _ = env.reset(seed=0)
    state = env.get_state()
    assert state.shape == (12,) and env.state_space.shape == (12,)
    assert env.state_space.contains(state)
    np.testing.assert_array_equal(state, obs[0])
    obs, *_ = env.step([2, 3, 4, 4])
    np.testing.assert_array_equal(env.get_state(), obs[3])
    state[0] = 0.5  # a copy: the env's own state is untouched
    assert env.get_state()[0] != 0.5


# --- 4. per-episode info ---------------------------------------------------------------------


def test_per_episode_figures_come_only_with_the_last_step() -> None:
    env = GymmaStandIn("coadapt:coadapt/GridWorld-v0", time_limit=6, layout="0.*\n1.*", max_steps=6)
    rng = np.random.default_rng(11)
    episodes = [run_episode(env, rng) for _ in range(12)]
    for episode in episodes:
        for info in episode.infos[:-1]:
            assert set(info) == {"resources_left"}
        assert set(episode.infos[-1]) == {"resources_left", *wrappers.EPISODE_INFO_KEYS}
        assert all(type(v) in (int, bool) for v in episode.infos[-1].values())
    outcomes = {e.terminated for e in episodes}
    assert outcomes == {True, False}, "the seed should give both endings"

    means = logged_means(episodes)
    # Independently: resources consumed are the availability bits that turned off.
    # (gymma's state is both agents' 6-value observations; agent_0's bits 4:6.)
    consumed = [2 - int(e.states[-1][4:6].sum()) for e in episodes]
    assert means["episode_resources_consumed_mean"] == pytest.approx(np.mean(consumed))
    assert means["resources_left_mean"] == pytest.approx(2 - np.mean(consumed))
    assert means["episode_limit_mean"] == pytest.approx(np.mean([e.truncated for e in episodes]))


# --- 6. rendering ----------------------------------------------------------------------------


def test_human_mode_prints_every_frame_although_gymma_drops_render(
    capsys: pytest.CaptureFixture[str],
) -> None:
    env = GymmaStandIn(PAPER, time_limit=25, render_mode="human")
    capsys.readouterr()
    episode = run_episode(env, render=True)
    out = capsys.readouterr().out
    base = env._env.unwrapped
    assert base.render() is None
    # One frame at reset and one per step, nothing extra from the runner's render() calls.
    assert out.count("step ") == episode.length + 1
    assert out.rstrip("\n").endswith(render.render_text(base.params, base.env_state))
    assert "step 0/25 | resources left 4/4" in out


def test_human_mode_in_the_parallel_env(capsys: pytest.CaptureFixture[str]) -> None:
    env = wrappers.parallel_env(render_mode="human")
    env.reset(seed=0)
    first = capsys.readouterr().out
    assert first == render.render_text(env.params, env.env_state) + "\n"
    env.step({"agent_0": 2, "agent_1": 3, "agent_2": 4, "agent_3": 4})
    second = capsys.readouterr().out
    assert second == render.render_text(env.params, env.env_state) + "\n"
    assert "step 1/25" in second and first != second
    assert env.render() is None
    assert capsys.readouterr().out == ""
