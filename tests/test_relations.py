"""Relational networks: eq. (2), the Fig. 1 presets, conversions, validation and drawing."""

from __future__ import annotations

import io
import itertools

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import networkx as nx
import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.patches import Circle, FancyArrowPatch

from coadapt.env.core import agent_color
from coadapt.errors import CoadaptError
from coadapt.relations import (
    RelationalNetwork,
    parse_relations,
    relational_rewards,
    support_matrix,
    team_reward,
)

HAND_W = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.2, 0.0, 1.0]], np.float32)


def test_team_reward_matches_a_hand_computation_of_eq_2() -> None:
    rewards = jnp.array([1.0, 2.0, 3.0])
    # Agent 0: 1*r0 + 0.5*r1 = 2; agent 1: r1 = 2; agent 2: 0.2*r0 + r2 = 3.2.
    np.testing.assert_allclose(relational_rewards(HAND_W, rewards), [2.0, 2.0, 3.2], rtol=1e-6)
    np.testing.assert_allclose(team_reward(HAND_W, rewards), 7.2, rtol=1e-6)


def test_team_reward_batched_equals_the_double_sum_and_is_jit_and_vmap_safe() -> None:
    rng = np.random.default_rng(0)
    weights = rng.uniform(0, 1, (4, 4)).astype(np.float32)
    rewards = rng.normal(0, 5, (6, 5, 4)).astype(np.float32)
    expected_team = np.zeros((6, 5))
    expected_rel = np.zeros((6, 5, 4))
    for a, b in itertools.product(range(6), range(5)):
        for i, j in itertools.product(range(4), range(4)):
            expected_team[a, b] += weights[i, j] * rewards[a, b, j]
            expected_rel[a, b, i] += weights[i, j] * rewards[a, b, j]
    w = jnp.asarray(weights)
    np.testing.assert_allclose(jax.jit(team_reward)(w, rewards), expected_team, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(relational_rewards)(w, rewards), expected_rel, rtol=1e-5)
    # vmap over a batch of networks (one per seed) with one reward vector each.
    ws = jnp.stack([w, jnp.eye(4)])
    rs = jnp.asarray(rewards[:2, 0])
    batched = jax.vmap(team_reward)(ws, rs)
    np.testing.assert_allclose(batched, [expected_team[0, 0], rewards[1, 0].sum()], rtol=1e-5)


def test_self_interested_is_vdns_equal_weighting() -> None:
    net = RelationalNetwork.self_interested(4)
    rewards = jnp.array([[6.0, -2.0, 5.0, -20.0]])
    np.testing.assert_allclose(team_reward(net.weights, rewards), [-11.0])
    np.testing.assert_allclose(relational_rewards(net, rewards), rewards)
    assert net.edges() == [(k, k, 1.0) for k in range(4)]
    np.testing.assert_array_equal(net.coefficients(), np.ones(4))


def test_support_preset_has_exactly_the_edges_of_fig_1c() -> None:
    net = RelationalNetwork.support(4, "agent_3")
    expected = {(k, k) for k in range(4)} | {(0, 3), (1, 3), (2, 3)}
    assert {(i, j) for i, j, _ in net.edges()} == expected
    assert all(w == 1.0 for _, _, w in net.edges())
    np.testing.assert_array_equal(net.coefficients(), [1.0, 1.0, 1.0, 4.0])
    assert net.supported() == [3]
    assert RelationalNetwork.support(4, 3) == net
    assert RelationalNetwork.support(4, ["agent_3"]) == net


def test_support_of_two_agents_with_a_weight() -> None:
    net = RelationalNetwork.support(4, ["agent_1", 3], weight=0.5)
    w = net.weights
    np.testing.assert_array_equal(np.diag(w), np.ones(4))
    for i in range(4):
        for j in (1, 3):
            if i != j:
                assert w[i, j] == 0.5
    assert w[0, 2] == 0.0 and w[2, 0] == 0.0
    np.testing.assert_allclose(net.coefficients(), [1.0, 2.5, 1.0, 2.5])
    assert RelationalNetwork.support(4, []) == RelationalNetwork.self_interested(4)


@pytest.mark.parametrize("weight", [1.0, 0.5])
def test_support_matrix_equals_the_support_preset_for_every_mask(weight: float) -> None:
    n = 4
    build = jax.jit(support_matrix)
    for bits in itertools.product([False, True], repeat=n):
        mask = jnp.array(bits)
        agents = [k for k in range(n) if bits[k]]
        expected = RelationalNetwork.support(n, agents, weight).weights
        np.testing.assert_array_equal(build(mask, weight), expected)
    np.testing.assert_array_equal(support_matrix(jnp.zeros(n, bool)), np.eye(n))


def test_support_matrix_vmaps_over_masks() -> None:
    masks = jnp.array([[False, False, False, True], [True, False, False, False]])
    out = jax.vmap(support_matrix)(masks)
    np.testing.assert_array_equal(out[0], RelationalNetwork.support(4, 3).weights)
    np.testing.assert_array_equal(out[1], RelationalNetwork.support(4, 0).weights)


def test_round_trips_through_matrix_edges_config_and_networkx() -> None:
    rng = np.random.default_rng(1)
    m = rng.uniform(0, 1, (5, 5)) * (rng.random((5, 5)) < 0.5)
    np.fill_diagonal(m, 1.0)
    net = RelationalNetwork.from_matrix(m)
    np.testing.assert_allclose(net.weights, m.astype(np.float32))
    assert RelationalNetwork.from_edges(5, net.edges()) == net
    assert RelationalNetwork.from_edges(5, [list(e) for e in net.edges()]) == net
    assert RelationalNetwork.from_edges(5, net.to_config()) == net
    graph = net.to_networkx()
    assert graph.number_of_edges() == len(net.edges())
    assert graph.nodes[2]["name"] == "agent_2"
    assert RelationalNetwork.from_networkx(graph) == net
    assert hash(RelationalNetwork.from_matrix(m)) == hash(net)
    assert net != RelationalNetwork.self_interested(5)


def test_from_edges_accepts_the_config_forms() -> None:
    net = RelationalNetwork.from_edges(
        4,
        [
            {"from": "agent_0", "to": "agent_3", "weight": 0.25},
            {"from": 1, "to": "agent_3"},
            [2, 2],
            ["agent_3", "agent_3", 1.0],
        ],
    )
    assert net.edges() == [(0, 3, 0.25), (1, 3, 1.0), (2, 2, 1.0), (3, 3, 1.0)]


def test_from_networkx_with_agent_names_default_weights_and_undirected_graphs() -> None:
    graph = nx.DiGraph()
    graph.add_nodes_from(["agent_1", "agent_0", "agent_2"])
    graph.add_edge("agent_0", "agent_2")
    graph.add_edge("agent_1", "agent_1", weight=0.5)
    net = RelationalNetwork.from_networkx(graph)
    assert net.edges() == [(0, 2, 1.0), (1, 1, 0.5)]
    undirected = nx.Graph([(0, 1)])
    assert RelationalNetwork.from_networkx(undirected).edges() == [(0, 1, 1.0), (1, 0, 1.0)]


def test_weights_are_read_only_and_copied() -> None:
    m = np.eye(3)
    net = RelationalNetwork.from_matrix(m)
    m[0, 1] = 1.0
    assert net.weights[0, 1] == 0.0
    assert net.weights.dtype == np.float32
    with pytest.raises(ValueError):
        net.weights[0, 0] = 0.5
    with pytest.raises(AttributeError):
        net.weights = np.eye(3)  # type: ignore[misc]


def test_a_weight_of_zero_is_allowed_and_adds_no_edge() -> None:
    net = RelationalNetwork.from_edges(2, [[0, 0], [1, 1], [0, 1, 0.0]])
    assert net == RelationalNetwork.self_interested(2) and net.edges() == [(0, 0, 1.0), (1, 1, 1.0)]
    assert parse_relations("support:agent_3@0", 4) == RelationalNetwork.self_interested(4)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (
            lambda: RelationalNetwork.from_matrix([[1, 0, 0, 1.5]] + [[0, 1, 0, 0]] * 3),
            "relational network: edge agent_0 -> agent_3 has weight 1.5; "
            "weights must lie in [0, 1]",
        ),
        (
            lambda: RelationalNetwork.from_matrix([[1, 0], [-0.5, 1]]),
            "edge agent_1 -> agent_0 has weight -0.5",
        ),
        (
            lambda: RelationalNetwork.from_matrix([[1, 0], [0, float("nan")]]),
            "edge agent_1 -> agent_1 has weight nan",
        ),
        (lambda: RelationalNetwork.from_matrix(np.ones((3, 4))), "got shape (3, 4)"),
        (lambda: RelationalNetwork.from_matrix(np.ones(3)), "got shape (3,)"),
        (lambda: RelationalNetwork.from_matrix(np.ones((0, 0))), "n >= 1"),
        (lambda: RelationalNetwork.from_matrix([["a"]]), "matrix of numbers"),
        (lambda: RelationalNetwork.from_matrix(np.zeros((2, 2))), "every weight is 0"),
        (
            lambda: RelationalNetwork.from_edges(4, [[0, 3, 1.5]]),
            "relational network: edge agent_0 -> agent_3 has weight 1.5; "
            "weights must lie in [0, 1]",
        ),
        (lambda: RelationalNetwork.from_edges(4, [[0, 3, "x"]]), "has weight 'x'"),
        (lambda: RelationalNetwork.from_edges(4, [[0, 9, 1.0]]), "unknown agent id 9"),
        (lambda: RelationalNetwork.from_edges(4, [["bob", 1]]), "unknown agent id 'bob'"),
        (
            lambda: RelationalNetwork.from_edges(4, [[0, 1], ["agent_0", "agent_1", 0.5]]),
            "edge agent_0 -> agent_1 is listed twice",
        ),
        (lambda: RelationalNetwork.from_edges(4, [[0]]), "bad edge [0]"),
        (lambda: RelationalNetwork.from_edges(4, [{"from": 0}]), "bad edge"),
        (lambda: RelationalNetwork.from_edges(4, [{"from": 0, "to": 1, "w": 1}]), "bad edge"),
        (lambda: RelationalNetwork.from_edges(0, []), "n must be an integer >= 1"),
        (lambda: RelationalNetwork.self_interested(0), "n must be an integer >= 1"),
        (lambda: RelationalNetwork.support(4, 3, weight=2.0), "a support edge has weight 2"),
        (lambda: RelationalNetwork.support(4, "agent_4"), "unknown agent id 'agent_4'"),
        (lambda: RelationalNetwork.from_networkx(nx.MultiDiGraph([(0, 1)])), "multigraphs"),
        (lambda: RelationalNetwork.from_networkx(nx.DiGraph()), "no nodes"),
        (lambda: RelationalNetwork.from_networkx(nx.DiGraph([(0, 5)])), "unknown agent id 5"),
        (lambda: RelationalNetwork.from_networkx(nx.DiGraph([(0, "0")])), "name some agent twice"),
        (
            lambda: RelationalNetwork.from_networkx(nx.DiGraph([(0, 1, {"weight": 3})])),
            "edge agent_0 -> agent_1 has weight 3",
        ),
    ],
)
def test_validation_errors_name_the_problem(build, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(CoadaptError) as info:
        build()
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_parse_relations() -> None:
    assert parse_relations("self", 4) == RelationalNetwork.self_interested(4)
    assert parse_relations(" Self ", 3) == RelationalNetwork.self_interested(3)
    assert parse_relations("support:agent_3", 4) == RelationalNetwork.support(4, [3])
    assert parse_relations("support:3", 4) == RelationalNetwork.support(4, [3])
    assert parse_relations("support:agent_1,agent_3", 4) == RelationalNetwork.support(4, [1, 3])
    assert parse_relations("support:agent_1, agent_3@0.5", 4) == RelationalNetwork.support(
        4, [1, 3], 0.5
    )
    half = parse_relations("support:agent_3@0.5", 4)
    assert half.edges() == [(0, 0, 1.0), (0, 3, 0.5), (1, 1, 1.0), (1, 3, 0.5)] + [
        (2, 2, 1.0),
        (2, 3, 0.5),
        (3, 3, 1.0),
    ]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("selfish", "unknown relational network 'selfish'"),
        ("support:", "names no agent"),
        ("support:agent_1,", "names no agent"),
        ("support:@0.5", "names no agent"),
        ("support:agent_9", "unknown agent id 'agent_9'"),
        ("support:agent_3@2", "has weight 2; weights must lie in [0, 1]"),
        ("support:agent_3@heavy", "has weight 'heavy'"),
    ],
)
def test_parse_relations_errors(spec: str, message: str) -> None:
    with pytest.raises(CoadaptError, match=None) as info:
        parse_relations(spec, 4)
    assert message in str(info.value)


def _patches(ax, kind):  # type: ignore[no-untyped-def]
    return [p for p in ax.patches if isinstance(p, kind)]


def test_draw_support_network_like_the_published_inset() -> None:
    net = RelationalNetwork.support(4, "agent_3")
    fig, ax = plt.subplots()
    assert net.draw(ax) is ax
    arrows = _patches(ax, FancyArrowPatch)
    circles = _patches(ax, Circle)
    assert len(arrows) == len(net.edges()) == 7
    assert len(circles) == 4
    centres = np.array([c.center for c in circles])
    # Blue top-left, red top-right, orange bottom-left, green bottom-right.
    assert centres[0, 0] < centres[1, 0] and centres[0, 1] == centres[1, 1]
    assert centres[2, 0] < centres[3, 0] and centres[2, 1] < centres[0, 1]
    assert centres[3, 0] == centres[1, 0]
    assert [to_hex(c.get_facecolor()) for c in circles] == [agent_color(k) for k in range(4)]
    assert not ax.axison
    assert len(ax.texts) == 0  # every weight is 1
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    assert buffer.getvalue()[:8] == b"\x89PNG\r\n\x1a\n"
    plt.close(fig)


def test_draw_labels_weights_and_circle_layout() -> None:
    net = parse_relations("support:agent_0@0.5", 6)
    fig, ax = plt.subplots()
    net.draw(ax, labels=[f"a{k}" for k in range(6)], colors=["k"] * 6)
    assert len(_patches(ax, FancyArrowPatch)) == 6 + 5
    texts = sorted(t.get_text() for t in ax.texts)
    assert texts == ["0.5"] * 5 + [f"a{k}" for k in range(6)]
    centres = np.array([c.center for c in _patches(ax, Circle)])
    radii = np.linalg.norm(centres - centres.mean(axis=0), axis=1)
    np.testing.assert_allclose(radii, radii[0])
    assert centres[0, 1] == centres[:, 1].max()  # agent 0 on top
    plt.close(fig)
    with pytest.raises(CoadaptError, match="2 labels for 6 agents"):
        net.draw(plt.subplots()[1], labels=["a", "b"])
    plt.close("all")


@pytest.mark.parametrize("n", [6, 10])
def test_circle_layout_keeps_adjacent_nodes_apart(n: int) -> None:
    fig, ax = plt.subplots()
    RelationalNetwork.self_interested(n).draw(ax)
    circles = _patches(ax, Circle)
    centres = np.array([c.center for c in circles])
    gaps = np.linalg.norm(centres - np.roll(centres, 1, axis=0), axis=1)
    assert gaps.min() >= 2 * circles[0].radius
    plt.close(fig)


def test_both_arrows_of_a_two_way_pair_are_curved() -> None:
    net = RelationalNetwork.from_edges(3, [[0, 1], [1, 0], [0, 2]])
    fig, ax = plt.subplots()
    net.draw(ax)
    rads = [a.get_connectionstyle().rad for a in _patches(ax, FancyArrowPatch)]
    assert [(i, j) for i, j, _ in net.edges()] == [(0, 1), (0, 2), (1, 0)]
    assert rads[0] != 0.0 and rads[2] != 0.0 and rads[1] == 0.0  # 0 -> 2 is one-way: straight
    plt.close(fig)
