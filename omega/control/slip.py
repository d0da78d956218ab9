"""The SLIP baseline: a model-based hopping controller with the spring-loaded-inverted-pendulum
assumptions (the public OMEGA MATLAB simulation, as ../shared/reference/omega_robot.md describes it),
run through the SAME environment physics as the learned policy.

Controller (:func:`slip_control`, pure and jittable over :class:`SlipState`). Every PD period
(the env's ``pd_hz``, 200 Hz by default) it reads only what the robot measures — motor angles q^P
and velocities q̇^P (encoders), IMU roll/pitch/yaw and body angular velocity, and its own clock —
and outputs motor torques τ^P:

* leg state from the kinematics: foot p = FK^P(q^P) in the leg frame, ṗ = J^P q̇^P (J^P as
  :func:`omega.kin.jacobian`, at the measured motor angles), leg length l = |p|, rate l̇ = u·ṗ;
* flight/stance state machine from the leg compression L0 − l: touchdown when the compression
  exceeds ``touchdown_compression_m`` after at least ``min_flight_s`` in flight, lift-off when it
  falls below ``liftoff_compression_m`` while the leg extends, after at least ``min_stance_s``;
* velocity estimate (how a robot without a velocity sensor does it): in stance the foot is fixed
  on the ground, so the hip velocity is v = −d/dt(R p) = −R(ω × p + ṗ) (R the IMU tilt, heading
  frame). A first-order observer predicts v with the commanded leg force (the ground pushes the
  robot with −R F on a light leg, plus gravity) and corrects toward that measurement with time
  constant ``velocity_filter_s``, so the estimate has no filter lag. In flight it is propagated
  ballistically (horizontal constant, vertical −g). Hip height: −(R p)_z in stance, integrated in
  flight. Position: odometry (the estimate integrated), used by the position-hold loop;
* stance: virtual leg spring F = k (L0 − l) − c l̇ along the leg; during the extension half of
  stance (l̇ > 0) an energy-pumping force k_E (E_des − E) along the leg, with the SLIP energy
  E = ½ m |v|² + m g h + ½ k (L0 − l)² and E_des = m g h_apex + ½ m |v_des|²; attitude PD
  τ_body = −kp (roll, pitch) − kd (ω_x, ω_y) applied as a hip torque (a foot force ⊥ the leg);
* flight: a length PD holds the leg at L0 (softer and better damped than the stance spring: the
  leg is light and the command may be delayed by the episode latency); Raibert foot placement,
  foot offset ``T_stance/2 · v − k_r (v_des − v)`` in the gravity-aligned heading frame
  (T_stance = measured duration of the previous stances, filtered), with the desired speed from
  a position loop ``v_des = v_cmd + k_p (x_hold − x̂)``; the leg angle is driven there by a
  hip-torque PD (kp, kd) on the absolute leg angle (the MATLAB model moves a massless leg
  kinematically; here the hip torque's reaction also turns the body);
* foot forces to motor torques τ^P = (J^P)ᵀ F, clipped by the AK60-6 envelope at the measured
  motor speed.

Physics (:func:`slip_substep`, :func:`slip_step`): the env's own PD substep loop, with the SLIP
torques in place of the PD: at every substep q^P, q̇^P from the template state, the torque
command (delayed by the episode's sampled latency, in PD periods, like the policy's targets),
the AK60-6 envelope with the episode's motor strength, τ^S = (J^S)ᵀ(J^P)⁻ᵀτ^P into the template
joints, ``mjx.step`` on the episode's randomized model. Observation, failure detection and pushes
are the env's (``env._observe``, ``env._push``), so evaluation code reads the same ``info``.

Deviations from the reference numbers (measured on this model, 2D mode, flat ground):
* energy-pumping gain 30 N/J instead of 5: with k_E = 5 and the virtual damper c = 10 the robot
  loses more energy per hop (damper, leg touchdown impact, soft contact) than the pump restores;
  it makes 2 low hops (apex ≈ 0.48 m) and falls within about 1 s. (The MATLAB stance model applies
  no damping at all; ``damping_n_s_m=0`` with k_E = 5 does hop, apex ≈ 0.54 m, but 2–3 of 5
  randomized episodes fall within 4 s.)
* flight leg-length PD (300 N/m, 12 N·s/m), the debounce times, thresholds and filters: not in
  the reference (its leg is massless); chosen as named in :class:`SlipConfig`.

Frames: leg frame = body frame at the hip-plane centre, z up (omega.kin); "heading frame" =
world rotated by the IMU yaw (gravity-aligned), where velocities, commands and foot offsets live.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from omega.kin import (
    DEFAULT_LEG,
    ParallelLeg,
    fk_unchecked,
    ik_jacobian,
    parallel_to_serial_torque,
    serial_to_parallel,
)
from omega.physics import robot as rb
from omega.physics.env import _quat_to_rpy

GRAVITY_M_S2 = 9.81

# Latency buffer length: the env samples latency_substeps and torque_delay_substeps in inclusive
# integer ranges; SLIP's torque command (no target to be late) is delayed by their sum, up to this
# many PD periods (chosen: above the env's default maxima, 2 + 0).
MAX_LATENCY_SUBSTEPS = 4


@dataclasses.dataclass(frozen=True)
class SlipConfig:
    """Gains and thresholds of the SLIP controller. Sources: ``ref`` = omega_robot.md ("SLIP
    baseline", the public MATLAB simulation), ``chosen`` = ours (not published)."""

    # virtual leg spring (ref)
    rest_length_m: float = 0.46  # ref: L0
    stiffness_n_m: float = 800.0  # ref: k
    damping_n_s_m: float = 10.0  # ref: c
    # flight: the MATLAB leg is massless and sits at L0; here the leg has mass (~0.2 kg at the
    # foot) and the torque command is delayed by up to 2 PD periods (10 ms), with which the ref
    # spring (k 800, c 10) on the light leg is at its stability limit (oscillates, false touchdowns).
    # Chosen: a softer, better damped length hold in flight (phase margin ~30° at 10 ms delay).
    flight_length_kp_n_m: float = 300.0  # chosen
    flight_length_kd_n_s_m: float = 12.0  # chosen
    # energy pumping in the extension half of stance (ref: gain 5, apex 0.55 m)
    # ref: "gain 5" [N of leg force per J of energy error]; chosen 30: with 5 the losses win and the
    # robot stops hopping after 2 hops (see the module docstring, "Deviations")
    pump_gain_n_per_j: float = 30.0
    apex_height_m: float = 0.55  # ref: desired apex height (hip above the ground)
    max_pump_force_n: float = 60.0  # chosen: bound on |pumping force|
    # attitude PD through hip torques in stance (ref)
    attitude_kp: float = 5.0  # ref [N·m/rad]
    attitude_kd: float = 1.0  # ref [N·m·s/rad]
    # Raibert foot placement in flight (ref)
    raibert_gain_s: float = 0.05  # ref: k_r [m per m/s]
    position_gain: float = 0.3  # ref: v_des = v_cmd + gain · position error [1/s]
    placement_kp: float = 10.0  # ref: hip-torque PD on the leg angle [N·m/rad]
    placement_kd: float = 1.0  # ref [N·m·s/rad]
    hold_position: bool = True  # position loop on (position hold around the start point)
    max_speed_m_s: float = 0.5  # chosen: clip of the desired speed
    max_foot_offset_m: float = 0.15  # chosen: clip of the Raibert offset (inside the workspace)
    # robot model used by the controller (nominal, not the episode's randomized one)
    mass_kg: float = rb.TOTAL_MASS_KG  # ref: 2.73 kg
    leg: ParallelLeg = DEFAULT_LEG  # ref: nominal 3-RSR geometry
    # state machine (chosen)
    touchdown_compression_m: float = 0.008  # chosen: L0 − l above this in flight = touchdown
    liftoff_compression_m: float = 0.004  # chosen: below this while extending = lift-off
    min_flight_s: float = 0.04  # chosen: debounce
    min_stance_s: float = 0.04  # chosen: debounce
    # estimation (chosen)
    velocity_filter_s: float = 0.02  # chosen: stance observer's correction time constant [s]
    stance_duration_filter: float = 0.5  # chosen: weight of the newest stance in T̂_stance
    sensor_noise: bool = True  # apply the env's sensor-noise model to q^P, rpy, ω (as the policy sees)

    @property
    def spring_stance_s(self) -> float:
        """Half period of the mass–spring, π sqrt(m/k) [s]: the initial T_stance estimate."""
        return math.pi * math.sqrt(self.mass_kg / self.stiffness_n_m)


@struct.dataclass
class SlipState:
    """Controller state (all estimates are the controller's own, from measurements only)."""

    stance: jnp.ndarray  # () 1.0 in stance, 0.0 in flight
    phase_time: jnp.ndarray  # () time in the current phase [s]
    time: jnp.ndarray  # () clock [s]
    vel: jnp.ndarray  # (3,) hip velocity estimate, heading frame [m/s]
    height: jnp.ndarray  # () hip height above the ground estimate [m]
    pos: jnp.ndarray  # (3,) odometry position relative to the start, world axes [m]
    hold: jnp.ndarray  # (3,) position to hold, same frame [m]
    stance_duration: jnp.ndarray  # () filtered stance duration [s]
    hops: jnp.ndarray  # () int: lift-offs so far
    apex: jnp.ndarray  # () highest estimated height in the current/last flight [m]
    v_des: jnp.ndarray  # (2,) desired speed (heading frame) of the last update [m/s]
    tau_cmd: jnp.ndarray  # (3,) last commanded motor torques [N·m]
    force: jnp.ndarray  # (3,) foot force of the last torque command, heading frame [N] (velocity observer)
    tau_buf: jnp.ndarray  # (MAX_LATENCY_SUBSTEPS + 1, 3) command history, newest first
    rng: jnp.ndarray


def slip_init(key: jnp.ndarray, cfg: SlipConfig = SlipConfig(), standing: bool = False) -> SlipState:
    """Initial controller state: at rest, holding the start point; in flight (the env's reset drops
    the robot from a few cm), or in stance with ``standing`` (foot on the ground at the start)."""
    z3 = jnp.zeros(3)
    return SlipState(
        stance=jnp.float32(1.0 if standing else 0.0),
        phase_time=jnp.float32(0.0),
        time=jnp.float32(0.0),
        vel=z3,
        height=jnp.float32(cfg.apex_height_m),
        pos=z3,
        hold=z3,
        stance_duration=jnp.float32(cfg.spring_stance_s),
        hops=jnp.int32(0),
        apex=jnp.float32(0.0),
        v_des=jnp.zeros(2),
        tau_cmd=z3,
        force=z3,
        tau_buf=jnp.zeros((MAX_LATENCY_SUBSTEPS + 1, 3)),
        rng=key,
    )


# ---------------------------------------------------------------------------------- helpers


def _rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def leg_jacobian(q: jnp.ndarray, leg: ParallelLeg = DEFAULT_LEG) -> jnp.ndarray:
    """J^P = ∂x/∂q = (∂IK^P/∂x)⁻¹ at x = FK^P(q), the closed form of :func:`omega.kin.jacobian`
    (equal to it inside the motor range, tests/test_slip.py) but without its motor-range check:
    a measured angle a little outside the range (sensor noise) must not give NaN torques."""
    x, _ = fk_unchecked(q, leg)
    return jnp.linalg.inv(ik_jacobian(x, leg))


def torques_from_foot_force(
    force: jnp.ndarray, q: jnp.ndarray, qd: jnp.ndarray, leg: ParallelLeg = DEFAULT_LEG, strength=1.0
) -> jnp.ndarray:
    """τ^P = (J^P)ᵀ F for a foot force F (leg frame, the force the leg exerts on the foot) [N],
    clipped by the AK60-6 speed–torque envelope at motor speeds ``qd``."""
    tau = leg_jacobian(q, leg).T @ force
    return rb.clip_motor_torque(tau, qd, strength)


def raibert_foot_offset(v: jnp.ndarray, v_des: jnp.ndarray, stance_duration, gain) -> jnp.ndarray:
    """Raibert foot placement: offset of the foot ahead of the hip, T_stance/2 · v − k_r (v_des − v)
    [m] (heading frame, per horizontal axis). Forward speed puts the foot forward."""
    return 0.5 * stance_duration * v - gain * (v_des - v)


# ---------------------------------------------------------------------------------- controller


def slip_control(cfg: SlipConfig, st: SlipState, q, qd, rpy, omega, command, dt) -> Tuple[jnp.ndarray, SlipState]:
    """One controller update from measurements.

    Args:
      cfg: the gains.
      st: controller state.
      q, qd: measured motor angles (3,) [rad] and velocities (3,) [rad/s].
      rpy: IMU roll, pitch, yaw (3,) [rad]; omega: IMU body angular velocity (3,) [rad/s].
      command: commanded speed (2,) [m/s] in the heading frame (position hold adds to it).
      dt: controller period [s].
    Returns:
      ``(tau_p, new_state)``: motor torques (3,) [N·m] inside the nominal AK60-6 envelope.
    """
    L0, k, c, m, g = cfg.rest_length_m, cfg.stiffness_n_m, cfg.damping_n_s_m, cfg.mass_kg, GRAVITY_M_S2
    r_tilt = _rot_y(rpy[1]) @ _rot_x(rpy[0])  # body → heading frame
    r_yaw = _rot_z(rpy[2])
    foot, _ = fk_unchecked(q, cfg.leg)
    jac = leg_jacobian(q, cfg.leg)
    foot_dot = jac @ qd
    length = jnp.maximum(jnp.linalg.norm(foot), 1e-3)
    u = foot / length
    l_dot = u @ foot_dot
    compression = L0 - length

    # ---- state machine
    stance = st.stance > 0.5
    # touchdown only while the (ballistic) estimate says the hip is descending: the leg's own
    # rebound after lift-off also compresses it briefly
    touchdown = (
        (~stance)
        & (compression > cfg.touchdown_compression_m)
        & (st.phase_time >= cfg.min_flight_s)
        & (st.vel[2] < 0.0)
    )
    liftoff = stance & (compression < cfg.liftoff_compression_m) & (l_dot > 0.0) & (st.phase_time >= cfg.min_stance_s)
    new_stance = jnp.where(touchdown, True, jnp.where(liftoff, False, stance))
    beta = cfg.stance_duration_filter
    stance_duration = jnp.where(liftoff, (1.0 - beta) * st.stance_duration + beta * st.phase_time, st.stance_duration)
    phase_time = jnp.where(touchdown | liftoff, 0.0, st.phase_time + dt)

    # ---- velocity / height / position estimate
    foot_h = r_tilt @ foot
    v_meas = -(r_tilt @ (jnp.cross(omega, foot) + foot_dot))  # stance: the foot is fixed on the ground
    alpha = dt / (cfg.velocity_filter_s + dt)
    gravity = jnp.array([0.0, 0.0, -g])
    # stance observer: predict with the commanded leg force (the ground pushes back with −F on a
    # light leg), correct with the kinematic measurement; flight: ballistic
    vel_pred = st.vel + (jnp.where(stance, -st.force / m, 0.0) + gravity) * dt
    vel_stance = vel_pred + alpha * (v_meas - vel_pred)
    vel_flight = st.vel + gravity * dt
    vel = jnp.where(new_stance, vel_stance, vel_flight)
    height = jnp.where(new_stance, -foot_h[2], st.height + vel[2] * dt)
    pos = st.pos + (r_yaw @ vel) * dt
    apex = jnp.where(liftoff, height, jnp.where(new_stance, st.apex, jnp.maximum(st.apex, height)))

    # ---- desired speed: command plus the position loop (heading frame)
    v_des = jnp.asarray(command, jnp.float32)
    if cfg.hold_position:
        err_h = r_yaw.T @ (st.hold - pos)
        v_des = v_des + cfg.position_gain * err_h[:2]
    v_des = jnp.clip(v_des, -cfg.max_speed_m_s, cfg.max_speed_m_s)

    # ---- leg spring and energy pumping (along the leg)
    f_spring = jnp.where(
        new_stance,
        k * compression - c * l_dot,
        cfg.flight_length_kp_n_m * compression - cfg.flight_length_kd_n_s_m * l_dot,
    )
    energy = 0.5 * m * jnp.sum(vel**2) + m * g * height + 0.5 * k * jnp.maximum(compression, 0.0) ** 2
    energy_des = m * g * cfg.apex_height_m + 0.5 * m * jnp.sum(v_des**2)
    pump = jnp.clip(cfg.pump_gain_n_per_j * (energy_des - energy), -cfg.max_pump_force_n, cfg.max_pump_force_n)
    pump = jnp.where(new_stance & (l_dot > 0.0) & (compression > 0.0), pump, 0.0)
    f_axial = (f_spring + pump) * u

    # ---- stance: attitude PD as a hip torque on the body, τ_body = −p × F  ⇒  F = p × τ_body / l²
    tau_body = jnp.array(
        [
            -cfg.attitude_kp * rpy[0] - cfg.attitude_kd * omega[0],
            -cfg.attitude_kp * rpy[1] - cfg.attitude_kd * omega[1],
            0.0,
        ]
    )
    f_att = jnp.cross(foot, tau_body) / length**2

    # ---- flight: Raibert placement, PD on the absolute leg angle; torque on the leg τ = p × F
    offset = raibert_foot_offset(vel[:2], v_des, stance_duration, cfg.raibert_gain_s)
    norm = jnp.linalg.norm(offset)
    offset = offset * jnp.minimum(1.0, cfg.max_foot_offset_m / jnp.maximum(norm, 1e-9))
    p_des_h = jnp.concatenate([offset, -jnp.sqrt(L0**2 - jnp.sum(offset**2))[None]])
    d_h = p_des_h / L0
    u_h = r_tilt @ u
    angle_err_h = jnp.cross(u_h, d_h)  # rotation axis × sin(angle) from the leg to the target
    w_leg_h = r_tilt @ (omega + jnp.cross(foot, foot_dot) / length**2)
    w_leg_h = w_leg_h - (w_leg_h @ u_h) * u_h
    tau_leg_h = cfg.placement_kp * angle_err_h - cfg.placement_kd * w_leg_h
    tau_leg = r_tilt.T @ tau_leg_h
    f_place = jnp.cross(tau_leg, foot) / length**2

    force = f_axial + jnp.where(new_stance, f_att, f_place)
    tau = rb.clip_motor_torque(jac.T @ force, qd, 1.0)
    tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, 0.0)
    force_applied = jnp.linalg.solve(jac.T, tau)  # the foot force the clipped torques give

    new = st.replace(
        stance=new_stance.astype(jnp.float32),
        phase_time=phase_time,
        time=st.time + dt,
        vel=vel,
        height=height,
        pos=pos,
        stance_duration=stance_duration,
        hops=st.hops + liftoff.astype(jnp.int32),
        apex=apex,
        v_des=v_des,
        tau_cmd=tau,
        force=jnp.where(new_stance & jnp.all(jnp.isfinite(force_applied)), r_tilt @ force_applied, 0.0),
    )
    return tau, new


# ---------------------------------------------------------------------------------- physics


def _measure(env, data, params, key, cfg: SlipConfig):
    """What the robot measures: motor angles/velocities (encoders) and IMU, with the env's noise
    model; plus the true parallel state for the physics. Velocities q̇^P are taken noise-free
    (the env's noise model has no velocity term)."""
    qs, qds = env.serial_state(data.qpos, data.qvel)
    pst = serial_to_parallel(qs, qds, params.leg)
    _, quat, _, ang = env.base_pose(data.qpos, data.qvel)
    rpy = _quat_to_rpy(quat)
    q = pst.q
    if cfg.sensor_noise:
        n, s = env.config.noise, params.noise_scale
        kq, kr, kw = jax.random.split(key, 3)
        q = q + s * n.motor_pos_rad * jax.random.normal(kq, (3,))
        rpy = rpy + s * n.rpy_rad * jax.random.normal(kr, (3,))
        ang = ang + s * n.ang_vel_rad_s * jax.random.normal(kw, (3,))
        if env.index.planar:  # the 2D mode has no roll or yaw to measure
            rpy = rpy * jnp.array([0.0, 1.0, 0.0])
            ang = ang * jnp.array([0.0, 1.0, 0.0])
    return pst, q, pst.qd, rpy, ang


def slip_substep(env, cfg: SlipConfig, model, data, params, ctrl: SlipState):
    """One PD period: measure, control, delay by the episode's latency and motor delay, motor envelope, torque map,
    ``mjx.step``. ``model`` is the episode's randomized mjx model. Returns
    ``(data, ctrl, tau_p_applied, leg_valid)``."""
    key, k_meas = jax.random.split(ctrl.rng)
    pst, q, qd, rpy, ang = _measure(env, data, params, k_meas, cfg)
    tau_cmd, ctrl = slip_control(cfg, ctrl, q, qd, rpy, ang, params.command, env.config.physics_dt)
    buf = jnp.concatenate([tau_cmd[None], ctrl.tau_buf[:-1]], axis=0)
    lat = jnp.clip(params.latency + params.torque_delay, 0, MAX_LATENCY_SUBSTEPS)
    tau_p = rb.clip_motor_torque(buf[lat], pst.qd, params.motor_strength)  # same envelope as the env's PD path
    data = env.apply_leg_torque_and_step(model, data, parallel_to_serial_torque(tau_p, pst))
    return data, ctrl.replace(tau_buf=buf, rng=key), tau_p, pst.valid


def slip_step(env, env_state, ctrl_state: SlipState, ctrl_cfg: SlipConfig = SlipConfig()):
    """One control step of the env (``n_substeps`` PD periods) with the SLIP controller in place of
    the policy and its PD. Pure (jit with ``env`` and ``ctrl_cfg`` closed over or static; vmap over
    environments). Returns ``(env_state, ctrl_state)``; ``env_state.info`` has the same keys as
    :meth:`HopperEnv.step_no_reset` (``failure`` uses the env's criteria); no auto-reset, reward 0."""
    cfg = env.config
    params = env_state.params
    model = env.episode_model(params)
    k_push, k_obs, k_next = jax.random.split(env_state.rng, 3)
    data, pushed = env._push(env_state.data, env_state, k_push)

    def body(carry, _):
        d, cs = carry
        d, cs, tau_p, valid = slip_substep(env, ctrl_cfg, model, d, params, cs)
        return (d, cs), (tau_p, valid)

    (data, ctrl_state), (taus, valid) = jax.lax.scan(body, (data, ctrl_state), None, length=cfg.n_substeps)
    leg_valid = jnp.all(valid)
    step_count = env_state.step_count + 1
    obs_t, priv, est_target, ex = env._observe(data, params, step_count, env_state.prev_target, taus[-1], pushed, k_obs)
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)) & jnp.all(jnp.isfinite(obs_t))
    failure = env.failed(ex, leg_valid, finite)
    timeout = step_count >= cfg.episode_steps
    obs, history, info = env.finish_step(env_state, obs_t, priv, est_target, ex, failure, timeout, finite)
    env_state = env_state.replace(
        data=data,
        obs=obs,
        reward=jnp.float32(0.0),
        done=(failure | timeout).astype(jnp.float32),
        info=info,
        step_count=step_count,
        history=history,
        rng=k_next,
    )
    return env_state, ctrl_state


def make_slip_step(env, ctrl_cfg: SlipConfig = SlipConfig()) -> Callable:
    """``step(env_state, ctrl_state) -> (env_state, ctrl_state)`` with ``env`` and the config bound
    (jit or vmap it)."""

    def step(env_state, ctrl_state):
        return slip_step(env, env_state, ctrl_state, ctrl_cfg)

    return step
