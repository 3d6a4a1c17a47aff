"""Algorithm 1 pieces checked against hand computation, plus schedule, syncs and determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from coadapt.config.bridge import make_trainer
from coadapt.config.load import load_config
from coadapt.learn.chunk import run_chunk
from coadapt.relations import RelationalNetwork

from .configs import tiny_config


def _batch(key, b=6, n=4, obs_dim=12):
    k = jax.random.split(key, 4)
    return {
        "obs": jax.random.uniform(k[0], (b, obs_dim)),
        "next_obs": jax.random.uniform(k[1], (b, obs_dim)),
        "actions": jax.random.randint(k[2], (b, n), 0, 5),
        "rewards": jax.random.normal(k[3], (b, n)) * 5,
        "terminated": jnp.array([False, True] * (b // 2)),
    }


def _q(trainer, params, obs):
    return np.asarray(trainer.networks.apply(params["agents"], obs))


@pytest.mark.parametrize("double_q", [False, True])
def test_vdn_td_loss_matches_hand_computation(double_q):
    cfg = tiny_config(f"learning.double_q={str(double_q).lower()}")
    tr = make_trainer(cfg, "ca-vdn")
    params = tr.init(0).params
    target = tr.init(1).params
    batch = _batch(jax.random.PRNGKey(0))
    w = RelationalNetwork.support(4, ["agent_3"]).weights
    loss = float(tr.td_loss(params, target, batch, jnp.asarray(w)))
    q = _q(tr, params, batch["obs"])
    a = np.asarray(batch["actions"])
    q_taken = np.take_along_axis(q, a[..., None], -1)[..., 0].sum(-1)
    qt = _q(tr, target, batch["next_obs"])
    if double_q:
        star = _q(tr, params, batch["next_obs"]).argmax(-1)
        q_next = np.take_along_axis(qt, star[..., None], -1)[..., 0].sum(-1)
    else:
        q_next = qt.max(-1).sum(-1)
    r = np.asarray(batch["rewards"])
    r_team = r[:, 0] + r[:, 1] + r[:, 2] + 4 * r[:, 3]  # eq. (2) under Fig. 1(c)
    y = r_team + 0.99 * (1 - np.asarray(batch["terminated"], float)) * q_next
    np.testing.assert_allclose(loss, np.mean((q_taken - y) ** 2), rtol=1e-5)


def test_iql_trains_each_agent_on_its_relational_reward():
    tr = make_trainer(tiny_config(), "ca-iql")
    params, target = tr.init(0).params, tr.init(1).params
    batch = _batch(jax.random.PRNGKey(1))
    w = np.array(RelationalNetwork.support(4, ["agent_1"]).weights)
    loss = float(tr.td_loss(params, target, batch, jnp.asarray(w)))
    q = _q(tr, params, batch["obs"])
    q_taken = np.take_along_axis(q, np.asarray(batch["actions"])[..., None], -1)[..., 0]
    q_next = _q(tr, target, batch["next_obs"]).max(-1)
    r_rel = np.asarray(batch["rewards"]) @ w.T  # agent i: sum_j w_ij r_j
    keep = 0.99 * (1 - np.asarray(batch["terminated"], float))[:, None]
    y = r_rel + keep * q_next
    np.testing.assert_allclose(loss, np.mean(np.sum((q_taken - y) ** 2, -1)), rtol=1e-5)


def _qmix_by_hand(params, qs, state):
    """QMIX's mixer (Rashid et al. 2018) in numpy, from the hypernetworks' weights: monotone
    in each agent's Q (absolute first-layer and second-layer weights), ELU in between."""
    p = params["params"]

    def dense(name, x):
        return x @ np.asarray(p[name]["kernel"]) + np.asarray(p[name]["bias"])

    def relu(x):
        return np.maximum(x, 0.0)

    n = qs.shape[-1]
    w1 = np.abs(dense("hyper_w1_out", relu(dense("hyper_w1_in", state))))
    w1 = w1.reshape(*state.shape[:-1], n, -1)
    pre = np.einsum("bn,bne->be", qs, w1) + dense("hyper_b1", state)
    hidden = np.where(pre > 0, pre, np.expm1(np.minimum(pre, 0.0)))
    w2 = np.abs(dense("hyper_w2_out", relu(dense("hyper_w2_in", state))))
    b2 = dense("hyper_b2_out", relu(dense("hyper_b2_in", state)))[..., 0]
    return (hidden * w2).sum(-1) + b2


@pytest.mark.slow
def test_qmix_loss_uses_the_target_mixer_on_next_states():
    tr = make_trainer(tiny_config(), "qmix")
    params, target = tr.init(0).params, tr.init(1).params
    batch = _batch(jax.random.PRNGKey(2))
    w = jnp.eye(4)
    loss = float(tr.td_loss(params, target, batch, w))
    q = _q(tr, params, batch["obs"])
    q_taken = np.take_along_axis(q, np.asarray(batch["actions"])[..., None], -1)[..., 0]
    q_tot = _qmix_by_hand(params["mixer"], q_taken, np.asarray(batch["obs"]))
    q_next = _q(tr, target, batch["next_obs"]).max(-1)
    q_tot_next = _qmix_by_hand(target["mixer"], q_next, np.asarray(batch["next_obs"]))
    y = (
        np.asarray(batch["rewards"]).sum(-1)
        + 0.99 * (1 - np.asarray(batch["terminated"], float)) * q_tot_next
    )
    np.testing.assert_allclose(loss, np.mean((q_tot - y) ** 2), rtol=1e-5)


def test_epsilon_decays_linearly_and_resets_at_detection(learn_run):
    _, m = learn_run("ca-vdn", (0,), 45)  # eps 1.0 -> 0.05 over 20 episodes
    eps = m["epsilon"][:, 0]
    np.testing.assert_allclose(eps[:21], 1.0 - 0.95 * np.arange(21) / 20, rtol=1e-6)
    np.testing.assert_allclose(eps[21:31], 0.05, rtol=1e-6)
    fired = np.flatnonzero(m["trigger_fired"][:, 0])
    assert fired.tolist() == [30]  # oracle: the scheduled malfunction episode
    np.testing.assert_allclose(eps[31], 1.0)  # the schedule restarts after the detection
    np.testing.assert_allclose(eps[41], 1.0 - 0.95 * 10 / 20, rtol=1e-6)
    # CA: the relational network switches to Fig. 1(c) after the detection, VDN's does not.
    w = m["relation_weights"][:, 0]
    np.testing.assert_array_equal(w[30], np.eye(4))
    np.testing.assert_array_equal(w[31], RelationalNetwork.support(4, ["agent_3"]).weights)
    assert m["malfunctioning"][29, 0].tolist() == [False] * 4
    assert m["malfunctioning"][30, 0].tolist() == [False, False, False, True]


@pytest.mark.slow
def test_keep_total_weight_rescales_the_support_network_after_the_detection():
    cfg = tiny_config("relations.keep_total_weight=true")
    tr = make_trainer(cfg, "ca-vdn")
    _, m = run_chunk(tr, tr.init_batch([0]), 0, 35)
    w = np.asarray(m["relation_weights"])[:, 0]
    np.testing.assert_array_equal(w[30], np.eye(4))  # untouched before the detection
    fig_1c = np.asarray(RelationalNetwork.support(4, ["agent_3"]).weights)
    # Fig. 1(c)'s proportions, at the base network's total weight (4 = trace of the identity).
    np.testing.assert_allclose(w[31], fig_1c * 4.0 / fig_1c.sum(), rtol=1e-6)
    team = np.asarray(m["relational_team_reward"])[31, 0]
    returns = np.asarray(m["train_reward"])[31, 0]
    np.testing.assert_allclose(team, (w[31] @ returns).sum(), rtol=1e-5)


def test_plain_variant_resets_exploration_but_keeps_self_interest(learn_run):
    _, m = learn_run("vdn", (0,), 45)
    w = m["relation_weights"][:, 0]
    assert all(np.array_equal(x, np.eye(4)) for x in w)
    np.testing.assert_allclose(m["epsilon"][31, 0], 1.0)


def test_target_network_syncs_every_k_episodes(trainer):
    tr = trainer("vdn")  # learning.target_update_every = 5
    leaf = lambda tree: np.asarray(jax.tree_util.tree_leaves(tree)[0])  # noqa: E731
    start = leaf(tr.init_batch([0]).target_params)
    state = tr.init_batch([0])
    for episode in range(4):  # chunks of one episode: one compile
        state, _ = run_chunk(tr, state, episode, 1)
    np.testing.assert_array_equal(leaf(state.target_params), start)  # not yet
    assert not np.array_equal(leaf(state.params), start)  # but learning happened
    state, _ = run_chunk(tr, state, 4, 1)  # episode 4 ends: (4 + 1) % 5 == 0
    np.testing.assert_array_equal(leaf(state.target_params), leaf(state.params))
    state, _ = run_chunk(tr, state, 5, 1)
    assert not np.array_equal(leaf(state.target_params), leaf(state.params))


def test_tests_every_n_episodes_and_nan_elsewhere(learn_run):
    _, m = learn_run("vdn", (0,), 45)
    tested = ~np.isnan(m["test_reward"][:, 0, 0])
    assert np.flatnonzero(tested).tolist() == [0, 10, 20, 30, 40]


def _same(a, b, skip=("loss",)):
    for k in a:
        if k in skip:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-5)
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_same_seed_is_identical_with_or_without_chunking_or_batching(trainer, learn_run, ca_vdn_45):
    tr = trainer("ca-vdn")
    whole = ca_vdn_45
    state, parts = tr.init_batch([0, 1]), []
    for start in (0, 15, 30):  # three chunks of one length: one compile
        state, part = run_chunk(tr, state, start, 15)
        parts.append(part)
    chunked = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in whole}
    _same(whole, chunked, skip=())
    # A one-seed batch compiles to another program, whose TD loss may differ in its last bits
    # (docs/configuration.md); everything else is exact at these sizes.
    _, alone = learn_run("ca-vdn", (1,), 45)  # the one-seed batch of the tests above
    _same({k: v[:, 1] for k, v in whole.items()}, {k: v[:, 0] for k, v in alone.items()})
    # Different seeds really differ.
    assert not np.array_equal(whole["train_reward"][:, 0], whole["train_reward"][:, 1])


@pytest.mark.slow
def test_a_seed_trains_to_the_same_bits_in_a_batch_of_two_or_eight_seeds(learn_run, ca_vdn_45):
    """How a run's seeds are sharded (``--workers``) changes no bit of a seed's run, the TD
    loss and the final parameters and optimiser state included: the trainer's sums run in a
    fixed order (coadapt.numerics). XLA's reduce rounds by the batch around it: summed by it,
    the head's bias gradient of a seed differs between batches of up to 6 and of 7 or more.
    One more compile (8 seeds). CA-QMIX and CA-IQL with the detecting trigger (at the paper's
    sizes), and clipping, the Huber loss and the rescaled support network (tiny config), were
    checked the same way by hand (docs/configuration.md): each pair of compiles would cost
    this suite another 10-20 s."""
    state_2, _ = learn_run("ca-vdn", (0, 1), 45)
    state_8, eight = learn_run("ca-vdn", tuple(range(8)), 45)
    _same(ca_vdn_45, {k: v[:, :2] for k, v in eight.items()}, skip=())
    pairs = zip(jax.tree_util.tree_leaves(state_2), jax.tree_util.tree_leaves(state_8), strict=True)
    for a, of_eight in pairs:
        a, of_eight = np.asarray(a), np.asarray(of_eight)
        np.testing.assert_array_equal(a, of_eight[:2] if of_eight.ndim else of_eight)


@pytest.mark.slow
def test_seeds_acting_one_after_another_equal_acting_as_one_batch(learn_run, trainer):
    """Seed by seed, each stopping at its own episode's end, and as one batch (vmap, until
    every episode has ended), acting gives the same rows, including where the seeds' episodes
    end at different steps; on a CPU the chunk's ``platform`` order is the seed-by-seed one."""
    from coadapt.learn.chunk import act_batch

    state, _ = learn_run("ca-vdn", (0, 1), 45)
    tr = trainer("ca-vdn")
    orders = {
        order: jax.jit(lambda st, e, order=order: act_batch(tr, st, e, order))
        for order in ("platform", "seed_by_seed", "batched")
    }
    lengths = []
    for e in range(45, 60):
        seed_by_seed = orders["seed_by_seed"](state, jnp.int32(e))
        together = orders["batched"](state, jnp.int32(e))
        pairs = zip(
            jax.tree_util.tree_leaves(seed_by_seed),
            jax.tree_util.tree_leaves(together),
            strict=True,
        )
        for a, b in pairs:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        lengths.append(np.asarray(seed_by_seed[1]).sum(-1).tolist())
    assert any(first != second for first, second in lengths), lengths
    # The seed loop is one more while loop around the rollout's: count them in each program.
    loops = {
        order: fn.lower(state, jnp.int32(45)).as_text().count("stablehlo.while")
        for order, fn in orders.items()
    }
    assert loops["seed_by_seed"] == loops["batched"] + 1, loops
    assert jax.default_backend() != "cpu" or loops["platform"] == loops["seed_by_seed"], loops
    with pytest.raises(ValueError, match="unknown acting order"):
        act_batch(tr, state, jnp.int32(0), "sideways")


@pytest.mark.slow
def test_an_episode_that_acts_itself_equals_the_chunks(learn_run, trainer):
    """``Trainer.episode(state, e)`` acts itself; the chunk passes in its acting (seed by seed
    on a CPU). Both vmapped over the same seeds (an unbatched episode's dots round in another
    order), episode 45 gives the same state and metrics."""
    tr = trainer("ca-vdn")
    state, _ = learn_run("ca-vdn", (0, 1), 45)
    alone_state, alone = jax.jit(jax.vmap(tr.episode, in_axes=(0, None)))(state, jnp.int32(45))
    chunk_state, chunk = run_chunk(tr, jax.tree_util.tree_map(jnp.copy, state), 45, 1)
    for key, value in alone.items():
        np.testing.assert_array_equal(np.asarray(value), np.asarray(chunk[key])[0], key)
    leaves = zip(
        jax.tree_util.tree_leaves(alone_state), jax.tree_util.tree_leaves(chunk_state), strict=True
    )
    for a, b in leaves:
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_vdn_learns_the_paper_world_to_near_the_optimum():
    """No malfunction: greedy team return climbs from the untrained level (about -100 per
    agent) to within 4 of the exact optimum (+24 for the team)."""
    cfg = load_config(
        preset="paper",
        overrides=[
            "episodes=250",
            "malfunctions=[]",
            "trigger.mode='off'",
            "exploration.decay_episodes=150",
            "learning.target_update_every=50",
            "evaluation.test_every=10",
            # Adam eps 1 learns within 250 episodes; the default 3 first scores the optimum
            # after 500-950 (docs/stability.md), too long for a unit test.
            "learning.adam_eps=1.0",
        ],
    )
    tr = make_trainer(cfg, "vdn")
    _, m = run_chunk(tr, tr.init_batch([0, 1]), 0, 250)
    team = np.asarray(m["test_reward"]).sum(-1)[::10]  # (tests, seeds)
    assert np.all(team[0] < -100)
    assert np.all(team[10:].max(axis=0) >= 24 - 4)


def test_one_compiled_program_serves_every_chunk_length_schedule_and_both_algorithms():
    from coadapt.learn.chunk import chunk_program

    vdn = make_trainer(tiny_config(), "vdn")
    moved = "malfunctions=[{agent='agent_1', type='one-way:up', episode=10}]"
    others = [make_trainer(tiny_config(), "ca-vdn"), make_trainer(tiny_config(moved), "vdn")]
    program = chunk_program(vdn.spec, vdn.chunk_length)
    assert all(chunk_program(t.spec, t.chunk_length) is program for t in others)
    state, a = run_chunk(vdn, vdn.init_batch([0, 1]), 0, 7)
    # The program is shared by the whole session; count only what this test adds to it.
    compiled = program._cache_size()
    state, b = run_chunk(vdn, state, 7, 30)  # longer than the compiled 25 episodes: two calls
    assert a["train_reward"].shape[:2] == (7, 2) and b["train_reward"].shape[:2] == (30, 2)
    for other in others:
        run_chunk(other, other.init_batch([0, 1]), 0, 3)
    assert program._cache_size() == compiled


# -- what a firing does to the learner (adapt/trigger.py, "Acting on a firing") -------------


def _after_a_detection(trainer, buffer_recent: float, **trigger_fields):
    """One seed's state after green (agent_3) was detected and supported long ago: epsilon at
    its floor, the trigger armed, its ring full of returns of 6 but for red (agent_1), whose
    recent window holds ``buffer_recent``."""
    import dataclasses

    state = trainer.init(0)
    support = RelationalNetwork.support(4, ["agent_3"]).weights
    t = trainer.trigger
    buffer = np.full((t.buffer_length, 4), 6.0, np.float32)
    buffer[t.reference_window :, 1] = buffer_recent
    trigger = dataclasses.replace(
        state.trigger,
        buffer=jnp.asarray(buffer),
        count=jnp.int32(t.buffer_length),
        ptr=jnp.int32(0),
        **trigger_fields,
    )
    return dataclasses.replace(
        state,
        supported=jnp.asarray([False, False, False, True]),
        weights=jnp.asarray(support),
        eps_anchor=jnp.int32(0),
        episodes_at_floor=jnp.int32(10_000),
        trigger=trigger,
    )


EPISODE = 20_000  # long after the detection: epsilon at its floor, the trigger armed
SMALL_TRIGGER = [
    "trigger.mode='detect'",
    # A recent window of 20: this episode's own return (of an untrained policy) moves its mean
    # by at most about 5, so the crafted ring decides.
    "trigger.window=20",
    "trigger.reference_window=4",
    "trigger.threshold=10.0",
    "trigger.z=0.0",
]


@pytest.mark.slow
def test_a_firing_on_supporters_only_changes_neither_exploration_nor_the_weights():
    """per-agent: red, a supporter of green, drops; the trigger fires, names it, and acts on
    nobody (a false alarm under this rule): epsilon and the network stay as they were."""
    tr = make_trainer(tiny_config(*SMALL_TRIGGER, "trigger.rearm='per-agent'"), "ca-vdn")
    state = _after_a_detection(tr, -60.0)
    after, m = jax.jit(tr.episode)(state, jnp.int32(EPISODE))
    assert bool(m["trigger_fired"]) and bool(m["trigger_named"][1])
    assert not bool(m["trigger_named"][3])  # green, already supported, is never named again
    assert not np.asarray(m["trigger_acted"]).any()
    assert int(after.eps_anchor) == 0 and int(after.episodes_at_floor) > 0
    np.testing.assert_array_equal(after.weights, state.weights)
    np.testing.assert_array_equal(after.supported, state.supported)
    # The clock rule acts on the same firing: exploration restarts, red gains support.
    clock = make_trainer(tiny_config(*SMALL_TRIGGER, "trigger.rearm='clock'"), "ca-vdn")
    after, m = jax.jit(clock.episode)(_after_a_detection(clock, -60.0), jnp.int32(EPISODE))
    assert bool(np.asarray(m["trigger_acted"])[1]) and int(after.eps_anchor) == EPISODE + 1
    assert bool(np.asarray(after.supported)[1])


@pytest.mark.slow
def test_a_confirmed_later_malfunction_is_supported_and_resets_exploration():
    """converged: red's drop fired 1,000 episodes ago (pending) and persists: the trigger
    acts on red. The network supports red and green, and epsilon restarts."""
    tr = make_trainer(
        tiny_config(*SMALL_TRIGGER, "trigger.rearm='converged'", "trigger.confirm_episodes=1000"),
        "ca-vdn",
    )
    pending = {
        "pending": jnp.asarray([False, True, False, False]),
        "pending_ref": jnp.full(4, 6.0, jnp.float32),
        "pending_at": jnp.int32(EPISODE - 1000),
    }
    episode = jax.jit(tr.episode)
    after, m = episode(_after_a_detection(tr, -60.0, **pending), jnp.int32(EPISODE))
    assert bool(m["trigger_fired"])
    np.testing.assert_array_equal(m["trigger_acted"], [False, True, False, False])
    np.testing.assert_array_equal(after.supported, [False, True, False, True])
    np.testing.assert_array_equal(
        after.weights, RelationalNetwork.support(4, ["agent_1", "agent_3"]).weights
    )
    assert int(after.eps_anchor) == EPISODE + 1 and bool(after.trigger.adapting)
    # Had red recovered (recent returns back at 6), the pending drop lapses: nothing acts.
    after, m = episode(_after_a_detection(tr, 6.0, **pending), jnp.int32(EPISODE))
    assert not np.asarray(m["trigger_acted"]).any() and int(after.eps_anchor) == 0
    assert not np.asarray(after.trigger.pending).any()
