"""The deployment loop (omega.deploy): observation/history vs HopperEnv, the 500 Hz PD holding a
pose on the closed-chain stand-in vs omega.kin.fk, safety (envelope clamp, tilt stop, joint-range
guard), the control delay, the checkpoint adapter and the joint-target action map.
"""

import dataclasses
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omega.deploy import (
    DeploymentLoop,
    JointTargetActions,
    LoopConfig,
    MotorModel,
    MotorModelConfig,
    Safety,
    Sensors,
    StandInBackend,
    TorqueMappingActions,
    load_checkpoint_policy,
    quantize_angle,
    rpy_to_quat,
)
from omega.kin import fk, serial_fk, serial_to_parallel

RPM = 2 * math.pi / 60


class FakeBackend:
    """Returns scripted sensor readings (one per tick, the last one repeated) and records the
    torques sent (also any sent after its emergency stop, which a correct loop never does) and
    the emergency stops."""

    pd_dt = 0.002

    def __init__(self, readings):
        self.readings, self.sent, self.ticks = list(readings), [], 0
        self.stop_reason, self.stops, self.sent_after_stop = None, [], []

    def reset(self):
        self.ticks = 0

    def read_sensors(self):
        s = self.readings[min(self.ticks, len(self.readings) - 1)]
        return Sensors(
            time_s=self.ticks * self.pd_dt,
            motor_pos=s["q"],
            imu_quat=s.get("quat", np.array([1.0, 0, 0, 0])),
            imu_gyro=s.get("gyro", np.zeros(3)),
            motor_vel=s.get("qd"),
        )

    def send_torques(self, tau):
        (self.sent if self.stop_reason is None else self.sent_after_stop).append(np.array(tau))

    def step(self):
        self.ticks += 1

    def emergency_stop(self, reason):
        self.stops.append(reason)
        if self.stop_reason is None:
            self.stop_reason = reason


class Scripted:
    """Policy returning given raw actions in turn and recording the observations it saw."""

    def __init__(self, actions):
        self.actions, self.seen = list(actions), []

    def __call__(self, obs):
        self.seen.append({k: np.array(v) for k, v in obs.items()})
        return self.actions[min(len(self.seen) - 1, len(self.actions) - 1)]


# --------------------------------------------------------------------------------------------
# Observation and history vs HopperEnv
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_observation_and_history_match_hopper_env():
    """Same sensor values → the loop's o_t and 5-step history equal HopperEnv's (layout, phase,
    previous-target slot, history order). The env's physics is stubbed out: before every step
    the test writes a random template state into the env, and the loop gets the sensors the
    robot would read in that state (motor angles through omega.kin, base quaternion, body rate)."""
    from omega.physics.config import EnvConfig, PushConfig, RandomizationConfig
    from omega.physics.env import HopperEnv
    from omega.physics.template_model import NOMINAL_LENGTH_M

    env = HopperEnv(
        EnvConfig(
            planar=False,
            randomization=RandomizationConfig.off(),
            push=PushConfig(random_interval_s=0.0),
            init_tilt_rad=0.0,
        )
    )
    env.physics = lambda data, params, target, prev_target, queue: (
        data,
        jnp.float32(0.0),
        jnp.zeros(3),
        jnp.bool_(True),
        queue,
    )
    state = jax.jit(env.reset)(jax.random.PRNGKey(3))
    # strong types: reset's and step's outputs then share avals (one compile of step)
    state = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), state)
    step = jax.jit(env.step_no_reset)
    to_parallel = jax.jit(serial_to_parallel)
    ix = env.index
    rng = np.random.default_rng(0)
    K = 8
    actions = rng.uniform(-1.2, 1.2, (K + 1, 3))  # some beyond ±1: the motor-range clip is exercised
    env_obs, sensors = [state.obs], []

    def robot_sensors(qpos, qvel):
        qs = np.asarray(qpos)[ix.leg_qpos] + np.array([0.0, 0.0, NOMINAL_LENGTH_M])
        q_motor = np.asarray(to_parallel(jnp.asarray(qs), jnp.asarray(np.asarray(qvel)[ix.leg_qvel])).q)
        return {"q": q_motor, "quat": np.asarray(qpos)[ix.base_qpos[3:7]], "gyro": np.asarray(qvel)[ix.base_qvel[3:6]]}

    sensors.append(robot_sensors(state.data.qpos, state.data.qvel))
    for k in range(K):
        qpos = np.array(state.data.qpos)
        qvel = rng.normal(0.0, 1.0, np.shape(state.data.qvel))
        qpos[ix.base_qpos[:3]] = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.4, 0.6)]
        qpos[ix.base_qpos[3:7]] = rpy_to_quat(*rng.uniform(-0.3, 0.3, 2), rng.uniform(-3.0, 3.0))
        qpos[ix.leg_qpos] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.38, 0.48) - NOMINAL_LENGTH_M]
        state = state.replace(
            data=state.data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32))
        )
        state = step(state, jnp.asarray(actions[k], jnp.float32))
        env_obs.append(state.obs)
        sensors.append(robot_sensors(state.data.qpos, state.data.qvel))
    # the scripted states jump between policy steps: no plausibility limits on rates
    cfg = LoopConfig(max_motor_speed_rad_s=math.inf, max_orientation_rate_rad_s=math.inf)
    readings = [sensors[j // cfg.decimation] for j in range((K + 1) * cfg.decimation)]
    policy = Scripted(actions)
    loop = DeploymentLoop(
        policy,
        FakeBackend(readings),
        cfg,
        command=np.asarray(state.params.command),
        period=float(state.params.period),
        action_map=TorqueMappingActions.from_env_config(env.config),
    )
    for _ in range((K + 1) * cfg.decimation):
        loop.tick()
    assert loop.stopped is None and len(policy.seen) == K + 1
    for k in range(K + 1):
        np.testing.assert_allclose(
            policy.seen[k]["state"], np.asarray(env_obs[k]["state"]), atol=2e-5, err_msg=f"o_{k}"
        )
        np.testing.assert_allclose(
            policy.seen[k]["history"], np.asarray(env_obs[k]["history"]), atol=2e-5, err_msg=f"history {k}"
        )
    # the phase slot really moves (t = k·20 ms) and the previous-target slot is the clipped target
    phi = -2 * math.pi + 4 * math.pi * ((K * 0.02 / float(state.params.period)) % 1.0)
    np.testing.assert_allclose(policy.seen[K]["state"][9:11], [math.cos(phi), math.sin(phi)], atol=1e-5)
    np.testing.assert_allclose(
        policy.seen[K]["state"][14:17], np.clip(0.3 + 0.5 * actions[K - 1], -math.pi / 3, math.radians(80)), atol=1e-6
    )


# --------------------------------------------------------------------------------------------
# PD on the stand-in
# --------------------------------------------------------------------------------------------


def test_pd_500hz_holds_pose_on_fixed_base_stand_in():
    """Fixed base, gravity on, full motor model (14-bit encoder, 2-tick delay, IMU noise), the
    paper's PD (20, 0.5) at 500 Hz, finite-difference velocities: after 0.6 s the foot sits where
    omega.kin.fk puts it for the commanded motor angles, and the policy ran at 50 Hz."""
    cfg = LoopConfig()
    for raw in (np.zeros(3), np.array([0.6, -0.2, 0.3]), np.array([-0.4, 0.5, 0.9])):
        backend = StandInBackend(planar=False, fixed_base=True, base_z_m=1.0)
        policy = Scripted([raw])
        loop = DeploymentLoop(policy, backend, cfg, command=(0.0, 0.0), period=0.4)
        log = loop.run(0.6, truth=backend.truth)
        assert log["stopped"] is None
        assert len(policy.seen) == 30  # 0.6 s at 50 Hz
        target = np.clip(0.3 + 0.5 * raw, -math.pi / 3, math.radians(80))
        foot_sim = log["truth/foot_leg"][-50:].mean(0)
        err_target = np.linalg.norm(foot_sim - np.asarray(fk(target)))
        assert err_target < 4e-3, (raw, err_target)  # measured 1.1–2.2 mm (gravity sag of the PD)
        q_true = log["truth/motor_pos"][-1]
        assert np.max(np.abs(q_true - target)) < math.radians(1.0)
        assert np.linalg.norm(log["truth/foot_leg"][-1] - np.asarray(fk(q_true))) < 5e-4  # closed chain = kin
        assert np.all(np.abs(log["tau"]) <= 9.0 + 1e-12)


# --------------------------------------------------------------------------------------------
# Safety
# --------------------------------------------------------------------------------------------


def _envelope_by_hand(rpm):
    return 9.0 if rpm <= 160 else max(0.0, 9.0 * (280 - rpm) / 120)


def test_torque_clamp_obeys_ak60_envelope():
    safety = Safety(LoopConfig())
    speeds_rpm = np.array([0.0, 100.0, 160.0, 190.0, 220.0, 250.0, 280.0, 320.0])
    for sign in (1.0, -1.0):
        qd = sign * speeds_rpm * RPM
        out = safety.clamp(np.full(len(qd), 25.0), qd)  # clamp works on any shape
        np.testing.assert_allclose(out, [_envelope_by_hand(r) for r in speeds_rpm], atol=1e-9)
        np.testing.assert_allclose(safety.clamp(np.full(len(qd), -25.0), qd), -out, atol=1e-9)
    np.testing.assert_allclose(safety.clamp([3.0, -2.0, 0.5], np.zeros(3)), [3.0, -2.0, 0.5])  # inside: untouched
    # Through the loop: driver velocity 220 rpm on motor 0, large tracking error → 4.5 N·m at most.
    readings = [{"q": np.array([-0.5, -0.5, -0.5]), "qd": np.array([220.0 * RPM, 0.0, 0.0])}]
    backend = FakeBackend(readings)
    loop = DeploymentLoop(Scripted([np.ones(3)]), backend, LoopConfig(velocity_source="driver"))
    out = loop.tick()
    np.testing.assert_allclose(backend.sent[0], [4.5, 9.0, 9.0], atol=1e-9)
    assert out["clamped"].tolist() == [True, True, True] and out["sent"]
    small = FakeBackend([{"q": np.array([0.25, 0.3, 0.35])}])  # PD torques of ±1 N·m: inside the clamp
    out = DeploymentLoop(Scripted([np.zeros(3)]), small, LoopConfig()).tick()
    np.testing.assert_allclose(out["tau"], [1.0, 0.0, -1.0], atol=1e-9)
    assert out["clamped"].tolist() == [False, False, False]
    # And the stand-in's motors limit what they apply by the envelope at their true speed.
    mm = MotorModel(MotorModelConfig(delay_ticks=0))
    np.testing.assert_allclose(
        mm.actuate([9.0, -9.0, 9.0], np.array([0.0, -250.0, 300.0]) * RPM), [9.0, -2.25, 0.0], atol=1e-9
    )


def test_tilt_beyond_limit_stops_loop_with_zero_torque():
    """Planar stand-in, started pitched 0.3 rad with the nominal pose held: it falls over; the
    loop stops on tilt (> 45°) through the backend's emergency stop: the motors apply zero torque
    at once (the 2 commands still in the delay line are dropped), nothing is sent from that tick
    on, and the policy no longer runs."""
    delay = 2
    backend = StandInBackend(planar=True, init_pitch_rad=0.3, motor=MotorModelConfig(delay_ticks=delay))
    policy = Scripted([np.zeros(3)])
    loop = DeploymentLoop(policy, backend, LoopConfig())
    log = loop.run(5.0, truth=backend.truth)
    assert log["stopped"] == "tilt" and backend.stop_reason == "tilt"
    pitch = log["truth/base_rpy"][:, 1]
    assert abs(pitch[-1]) > math.radians(44.0)  # the IMU (noise 0.01 rad) saw > 45°
    assert np.all(np.abs(pitch[:-2]) < math.radians(47.0))  # ... and the stop came right away
    assert np.any(np.abs(log["tau"][:-1]) > 0.1) and np.all(log["tau"][-1] == 0.0)
    assert np.all(log["sent"][:-1]) and not log["sent"][-1]
    assert np.all(log["truth/applied_torque"][-1] == 0.0)  # disabled on the stopping tick, despite the delay
    calls, sent = len(policy.seen), backend.commands_sent
    assert sent == len(log["t"]) - 1
    for _ in range(delay + 3):
        out = loop.tick()
        assert np.all(out["tau"] == 0.0) and not out["sent"]
    assert np.all(backend.applied == 0.0) and len(policy.seen) == calls  # limp; the policy no longer runs
    assert backend.commands_sent == sent and backend.commands_refused == 0  # the loop sent nothing more
    # Upright within the limit: no stop.
    ok = DeploymentLoop(
        Scripted([np.zeros(3)]), StandInBackend(planar=True, init_pitch_rad=math.radians(40.0)), LoopConfig()
    )
    ok.tick()
    assert ok.stopped is None


def test_joint_range_violation_is_caught():
    q_max = math.radians(80.0)
    for excess_deg, stops in ((4.0, False), (6.0, True)):
        q = np.array([0.3, q_max + math.radians(excess_deg), 0.3])
        backend = FakeBackend([{"q": q}])
        loop = DeploymentLoop(Scripted([np.zeros(3)]), backend, LoopConfig(joint_margin_rad=math.radians(5.0)))
        loop.tick()
        assert (loop.stopped == "joint_range") == stops
        if stops:  # nothing sent, the backend stopped
            assert backend.sent == [] and backend.stop_reason == "joint_range"
    low = FakeBackend([{"q": np.array([0.0, 0.0, math.radians(-66.0)])}])
    loop = DeploymentLoop(Scripted([np.zeros(3)]), low, LoopConfig())
    loop.tick()
    assert loop.stopped == "joint_range"
    nan = FakeBackend([{"q": np.array([0.0, np.nan, 0.0])}])
    loop = DeploymentLoop(Scripted([np.zeros(3)]), nan, LoopConfig())
    loop.tick()
    assert loop.stopped == "nonfinite"


# --------------------------------------------------------------------------------------------
# Control delay and sensors
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", [0, 3])
def test_control_delay_shifts_applied_torque(delay):
    """Torques sent at tick k reach the motors at tick k + delay; the physics agrees: with gravity
    off and the base fixed, the motor starts moving only after the delay."""
    backend = StandInBackend(planar=False, fixed_base=True, base_z_m=1.0, motor=MotorModelConfig(delay_ticks=delay))
    backend.model.opt.gravity[:] = 0.0
    rng = np.random.default_rng(1)
    sent = np.zeros((12, 3))
    sent[2:] = rng.uniform(-2, 2, (10, 3))  # nothing for two ticks, then a torque every tick
    applied, vel = [], []
    for k in range(len(sent)):
        backend.send_torques(sent[k])
        backend.step()
        applied.append(backend.applied.copy())
        vel.append(backend.data.qvel[backend.index.motor_qvel].copy())
    applied, vel = np.array(applied), np.array(vel)
    expected = np.vstack([np.zeros((delay, 3)), sent[: len(sent) - delay]])
    np.testing.assert_allclose(applied, expected, atol=1e-12)
    first_move = int(np.argmax(np.any(np.abs(vel) > 1e-2, axis=1)))  # rad/s; a torque of ~1 N·m gives ~1 rad/s per tick
    assert np.max(np.abs(vel[: 2 + delay])) < 1e-3
    assert first_move == 2 + delay


def test_encoder_resolution_and_joint_target_map():
    lsb = 2 * math.pi / 2**14
    q = np.array([0.1234567, -0.7654321, 1.2])
    qq = quantize_angle(q, 14)
    assert np.all(np.abs(qq - q) <= lsb / 2 + 1e-15)
    np.testing.assert_allclose(qq / lsb, np.round(qq / lsb), atol=1e-9)
    # joint-target mapping: desired serial joints → motor targets with the same foot position
    jt = JointTargetActions(serial_nominal=[0.0, 0.0, 0.42], serial_scale=[0.2, 0.2, 0.06])
    for raw in (np.zeros(3), np.array([0.5, -0.8, 1.0]), np.array([-1.0, 0.3, -0.7])):
        qs, a = jt(raw)
        np.testing.assert_allclose(qs, [0.2 * raw[0], 0.2 * raw[1], 0.42 + 0.06 * raw[2]], atol=1e-12)
        np.testing.assert_allclose(np.asarray(fk(a)), np.asarray(serial_fk(jnp.asarray(qs))), atol=2e-5)


# --------------------------------------------------------------------------------------------
# Checkpoint adapter
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_checkpoint_policy_matches_make_policy(tmp_path):
    """A two-run sweep checkpoint (proposed, estimation_only): the adapter picks the proposed run
    and returns what omega.evaluation.make_policy gives on the same parameters."""
    from omega.agents import checkpoint as ckpt
    from omega.agents.config import TrainConfig
    from omega.agents.networks import init_params, make_networks
    from omega.agents.normalization import init_obs_stats
    from omega.agents.variants import VARIANTS
    from omega.evaluation import make_policy

    cfg = TrainConfig()
    nets = make_networks(cfg.network, 17, 26, 5, 3)
    init = jax.jit(lambda k: init_params(nets, k))
    runs = [init(jax.random.PRNGKey(i)) for i in (7, 8)]
    stats = init_obs_stats(17, 26)
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(2, 17)).astype(np.float32)
    std = rng.uniform(0.5, 2.0, (2, 17)).astype(np.float32)
    tree = {
        "params": jax.tree.map(lambda *x: jnp.stack(x), *runs),
        "obs_stats": {
            "mean": {"state": mean, "privileged_state": np.zeros((2, 43), np.float32)},
            "std": {"state": std, "privileged_state": np.ones((2, 43), np.float32)},
            "summed_variance": {
                "state": np.ones((2, 17), np.float32),
                "privileged_state": np.ones((2, 43), np.float32),
            },
        },
        "variant": np.stack([VARIANTS["estimation_only"], VARIANTS["proposed"]]),
        "iteration": np.array([5, 5], np.int32),
    }
    mgr = ckpt.make_manager(str(tmp_path / "train" / "checkpoints"))
    ckpt.save_checkpoint(mgr, 1, tree, {"chunk": 1, "runs": 2})
    mgr.close()
    pol = load_checkpoint_policy(tmp_path, preset="cpu")  # proposed → run index 1 (TrainConfig() is the cpu preset's)
    assert pol.info["run_index"] == 1
    obs = {"state": rng.normal(size=17).astype(np.float32), "history": rng.normal(size=(5, 17)).astype(np.float32)}
    ref_stats = stats.replace(
        mean={"state": jnp.asarray(mean[1]), "privileged_state": jnp.zeros(43)},
        std={"state": jnp.asarray(std[1]), "privileged_state": jnp.ones(43)},
    )
    ref, _, _ = jax.jit(make_policy(nets))(
        runs[1],
        ref_stats,
        jnp.asarray(VARIANTS["proposed"]),
        {**{k: jnp.asarray(v) for k, v in obs.items()}, "privileged_state": jnp.zeros(43)},
    )
    np.testing.assert_allclose(pol(obs), np.asarray(ref), rtol=1e-4, atol=1e-7)
    assert np.max(np.abs(np.asarray(ref))) > 1e-4  # a non-trivial output
    with pytest.raises(ValueError):
        load_checkpoint_policy(tmp_path, variant="latent_only", preset="cpu")


@pytest.mark.parametrize("planar", [True, False])
def test_stand_in_sensors_agree_with_mujoco(planar):
    """Ideal sensors read what MuJoCo itself computes: the base orientation (xquat after
    mj_kinematics), the body-frame angular rate (mj_objectVelocity, local) and the hinge angles."""
    import mujoco

    b = StandInBackend(
        planar=planar, motor=MotorModelConfig.ideal(), init_pitch_rad=0.2, init_roll_rad=0.0 if planar else -0.1
    )
    rng = np.random.default_rng(2)
    b.data.qvel[:] = rng.normal(0.0, 1.0, b.model.nv)
    for _ in range(5):
        b.send_torques(rng.uniform(-3, 3, 3))
        b.step()
    s = b.read_sensors()
    mujoco.mj_kinematics(b.model, b.data)
    quat = b.data.xquat[b.index.base_body]
    assert min(np.linalg.norm(s.imu_quat - quat), np.linalg.norm(s.imu_quat + quat)) < 1e-9
    vel = np.zeros(6)
    mujoco.mj_comPos(b.model, b.data)
    mujoco.mj_comVel(b.model, b.data)
    mujoco.mj_objectVelocity(b.model, b.data, mujoco.mjtObj.mjOBJ_BODY, b.index.base_body, vel, 1)
    np.testing.assert_allclose(s.imu_gyro, vel[:3], atol=1e-9)
    np.testing.assert_allclose(s.motor_pos, b.data.qpos[b.index.motor_qpos], atol=0)
    assert s.time_s == pytest.approx(5 * 0.002)


def test_loop_refuses_a_policy_with_another_history_window(tmp_path):
    """A checkpoint policy whose encoder reads 25 steps (a docs policy with its encoder widened to
    25 steps) is refused by a loop built for the paper's 5, with a message naming the setting; with
    LoopConfig(history_len=25) the loop runs it and hands it a (25, 17) history."""
    from pathlib import Path
    from types import SimpleNamespace

    from omega.agents.history_input import widen_encoder_history
    from omega.api import load_policy, save_policies

    docs = Path(__file__).resolve().parents[1] / "docs" / "policies" / "joint_target_gpu.npz"
    _, info = load_policy(str(docs))  # the file records its configuration
    path = tmp_path / "h25.npz"
    save_policies(
        path,
        SimpleNamespace(
            params=widen_encoder_history(info["params"], 17, 25),
            obs_stats=info["obs_stats"],
            variant=info["variant"],
            iteration=info["iteration"],
            learning_rate=info["learning_rate"],
        ),
    )
    pol = load_checkpoint_policy(path, preset="paper")  # the widened file records none: its preset
    assert pol.history_len == 25
    with pytest.raises(ValueError, match=r"LoopConfig\(history_len=25\)"):
        DeploymentLoop(pol, StandInBackend(planar=True), LoopConfig())
    # the exported NumPy policy, passed as its bound .action as on the robot, is refused too
    from omega.deploy.export import NumpyPolicy, PolicyWeights
    from omega.presets import get_preset

    w = PolicyWeights.from_params(
        pol.params,
        pol.obs_stats,
        pol.variant,
        normalize=pol.normalize,
        obs_clip=pol.obs_clip,
        activation=get_preset("paper").train.network.activation,
    )
    assert NumpyPolicy(w).history_len == 25
    with pytest.raises(ValueError, match=r"LoopConfig\(history_len=25\)"):
        DeploymentLoop(NumpyPolicy(w).action, StandInBackend(planar=True), LoopConfig())
    seen = []

    def spy(obs):
        seen.append(np.shape(obs["history"]))
        return pol(obs)

    spy.history_len = pol.history_len
    loop = DeploymentLoop(spy, StandInBackend(planar=True), LoopConfig(history_len=25))
    out = loop.tick()
    assert seen == [(25, 17)] and np.all(np.isfinite(out["tau"]))


def test_command_integrating_policy_shows_the_corrected_command():
    """omega.deploy.CommandIntegratingPolicy in the loop, around a stand-in policy whose velocity
    estimate is the command it is shown plus a bias b: v̂ − c = b − k_i·I, so the command it sees at
    policy step n is c − b (1 − (1 − k_i Δt)^(n − n_settle)) once settled (the closed form of
    tests/test_command_integrator.py's evaluator case). A policy keeping no estimate is refused."""
    from omega.control.command_integrator import CommandIntegratorConfig
    from omega.deploy import CommandIntegratingPolicy

    bias, c = np.array([0.1, -0.05]), np.array([0.2, 0.05])

    class Biased(Scripted):
        last_velocity = np.zeros(3)

        def __call__(self, obs):
            a = super().__call__(obs)
            self.last_velocity = np.array([obs["state"][11] + bias[0], obs["history"][0, 12] + bias[1], 0.0])
            return a

    inner = Biased([np.zeros(3)])
    cfg = CommandIntegratorConfig(gain_per_s=2.0, max_correction_mps=1.0, settle_s=0.2)
    pol = CommandIntegratingPolicy(inner, cfg, policy_hz=50.0)  # reads c from the loop's o_t
    q0 = TorqueMappingActions().initial_motor_target()
    loop = DeploymentLoop(pol, FakeBackend([{"q": q0}]), LoopConfig(), command=tuple(c), period=0.4)
    for _ in range(10 * 40):  # 40 policy steps at 10 PD ticks each
        loop.tick()
    seen = np.array([o["state"][11:13] for o in inner.seen])
    assert len(seen) == 40
    n = np.clip(np.arange(40) - 10, 0, None)  # settle_s = 0.2 s = 10 policy steps
    want = c - bias[None] * (1.0 - (1.0 - 2.0 * 0.02) ** n)[:, None]
    np.testing.assert_allclose(seen, want, atol=1e-5)
    assert all(np.allclose(o["history"][:, 11:13], o["state"][11:13]) for o in inner.seen)
    loop.reset()  # a new episode starts the integral from zero
    assert np.all(pol.integral == 0) and pol.steps == 0
    with pytest.raises(TypeError, match="last_velocity"):
        CommandIntegratingPolicy(Scripted([np.zeros(3)]))


@pytest.mark.slow
def test_command_integrating_policy_on_leg_odometry():
    """reference="odometry": the robot's base moves at v over a planted foot (motor angles from the
    closed-form IK^P, a fixed tilted and yawed attitude), the stand-in policy's own estimate is
    exactly the command it is shown, so only the odometry can move the loop: I grows by Δt (v − c)
    per policy step once settled (v in the heading frame), and last_reference is v."""
    from omega.control.command_integrator import CommandIntegratorConfig
    from omega.deploy import CommandIntegratingPolicy
    from omega.deploy.loop import rpy_to_quat
    from omega.kin.geometry import DEFAULT_LEG, nominal_foot_depth
    from omega.kin.parallel import solve_ik

    c, v_w, rpy = np.array([0.2, 0.05]), np.array([0.06, -0.03, 0.0]), np.array([0.02, -0.03, 0.1])
    cr, sr, cp, sp, cy, sy = (
        np.cos(rpy[0]),
        np.sin(rpy[0]),
        np.cos(rpy[1]),
        np.sin(rpy[1]),
        np.cos(rpy[2]),
        np.sin(rpy[2]),
    )
    rot = (
        np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    )
    foot_w = np.array([0.024, -0.012, -float(nominal_foot_depth(DEFAULT_LEG))])
    readings = []
    for tick in range(10 * 40 + 1):
        q, ws, rng = solve_ik(rot.T @ (foot_w - v_w * tick * FakeBackend.pd_dt), DEFAULT_LEG)
        assert bool(np.all(ws)) and bool(np.all(rng))
        readings.append({"q": np.asarray(q, np.float64), "quat": rpy_to_quat(*rpy), "qd": np.zeros(3)})

    class Exact(Scripted):
        last_velocity, last_contact = np.zeros(3), 1.0

        def __call__(self, obs):
            a = super().__call__(obs)
            self.last_velocity = np.array([obs["state"][11], obs["state"][12], 0.0])
            return a

    inner = Exact([np.zeros(3)])
    cfg = CommandIntegratorConfig(gain_per_s=2.0, max_correction_mps=1.0, settle_s=0.2)
    pol = CommandIntegratingPolicy(inner, cfg, policy_hz=50.0, reference="odometry")
    loop = DeploymentLoop(pol, FakeBackend(readings), LoopConfig(), command=tuple(c), period=0.4)
    for _ in range(10 * 40):
        loop.tick()
    v_yaw = np.array([cy * v_w[0] + sy * v_w[1], -sy * v_w[0] + cy * v_w[1]])
    np.testing.assert_allclose(pol.last_reference, v_yaw, atol=2e-3)
    seen = np.array([o["state"][11:13] for o in inner.seen])
    n = np.clip(np.arange(40) - 10, 0, None)
    np.testing.assert_allclose(seen, c - 2.0 * 0.02 * n[:, None] * (v_yaw - c)[None], atol=2e-3)
    with pytest.raises(ValueError, match="true velocity"):
        CommandIntegratingPolicy(inner, reference="true")

    # reference="blend": the bias follows v̂ − v_odo (v̂ = the command shown) from the first valid odometry step on
    inner = Exact([np.zeros(3)])
    pol = CommandIntegratingPolicy(inner, cfg, policy_hz=50.0, reference="blend")
    loop = DeploymentLoop(pol, FakeBackend(readings), LoopConfig(), command=tuple(c), period=0.4)
    for _ in range(10 * 40):
        loop.tick()
    shown = np.array([o["state"][11:13] for o in inner.seen])
    b, tau = np.zeros(2), pol.odometry_config.bias_time_constant_s
    for k in range(1, 40):  # step 0 has one measurement, no odometry yet
        b = b + 0.02 / tau * ((shown[k] - v_yaw) - b)
    np.testing.assert_allclose(np.asarray(pol.reference_state.blend.bias), b, atol=2e-3)
    assert np.abs(b).max() > 0.02


# --------------------------------------------------------------------------------------------
# Safe stops (fault injection): every stop ends in the backend's emergency stop, nothing sent after
# --------------------------------------------------------------------------------------------

UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
Q_NOM = np.full(3, 0.3)
DPS = math.pi / 180.0


def _readings(n, **at):
    """n ticks at the nominal pose; ``at[k] = dict`` overrides the reading of tick k onwards."""
    out, cur = [], {"q": Q_NOM.copy()}
    for k in range(n):
        cur = dict(cur, **at.get(f"t{k}", {}))
        out.append(cur)
    return out


class NanPolicy(Scripted):
    def __call__(self, obs):
        super().__call__(obs)
        return np.array([0.0, np.nan, 0.0]) if len(self.seen) >= 3 else np.zeros(3)


FAULTS = {
    # name: (readings, policy, expected stop, first stopping tick)
    "tilt": (_readings(20, t4={"quat": rpy_to_quat(math.radians(50.0), 0.0, 0.0)}), None, "tilt", 4),
    "joint_range": (_readings(20, t3={"q": np.array([0.3, math.radians(86.0), 0.3])}), None, "joint_range", 3),
    "nonfinite_sensor": (_readings(20, t2={"gyro": np.array([0.0, np.nan, 0.0])}), None, "nonfinite", 2),
    "nonfinite_action": (_readings(40), "nan", "nonfinite_action", 20),  # third policy call (ticks 0, 10, 20)
    "gyro_1e6": (_readings(20, t5={"gyro": np.array([1e6, 0.0, 0.0])}), None, "gyro_range", 5),
    "gyro_2001dps": (_readings(20, t5={"gyro": np.array([0.0, 0.0, -2001.0 * DPS])}), None, "gyro_range", 5),
    # an orientation that jumps by 1 rad: 1 rad over the 10 ms window = 100 rad/s > √3·2000 °/s
    "orientation_jump": (_readings(30, t6={"quat": rpy_to_quat(0.0, 0.0, 1.0)}), None, "orientation_rate", 10),
    # an encoder glitch of 0.2 rad within one 2 ms tick = 100 rad/s > 45 rad/s
    "encoder_jump": (_readings(20, t7={"q": np.array([0.3, 0.5, 0.3])}), None, "motor_speed", 7),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_every_stop_ends_in_the_backend_safe_state(fault):
    """Each fault, injected into the sensors or the policy, stops the loop at the tick computed by
    hand, through the backend's emergency stop (stop_reason set, once), with nothing sent on that
    tick or on any later one and the policy no longer called."""
    readings, pol, reason, tick = FAULTS[fault]
    policy = NanPolicy([np.zeros(3)]) if pol == "nan" else Scripted([np.zeros(3)])
    backend = FakeBackend(readings)
    loop = DeploymentLoop(policy, backend, LoopConfig())
    for _ in range(len(readings)):
        loop.tick()
    assert loop.stopped == reason and backend.stop_reason == reason
    assert len(backend.sent) == tick and backend.sent_after_stop == []
    assert loop.stop_time == pytest.approx(tick * backend.pd_dt)
    calls = len(policy.seen)
    loop.tick()
    assert backend.sent_after_stop == [] and len(policy.seen) == calls


def test_plausible_readings_do_not_stop():
    """Just inside every limit: a 1999 °/s gyro axis, an orientation turning at 50 rad/s about
    one axis (√3·2000 °/s ≈ 60.5 rad/s allowed), a motor at 44 rad/s."""
    n = 40
    dt = FakeBackend.pd_dt
    readings = [
        {
            "q": Q_NOM + np.array([44.0 * dt * k, 0.0, 0.0]),
            "gyro": np.array([1999.0 * DPS, 0.0, 0.0]),
            "quat": rpy_to_quat(0.0, 0.0, 50.0 * dt * k),
        }
        for k in range(n)
    ]
    backend = FakeBackend(readings)
    loop = DeploymentLoop(Scripted([np.zeros(3)]), backend, LoopConfig(joint_margin_rad=10.0, max_tilt_rad=math.pi))
    for _ in range(n):
        loop.tick()
    assert loop.stopped is None and len(backend.sent) == n


def test_backend_and_run_stops_are_safe_stops():
    """A stop the backend latches itself (a driver fault) and a ``run(stop_when=...)`` stop end the
    same way: stopped set, nothing sent afterwards."""

    class Faulting(FakeBackend):
        def step(self):
            super().step()
            if self.ticks == 6:
                self.stop_reason = "motor 2 reports fault 2 (over-current)"

    backend = Faulting(_readings(20))
    loop = DeploymentLoop(Scripted([np.zeros(3)]), backend, LoopConfig())
    log = loop.run(0.04)
    assert log["stopped"] == "backend: motor 2 reports fault 2 (over-current)"
    assert len(backend.sent) == 6 and backend.sent_after_stop == [] and log["ticks"] == 7
    backend = FakeBackend(_readings(20))
    loop = DeploymentLoop(Scripted([np.zeros(3)]), backend, LoopConfig())
    log = loop.run(
        0.04,
        truth=lambda: {"time_s": backend.ticks * backend.pd_dt},
        stop_when=lambda tr: "fall" if tr["time_s"] > 0.0069 else None,
    )
    assert log["stopped"] == "fall" and backend.stop_reason == "fall" and len(backend.sent) == 4
    assert backend.sent_after_stop == []


class FakeMotors:
    """A MotorBackend without a bus: records every MIT command and the enable state."""

    def __new__(cls):
        from omega.deploy.ak60 import MotorBackend, MotorStates

        class _Motors(MotorBackend):
            def __init__(self):
                self.enabled, self.commands = True, []

            def enable(self):
                self.enabled = True
                return self.read_states()

            def disable(self):
                self.enabled = False

            def zero(self):
                return self.read_states()

            def read_states(self):
                n = 3
                return MotorStates(
                    q=Q_NOM.copy(),
                    qd=np.zeros(n),
                    tau=np.zeros(n),
                    temperature=np.zeros(n),
                    error=np.zeros(n, np.int64),
                    stamp=np.zeros(n),
                    fresh=np.ones(n, bool),
                )

            def send_mit(self, commands):
                if not self.enabled:
                    raise AssertionError("command to a disabled motor")
                self.commands.append(list(commands))
                return self.read_states()

        return _Motors()


@pytest.mark.parametrize("fault", ["tilt", "gyro_1e6", "nonfinite_action"])
def test_loop_stop_disables_the_robot(fault):
    """On the robot backend a loop-level stop (tilt, an impossible gyro reading, a NaN action)
    commands zero torque, disables the motors and sets the robot's stop_reason; later ticks send no
    frame."""
    from omega.deploy.ak60 import RobotBackend
    from omega.deploy.imu import FakeImu

    clock = itertools.count()
    now = lambda: 0.002 * next(clock)  # noqa: E731
    rpy = (math.radians(50.0), 0.0, 0.0) if fault == "tilt" else (0.0, 0.0, 0.0)
    gyro = (1e6, 0.0, 0.0) if fault == "gyro_1e6" else (0.0, 0.0, 0.0)
    imu = FakeImu(
        source=lambda t: (rpy if t > 0.01 else (0.0, 0.0, 0.0), gyro if t > 0.01 else (0.0, 0.0, 0.0)),
        clock=now,
        max_age_s=1.0,
    )
    motors = FakeMotors()
    robot = RobotBackend(motors, imu, pd_dt=0.002, realtime=False, clock=now)
    policy = NanPolicy([np.zeros(3)]) if fault == "nonfinite_action" else Scripted([np.zeros(3)])
    loop = DeploymentLoop(policy, robot, LoopConfig())
    log = loop.run(0.2)
    expected = {"tilt": "tilt", "gyro_1e6": "gyro_range", "nonfinite_action": "nonfinite_action"}[fault]
    assert log["stopped"] == expected and robot.stop_reason == expected and not motors.enabled
    last = motors.commands[-1]
    assert all(c.torque == 0.0 and c.kp == 0.0 and c.kd == 0.0 for c in last)  # the zero-torque command
    n = len(motors.commands)
    for _ in range(3):
        loop.tick()
    assert len(motors.commands) == n


def test_backend_protocol_is_checked():
    class NoStop:
        pd_dt = 0.002

        def read_sensors(self): ...

        def send_torques(self, tau): ...

        def step(self): ...

    with pytest.raises(TypeError, match="lacks stop_reason, reset, emergency_stop"):
        DeploymentLoop(Scripted([np.zeros(3)]), NoStop(), LoopConfig())


def test_reset_resets_the_backend_and_log_times_follow_truth():
    """``DeploymentLoop.reset`` restarts the stand-in: a second episode repeats the first exactly
    (ideal sensors), and ``truth/time_s`` is the loop time plus one PD tick in both."""
    backend = StandInBackend(planar=True, motor=MotorModelConfig(delay_ticks=1))
    loop = DeploymentLoop(Scripted([np.array([0.4, -0.3, 0.2])]), backend, LoopConfig())
    first = loop.run(0.2, truth=backend.truth)
    loop.reset()
    assert backend.ticks == 0
    second = loop.run(0.2, truth=backend.truth)
    for log in (first, second):
        np.testing.assert_allclose(log["truth/time_s"], log["t"] + backend.pd_dt, atol=1e-12)
        np.testing.assert_allclose(log["t"], np.arange(100) * backend.pd_dt, atol=1e-12)
    np.testing.assert_array_equal(first["truth/base_pos"], second["truth/base_pos"])
    np.testing.assert_array_equal(first["tau"], second["tau"])


def test_motor_convention_is_a_loop_option():
    """A stand-in whose motors report and take another convention (directions and zero offsets,
    as a real robot's may), driven with the same mapping in LoopConfig, moves exactly as the
    model-convention stand-in under the identity mapping; without the mapping it does not."""
    d, o = (-1.0, 1.0, -1.0), (0.1, -0.2, 0.05)
    raw = np.array([0.5, -0.4, 0.2])

    def episode(backend_map, loop_map):
        b = StandInBackend(
            planar=True,
            motor=MotorModelConfig.ideal(),
            motor_directions=backend_map[0],
            motor_offsets_rad=backend_map[1],
        )
        cfg = LoopConfig(motor_directions=loop_map[0], motor_offsets_rad=loop_map[1], max_tilt_rad=math.pi)
        return DeploymentLoop(Scripted([raw]), b, cfg).run(0.3, truth=b.truth)

    ident = ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    ref, mapped, wrong = episode(ident, ident), episode((d, o), (d, o)), episode((d, o), ident)
    np.testing.assert_allclose(mapped["truth/motor_pos"], ref["truth/motor_pos"], atol=1e-9)
    np.testing.assert_allclose(mapped["q"], ref["q"], atol=1e-9)
    assert np.max(np.abs(wrong["truth/motor_pos"][-1] - ref["truth/motor_pos"][-1])) > 0.05
    with pytest.raises(ValueError, match="motor_directions"):
        LoopConfig(motor_directions=(1.0, 0.5, 1.0)).validate()


def test_imu_mounting_tilt_rotates_the_readings():
    """A sensor mounted rolled by 3°: an upright body reads roll 3°, and a body yaw rate ω_z reads
    (0, ω_z sin 3°, ω_z cos 3°) in the sensor frame (R_x(3°)ᵀ by hand)."""
    from omega.deploy.loop import quat_to_rpy

    a = math.radians(3.0)
    mm = MotorModel(dataclasses.replace(MotorModelConfig.ideal(), imu_mount_rpy_rad=(a, 0.0, 0.0)))
    quat, gyro = mm.imu(UPRIGHT, np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(quat_to_rpy(quat), [a, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(gyro, [0.0, 2.0 * math.sin(a), 2.0 * math.cos(a)], atol=1e-12)
