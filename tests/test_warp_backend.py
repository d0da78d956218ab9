"""MJX's Warp backend (``EnvConfig.physics_impl="warp"``) against its JAX backend, on the CPU.

The same states (randomized per-env models: masses, CoM, inertia, armature, damping, friction,
contact softness) take the same control step on both backends; in flight the two agree to
float32 rounding, in contact to the solvers' tolerance for the typical env. Also: the auto-reset
keeps Warp's shared contact buffer unbatched, and stacking runs leaves it alone.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega.physics.config import (
    WARP_CONTACTS_PER_ENV,
    WARP_DEFAULT_WORLDS,
    EnvConfig,
    for_worlds,
    validate,
    warp_naconmax,
)
from omega.physics.env import HopperEnv, contact_overflow
from omega.studies.common import run_slice, stack_trees

N = 16


@pytest.fixture(scope="module")
def envs():
    """The two backends' jitted functions, compiled once for the module."""
    cfg = EnvConfig()  # the default randomization: every env its own model
    env_j = HopperEnv(cfg)
    env_w = HopperEnv(dataclasses.replace(cfg, physics_impl="warp", warp_naconmax=WARP_CONTACTS_PER_ENV * N))

    def on_warp(state):  # the JAX state with its physics state moved into Warp data
        return state.replace(data=jax.vmap(env_w.adopt_data)(state.data))

    return dict(
        reset=jax.jit(jax.vmap(env_j.reset)),
        step_j=jax.jit(jax.vmap(env_j.step_no_reset)),
        step_w=jax.jit(lambda s, a: jax.vmap(env_w.step_no_reset)(on_warp(s), a)),
        auto_w=jax.jit(lambda s, a: jax.vmap(env_w.step)(on_warp(s), a)),
    )


def test_config_checks():
    with pytest.raises(ValueError, match="physics_impl"):
        validate(EnvConfig(physics_impl="cuda"))
    with pytest.raises(ValueError, match="warp_naconmax"):
        validate(EnvConfig(physics_impl="warp", warp_naconmax=-1))
    cfg = EnvConfig(physics_impl="warp")
    assert warp_naconmax(cfg) == WARP_CONTACTS_PER_ENV * WARP_DEFAULT_WORLDS
    assert for_worlds(cfg, 1000) == cfg
    assert for_worlds(cfg, 2 * WARP_DEFAULT_WORLDS).warp_naconmax == 2 * WARP_CONTACTS_PER_ENV * WARP_DEFAULT_WORLDS
    assert for_worlds(EnvConfig(), 10**6) == EnvConfig()  # JAX: nothing to size


def test_flight_step_matches_jax(envs):
    state = envs["reset"](jax.random.split(jax.random.PRNGKey(0), N))
    a = jax.random.uniform(jax.random.PRNGKey(1), (N, 3), minval=-1.0, maxval=1.0)
    sj = envs["step_j"](state, a)
    sw = envs["step_w"](state, a)
    # the first 20 ms after reset: the foot 5 cm up, no contact; PD torques through the torque map
    np.testing.assert_allclose(np.asarray(sw.data.qpos), np.asarray(sj.data.qpos), atol=1e-5)
    np.testing.assert_allclose(np.asarray(sw.data.qvel), np.asarray(sj.data.qvel), atol=1e-3, rtol=1e-4)
    assert not bool(jnp.any(jax.vmap(contact_overflow)(sw.data)))


def test_contact_step_matches_jax_and_reset_keeps_buffer(envs):
    state = envs["reset"](jax.random.split(jax.random.PRNGKey(2), N))
    acts = jax.random.uniform(jax.random.PRNGKey(3), (25, N, 3), minval=-1.0, maxval=1.0)
    for a in acts[:-1]:  # 0.5 s of hopping: landings included
        state = envs["step_j"](state, a)
    sj = envs["step_j"](state, acts[-1])
    sw = envs["step_w"](state, acts[-1])
    dv = np.max(np.abs(np.asarray(sw.data.qvel) - np.asarray(sj.data.qvel)), axis=-1)
    assert np.median(dv) < 1e-4, dv  # measured ~2e-6; single envs differ where the 4-iteration solvers do
    # the auto-reset (Data.where) on Warp: the contact buffer stays one, shared by all envs
    stepped = envs["auto_w"](state, acts[-1])
    assert stepped.data._impl.contact__dist.shape == (WARP_CONTACTS_PER_ENV * N,)
    assert np.all(np.isfinite(np.asarray(stepped.data.qpos)))
    # two runs stacked and sliced: per-env fields gain and lose the run axis, the buffer neither
    both = stack_trees([stepped, stepped])
    assert both.data.qpos.shape == (2,) + stepped.data.qpos.shape
    assert both.data._impl.contact__dist.shape == stepped.data._impl.contact__dist.shape
    assert run_slice(both, 1).data.qpos.shape == stepped.data.qpos.shape
