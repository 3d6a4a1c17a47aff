"""Every recipe of docs/interop.md, read from the page itself so that the docs cannot drift.

Blocks are marked ``<!-- interop-test: KIND -->``. Python blocks run as they are; a trailing
``# ...`` comment on a top-level ``print(...)`` line is that line's expected output. EPyMARL's
command lines and its files run against ``epymarl_standin`` (EPyMARL is no package).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.env.epymarl_standin import GymmaStandIn, logged_means, run_episode

DOC = Path(__file__).resolve().parents[2] / "docs" / "interop.md"
MARKED = re.compile(r"<!-- interop-test: ([\w-]+) -->\n```(\w+)\n(.*?)\n```", re.S)
FENCE = re.compile(r"^```(\w+)$", re.M)
#: EPyMARL's value-based algorithm configs (src/config/algs) the recipes may name.
EPYMARL_ALGS = {"iql", "iql_ns", "vdn", "vdn_ns", "qmix", "qmix_ns"}


def _blocks(kind: str) -> list[str]:
    return [code for k, _, code in MARKED.findall(DOC.read_text()) if k == kind]


def test_every_code_block_is_marked_and_counted() -> None:
    text = DOC.read_text()
    fences = FENCE.findall(text)
    assert len(fences) == len(MARKED.findall(text)), "an unmarked code block would go untested"
    counts = {k: len(_blocks(k)) for k in ("python", "jaxmarl", "epymarl-command")}
    assert counts == {"python": 2, "jaxmarl": 2, "epymarl-command": 2}
    for kind in ("epymarl-envs-init", "epymarl-env-config", "epymarl-frame"):
        assert len(_blocks(kind)) == 1, kind


def _run_python(code: str) -> dict[str, Any]:
    """Execute ``code``; check each commented top-level print against its comment."""
    printed: list[str] = []

    def record(*args: Any, sep: str = " ", **_: Any) -> None:
        printed.append(sep.join(str(a) for a in args))

    expected = []
    for line in code.splitlines():
        if line.startswith("print("):
            comment = line.partition(")  # ")[2]
            expected.append(comment or None)
    namespace: dict[str, Any] = {"__name__": "__interop_doc__", "print": record}
    exec(compile(code, str(DOC), "exec"), namespace)
    assert len(printed) == len(expected), printed
    for got, want in zip(printed, expected, strict=True):
        if want is not None:
            assert got == want
    return namespace


@pytest.mark.parametrize("index", [0, 1], ids=["gymnasium", "pettingzoo"])
def test_python_recipes_run(index: int) -> None:
    _run_python(_blocks("python")[index])


@pytest.mark.slow
@pytest.mark.parametrize("index", [0, 1], ids=["log-wrapper", "ct-rollout-manager"])
def test_jaxmarl_recipes_run(index: int) -> None:
    pytest.importorskip("jaxmarl")
    namespace = _run_python(_blocks("jaxmarl")[index])
    if index == 0:
        # A random team with one robot immobile loses: it rarely consumes every resource.
        assert float(namespace["mean_team_return"](namespace["jax"].random.key(0))) < 0


def _epymarl_command(block: str) -> tuple[dict[str, str], dict[str, str], list[str]]:
    """Environment variables, ``with`` settings and options of the block's main.py line."""
    variables: dict[str, str] = {}
    for line in block.splitlines():
        words = shlex.split(line, comments=True)
        if words and "=" in words[0] and len(words) == 1:
            name, _, value = words[0].partition("=")
            variables[name] = value
    line = next(x for x in block.splitlines() if "src/main.py" in x)
    for name, value in variables.items():
        line = line.replace(f'"${name}"', shlex.quote(value))
    words = shlex.split(line)
    main = words.index("src/main.py")
    env = dict(w.split("=", 1) for w in words[: main - 1])
    assert words[main - 1] == "python3"
    options = words[main + 1 : words.index("with")]
    settings = dict(w.split("=", 1) for w in words[words.index("with") + 1 :])
    return env, settings, options


def _gymma_from(settings: dict[str, str]) -> GymmaStandIn:
    env_args = {k.split(".", 1)[1]: v for k, v in settings.items() if k.startswith("env_args.")}
    return GymmaStandIn(
        key=env_args.pop("key"), time_limit=int(env_args.pop("time_limit")), seed=1, **env_args
    )


def test_epymarl_training_command() -> None:
    env_vars, settings, options = _epymarl_command(_blocks("epymarl-command")[0])
    assert env_vars == {"JAX_PLATFORMS": "cpu"}
    assert options[0].removeprefix("--config=") in EPYMARL_ALGS
    assert options[1:] == ["--env-config=gymma"]
    assert set(settings) == {"env_args.key", "env_args.time_limit"}
    env = _gymma_from(settings)
    # time_limit is the env's own max_steps: the buffer fits, and timeouts carry episode_limit.
    assert env.episode_limit == env._env.unwrapped.params.max_steps == 25
    rng = np.random.default_rng(0)
    episodes = [run_episode(env)] + [run_episode(env, rng) for _ in range(3)]
    assert episodes[0].truncated and episodes[0].stored_terminated == [False] * 25
    for e in episodes:  # terminal only when every resource was consumed
        assert e.stored_terminated == [False] * (e.length - 1) + [e.terminated]
    assert set(logged_means(episodes)) == {
        "resources_left_mean",
        "episode_resources_consumed_mean",
        "episode_limit_mean",
    }


def test_epymarl_watch_command(capsys: pytest.CaptureFixture[str]) -> None:
    _, train, _ = _epymarl_command(_blocks("epymarl-command")[0])
    _, settings, options = _epymarl_command(_blocks("epymarl-command")[1])
    assert settings.pop("evaluate") == "True" and settings.pop("test_nepisode") == "1"
    checkpoint = settings.pop("checkpoint_path")
    # EPyMARL's run folder: <name>_seed<seed>_<env_args.key>_<date time>, under results/models.
    assert checkpoint.startswith(f"results/models/{options[0].removeprefix('--config=')}_seed")
    assert f"_{train['env_args.key']}_" in checkpoint
    assert settings.pop("env_args.render_mode") == "human"
    assert settings == train  # the same env as in training
    env = _gymma_from({**settings, "env_args.render_mode": "human"})
    capsys.readouterr()
    episode = run_episode(env, render=True)
    frames = capsys.readouterr().out
    assert frames.count("resources left") == episode.length + 1
    assert frames.startswith(_blocks("epymarl-frame")[0] + "\n")  # the frame the docs show


def test_epymarl_state_once_entry_and_its_config() -> None:
    yaml = pytest.importorskip("yaml")
    registry: dict[str, Any] = {}
    namespace = {"GymmaWrapper": GymmaStandIn, "REGISTRY": registry}
    exec(compile(_blocks("epymarl-envs-init")[0], str(DOC), "exec"), namespace)
    config = yaml.safe_load(_blocks("epymarl-env-config")[0])
    assert list(registry) == [config["env"]]
    args = config["env_args"]
    env = registry[config["env"]](**args, seed=0, common_reward=True, reward_scalarisation="sum")
    info = env.get_env_info()
    assert info["state_shape"] == 12 and info["episode_limit"] == 25
    episode = run_episode(env, np.random.default_rng(4))
    assert all(state.shape == (12,) for state in episode.states)
    np.testing.assert_array_equal(episode.states[-1], env.get_obs()[0])
    # The rest of the config is gymma's own; the command line in the docs names it.
    text = DOC.read_text()
    assert f"--env-config={config['env']}" in text
    assert f"src/config/envs/{config['env']}.yaml" in text
