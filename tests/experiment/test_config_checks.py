"""The config's checks across sections and of its run name, at their limits, and its
malfunction schedule on the host (``experiment.config_checks``, ``experiment.schedule``)."""

from __future__ import annotations

import pytest

from coadapt.config.bridge import host_schedule
from coadapt.config.load import load_config
from coadapt.errors import ConfigError


def _tiny(*overrides: str):
    return load_config(preset="tiny", overrides=list(overrides))


def test_a_replay_buffer_of_exactly_one_episode_is_enough() -> None:
    """The tiny preset's episodes are 25 steps: a buffer of 25 holds one, 24 does not."""
    assert _tiny("learning.buffer_size=25").learning.buffer_size == 25
    with pytest.raises(ConfigError) as info:
        _tiny("learning.buffer_size=24")
    assert str(info.value) == (
        "config: learning.buffer_size: 24 transitions hold less than one episode (25 steps); "
        "give at least 25"
    )


@pytest.mark.parametrize("name", ["runs\\one", "runs:one"])
def test_a_run_name_with_a_backslash_or_a_colon_is_refused(name: str) -> None:
    with pytest.raises(ConfigError) as info:
        _tiny(f"name='{name}'")  # a TOML literal string: the backslash stays one
    assert str(info.value).startswith(
        f"config: name: {name!r} holds a control character, a backslash or a colon; use "
        "letters, digits"
    )


def test_a_part_of_a_run_name_is_at_most_100_bytes() -> None:
    assert _tiny(f"name='sweep/{'n' * 100}'").name == f"sweep/{'n' * 100}"
    for part in ("n" * 101, "é" * 51):  # 51 characters, 102 bytes
        with pytest.raises(ConfigError) as info:
            _tiny(f"name='sweep/{part}'")
        assert str(info.value).endswith("is too long for a folder name (100 bytes at most)")


def test_a_constant_epsilon_is_a_valid_schedule() -> None:
    exploration = _tiny("exploration.eps_start=0.05", "exploration.eps_end=0.05").exploration
    assert exploration.eps_start == exploration.eps_end == 0.05


def test_the_host_schedule_has_the_agents_of_the_layout() -> None:
    config = _tiny(
        "env.layout='six-agents'",
        "malfunctions=[{agent='agent_5', type='immobile', episode=150}]",
    )
    schedule = host_schedule(config)
    assert schedule.n_agents == 6
    assert schedule.breakdowns() == [(150, [5])]
    assert schedule.at_end() == {"agent_5": "immobile"}
