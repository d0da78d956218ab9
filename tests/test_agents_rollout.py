"""The rollout's two forms of the critic pass (TrainConfig.value_pass): V(s_t) and V(s_{t+1})
evaluated inside the env loop at every step, or once over all (T, N) rows after it, give the same
transitions. The per-step form is the independent computation here; the toy env's episodes end
inside the rollout, so V(s_{t+1}) of pre-reset final observations is covered too."""

import dataclasses

import jax
import numpy as np

from omega.agents.networks import init_params, make_networks
from omega.agents.normalization import init_obs_stats
from omega.agents.rollout import EpisodeTracker, make_rollout
from omega.agents.testing import small_config
from omega.agents.toy_env import ToyHopEnv
from omega.agents.variants import VARIANTS, variant_array


def test_value_pass_after_rollout_matches_per_step():
    env = ToyHopEnv()
    cfg = small_config()
    nets = make_networks(cfg.network, env.observation_size, env.privileged_size, env.history_len, env.action_size)
    params = init_params(nets, jax.random.PRNGKey(0))
    stats = init_obs_stats(env.observation_size, env.privileged_size)
    env_state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), cfg.num_envs))
    tracker = EpisodeTracker.zeros(cfg.num_envs)
    out = {}
    for mode in ("per_step", "after_rollout"):
        rollout = jax.jit(make_rollout(env, nets, dataclasses.replace(cfg, value_pass=mode)))
        out[mode] = jax.device_get(rollout(params, stats, variant_array(VARIANTS["proposed"]), env_state, tracker,
                                           jax.random.PRNGKey(2)))
    a, b = out["per_step"][2], out["after_rollout"][2]
    assert np.asarray(a.done).sum() > 0  # some episodes end inside the rollout
    assert np.std(np.asarray(a.value)) > 0  # the critic is not constant (a real comparison)
    for name in ("value", "next_value"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-5, atol=1e-6)
    for name in ("reward", "done", "action", "privileged_state", "next_state"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))


def test_value_pass_is_validated():
    import pytest

    with pytest.raises(ValueError, match="value_pass"):
        dataclasses.replace(small_config(), value_pass="sometimes").validate()
