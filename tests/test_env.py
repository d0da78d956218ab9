"""The MJX hopping environment: physics sanity, the control path, rewards, phase, randomization,
terrain, pushes, 2D mode and configuration errors. One env per module; jitted functions compiled
once and reused (module-scoped fixtures)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from omega.kin import fk, jacobian, serial_fk, serial_jacobian
from omega.physics import robot as rb
from omega.physics.config import EnvConfig, PushConfig, RandomizationConfig, override, validate
from omega.physics.env import OBS_SIZE, PRIVILEGED_SIZE, HopperEnv
from omega.physics.template_model import build_template_model
from omega.physics.terrain import TerrainConfig, build_heightfield

pytestmark = pytest.mark.slow  # compiles MJX programs or runs whole pipelines


@pytest.fixture(scope="module")
def env():
    cfg = EnvConfig(
        push=PushConfig(random_interval_s=0.0, scheduled_time_s=0.1, scheduled_velocity_m_s=(0.4, 0.0, 0.0))
    )
    return HopperEnv(
        override(cfg, [f"rewards.weights.tracking_mean_lin_vel={MEAN_TRACKING_WEIGHT}", "critic_vel_mean=True"])
    )


MEAN_TRACKING_WEIGHT = 1.5  # on in this module's env (0 by default) to check its reward term
# and critic_vel_mean on (off by default): the privileged state ends with info["vel_mean"]


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step_no_reset), jax.jit(env.step)


def leg_torques(env, qs, qds, target, params):
    """The env's control path of one PD period without motor delay: the PD's command, then the
    motor envelope and the map to the template. Returns ``(tau_s, tau_p, parallel_state)``."""
    cmd, pst = env.pd_command(qs, qds, target, params)
    tau_s, tau_p = env.motor_output(cmd, pst, params)
    return tau_s, tau_p, pst


def lifted(env, state, height=5.0):
    """The same state with the base moved high into the air (free fall: no ground loads)."""
    qpos = state.data.qpos.at[env.index.base_qpos[2]].add(height)
    return state.replace(data=state.data.replace(qpos=qpos))


def test_total_mass(env):
    assert abs(float(np.sum(env.mj_model.body_mass)) - 2.73) < 1e-6


def test_drop_settles_without_nan(env, fns):
    """A 5 cm drop with zero action: it lands, the bounce dies out without NaN and with little
    penetration; then, on a point foot with no balance control, it tips over, flagged as a failure."""
    reset, step_nr, _ = fns
    s = reset(jax.random.PRNGKey(0))
    s = s.replace(step_count=jnp.int32(10))  # past the scheduled push step
    log = []
    for _ in range(100):  # 2 s
        s = step_nr(s, jnp.zeros(3))
        assert float(s.info["nonfinite"]) == 0.0
        assert np.all(np.isfinite(np.asarray(s.data.qpos)))
        log.append(
            (
                float(s.info["base_height"]),
                float(s.info["base_lin_vel_world"][2]),
                float(s.info["foot_clearance"]),
                float(s.info["failure"]),
            )
        )
    h, vz, clear, fail = map(np.array, zip(*log))
    settled = slice(15, 25)  # 0.3–0.5 s after the drop
    assert np.all(np.abs(vz[settled]) < 0.3) and np.all((h[settled] > 0.36) & (h[settled] < 0.43))
    first_fail = int(np.argmax(fail > 0)) if fail.any() else len(fail)
    assert first_fail > 20  # stands for a while
    assert np.all(clear[:first_fail] > -0.008)  # contact penetration stays small
    assert fail.any()  # and the uncontrolled monopod falls, which is detected


def test_pd_in_parallel_space_holds_foot_position(env, fns):
    _, step_nr, _ = fns
    s = lifted(env, fns[0](jax.random.PRNGKey(1))).replace(step_count=jnp.int32(10))
    raw = jnp.array([0.4, -0.2, 0.6])
    for _ in range(40):  # 0.8 s of free fall: only the PD acts on the leg
        s = step_nr(s, raw)
    target = env.motor_targets(raw)
    foot_sim = np.asarray(serial_fk(s.info["q_serial"]))
    foot_ref = np.asarray(fk(target, s.params.leg))
    np.testing.assert_allclose(foot_sim, foot_ref, atol=3e-3)


def test_foot_force_of_template_torque_equals_parallel(env, fns):
    s = fns[0](jax.random.PRNGKey(2))
    rng = np.random.default_rng(0)
    for _ in range(20):
        qs = jnp.asarray([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.32, 0.5)])
        qds = jnp.asarray(rng.normal(size=3))
        a = jnp.asarray(rng.uniform(-0.5, 1.2, size=3))
        tau_s, tau_p, pst = leg_torques(env, qs, qds, a, s.params)
        # the motor envelope holds
        assert np.all(
            np.abs(np.asarray(tau_p)) <= np.asarray(rb.motor_torque_limit(pst.qd, s.params.motor_strength)) + 1e-5
        )
        # F from τ^S through the serial Jacobian equals F from τ^P through J^P = (∂IK/∂x)⁻¹
        jp = jacobian(pst.q, s.params.leg)
        f_p = np.linalg.solve(np.asarray(jp, np.float64).T, np.asarray(tau_p, np.float64))
        f_s = np.linalg.solve(np.asarray(serial_jacobian(qs), np.float64).T, np.asarray(tau_s, np.float64))
        np.testing.assert_allclose(f_s, f_p, rtol=2e-3, atol=2e-3)


def test_phase_schedule_in_observation(env, fns):
    reset, step_nr, _ = fns
    s = reset(jax.random.PRNGKey(3))
    period = float(s.params.period)
    for k in range(1, 30):
        s = step_nr(s, jnp.zeros(3))
        t = k * 0.02
        phi = -2 * math.pi + 4 * math.pi * ((t / period) % 1.0)
        np.testing.assert_allclose(np.asarray(s.obs["state"][9:11]), [math.cos(phi), math.sin(phi)], atol=2e-4)
        assert (float(s.info["phase"]) < 0) == (((t / period) % 1.0) < 0.5)
    # the rest of the observation layout: command, period, previous target
    np.testing.assert_allclose(np.asarray(s.obs["state"][11:13]), np.asarray(s.params.command), atol=1e-6)
    assert abs(float(s.obs["state"][13]) - period) < 1e-6
    np.testing.assert_allclose(
        np.asarray(s.obs["state"][14:17]), np.asarray(env.motor_targets(jnp.zeros(3))), atol=1e-6
    )
    assert s.obs["history"].shape == (5, 17)
    np.testing.assert_allclose(np.asarray(s.obs["history"][-1]), np.asarray(s.obs["state"]))


def test_reward_term_signs(env, fns):
    reset, step_nr, _ = fns
    base = reset(jax.random.PRNGKey(4)).replace(step_count=jnp.int32(10))
    base = base.replace(params=base.params.replace(command=jnp.array([0.3, 0.0])))
    # orientation: a 20° roll is penalised more than upright
    up = step_nr(base, jnp.zeros(3))
    q = base.data.qpos.at[env.index.base_qpos[3:7]].set(jnp.array([math.cos(0.175), math.sin(0.175), 0.0, 0.0]))
    tilted = step_nr(base.replace(data=base.data.replace(qpos=q)), jnp.zeros(3))
    assert float(tilted.metrics["orientation"]) < float(up.metrics["orientation"]) <= 0.0
    # tracking: moving at the commanded velocity scores higher than standing still
    yaw = float(up.info["base_rpy"][2])
    v_world = jnp.array([0.3 * math.cos(yaw), 0.3 * math.sin(yaw), 0.0])
    moving = base.replace(data=base.data.replace(qvel=base.data.qvel.at[env.index.base_qvel[:3]].set(v_world)))
    assert float(step_nr(moving, jnp.zeros(3)).metrics["tracking_lin_vel"]) > float(up.metrics["tracking_lin_vel"]) > 0
    # phase schedule: contact rewarded in stance, absence of contact in swing (lifted = no contact)
    settled = base
    for _ in range(30):
        settled = step_nr(settled, jnp.zeros(3))
    p = float(settled.params.period)
    st = step_nr(settled.replace(step_count=jnp.int32(round(3 * p / 0.02))), jnp.zeros(3))
    assert float(st.info["phase"]) < 0 and float(st.info["contact"]) == 1.0
    assert float(st.metrics["stance_contact"]) > 0 and float(st.metrics["swing_no_contact"]) == 0
    sw = step_nr(lifted(env, settled).replace(step_count=jnp.int32(round(3.6 * p / 0.02))), jnp.zeros(3))
    assert float(sw.info["phase"]) > 0 and float(sw.info["contact"]) == 0.0
    assert float(sw.metrics["swing_no_contact"]) > 0 and float(sw.metrics["swing_clearance"]) > 0
    assert float(sw.metrics["stance_contact"]) == 0
    # torque and action rate are penalties
    jumpy = step_nr(settled, jnp.array([1.0, -1.0, 1.0]))
    assert float(jumpy.metrics["action_rate"]) < 0 and float(jumpy.metrics["torque"]) < float(st.metrics["torque"]) <= 0
    # a fall is a failure with the termination penalty, not a timeout
    q = base.data.qpos.at[env.index.base_qpos[3:7]].set(jnp.array([math.cos(0.5), math.sin(0.5), 0.0, 0.0]))
    fell = step_nr(base.replace(data=base.data.replace(qpos=q)), jnp.zeros(3))
    assert float(fell.done) == 1.0 and float(fell.info["failure"]) == 1.0 and float(fell.info["truncation"]) == 0.0
    assert float(fell.metrics["termination"]) < 0
    # a timeout is a truncation (from the upright start: the uncontrolled monopod tips over later)
    late = step_nr(base.replace(step_count=jnp.int32(env.config.episode_steps - 1)), jnp.zeros(3))
    assert float(late.done) == 1.0 and float(late.info["truncation"]) == 1.0 and float(late.info["failure"]) == 0.0


def test_randomization_changes_between_episodes(env, fns):
    reset = fns[0]
    a, b = reset(jax.random.PRNGKey(10)), reset(jax.random.PRNGKey(11))
    for f in ("body_mass", "kp", "kd", "motor_strength", "command", "period", "friction_value"):
        assert not np.allclose(np.asarray(getattr(a.params, f)), np.asarray(getattr(b.params, f))), f
    base_mass = np.asarray(a.params.body_mass)[env.index.base_body]
    lo, hi = env.config.randomization.base_mass_scale
    assert lo * rb.BASE_MASS_KG - 1e-6 <= base_mass <= hi * rb.BASE_MASS_KG + 1e-6
    # auto-reset draws a new episode: force a failure and compare parameters
    step = fns[2]
    q = a.data.qpos.at[env.index.base_qpos[3:7]].set(jnp.array([math.cos(0.5), math.sin(0.5), 0.0, 0.0]))
    after = step(a.replace(data=a.data.replace(qpos=q)), jnp.zeros(3))
    assert float(after.done) == 1.0 and int(after.step_count) == 0
    assert not np.allclose(np.asarray(after.params.kp), np.asarray(a.params.kp))
    np.testing.assert_allclose(np.asarray(after.info["final_obs"]["state"][3]), 1.0, atol=0.1)  # the fallen roll
    assert abs(float(after.obs["state"][3])) < 0.1  # the fresh episode is upright


def test_sampled_friction_is_the_contact_friction():
    """The contact's friction coefficient and solref time constant are the sampled ones, friction
    also below the MJCF's 1.0: checked with C MuJoCo's own contact (its rule for two geoms of equal
    priority is the larger of the two coefficients, so a value set on the foot alone was raised to
    1.0) and with MJX's."""
    from mujoco import mjx

    rz = dataclasses.replace(RandomizationConfig.off(), friction=(0.3, 0.6), contact_timeconst_s=(0.01, 0.05))
    e = HopperEnv(EnvConfig(randomization=rz))
    reset = jax.jit(e.reset)  # jitted: op-by-op MJX on this CPU took a minute
    forward = jax.jit(lambda params, d: mjx.forward(e.episode_model(params), d))
    for seed in (0, 1):
        s = reset(jax.random.PRNGKey(seed))
        fr = float(s.params.friction_value)
        assert 0.3 <= fr <= 0.6
        m = e.mj_model.__copy__()
        m.geom_friction[:] = np.asarray(s.params.geom_friction)
        m.geom_solref[:] = np.asarray(s.params.geom_solref)
        tc = float(s.params.geom_solref[e.index.foot_geom, 0])
        assert 0.01 <= tc <= 0.05
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(s.data.qpos)
        d.qpos[e.index.base_qpos[2]] -= e.config.init_height_m + 0.002  # foot 2 mm into the floor
        mujoco.mj_forward(m, d)
        assert d.ncon >= 1
        np.testing.assert_allclose(d.contact.friction[: d.ncon, 0], fr, rtol=1e-6)
        np.testing.assert_allclose(d.contact.solref[: d.ncon], [[tc, 1.0]] * d.ncon, rtol=1e-6)
        dx = forward(s.params, mjx.put_data(m, d))
        contact = dx._impl.contact if hasattr(dx, "_impl") else dx.contact
        active = np.asarray(contact.dist) < 0
        assert active.any()
        np.testing.assert_allclose(np.asarray(contact.friction)[active, 0], fr, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(contact.solref)[active, 0], tc, rtol=1e-6)


def test_push_changes_base_velocity(env, fns):
    reset, step_nr, _ = fns
    s = lifted(env, reset(jax.random.PRNGKey(5)))
    at = round(0.1 / 0.02)
    pushed = step_nr(s.replace(step_count=jnp.int32(at)), jnp.zeros(3))
    plain = step_nr(s.replace(step_count=jnp.int32(at + 1)), jnp.zeros(3))
    dv = np.asarray(pushed.info["base_lin_vel_world"]) - np.asarray(plain.info["base_lin_vel_world"])
    yaw = float(plain.info["base_rpy"][2])  # the push is given in the heading (yaw) frame
    np.testing.assert_allclose(dv, [0.4 * math.cos(yaw), 0.4 * math.sin(yaw), 0.0], atol=2e-3)
    assert float(pushed.metrics["pushed"]) == 1.0 and float(plain.metrics["pushed"]) == 0.0


def test_nonfinite_state_is_flagged_and_reset(env, fns):
    s = fns[0](jax.random.PRNGKey(6))
    bad = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0].set(jnp.nan)))
    out = fns[2](bad, jnp.zeros(3))
    assert float(out.info["nonfinite"]) == 1.0 and float(out.done) == 1.0
    assert float(out.reward) == 0.0
    assert np.all(np.isfinite(np.asarray(out.obs["state"]))) and np.all(np.isfinite(np.asarray(out.data.qvel)))


def test_bad_configuration_is_rejected(env):
    with pytest.raises(ValueError, match="unknown terrain"):
        TerrainConfig(types=("lava",))
    with pytest.raises(ValueError, match="min 0.5 > max 0.3"):
        HopperEnv(EnvConfig(cmd_vx_range=(0.5, 0.3)))
    with pytest.raises(ValueError, match="randomization.friction"):
        HopperEnv(EnvConfig(randomization=dataclasses.replace(RandomizationConfig(), friction=(1.0, 0.2))))
    with pytest.raises(ValueError, match="multiple of policy_hz"):
        HopperEnv(EnvConfig(pd_hz=130.0))
    with pytest.raises(ValueError, match="critic_vel_mean must be True or False"):
        HopperEnv(EnvConfig(critic_vel_mean=1))
    with pytest.raises(ValueError, match="action must have shape"):
        env.motor_targets(jnp.zeros(2))


def test_terrain_height_matches_mujoco_heightfield():
    cfg = TerrainConfig(types=("flat", "slope", "rough_slope", "stairs"), levels=2, tile_size_m=2.0, resolution_m=0.05)
    hf = build_heightfield(cfg)
    model, _ = build_template_model(0.005, hfield=hf)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    env_like = HopperEnv.__new__(HopperEnv)  # only the terrain lookup is needed
    env_like.hfield = hf
    env_like._heights = jnp.asarray(hf.heights, jnp.float32)
    rng = np.random.default_rng(0)
    xy = np.stack(
        [rng.uniform(-hf.half_x + 0.1, hf.half_x - 0.1, 300), rng.uniform(-hf.half_y + 0.1, hf.half_y - 0.1, 300)], 1
    )
    ours = np.asarray(env_like.terrain_height(jnp.asarray(xy)))
    geomid = np.zeros(1, np.int32)
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    for (x, y), h in zip(xy, ours):
        dist = mujoco.mj_ray(model, data, np.array([x, y, 5.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
        assert geomid[0] == floor
        assert abs((5.0 - dist) - h) < 1e-3, (x, y, 5.0 - dist, h)
    # 10° slopes are reachable
    steep = build_heightfield(TerrainConfig(types=("slope",), slope_deg=(10.0, 10.0), levels=1))
    grad = np.diff(steep.heights[0]) / 0.05
    np.testing.assert_allclose(grad[5:-5], math.tan(math.radians(10.0)), rtol=1e-6)


def test_planar_mode_keeps_body_in_plane():
    env2 = HopperEnv(EnvConfig(planar=True, episode_length_s=2.0))
    reset, step = jax.jit(env2.reset), jax.jit(env2.step)
    s = reset(jax.random.PRNGKey(7))
    assert float(s.params.command[1]) == 0.0
    rng = np.random.default_rng(1)
    s = s.replace(data=s.data.replace(qvel=s.data.qvel.at[env2.index.base_qvel[0]].set(0.5)))
    for _ in range(60):
        s = step(s, jnp.asarray(rng.uniform(-1, 1, 3), jnp.float32))
        pos, rpy = np.asarray(s.info["base_pos"]), np.asarray(s.info["base_rpy"])
        assert abs(pos[1]) < 1e-9 and abs(rpy[0]) < 1e-6 and abs(rpy[2]) < 1e-6
    assert env2.mj_model.nq == 6


def test_serial_pd_low_level():
    """low_level='serial_pd' (the joint-target baseline): τ^S is the serial PD law itself where the
    envelope does not bind; the motor torques are its equivalent (foot force and power balance
    τ^S·q̇^S = τ^P·q̇^P, with q̇^P = M q̇^S by central differences of IK^P(FK^S)); the envelope
    holds; the reset's previous-target slot is the serial nominal pose; a bad name is refused."""
    from omega.kin import ik

    e = HopperEnv(EnvConfig(low_level="serial_pd", randomization=RandomizationConfig.off()))
    s = jax.jit(e.reset)(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(s.obs["state"][14:17]), np.asarray(e.serial_nominal), atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(e.motor_targets(jnp.array([1.0, -1.0, 0.5]))),
        np.asarray(e.serial_nominal) + np.array([0.3, -0.3, 0.04]),
        atol=1e-6,
    )
    torques = jax.jit(lambda *args: leg_torques(e, *args))
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(20):
        qs = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.36, 0.46)])
        qds = rng.normal(size=3) * 0.2
        target = np.asarray(e.serial_nominal) + rng.uniform(-0.03, 0.03, 3)
        tau_s, tau_p, pst = map(lambda x: x, torques(jnp.asarray(qs), jnp.asarray(qds), jnp.asarray(target), s.params))
        lim = np.asarray(rb.motor_torque_limit(pst.qd, s.params.motor_strength))
        assert np.all(np.abs(np.asarray(tau_p)) <= lim + 1e-5)
        h = 1e-4
        qd_p = (
            np.asarray(ik(serial_fk(jnp.asarray(qs + h * qds)))) - np.asarray(ik(serial_fk(jnp.asarray(qs - h * qds))))
        ) / (2 * h)
        np.testing.assert_allclose(float(np.dot(tau_s, qds)), float(np.dot(tau_p, qd_p)), rtol=2e-2, atol=2e-3)
        if np.all(np.abs(np.asarray(tau_p)) < 0.95 * lim):
            law = np.asarray(e.kp_serial) * (target - qs) - np.asarray(e.kd_serial) * qds
            np.testing.assert_allclose(np.asarray(tau_s), law, rtol=1e-3, atol=1e-3)
            checked += 1
    assert checked >= 5
    with pytest.raises(ValueError, match="low_level"):
        HopperEnv(EnvConfig(low_level="serial"))


def test_config_override():
    """--env NAME=VALUE: nested fields, one reward weight, tuples, strings; wrong names, types and
    shapes are refused with the name in the message; the result is validated."""
    from omega.physics.config import override

    c = override(
        EnvConfig(),
        [
            "rewards.weights.alive=1.25",
            "randomization.friction=(0.3, 1.0)",
            "low_level=serial_pd",
            "push.random_interval_s=0",
            "kp=25",
        ],
    )
    assert dict(c.rewards.weights)["alive"] == 1.25
    assert dict(c.rewards.weights)["tracking_lin_vel"] == dict(EnvConfig().rewards.weights)["tracking_lin_vel"]
    assert c.randomization.friction == (0.3, 1.0) and c.low_level == "serial_pd"
    assert c.push.random_interval_s == 0.0 and isinstance(c.push.random_interval_s, float) and c.kp == 25.0
    for bad, msg in (
        ("rewards.weights.jump=1", "unknown reward term"),
        ("randomization.fricton=(0,1)", "no field"),
        ("randomization.friction=0.5", "tuple"),
        ("randomization.friction=(0.1,0.2,0.3)", "needs 2"),
        ("kp=fast", "float"),
        ("rewards=1", "group"),
        ("low_level=serial", "low_level"),
        ("randomization.friction=(1.0, 0.3)", "min"),
        ("kp", "NAME=VALUE"),
    ):
        with pytest.raises(ValueError, match=msg):
            override(EnvConfig(), [bad])


def test_assign_fields_on_train_config():
    """The benchmark's --train-cfg: dotted assignments on any frozen dataclass, the same as
    dataclasses.replace by hand; wrong names and types refused with the name in the message."""
    import dataclasses

    from omega.agents.config import TrainConfig
    from omega.physics.config import assign_fields

    base = TrainConfig(num_envs=64)
    got = assign_fields(base, ["ppo.num_epochs=1", "network.matmul_precision=BF16_BF16_F32", "num_steps=12"])
    want = dataclasses.replace(
        base,
        num_steps=12,
        ppo=dataclasses.replace(base.ppo, num_epochs=1),
        network=dataclasses.replace(base.network, matmul_precision="BF16_BF16_F32"),
    )
    assert got == want
    for bad, msg in (
        ("ppo.num_epoch=1", "no field"),
        ("ppo.num_epochs=many", "int"),
        ("ppo=1", "group"),
        ("network.actor_hidden=(64,)", "needs 3"),
        ("num_steps", "NAME=VALUE"),
    ):
        with pytest.raises(ValueError, match=msg):
            assign_fields(base, [bad])


def test_auto_reset_restarts_only_the_episode_that_ended(env, fns):
    """auto_reset(step_no_reset(s, a), fresh): where the step ends the episode (here by the time
    limit), the physics, observation, parameters and step count are fresh's and the transition's
    reward, done and final observation stay; where it goes on, nothing of fresh is taken. step()
    is the same with fresh = reset(the stepped state's rng)."""
    reset, step_no_reset, step = fns
    auto = jax.jit(env.auto_reset)
    s = reset(jax.random.PRNGKey(11))
    fresh = reset(jax.random.PRNGKey(12))
    a = jnp.zeros(3)
    ending = s.replace(step_count=jnp.int32(env.config.episode_steps - 1))
    for start, ends in ((ending, True), (s, False)):
        nxt = step_no_reset(start, a)
        assert float(nxt.done) == float(ends)
        out = auto(nxt, fresh)
        ref = fresh if ends else nxt
        np.testing.assert_array_equal(np.asarray(out.data.qpos), np.asarray(ref.data.qpos))
        np.testing.assert_array_equal(np.asarray(out.obs["history"]), np.asarray(ref.obs["history"]))
        np.testing.assert_array_equal(np.asarray(out.params.command), np.asarray(ref.params.command))
        assert int(out.step_count) == int(ref.step_count)
        assert float(out.reward) == float(nxt.reward) and float(out.done) == float(nxt.done)
        np.testing.assert_array_equal(
            np.asarray(out.info["final_obs"]["state"]), np.asarray(nxt.info["final_obs"]["state"])
        )
    nxt = step_no_reset(ending, a)
    np.testing.assert_array_equal(np.asarray(step(ending, a).obs["state"]), np.asarray(reset(nxt.rng).obs["state"]))
    assert not np.array_equal(np.asarray(reset(nxt.rng).obs["state"]), np.asarray(fresh.obs["state"]))


def test_running_mean_velocity_and_its_reward(env, fns):
    """info["vel_mean"] is the exponential mean of the yaw-frame v_xy with time constant T,
    recomputed here in numpy from the per-step velocities (through the push at 0.1 s, so it
    changes); the tracking_mean_lin_vel reward is w·exp(−|v̄ − v_cmd|²/σ̄²)·Δt of it; an episode
    restart zeroes the mean. With critic_vel_mean the privileged state is the default one with
    the recomputed mean appended (its other entries as in the module's o_t and base velocity)."""
    reset, step_no_reset, step = fns
    cfg = env.config
    assert env.privileged_size == PRIVILEGED_SIZE + 2 and HopperEnv.privileged_size == PRIVILEGED_SIZE
    s = reset(jax.random.PRNGKey(21))
    assert s.obs["privileged_state"].shape == (OBS_SIZE + PRIVILEGED_SIZE + 2,)
    np.testing.assert_array_equal(np.asarray(s.obs["privileged_state"][-2:]), np.zeros(2))
    s = s.replace(params=s.params.replace(command=jnp.array([0.2, -0.1])))
    alpha = cfg.control_dt / float(s.params.period)
    ref = np.zeros(2)
    rng = np.random.default_rng(0)
    for _ in range(40):
        s = step_no_reset(s, jnp.asarray(rng.uniform(-0.5, 0.5, 3), jnp.float32))
        ref = ref + alpha * (np.asarray(s.info["base_lin_vel"][:2], np.float64) - ref)
        np.testing.assert_allclose(np.asarray(s.info["vel_mean"]), ref, atol=1e-5)
        priv = np.asarray(s.obs["privileged_state"])
        np.testing.assert_allclose(priv[-2:], ref, atol=1e-5)
        np.testing.assert_array_equal(priv[:OBS_SIZE], np.asarray(s.obs["state"]))
        np.testing.assert_array_equal(priv[OBS_SIZE : OBS_SIZE + 3], np.asarray(s.info["base_lin_vel"]))
        err2 = np.sum((ref - np.array([0.2, -0.1])) ** 2)
        expect = MEAN_TRACKING_WEIGHT * math.exp(-err2 / cfg.rewards.mean_tracking_sigma**2) * cfg.control_dt
        np.testing.assert_allclose(float(s.metrics["tracking_mean_lin_vel"]), expect, rtol=1e-4)
    assert np.linalg.norm(ref) > 0.05  # the push moved it
    ended = step(s.replace(step_count=jnp.int32(cfg.episode_steps - 1)), jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(ended.info["vel_mean"]), np.zeros(2))
    np.testing.assert_array_equal(np.asarray(ended.obs["privileged_state"][-2:]), np.zeros(2))


# ---------------------------------------------------------------- the widened randomization

WIDE = dict(
    base_mass_scale=(0.7, 1.3),
    link_mass_scale=(0.7, 1.3),
    com_offset_m=(-0.03, 0.03),
    base_inertia_scale=(0.2, 2.0),
    armature_scale=(0.25, 4.0),
    damping_scale=(0.25, 4.0),
    friction=(0.3, 1.2),
    contact_timeconst_s=(0.01, 0.05),
    motor_strength=(0.8, 1.2),
    kp_scale=(0.8, 1.2),
    kd_scale=(0.7, 1.3),
    imu_tilt_rad=(-math.radians(3.0), math.radians(3.0)),
)  # the training ranges, restated


def test_widened_ranges_are_the_defaults_and_draws_stay_inside(env):
    """Each per-episode draw of the default (training) randomization lies inside its range, spans
    beyond the old narrow ranges, and keeps the base's principal moments a rigid body's (triangle
    inequality); the base's free DoFs keep no armature and no damping; the target latency of 0–2 PD
    periods is 0–10 ms at 200 Hz."""
    rz = RandomizationConfig()
    for name, r in WIDE.items():
        assert getattr(rz, name) == pytest.approx(r), name
    assert env.config.randomization == rz
    p = jax.jit(jax.vmap(env._sample_params))(jax.random.split(jax.random.PRNGKey(30), 64))
    m, b = env.mj_model, env.index.base_body
    links, dofs = env._link_bodies, np.asarray(env.index.leg_qvel)
    factor = {
        "base_mass_scale": np.asarray(p.body_mass)[:, b] / m.body_mass[b],
        "link_mass_scale": np.asarray(p.body_mass)[:, links] / m.body_mass[links],
        "com_offset_m": np.asarray(p.body_ipos)[:, b] - m.body_ipos[b],
        "base_inertia_scale": np.asarray(p.body_inertia)[:, b] / m.body_inertia[b],
        "armature_scale": np.asarray(p.dof_armature)[:, dofs] / m.dof_armature[dofs],
        "damping_scale": np.asarray(p.dof_damping)[:, dofs] / m.dof_damping[dofs],
        "friction": np.asarray(p.friction_value),
        "contact_timeconst_s": np.asarray(p.geom_solref)[:, env.index.foot_geom, 0],
        "motor_strength": np.asarray(p.motor_strength),
        "kp_scale": np.asarray(p.kp) / env.config.kp,
        "kd_scale": np.asarray(p.kd) / env.config.kd,
        "imu_tilt_rad": np.asarray(p.imu_tilt),
    }
    for name, x in factor.items():
        lo, hi = WIDE[name]
        assert np.all(x >= lo - 1e-6) and np.all(x <= hi + 1e-6), name
        assert x.max() - x.min() > 0.6 * (hi - lo), name  # the draws use the range
    assert np.abs(factor["com_offset_m"]).max() > 0.02
    inertia = np.asarray(p.body_inertia)[:, b]
    assert np.all(inertia.max(1) <= inertia.sum(1) - inertia.max(1) + 1e-7)  # float32 rounding of the clip
    assert np.any(factor["base_inertia_scale"] < 0.3) and np.any(factor["base_inertia_scale"] > 1.8)
    geom = np.asarray(p.geom_friction)[:, [env.index.foot_geom, env.index.floor_geom], 0]
    np.testing.assert_allclose(geom, np.repeat(factor["friction"][:, None], 2, 1))
    solref = np.asarray(p.geom_solref)[:, [env.index.foot_geom, env.index.floor_geom]]
    np.testing.assert_allclose(solref[..., 0], np.repeat(factor["contact_timeconst_s"][:, None], 2, 1))
    np.testing.assert_allclose(solref[..., 1], 1.0)
    base_dofs = np.asarray(env.index.base_qvel)
    assert np.all(np.asarray(p.dof_armature)[:, base_dofs] == 0) and np.all(
        np.asarray(p.dof_damping)[:, base_dofs] == 0
    )
    assert set(np.asarray(p.latency).tolist()) == {0, 1, 2}
    assert rz.latency_substeps[1] * env.config.physics_dt == pytest.approx(0.010)
    assert np.all(np.asarray(p.torque_delay) == 0)  # the motor delay is off in training (its comment)


def _ks_uniform(x: np.ndarray, lo: float, hi: float) -> float:
    """Kolmogorov–Smirnov distance of the sample ``x`` from the uniform distribution on [lo, hi]."""
    x = np.sort(np.ravel(x))
    cdf = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    n = len(x)
    return float(max(np.max(np.arange(1, n + 1) / n - cdf), np.max(cdf - np.arange(n) / n)))


LOG_DRAWN = ("armature_scale", "damping_scale", "contact_timeconst_s")


def test_log_uniform_ranges_have_a_uniform_logarithm_the_others_are_uniform(env):
    """With ``log_uniform`` naming armature, damping and the contact time constant, their factors
    have a logarithm uniform on the range's (a ×0.25 hip as likely as a ×4 one: half the draws
    below ×1) while the link masses stay uniform; by default (none) the armature is uniform (a
    fifth below ×1). Kolmogorov–Smirnov distances on 2,048 draws (the 1 % critical value is
    0.036)."""
    keys = jax.random.split(jax.random.PRNGKey(31), 2048)
    dofs, links = np.asarray(env.index.leg_qvel), env._link_bodies
    m = env.mj_model

    def factors(e):
        p = jax.jit(jax.vmap(e._sample_params))(keys)
        return (
            np.asarray(p.dof_armature)[:, dofs] / m.dof_armature[dofs],
            np.asarray(p.dof_damping)[:, dofs] / m.dof_damping[dofs],
            np.asarray(p.geom_solref)[:, env.index.foot_geom, 0],
            np.asarray(p.body_mass)[:, links] / m.body_mass[links],
        )

    logged = HopperEnv(dataclasses.replace(env.config, randomization=RandomizationConfig(log_uniform=LOG_DRAWN)))
    armature, damping, timeconst, link = factors(logged)
    for x, (lo, hi) in ((armature, (0.25, 4.0)), (damping, (0.25, 4.0)), (timeconst, (0.01, 0.05))):
        assert _ks_uniform(np.log(x), np.log(lo), np.log(hi)) < 0.036
        assert _ks_uniform(x, lo, hi) > 0.15  # not uniform in the factor itself
    assert np.mean(armature < 1.0) == pytest.approx(0.5, abs=0.03)
    assert _ks_uniform(link, 0.7, 1.3) < 0.036
    armature_uniform = factors(env)[0]
    assert _ks_uniform(armature_uniform, 0.25, 4.0) < 0.036
    assert np.mean(armature_uniform < 1.0) == pytest.approx(0.2, abs=0.03)


def test_a_log_uniform_range_must_be_a_positive_real_range():
    for names in (("friction_typo",), ("com_offset_m",), ("latency_substeps",), ("armature_scale", "armature_scale")):
        with pytest.raises(ValueError, match="log_uniform"):
            validate(EnvConfig(randomization=RandomizationConfig(log_uniform=names)))
    cfg = override(EnvConfig(), ['randomization.log_uniform=("base_inertia_scale",)'])  # a list of any length
    assert cfg.randomization.log_uniform == ("base_inertia_scale",)


def test_off_is_the_nominal_model_and_the_imu_tilt_and_encoder_reach_the_observation():
    """With RandomizationConfig.off() (IMU tilt and the noise scale set apart) the episode's model
    is the MJCF's, field by field; an upright base at yaw ψ seen through an IMU tilted by (α, β)
    reads roll α, pitch β, yaw ψ; with the white noise off the encoder angles are whole counts
    within half a count of the true angles."""
    from omega.physics.config import NoiseConfig

    alpha = 0.04  # [rad] the range (α, α) draws the tilt (α, α)
    rz = dataclasses.replace(RandomizationConfig.off(), imu_tilt_rad=(alpha, alpha), obs_noise_scale=(1.0, 1.0))
    noise = NoiseConfig(motor_pos_rad=0.0, rpy_rad=0.0, ang_vel_rad_s=0.0)
    e = HopperEnv(EnvConfig(randomization=rz, noise=noise, init_tilt_rad=0.0))
    s = jax.jit(e.reset)(jax.random.PRNGKey(31))
    model = e.episode_model(s.params)
    for f in ("body_mass", "body_ipos", "body_inertia", "dof_armature", "dof_damping"):
        np.testing.assert_array_equal(np.asarray(getattr(model, f)), np.asarray(getattr(e.mjx_model, f)), err_msg=f)
        np.testing.assert_array_equal(
            np.asarray(getattr(model, f)), getattr(e.mj_model, f).astype(np.float32), err_msg=f
        )
    off = RandomizationConfig.off()
    assert off.imu_tilt_rad == (0.0, 0.0) and off.base_inertia_scale == (1.0, 1.0)
    assert off.armature_scale == (1.0, 1.0) and off.damping_scale == (1.0, 1.0)
    yaw = float(s.info["base_rpy"][2])
    np.testing.assert_allclose(np.asarray(s.obs["state"][3:6]), [alpha, alpha, yaw], atol=2e-6)
    np.testing.assert_allclose(np.asarray(s.obs["state"][6:9]), 0.0, atol=1e-7)
    lsb = 2 * math.pi / 2**14
    q_obs, q_true = np.asarray(s.obs["state"][0:3], np.float64), np.asarray(s.info["q_parallel"], np.float64)
    np.testing.assert_allclose(q_obs / lsb, np.round(q_obs / lsb), atol=1e-3)
    assert np.all(np.abs(q_obs - q_true) <= 0.5 * lsb + 1e-6) and np.any(q_obs != q_true)


def _rot_x(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _rot_y(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rot_z(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def test_imu_tilt_rotates_the_measured_attitude_and_rate(env):
    """env.measure with the noise off: the measured roll-pitch-yaw, turned back into a rotation
    matrix (R_z R_y R_x), is R_WB R_BS with R_WB from C MuJoCo's quaternion conversion and R_BS =
    R_y(β) R_x(α); its angle from the true attitude is the tilt's; the rate is R_BSᵀ ω_B."""
    measure = jax.jit(env.measure)
    base = env._sample_params(jax.random.PRNGKey(32))
    rng = np.random.default_rng(3)
    for _ in range(5):
        a, b = rng.uniform(-math.radians(3), math.radians(3), 2)
        params = base.replace(imu_tilt=jnp.array([a, b], jnp.float32), noise_scale=jnp.float32(0.0))
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        w = rng.normal(size=3)
        _, rpy, gyro = measure(
            jnp.zeros(3), jnp.asarray(quat, jnp.float32), jnp.asarray(w, jnp.float32), params, jax.random.PRNGKey(0)
        )
        r_wb = np.zeros(9)
        mujoco.mju_quat2Mat(r_wb, quat)
        r_wb = r_wb.reshape(3, 3)
        r_bs = _rot_y(b) @ _rot_x(a)
        r, p, y = np.asarray(rpy, np.float64)
        np.testing.assert_allclose(_rot_z(y) @ _rot_y(p) @ _rot_x(r), r_wb @ r_bs, atol=2e-5)
        rel = r_wb.T @ (_rot_z(y) @ _rot_y(p) @ _rot_x(r))
        angle = math.acos(np.clip((np.trace(rel) - 1) / 2, -1, 1))
        ref_angle = math.acos(np.clip((np.trace(r_bs) - 1) / 2, -1, 1))
        assert abs(angle - ref_angle) < 2e-3 and ref_angle > 0
        np.testing.assert_allclose(np.asarray(gyro), r_bs.T @ w, atol=1e-5)


def _reference_step(env, params, qpos, qvel, target):
    """One control step in C MuJoCo (float64) on the MJCF model with the episode's fields set by
    hand, the template torques of :func:`leg_torques` applied at every PD period."""
    m = env.mj_model.__copy__()
    for f in ("body_mass", "body_ipos", "body_inertia", "dof_armature", "dof_damping", "geom_friction", "geom_solref"):
        getattr(m, f)[:] = np.asarray(getattr(params, f))
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    torques = jax.jit(lambda *args: leg_torques(env, *args))
    for _ in range(env.config.n_substeps):
        qs, qds = env.serial_state(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32))
        tau_s, _, _ = torques(qs, qds, target, params)
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[env.index.leg_qvel] = np.asarray(tau_s, np.float64)
        mujoco.mj_step(m, d)
    return d.qvel.copy()


def test_episode_steps_with_its_inertia_armature_and_damping(env, fns):
    """In the air, with a leg action and a spinning base, one control step of the env matches C
    MuJoCo on the model with the episode's scaled base inertia, armature and damping, and not the
    model with any one of them nominal; the vertical free fall (base at rest, the leg held at its
    target) is g·t whatever the inertia."""
    reset, step_nr, _ = fns
    s = lifted(env, reset(jax.random.PRNGKey(33))).replace(step_count=jnp.int32(10))  # past the scheduled push
    m, b, dofs = env.mj_model, env.index.base_body, env.index.leg_qvel
    nominal = s.params.replace(
        body_mass=jnp.asarray(m.body_mass, jnp.float32),
        body_ipos=jnp.asarray(m.body_ipos, jnp.float32),
        body_inertia=jnp.asarray(m.body_inertia, jnp.float32),
        dof_armature=jnp.asarray(m.dof_armature, jnp.float32),
        dof_damping=jnp.asarray(m.dof_damping, jnp.float32),
        latency=jnp.int32(0),
    )
    scaled = nominal.replace(
        body_inertia=nominal.body_inertia.at[b].multiply(jnp.array([0.25, 1.8, 1.0])),
        dof_armature=nominal.dof_armature.at[dofs].multiply(jnp.array([3.5, 0.3, 3.0])),
        dof_damping=nominal.dof_damping.at[dofs].multiply(jnp.array([0.3, 3.5, 3.0])),
    )
    action = jnp.array([0.6, -0.5, 0.4])
    target = env.motor_targets(action)
    qvel0 = np.asarray(s.data.qvel).copy()
    qvel0[env.index.base_qvel[3:6]] = [2.0, -1.0, 3.0]  # body-frame angular velocity [rad/s]
    start = s.replace(params=scaled, data=s.data.replace(qvel=jnp.asarray(qvel0, jnp.float32)))
    got = np.asarray(step_nr(start, action).data.qvel, np.float64)
    qpos0 = np.asarray(s.data.qpos, np.float64)
    ref = _reference_step(env, scaled, qpos0, qvel0, target)
    err = np.abs(got - ref).max()
    assert err < 2e-3, err
    for name in ("body_inertia", "dof_armature", "dof_damping"):
        other = _reference_step(env, scaled.replace(**{name: getattr(nominal, name)}), qpos0, qvel0, target)
        assert np.abs(other - ref).max() > 10 * max(err, 1e-4), name
    # free fall: the base and the leg at rest, the leg at its target, no angular velocity
    g, t = 9.81, env.config.control_dt
    for params in (nominal, scaled):
        rest = s.replace(params=params, data=s.data.replace(qvel=jnp.zeros_like(s.data.qvel)))
        fell = step_nr(rest, jnp.zeros(3))
        v = np.asarray(fell.info["base_lin_vel_world"])
        np.testing.assert_allclose(v, [0.0, 0.0, -g * t], atol=2e-4)
        np.testing.assert_allclose(np.asarray(fell.info["base_ang_vel"]), 0.0, atol=2e-3)


def _reference_delayed(env, params, qpos, qvel, targets, delay):
    """Control steps in C MuJoCo (float64), one per target, the motors driven through a FIFO of
    ``delay`` PD periods (zeros first): each PD period the paper's PD torque (omega.kin.torque_map)
    of the current state is queued, and the one ``delay`` periods old is limited by the envelope
    at the current motor speed and mapped to the template at the current pose."""
    from omega.kin import PDGains, serial_to_parallel, torque_map

    m = env.mj_model.__copy__()
    for f in ("body_mass", "body_ipos", "body_inertia", "dof_armature", "dof_damping", "geom_friction", "geom_solref"):
        getattr(m, f)[:] = np.asarray(getattr(params, f))
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    fifo = [np.zeros(3)] * delay
    for target in targets:
        for _ in range(env.config.n_substeps):
            qs, qds = env.serial_state(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32))
            _, cmd, _ = torque_map(qs, qds, target, PDGains(params.kp, params.kd), params.leg)
            fifo.append(np.asarray(cmd, np.float64))
            pst = serial_to_parallel(qs, qds, params.leg)
            tau_p = np.asarray(
                rb.clip_motor_torque(jnp.asarray(fifo.pop(0), jnp.float32), pst.qd, params.motor_strength)
            )
            tau_s = np.asarray(pst.serial_jac, np.float64).T @ np.asarray(pst.ik_jac, np.float64).T @ tau_p
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[env.index.leg_qvel] = tau_s
            mujoco.mj_step(m, d)
    return d.qvel.copy()


def test_the_motors_apply_the_pd_torque_of_torque_delay_periods_earlier(env):
    """With a motor delay of d PD periods, two control steps in the air (a spinning base, two
    different actions) match C MuJoCo driven through a FIFO of d periods, and not through the
    other delays; the reset's queue is zeros, the stand-in delay line's start."""
    env = HopperEnv(override(env.config, ["randomization.torque_delay_substeps=(0, 2)"]))
    reset, step_nr = jax.jit(env.reset), jax.jit(env.step_no_reset)
    s = lifted(env, reset(jax.random.PRNGKey(34))).replace(step_count=jnp.int32(10))  # past the scheduled push
    assert env.tau_queue_len == 2 and np.all(np.asarray(s.tau_queue) == 0.0)
    params = s.params.replace(latency=jnp.int32(0))
    qvel0 = np.asarray(s.data.qvel).copy()
    qvel0[env.index.base_qvel[3:6]] = [1.5, -2.0, 0.5]  # body-frame angular velocity [rad/s]
    s = s.replace(data=s.data.replace(qvel=jnp.asarray(qvel0, jnp.float32)))
    actions = [jnp.array([0.6, -0.5, 0.4]), jnp.array([-0.4, 0.7, -0.6])]
    qpos0 = np.asarray(s.data.qpos, np.float64)
    targets = [env.motor_targets(a) for a in actions]
    refs = {k: _reference_delayed(env, params, qpos0, qvel0, targets, k) for k in (0, 1, 2)}
    for k in (0, 1, 2):
        st = s.replace(params=params.replace(torque_delay=jnp.int32(k)))
        for a in actions:
            st = step_nr(st, a)
        err = np.abs(np.asarray(st.data.qvel, np.float64) - refs[k]).max()
        assert err < 2e-3, (k, err)
        for other in {0, 1, 2} - {k}:
            assert np.abs(refs[other] - refs[k]).max() > 10 * max(err, 1e-4), (k, other)
