import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.learn.mixers import Mixer
from coadapt.learn.networks import AgentNetworks


@pytest.mark.slow
def test_separate_mlps_have_every_hidden_layer():
    nets = AgentNetworks(n_agents=4, obs_dim=12, n_actions=5, hidden=(128, 128), share=False)
    params = nets.init(jax.random.PRNGKey(0))["params"]
    assert sorted(params) == ["head", "hidden_0", "hidden_1"]
    assert params["hidden_0"]["kernel"].shape == (4, 12, 128)
    assert params["hidden_1"]["kernel"].shape == (4, 128, 128)
    assert params["head"]["kernel"].shape == (4, 128, 5)
    # Each agent has its own weights.
    k = np.asarray(params["hidden_0"]["kernel"])
    assert not np.allclose(k[0], k[1])


@pytest.mark.slow
def test_three_hidden_layers_are_all_built():
    nets = AgentNetworks(4, 12, 5, hidden=(64, 32, 16), share=False)
    params = nets.init(jax.random.PRNGKey(0))["params"]
    shapes = [params[f"hidden_{i}"]["kernel"].shape[1:] for i in range(3)]
    assert shapes == [(12, 64), (64, 32), (32, 16)]
    assert params["head"]["kernel"].shape[1:] == (16, 5)


@pytest.mark.slow
def test_forward_matches_a_hand_written_mlp():
    nets = AgentNetworks(3, 6, 5, hidden=(8, 8), share=False)
    params = nets.init(jax.random.PRNGKey(1))
    obs = jax.random.uniform(jax.random.PRNGKey(2), (7, 6))
    q = np.asarray(nets.apply(params, obs))
    assert q.shape == (7, 3, 5)
    p = jax.tree_util.tree_map(np.asarray, params["params"])
    for i in range(3):
        h = np.maximum(np.asarray(obs) @ p["hidden_0"]["kernel"][i] + p["hidden_0"]["bias"][i], 0)
        h = np.maximum(h @ p["hidden_1"]["kernel"][i] + p["hidden_1"]["bias"][i], 0)
        out = h @ p["head"]["kernel"][i] + p["head"]["bias"][i]
        np.testing.assert_allclose(q[:, i], out, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_shared_parameters_use_an_agent_one_hot():
    nets = AgentNetworks(4, 12, 5, hidden=(16,), share=True)
    params = nets.init(jax.random.PRNGKey(0))["params"]
    assert params["hidden_0"]["kernel"].shape == (16, 16)  # 12 obs + 4 one-hot
    q = nets.apply({"params": params}, jnp.zeros((2, 12)))
    assert q.shape == (2, 4, 5)
    # Same observation, different agents: the one-hot makes their values differ.
    assert not np.allclose(q[0, 0], q[0, 1])


@pytest.mark.slow
def test_qmix_is_monotonic_in_every_agent_value():
    mixer = Mixer("qmix", n_agents=4, state_dim=12)
    params = mixer.init(jax.random.PRNGKey(3))
    qs = jax.random.normal(jax.random.PRNGKey(4), (64, 4)) * 5
    states = jax.random.uniform(jax.random.PRNGKey(5), (64, 12))
    grads = jax.vmap(jax.grad(lambda q, s: mixer.apply(params, q, s)))(qs, states)
    assert grads.shape == (64, 4)
    assert bool(jnp.all(grads >= 0))
    assert bool(jnp.any(grads > 0))


def test_sum_and_none_mixers():
    qs = jnp.array([[1.0, 2.0, 3.0, -1.0]])
    assert float(Mixer("sum", 4, 12).apply({}, qs, jnp.zeros((1, 12)))[0]) == 5.0
    np.testing.assert_array_equal(Mixer("none", 4, 12).apply({}, qs, jnp.zeros((1, 12))), qs)


@pytest.mark.slow
def test_dense_backward_equals_autodiff_of_the_plain_product():
    # The hand-laid-out backward (coadapt.learn.networks.dense): every cotangent, with extra
    # leading axes (episode batches) and under vmap (seeds, agents).
    from coadapt.learn.networks import dense

    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    x = jax.random.normal(keys[0], (3, 7, 2, 6))
    kernel = jax.random.normal(keys[1], (3, 6, 4))
    bias = jax.random.normal(keys[2], (3, 4))
    g = jax.random.normal(keys[3], (3, 7, 2, 4))

    def plain(x, k, b):
        return x @ k + b

    for f in (plain, dense):
        np.testing.assert_allclose(jax.vmap(f)(x, kernel, bias), jax.vmap(plain)(x, kernel, bias))
    want = jax.vmap(lambda *a: jax.vjp(plain, *a[:3])[1](a[3]))(x, kernel, bias, g)
    got = jax.vmap(lambda *a: jax.vjp(dense, *a[:3])[1](a[3]))(x, kernel, bias, g)
    for w, o in zip(want, got, strict=True):
        assert w.shape == o.shape
        np.testing.assert_allclose(o, w, rtol=1e-5, atol=1e-5)


def test_the_q_network_has_nn_dense_parameters_and_initialisation():
    import flax.linen as nn

    from coadapt.learn.networks import QNetwork

    class WithFlaxDense(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Dense(8, name="hidden_0")(x))
            return nn.Dense(5, name="head")(x)

    key, x = jax.random.PRNGKey(4), jnp.zeros((6,))
    ours, flax_dense = QNetwork((8,), 5).init(key, x), WithFlaxDense().init(key, x)
    assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(flax_dense)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(ours), leaves(flax_dense), strict=True):
        np.testing.assert_array_equal(a, b)
