"""The PettingZoo AEC view (``wrappers.aec_env``, PettingZoo's own ``parallel_to_aec``)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, seed_test

from coadapt.env import wrappers

AGENTS = ["agent_0", "agent_1", "agent_2", "agent_3"]


@pytest.mark.slow
def test_api_test_passes() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PettingZoo reports API slips as warnings
        api_test(wrappers.aec_env(), num_cycles=60)
        api_test(
            wrappers.aec_env(malfunctions={"agent_1": "erratic:0.5"}, max_steps=4), num_cycles=30
        )


def test_seed_test_passes() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        seed_test(lambda: wrappers.aec_env(malfunctions={"agent_2": "erratic:0.6"}), num_cycles=20)


def test_aec_cycles_equal_parallel_steps() -> None:
    malfunctions = {"agent_3": "immobile", "agent_0": "erratic:0.4"}
    aec = wrappers.aec_env(malfunctions=malfunctions, max_steps=8)
    par = wrappers.parallel_env(malfunctions=malfunctions, max_steps=8)
    aec.reset(seed=7)
    par.reset(seed=7)
    rng = np.random.default_rng(1)
    cycles = 0
    while par.agents:
        joint = dict(zip(AGENTS, rng.integers(0, 5, size=4).tolist(), strict=True))
        for k, agent in enumerate(AGENTS):
            assert aec.agent_selection == agent
            aec.step(joint[agent])
            if k < 3:  # the joint step waits for the last agent
                assert all(aec.rewards[a] == 0 for a in AGENTS)
        obs, rewards, terminations, truncations, infos = par.step(joint)
        cycles += 1
        assert aec.rewards == rewards
        assert aec.terminations == terminations and aec.truncations == truncations
        for agent in AGENTS:
            np.testing.assert_array_equal(aec.observe(agent), obs[agent])
            assert aec.infos[agent] == infos[agent]
        np.testing.assert_array_equal(aec.state(), par.state())
    assert cycles == 8  # ran to the truncation, both ended together
    for _agent in aec.agent_iter():  # the AEC env retires its agents with None actions
        aec.step(None)
    assert aec.agents == []
