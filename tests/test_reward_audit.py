"""experiments.reward_audit's bookkeeping, checked against sums computed independently from the
per-step trace of the same episode (the env's own step reward, contact and failure flags)."""

import jax
import jax.numpy as jnp
import numpy as np

from experiments.reward_audit import audit_env, make_rollout


def test_audit_sums_match_the_episode_trace():
    env = audit_env(seconds=2.0)
    steps = 100
    pump = lambda obs, half, g: jnp.full(3, g[1]) + g[0] * jnp.sin(half + g[2])  # noqa: E731
    run = jax.jit(jax.vmap(make_rollout(env, steps, pump, record=True), in_axes=(None, 0)))
    grid = jnp.array([[0.8, 0.0, 0.0], [0.0, 0.0, 0.0]])  # a pumping gait and the nominal hold
    res = jax.device_get(run(jax.random.PRNGKey(0), grid))
    dt = env.config.control_dt
    for i in range(len(grid)):
        tr = {k: np.asarray(v[i]) for k, v in res["trace"].items()}
        failed = np.flatnonzero(tr["failure"] > 0)
        n_alive = int(failed[0]) if failed.size else steps
        paid = n_alive + int(failed.size > 0)  # the failing step pays the termination penalty
        assert abs(res["survival_time_s"][i] - n_alive * dt) < 1e-6
        np.testing.assert_allclose(res["total"][i], tr["reward"][:paid].sum(), rtol=1e-5, atol=1e-5)
        c = np.concatenate([[1.0], tr["contact"][:n_alive]])  # episodes start "in contact", as omega.evaluation
        tds = np.flatnonzero((c[1:] > 0) & (c[:-1] <= 0)) + 1  # touchdown steps (1-based times)
        assert res["hops"][i] == max(len(tds) - 1, 0)
        if len(tds) > 1:
            np.testing.assert_allclose(res["hop_period_s"][i], np.mean(np.diff(tds)) * dt, rtol=1e-5)
    assert res["hops"][0] >= 2 and res["hops"][1] == 0  # the pump hops; the hold lands once and stands
