"""Loss functions: exact zero gradients of disabled heads, the actor_grad_to_encoder switch,
masking of invalid samples, PPO terms against NumPy, and the estimator on a synthetic task."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from omega.agents import distributions
from omega.agents.config import EstimatorConfig, NetworkConfig, PPOConfig
from omega.agents.losses import estimator_loss, ppo_loss, total_loss
from omega.agents.networks import actor_input, init_params, make_networks
from omega.agents.train import adapt_learning_rate
from omega.agents.types import Batch, Transition
from omega.agents.variants import VARIANTS

OBS, PRIV, H, A, LATENT = 6, 4, 5, 3, 4
NET = NetworkConfig(encoder_hidden=(32,), latent_dim=LATENT, decoder_hidden=(32,),
                    actor_hidden=(32,), critic_hidden=(32,), init_log_std=-0.5)
PPO = PPOConfig()
NETS = make_networks(NET, OBS, PRIV, H, A)


def random_batch(key, n=64, valid=None):
    ks = jax.random.split(key, 12)
    nrm = lambda k, *s: jax.random.normal(k, s)
    tr = Transition(
        history=nrm(ks[0], n, H, OBS), state=nrm(ks[1], n, OBS),
        privileged_state=nrm(ks[2], n, OBS + PRIV), next_state=nrm(ks[3], n, OBS),
        estimator_target=jnp.concatenate(
            [nrm(ks[4], n, 3), (jax.random.uniform(ks[5], (n, 1)) < 0.5).astype(jnp.float32)], -1),
        action=nrm(ks[6], n, A), log_prob=-3.0 + 0.3 * nrm(ks[7], n), mean=0.3 * nrm(ks[8], n, A),
        log_std=jnp.full((n, A), -0.4), value=nrm(ks[9], n), next_value=nrm(ks[10], n),
        reward=nrm(ks[11], n), done=jnp.zeros(n), truncation=jnp.zeros(n),
        valid=jnp.ones(n) if valid is None else valid,
        raw_state=jnp.zeros((n, OBS)), raw_privileged_state=jnp.zeros((n, OBS + PRIV)))
    adv = nrm(jax.random.fold_in(key, 1), n)
    ret = nrm(jax.random.fold_in(key, 2), n)
    return Batch(transition=tr, advantage=adv, ret=ret)


@pytest.fixture(scope="module")
def setup():
    params = init_params(NETS, jax.random.PRNGKey(0))
    batch = random_batch(jax.random.PRNGKey(1))
    grad_fns = {}
    for flag in (False, True):
        est = EstimatorConfig(actor_grad_to_encoder=flag)
        grad_fns[flag] = jax.jit(jax.grad(
            lambda p, b, v, k, est=est: total_loss(p, NETS, b, v, PPO, est, k)[0]))
    return params, batch, grad_fns


def _all_zero(tree):
    return all(bool(np.all(np.asarray(x) == 0)) for x in jax.tree_util.tree_leaves(tree))


def _all_nonzero(tree):
    return all(bool(np.any(np.asarray(x) != 0)) for x in jax.tree_util.tree_leaves(tree))


@pytest.mark.parametrize("flag", [False, True])
@pytest.mark.parametrize("name", list(VARIANTS))
def test_disabled_head_gradient_is_exactly_zero(setup, name, flag):
    params, batch, grad_fns = setup
    use_latent, use_estimate = VARIANTS[name]
    g = grad_fns[flag](params, batch, jnp.asarray(VARIANTS[name]), jax.random.PRNGKey(2))
    enc = g["encoder"]["params"]
    actor_w = np.asarray(g["actor"]["params"]["trunk"]["dense_0"]["kernel"])
    latent_heads = {"mean": enc["latent_mean"], "logvar": enc["latent_logvar"],
                    "decoder": g["decoder"]}
    estimate_heads = {"velocity": enc["velocity"], "contact": enc["contact"]}
    for heads, rows, on in ((latent_heads, slice(0, LATENT), use_latent),
                            (estimate_heads, slice(LATENT, LATENT + 3), use_estimate)):
        if on:
            assert _all_nonzero(heads)
            assert np.any(actor_w[rows] != 0)
        else:
            assert _all_zero(heads), f"{name}: disabled head got gradient"
            assert np.all(actor_w[rows] == 0), f"{name}: disabled actor input got gradient"
    assert _all_nonzero(enc["trunk"]) and _all_nonzero(g["actor"]) and _all_nonzero(g["critic"])


@pytest.mark.parametrize("flag", [False, True])
def test_actor_grad_to_encoder_switch(setup, flag):
    params, batch, _ = setup
    v = jnp.asarray(VARIANTS["proposed"])
    g = jax.grad(lambda p: ppo_loss(NETS, p, batch, v, PPO, flag)[0])(params)
    assert _all_zero(g["decoder"])
    if flag:
        assert _all_nonzero(g["encoder"]["params"]["latent_mean"])
        assert _all_nonzero(g["encoder"]["params"]["velocity"])
    else:
        assert _all_zero(g["encoder"])
    assert _all_zero(g["encoder"]["params"]["contact"])  # contact never feeds the actor
    assert _all_zero(g["encoder"]["params"]["latent_logvar"])


def test_invalid_samples_are_excluded(setup):
    """A sample with weight 0 (a non-finite transition, sanitised) changes neither the loss
    nor the gradient: equal to the loss on the batch without that sample."""
    params, batch, grad_fns = setup
    n = batch.advantage.shape[0]
    bad = 5
    valid = jnp.ones(n).at[bad].set(0.0)
    garbage = jax.tree_util.tree_map(lambda x: x.at[bad].set(1e3), batch)
    garbage = garbage.replace(transition=garbage.transition.replace(valid=valid))
    keep = np.delete(np.arange(n), bad)
    reduced = jax.tree_util.tree_map(lambda x: x[keep], batch)
    v, key = jnp.asarray(VARIANTS["proposed"]), jax.random.PRNGKey(3)
    # The reparameterisation noise is drawn per sample: give both batches the same noise by
    # checking the deterministic parts separately and the total gradient for the PPO part.
    l1, a1 = ppo_loss(NETS, params, garbage, v, PPO, False)
    l2, a2 = ppo_loss(NETS, params, reduced, v, PPO, False)
    np.testing.assert_allclose(l1, l2, rtol=1e-5)
    for k in ("policy", "value", "entropy", "kl"):
        np.testing.assert_allclose(a1[k], a2[k], rtol=1e-5, atol=1e-7)
    est = EstimatorConfig(beta=0.0, reconstruction_coef=0.0)  # deterministic terms only
    tr_g, tr_r = garbage.transition, reduced.transition
    e1 = estimator_loss(NETS, params, tr_g.history, tr_g.next_state, tr_g.estimator_target,
                        tr_g.valid, v, est, key)[1]
    e2 = estimator_loss(NETS, params, tr_r.history, tr_r.next_state, tr_r.estimator_target,
                        tr_r.valid, v, est, key)[1]
    for k in ("velocity", "contact", "kl_latent"):
        np.testing.assert_allclose(e1[k], e2[k], rtol=1e-5)
    g1 = jax.grad(lambda p: ppo_loss(NETS, p, garbage, v, PPO, False)[0])(params)
    g2 = jax.grad(lambda p: ppo_loss(NETS, p, reduced, v, PPO, False)[0])(params)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), g1, g2)


def test_ppo_terms_match_numpy(setup):
    params, batch, _ = setup
    v = jnp.asarray(VARIANTS["proposed"])
    cfg = dataclasses.replace(PPO, clip_eps=0.1, value_clip_eps=0.05, entropy_coef=0.02,
                              value_coef=0.7)
    tr = batch.transition
    enc = NETS.encoder.apply(params["encoder"], tr.history)
    x = actor_input(enc.latent_mean, enc.velocity, tr.state, v, True)
    mean, log_std = map(np.asarray, NETS.actor.apply(params["actor"], x))
    value = np.asarray(NETS.critic.apply(params["critic"], tr.privileged_state))
    act, old_lp, adv, ret = map(np.asarray, (tr.action, tr.log_prob, batch.advantage, batch.ret))
    std = np.exp(log_std)
    logp = np.sum(-0.5 * ((act - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    ratio = np.exp(logp - old_lp)
    pol = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 0.9, 1.1) * adv))
    old_v = np.asarray(tr.value)
    v_cl = old_v + np.clip(value - old_v, -0.05, 0.05)
    val = np.mean(np.maximum((value - ret) ** 2, (v_cl - ret) ** 2))
    ent = np.mean(np.sum(log_std + 0.5 * np.log(2 * np.pi * np.e), -1))
    m0, s0 = np.asarray(tr.mean), np.exp(np.asarray(tr.log_std))
    kl = np.mean(np.sum(np.log(std / s0) + (s0**2 + (m0 - mean) ** 2) / (2 * std**2) - 0.5, -1))
    loss, aux = ppo_loss(NETS, params, batch, v, cfg, False)
    np.testing.assert_allclose(aux["policy"], pol, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(aux["value"], val, rtol=1e-4)
    np.testing.assert_allclose(aux["entropy"], ent, rtol=1e-5)
    np.testing.assert_allclose(aux["kl"], kl, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(loss, pol + 0.7 * val - 0.02 * ent, rtol=1e-4, atol=1e-6)
    # distributions.kl of identical Gaussians is 0, sampling has the right moments
    assert float(jnp.abs(distributions.kl(mean, log_std, mean, log_std)).max()) < 1e-6
    s = distributions.sample(jax.random.PRNGKey(0), jnp.full((20000, 1), 2.0), jnp.full((20000, 1), np.log(0.5)))
    assert abs(float(s.mean()) - 2.0) < 0.02 and abs(float(s.std()) - 0.5) < 0.02


def test_adaptive_learning_rate_rule():
    lr = jnp.float32(1e-3)
    np.testing.assert_allclose(adapt_learning_rate(lr, 0.05, 0.01, 1.5, 1e-5, 1e-2), 1e-3 / 1.5, rtol=1e-6)
    np.testing.assert_allclose(adapt_learning_rate(lr, 0.001, 0.01, 1.5, 1e-5, 1e-2), 1.5e-3, rtol=1e-6)
    np.testing.assert_allclose(adapt_learning_rate(lr, 0.01, 0.01, 1.5, 1e-5, 1e-2), 1e-3, rtol=1e-6)
    np.testing.assert_allclose(adapt_learning_rate(jnp.float32(1e-2), 0.0, 0.01, 1.5, 1e-5, 1e-2), 1e-2, rtol=1e-6)
    np.testing.assert_allclose(adapt_learning_rate(jnp.float32(1e-5), 1.0, 0.01, 1.5, 1e-5, 1e-2), 1e-5, rtol=1e-6)


def synthetic_estimation_data(key, n, dt=0.1):
    """Histories of noisy positions of bodies moving at constant velocity v ~ N(0, I).
    o_k = [p_k (3), noise (3)]; target = [v, 1{v_z < 0}]; next obs o_{t+1} = [p_t + v dt, .]."""
    k_p, k_v, k_n, k_n2 = jax.random.split(key, 4)
    p0 = jax.random.normal(k_p, (n, 1, 3))
    v = jax.random.normal(k_v, (n, 1, 3))
    steps = jnp.arange(H + 1, dtype=jnp.float32)[None, :, None]
    pos = p0 + v * dt * steps
    noise = jax.random.normal(k_n, (n, H + 1, 3))
    obs = jnp.concatenate([pos, noise], -1)
    history, nxt = obs[:, :H], obs[:, H]
    nxt = nxt.at[:, 3:].set(0.0)  # the noise part of o_{t+1} is unpredictable: zero it
    target = jnp.concatenate([v[:, 0], (v[:, 0, 2:3] < 0).astype(jnp.float32)], -1)
    return history, nxt, target


def test_estimator_fits_synthetic_velocity():
    est = EstimatorConfig()
    net = NetworkConfig(encoder_hidden=(64, 64), latent_dim=LATENT, decoder_hidden=(64,),
                        actor_hidden=(8,), critic_hidden=(8,))
    nets = make_networks(net, OBS, PRIV, H, A)
    params = init_params(nets, jax.random.PRNGKey(0))
    params = {k: params[k] for k in ("encoder", "decoder")}
    v = jnp.asarray(VARIANTS["proposed"])
    hist, nxt, tgt = synthetic_estimation_data(jax.random.PRNGKey(1), 4096)
    hist_t, nxt_t, tgt_t = synthetic_estimation_data(jax.random.PRNGKey(2), 2048)
    w = jnp.ones(hist.shape[0])
    tx = optax.adam(3e-3)

    def loss(p, idx, key):
        return estimator_loss(nets, p, hist[idx], nxt[idx], tgt[idx], w[idx], v, est, key)

    @jax.jit
    def fit(params):
        def step(carry, key):
            p, o = carry
            k_idx, k_z = jax.random.split(key)
            idx = jax.random.randint(k_idx, (256,), 0, hist.shape[0])
            g = jax.grad(lambda p: loss(p, idx, k_z)[0])(p)
            u, o = tx.update(g, o, p)
            return (optax.apply_updates(p, u), o), None
        (p, _), _ = jax.lax.scan(step, (params, tx.init(params)),
                                 jax.random.split(jax.random.PRNGKey(3), 1500))
        return p

    evaluate = jax.jit(lambda p: estimator_loss(nets, p, hist_t, nxt_t, tgt_t, jnp.ones(2048), v,
                                                est, jax.random.PRNGKey(4))[1])
    before = evaluate(params)
    after = evaluate(fit(params))
    baseline = float(jnp.mean(jnp.var(tgt_t[:, :3], axis=0)))  # MSE of predicting the mean
    assert float(after["velocity"]) < 0.05 * baseline, (before, after)
    assert float(after["contact"]) < 0.35  # chance level is log 2 = 0.69
    assert float(after["reconstruction"]) < 0.5 * float(before["reconstruction"])
