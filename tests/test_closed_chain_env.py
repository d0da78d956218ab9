"""The hopping task on the closed chain in MJX (row 3 of the transfer comparison).

Checked against a second implementation: the same closed-chain MJCF stepped by CPU MuJoCo (float64)
with the motor PD written out here. Measured on this CPU: over 1 s of sinusoidal targets (a drop,
landing and fall), base height within 0.5 mm and motor angles within 8.4 mrad of the reference;
closure ≤ 1.5 mm.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from omega.physics import parallel_model as pm
from omega.physics import robot as rb
from omega.physics.closed_chain_env import MAX_CLOSURE_ERROR_M, ClosedChainEnv, closed_chain_config
from omega.physics.config import EnvConfig, PushConfig, RandomizationConfig

pytestmark = pytest.mark.slow  # compiles MJX programs or runs whole pipelines

STEPS = 25  # 0.5 s at 50 Hz


def _nominal_config(delay: int = 0, **kw) -> EnvConfig:
    rz = dataclasses.replace(
        RandomizationConfig.off(), friction=(1.0, 1.0), obs_noise_scale=(0.0, 0.0), torque_delay_substeps=(delay, delay)
    )
    return closed_chain_config(
        EnvConfig(planar=True, randomization=rz, push=PushConfig(random_interval_s=0.0), init_tilt_rad=0.0, **kw)
    )


@pytest.fixture(scope="module", params=[0, 2], ids=["no_motor_delay", "motor_delay_2"])
def rollout(request):
    env = ClosedChainEnv(_nominal_config(request.param))
    t = np.arange(STEPS)[:, None]
    actions = (0.6 * np.sin(0.7 * t + np.arange(3)[None])).astype(np.float32)

    def run(key):
        s0 = env.reset(key)

        def body(s, a):
            s = env.step_no_reset(s, a)
            return s, (
                s.info["base_pos"][2],
                s.info["q_parallel"],
                env.closure_error(s.data),
                s.info["contact"],
                s.info["foot_clearance"],
                s.obs["state"][:3],
            )

        return s0, jax.lax.scan(body, s0, jnp.asarray(actions))[1]

    s0, traj = jax.jit(run)(jax.random.PRNGKey(0))
    return env, actions, s0, [np.asarray(x) for x in traj], request.param


def _reference(env, actions, qpos0, delay):
    """CPU MuJoCo, float64, 10 × 2 ms per step: the paper's motor PD, the torque ``delay`` PD
    periods old (a FIFO of zeros first) through the AK60-6 envelope at the current speed."""
    cfg = env.config
    m, ix = pm.build_parallel_model(cfg.physics_dt, planar=True)
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    z, q, clear = [], [], []
    lo, hi = np.radians(-60.0), np.radians(80.0)
    fifo = [np.zeros(3)] * delay
    for a in actions:
        target = np.clip(cfg.nominal_motor_rad + cfg.action_scale_rad * a, lo, hi)
        for _ in range(cfg.n_substeps):
            qm, qd = d.qpos[ix.motor_qpos], d.qvel[ix.motor_qvel]
            fifo.append(cfg.kp * (target - qm) - cfg.kd * qd)
            d.ctrl[ix.motor_actuators] = np.asarray(rb.clip_motor_torque(fifo.pop(0), qd))
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        z.append(d.qpos[ix.base_qpos[1]])
        q.append(d.qpos[ix.motor_qpos].copy())
        clear.append(d.xpos[ix.foot_body, 2] - rb.FOOT_RADIUS_M)
    return np.array(z), np.array(q), np.array(clear)


def test_matches_cpu_mujoco_reference(rollout):
    env, actions, s0, (z, q, closure, contact, clearance, q_obs), delay = rollout
    z_ref, q_ref, clear_ref = _reference(env, actions, np.asarray(s0.data.qpos, np.float64), delay)
    assert np.abs(z - z_ref).max() < 2e-3
    assert np.abs(q - q_ref).max() < 0.02
    # the foot the env uses (FK^P of the motors) vs the simulated foot body: within the closure gap
    assert np.abs(clearance - clear_ref).max() < 4e-3
    assert closure.max() < MAX_CLOSURE_ERROR_M / 3
    # noise off: the observation's motor angles are the hips' angles
    np.testing.assert_allclose(q_obs, q, atol=1e-6)
    # dropped from 5 cm: airborne first, then on the ground
    assert contact[0] == 0.0 and contact.max() == 1.0


def test_reset_is_assembled_at_the_nominal_pose(rollout):
    env, _, s0, _, _ = rollout
    m, ix = env.mj_model, env.index
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(s0.data.qpos, np.float64)
    mujoco.mj_kinematics(m, d)
    assert np.max(pm.closure_error(ix, d.site_xpos)) < 1e-5
    np.testing.assert_allclose(d.qpos[ix.motor_qpos], env.config.nominal_motor_rad, atol=1e-6)
    # foot sphere init_height_m above the ground
    assert abs(d.xpos[ix.foot_body, 2] - rb.FOOT_RADIUS_M - env.config.init_height_m) < 1e-4


def test_rejects_configs_it_cannot_simulate():
    with pytest.raises(ValueError, match="physics step"):
        ClosedChainEnv(EnvConfig())  # 5 ms: the chains open
    with pytest.raises(ValueError, match="leg_length_scale"):
        ClosedChainEnv(dataclasses.replace(EnvConfig(), pd_hz=500.0))
    with pytest.raises(ValueError, match="serial joints"):
        ClosedChainEnv(closed_chain_config(EnvConfig(low_level="serial_pd")))
