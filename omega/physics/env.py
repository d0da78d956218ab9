"""The MJX hopping environment on the serial template, with the paper's torque-mapped PD.

One environment's ``reset(key)`` and ``step(state, action)`` are pure functions over
:class:`EnvState` (jit and vmap them). Inside one 50 Hz step, at every physics substep (the PD
rate): q^P, q̇^P from the serial state through :mod:`omega.kin`, the PD in parallel space on the
desired motor angles, the AK60-6 envelope on τ^P, then τ^S = (J^S)ᵀ(J^P)⁻ᵀτ^P into the template
joints. The policy never sees serial quantities.

Frames: world z up. "Yaw frame" = the world frame rotated by the base yaw (velocities, commands).
Observation o_t (17): motor angles q^P (3) [rad], base roll/pitch/yaw (3) [rad], base angular
velocity in the body frame (3) [rad/s], cos φ, sin φ, command v_x, v_y in the yaw frame [m/s],
gait period T [s], previous motor targets a_{t−1} (3) [rad]. The sensed entries are what the
sensors report (:meth:`HopperEnv.measure`: encoder noise and counts, an IMU tilted on its mount,
white noise).

``info["vel_mean"]`` (2) [m/s, yaw frame]: a running mean of the base's horizontal velocity,
v̄ ← v̄ + (Δt/T)(v_xy − v̄) each control step (time constant = the commanded period T, zero at
reset); the reward term ``tracking_mean_lin_vel`` scores it against the command. With
``EnvConfig.critic_vel_mean`` it is also the last 2 entries of the privileged state
(``env.privileged_size`` = PRIVILEGED_SIZE + 2).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from omega.agents.config import CURRICULUM_INFO_KEY
from omega.kin import (
    DEFAULT_TEMPLATE,
    ParallelLeg,
    PDGains,
    ik_jacobian,
    parallel_to_serial_torque,
    serial_fk,
    serial_jacobian,
    serial_to_parallel,
    torque_map,
)
from omega.kin.geometry import DEFAULT_LEG
from omega.kin.parallel import fk, solve_ik
from omega.kin.serial import serial_ik
from omega.physics import robot as rb
from omega.physics.config import (
    EVENT_TERMS,
    UNIT_METRIC_PREFIX,
    EnvConfig,
    RandomizationConfig,
    validate,
    warp_naconmax,
)
from omega.physics.mirror import hopper_mirror
from omega.physics.template_model import NOMINAL_LENGTH_M, build_template_model
from omega.physics.terrain import build_heightfield, height_at

OBS_SIZE = 17
OBS_MOTOR_POS = slice(0, 3)  # measured motor angles q^P [rad] in o_t
OBS_RPY = slice(3, 6)  # measured base roll, pitch, yaw [rad] in o_t
OBS_COMMAND_PERIOD = slice(11, 14)  # v_x, v_y [m/s], T [s] in o_t (and in the privileged state's o_t part)
OBS_COMMAND = slice(OBS_COMMAND_PERIOD.start, OBS_COMMAND_PERIOD.start + 2)  # v_x, v_y [m/s] alone
PRIVILEGED_SIZE = 26  # without EnvConfig.critic_vel_mean (+2 with it): see env.privileged_size
VEL_MEAN_SIZE = 2  # info["vel_mean"]: v̄_x, v̄_y [m/s, yaw frame]
ESTIMATOR_TARGET_SIZE = 4
ACTION_SIZE = 3
CONTACT_TOLERANCE_M = 0.002  # chosen: foot counts as touching within 2 mm of the ground


@struct.dataclass
class EpisodeParams:
    """Everything sampled once per episode (domain randomization, command, terrain tile, push)."""

    body_mass: jnp.ndarray  # (nbody,) [kg]
    body_ipos: jnp.ndarray  # (nbody, 3) CoM in the body frame [m]
    body_inertia: jnp.ndarray  # (nbody, 3) principal moments of inertia [kg·m²]
    dof_armature: jnp.ndarray  # (nv,) [kg·m² | kg]
    dof_damping: jnp.ndarray  # (nv,) [N·m·s/rad | N·s/m]
    geom_friction: jnp.ndarray
    geom_solref: jnp.ndarray  # (ngeom, 2) contact softness: time constant [s], damping ratio
    motor_strength: jnp.ndarray  # (3,)
    kp: jnp.ndarray  # (3,) [N·m/rad]
    kd: jnp.ndarray  # (3,) [N·m·s/rad]
    latency: jnp.ndarray  # () int, PD periods the policy's target arrives late
    torque_delay: jnp.ndarray  # () int, PD periods between the PD's torque and the motor's
    noise_scale: jnp.ndarray  # ()
    imu_tilt: jnp.ndarray  # (2,) [rad] IMU mounting tilt: roll about body x, then pitch about y (see imu_mount_quat)
    leg: ParallelLeg
    command: jnp.ndarray  # (2,) [m/s] yaw frame
    period: jnp.ndarray  # () [s]
    origin: jnp.ndarray  # (3,) start point on the terrain, world [m]
    friction_value: jnp.ndarray  # () sampled friction (privileged)
    mass_scale: jnp.ndarray  # () base mass scale (privileged)


@struct.dataclass
class EnvState:
    """State of one environment. ``obs``, ``reward``, ``done``, ``metrics``, ``info`` follow the
    brax convention; the rest is internal."""

    data: mjx.Data
    obs: dict
    reward: jnp.ndarray
    done: jnp.ndarray
    metrics: dict
    info: dict
    params: EpisodeParams
    step_count: jnp.ndarray
    prev_target: jnp.ndarray  # (3,) motor targets of the previous step [rad]
    # (K, 3) the motor torques τ^P [N·m] the PD commanded in the last K PD periods, newest first
    # (K = the largest torque delay, at least 1; see delay_line); zeros at reset, as the stand-in's
    # delay line starts
    tau_queue: jnp.ndarray
    history: jnp.ndarray  # (H, 17) observations, newest last
    rng: jnp.ndarray


def _quat_to_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _quat_to_rpy(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


def _rpy_to_quat(roll, pitch, yaw):
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return jnp.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def _quat_mul(a, b):
    """Hamilton product of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def imu_mount_quat(tilt):
    """Orientation (w, x, y, z) of the IMU in the base frame for a mounting tilt ``tilt`` (2,)
    [rad]: R_BS = R_y(tilt[1]) R_x(tilt[0]) (roll-pitch-yaw with yaw 0)."""
    return _rpy_to_quat(tilt[0], tilt[1], 0.0 * tilt[0])


def delay_line(queue: jnp.ndarray, command: jnp.ndarray, delay: jnp.ndarray):
    """One PD period of a motor-delay line: ``command`` (3,) enters, the command ``delay`` periods
    old leaves (``delay`` ≤ K). ``queue`` (K, 3): the last K commands, newest first. Returns
    ``(command applied, queue)``."""
    line = jnp.concatenate([command[None], queue])  # line[j]: commanded j periods ago
    return line[delay], line[:-1]


# The mjx model fields each episode draws (EpisodeParams fields of the same names).
EPISODE_MODEL_FIELDS = (
    "body_mass",
    "body_ipos",
    "body_inertia",
    "dof_armature",
    "dof_damping",
    "geom_friction",
    "geom_solref",
)


def put_physics(mj_model, cfg: EnvConfig):
    """``(mjx.Model, mjx.Data)`` of ``mj_model`` on ``cfg.physics_impl``'s backend. Warp: its
    console output off (warp.config.log_level, the solver's overflow prints), one contact buffer of
    ``warp_naconmax(cfg)`` shared by all envs of a program."""
    if cfg.physics_impl == "jax":
        return mjx.put_model(mj_model), mjx.make_data(mj_model)
    import warp

    warp.config.log_level = warp.LOG_WARNING
    model = mjx.put_model(mj_model, impl="warp")
    model = model.replace(opt=model.opt.replace(_impl=model.opt._impl.replace(warn_overflow=0)))
    data = mjx.make_data(mj_model, impl="warp", naconmax=warp_naconmax(cfg), njmax=cfg.warp_njmax)
    return model, data


def shared_physics_field(path) -> bool:
    """Whether the pytree ``path`` (of a state holding mjx.Data) ends in a field that MJX's Warp
    backend shares among all envs of a program (mujoco.mjx.warp.types.DATA_NON_VMAP: the contact
    buffer, its sizes): such a field has no env or run axis; stacking or slicing leaves it alone."""
    if len(path) < 2 or getattr(path[-2], "name", None) != "_impl":
        return False
    return getattr(path[-1], "name", None) in _warp_shared_fields()


@functools.lru_cache(maxsize=1)
def _warp_shared_fields() -> frozenset:
    try:
        from mujoco.mjx.warp import types as warp_types
    except ImportError:  # no warp-lang: no Warp data either
        return frozenset()
    return frozenset(warp_types.DATA_NON_VMAP)


def contact_overflow(data) -> jnp.ndarray:
    """True where the Warp backend's shared contact buffer overflowed (contacts were dropped) in
    the last step; always False on the JAX backend."""
    impl = getattr(data, "_impl", None)
    if not hasattr(impl, "nacon"):
        return jnp.bool_(False)
    return jnp.any(impl.nacon > impl.contact__dist.shape[0])


def _uniform(key, rng, shape=()):
    lo, hi = rng
    return jax.random.uniform(key, shape, minval=lo, maxval=hi)


class HopperEnv:
    """The serial-template hopping task (see module docstring). Build once; then use the pure
    functions :meth:`reset` and :meth:`step`."""

    observation_size = OBS_SIZE
    privileged_size = PRIVILEGED_SIZE  # the default; an instance with critic_vel_mean has + VEL_MEAN_SIZE
    estimator_target_size = ESTIMATOR_TARGET_SIZE
    action_size = ACTION_SIZE

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = validate(config)
        cfg = self.config
        self.history_len = cfg.history_len
        self.privileged_size = PRIVILEGED_SIZE + (VEL_MEAN_SIZE if cfg.critic_vel_mean else 0)
        self.hfield = None if cfg.terrain.is_flat else build_heightfield(cfg.terrain)
        self.mj_model, self.index = self._build_model()
        self.mjx_model, self._data0 = put_physics(self.mj_model, cfg)
        self._nominal_motor = jnp.full(3, cfg.nominal_motor_rad)
        self._q_min, self._q_max = DEFAULT_LEG.q_min, DEFAULT_LEG.q_max
        self.serial_pd = cfg.low_level == "serial_pd"
        if self.serial_pd:  # the joint-target baseline (EnvConfig.low_level)
            foot0 = fk(self._nominal_motor)
            self.serial_nominal = serial_ik(foot0)
            m = ik_jacobian(foot0) @ serial_jacobian(self.serial_nominal)  # ∂q^P/∂q^S at the nominal pose
            g = jnp.diag(m.T @ m)
            self.kp_serial, self.kd_serial = cfg.kp * g, cfg.kd * g  # [N·m/rad | N/m], [N·m·s/rad | N·s/m]
            self.serial_scale = jnp.asarray(cfg.serial_action_scale, jnp.float32)
            t = DEFAULT_TEMPLATE
            self.serial_low = jnp.array([t.roll_range[0], t.pitch_range[0], t.length_range[0]])
            self.serial_high = jnp.array([t.roll_range[1], t.pitch_range[1], t.length_range[1]])
        self.mirror = hopper_mirror(serial_targets=self.serial_pd)  # fore-aft mirror (omega.physics.mirror)
        # the target the low level holds at reset (also the observation's "previous target")
        self._initial_target = self.serial_nominal.astype(jnp.float32) if self.serial_pd else self._nominal_motor
        if self.hfield is not None:
            self._heights = jnp.asarray(self.hfield.heights, jnp.float32)
            self._tiles = jnp.asarray(self.hfield.tile_centers.reshape(-1, 3), jnp.float32)
            types = np.tile(np.arange(len(cfg.terrain.types)), cfg.terrain.levels)
            self._tile_logits = jnp.asarray(np.log(cfg.terrain.weights[types] + 1e-12), jnp.float32)
        self._w = {n: float(w) for n, w in cfg.rewards.weights}
        self._unit_terms = tuple(n for n, w in self._w.items() if w == 0.0)
        self._link_bodies = self._link_body_ids()
        self._driven_dofs = self._driven_dof_ids()
        # the motor-delay line, only where the randomization can delay (its queue keeps at least
        # one row: checkpoints hold no zero-size arrays)
        self.motor_delay = cfg.randomization.torque_delay_substeps[1] > 0
        self.tau_queue_len = max(1, int(cfg.randomization.torque_delay_substeps[1]))

    def _build_model(self):
        """The MuJoCo model of the body and its index (here: the serial template)."""
        return build_template_model(self.config.physics_dt, self.config.planar, self.hfield)

    def _link_body_ids(self) -> np.ndarray:
        """The leg bodies whose masses the link-mass randomization scales (one factor each)."""
        return np.array(
            [
                mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, n)
                for n in ("roll_link", "upper_leg", "lower_leg")
            ]
        )

    def _driven_dof_ids(self) -> np.ndarray:
        """The DoFs whose armature and damping the randomization scales (one factor each): the
        template's roll, pitch and prismatic joints."""
        return np.asarray(self.index.leg_qvel)

    # ------------------------------------------------------------------ terrain and base pose

    def terrain_height(self, xy: jnp.ndarray) -> jnp.ndarray:
        """Terrain height [m] under world points ``xy`` (..., 2)."""
        if self.hfield is None:
            return jnp.zeros(xy.shape[:-1])
        return height_at(self._heights, self.hfield.half_x, self.hfield.half_y, xy)

    def base_pose(self, qpos, qvel):
        """Base position (3), rotation matrix (3, 3), linear velocity in world (3) and angular
        velocity in the body frame (3), in both the 3D and the 2D mode."""
        idx = self.index
        if idx.planar:
            x, z, pitch = qpos[idx.base_qpos[0]], qpos[idx.base_qpos[1]], qpos[idx.base_qpos[2]]
            pos = jnp.stack([x, 0.0 * x, z])
            quat = _rpy_to_quat(0.0 * pitch, pitch, 0.0 * pitch)
            vx, vz, wy = qvel[idx.base_qvel[0]], qvel[idx.base_qvel[1]], qvel[idx.base_qvel[2]]
            lin = jnp.stack([vx, 0.0 * vx, vz])
            ang = jnp.stack([0.0 * wy, wy, 0.0 * wy])
        else:
            pos, quat = qpos[idx.base_qpos[:3]], qpos[idx.base_qpos[3:7]]
            lin, ang = qvel[idx.base_qvel[:3]], qvel[idx.base_qvel[3:6]]
        return pos, quat, lin, ang

    def serial_state(self, qpos, qvel):
        """Template joints q^S = [roll, pitch, length] and their rates."""
        qs = qpos[self.index.leg_qpos] + jnp.array([0.0, 0.0, NOMINAL_LENGTH_M])
        return qs, qvel[self.index.leg_qvel]

    # ------------------------------------------------------------------ sampling

    def _sample_params(self, key, level=1.0) -> EpisodeParams:
        """One episode's draw. ``level`` in [0, 1] scales every randomization range toward the
        modelled robot (RandomizationConfig.off()): 0 draws the modelled robot, 1 the ranges."""
        cfg, rz, off = self.config, self.config.randomization, RandomizationConfig.off()

        def span(name: str, log: bool = False):
            (lo, hi), o = getattr(rz, name), getattr(off, name)[0]
            if log:  # the range of the logarithm
                lo, hi, o = math.log(lo), math.log(hi), math.log(o)
            return o + level * (lo - o), o + level * (hi - o)

        def draw(key, name: str, shape=()):
            """A factor of range ``name`` at ``level``: uniform, or for ``rz.log_uniform`` with its
            logarithm uniform (the range scaled toward the modelled value in log space)."""
            if name in rz.log_uniform:
                return jnp.exp(_uniform(key, span(name, log=True), shape))
            return _uniform(key, span(name), shape)

        ks = jax.random.split(key, 14)
        m = self.mjx_model
        mass = m.body_mass
        base = self.index.base_body
        mass_scale = draw(ks[0], "base_mass_scale")
        mass = mass.at[base].multiply(mass_scale)
        mass = mass.at[self._link_bodies].multiply(draw(ks[1], "link_mass_scale", (len(self._link_bodies),)))
        ipos = m.body_ipos.at[base].add(draw(ks[2], "com_offset_m", (3,)))
        kn = jax.random.split(jax.random.fold_in(key, 1), 5)  # the draws added later, apart from the first 14
        inertia = m.body_inertia[base] * draw(kn[0], "base_inertia_scale", (3,))
        inertia = jnp.minimum(inertia, jnp.sum(inertia) - inertia)  # triangle inequality: clips the largest
        inertia = m.body_inertia.at[base].set(inertia)
        dofs, n_dofs = self._driven_dofs, len(self._driven_dofs)
        armature = m.dof_armature.at[dofs].multiply(draw(kn[1], "armature_scale", (n_dofs,)))
        damping = m.dof_damping.at[dofs].multiply(draw(kn[2], "damping_scale", (n_dofs,)))
        fr = draw(ks[3], "friction")
        # MuJoCo (and MJX) use the larger of the two geoms' coefficients for a contact of equal
        # priority, so the sampled value goes on the foot and on the floor alike: set on the foot
        # alone, any value below the floor's 1.0 was silently raised to 1.0.
        contact_geoms = jnp.array([self.index.foot_geom, self.index.floor_geom])
        friction = m.geom_friction.at[contact_geoms, 0].set(fr)
        # equal values on both geoms: MuJoCo's mix of two geoms' solref is then that value
        solref = m.geom_solref.at[contact_geoms].set(jnp.stack([draw(kn[4], "contact_timeconst_s"), jnp.float32(1.0)]))
        leg_scale = draw(ks[4], "leg_length_scale", (2,))
        leg = ParallelLeg(
            r=DEFAULT_LEG.r,
            D=DEFAULT_LEG.D * leg_scale[0],
            d=DEFAULT_LEG.d * leg_scale[1],
            q_min=DEFAULT_LEG.q_min,
            q_max=DEFAULT_LEG.q_max,
        )
        lat_lo, lat_hi = (jnp.floor(x + 0.5).astype(jnp.int32) for x in span("latency_substeps"))
        td_lo, td_hi = (jnp.floor(x + 0.5).astype(jnp.int32) for x in span("torque_delay_substeps"))
        vy_range = (0.0, 0.0) if cfg.planar else cfg.cmd_vy_range
        command = jnp.stack([_uniform(ks[5], cfg.cmd_vx_range), _uniform(ks[6], vy_range)])
        if self.hfield is None:
            origin = jnp.zeros(3)
        else:
            tile = jax.random.categorical(ks[7], self._tile_logits)
            origin = self._tiles[tile]
        return EpisodeParams(
            body_mass=mass,
            body_ipos=ipos,
            body_inertia=inertia,
            dof_armature=armature,
            dof_damping=damping,
            geom_friction=friction,
            geom_solref=solref,
            motor_strength=draw(ks[8], "motor_strength", (3,)),
            kp=cfg.kp * draw(ks[9], "kp_scale", (3,)),
            kd=cfg.kd * draw(ks[10], "kd_scale", (3,)),
            latency=jax.random.randint(ks[11], (), lat_lo, lat_hi + 1),
            torque_delay=jax.random.randint(jax.random.fold_in(key, 2), (), td_lo, td_hi + 1),
            noise_scale=draw(ks[12], "obs_noise_scale"),
            imu_tilt=draw(kn[3], "imu_tilt_rad", (2,)),
            leg=leg,
            command=command,
            period=_uniform(ks[13], cfg.period_range),
            origin=origin,
            friction_value=fr,
            mass_scale=mass_scale,
        )

    def with_command(self, state: EnvState, command, period) -> EnvState:
        """Override the episode's command (2,) [m/s] and gait period [s] (evaluation), in its
        parameters and in what the policy sees now: o_t, its history and the privileged state."""
        command, period = jnp.asarray(command, jnp.float32), jnp.asarray(period, jnp.float32)
        params = state.params.replace(command=command, period=period)
        value = jnp.concatenate([command, period[None]])
        obs = dict(state.obs)
        obs["state"] = obs["state"].at[OBS_COMMAND_PERIOD].set(value)
        obs["history"] = obs["history"].at[:, OBS_COMMAND_PERIOD].set(value)
        obs["privileged_state"] = obs["privileged_state"].at[OBS_COMMAND_PERIOD].set(value)
        return state.replace(params=params, obs=obs, history=obs["history"])

    # ------------------------------------------------------------------ reset / step

    def reset(self, key: jnp.ndarray, level=1.0) -> EnvState:
        """Start an episode: new randomized parameters, command, terrain tile; the robot just above
        the ground with its motors at the nominal pose. ``level`` in [0, 1]: the randomization's
        scale (see :meth:`_sample_params`), kept in ``info[CURRICULUM_INFO_KEY]``; the automatic
        reset of :meth:`step` restarts at the level the ended episode had."""
        cfg = self.config
        k_par, k_pose, k_obs, k_next = jax.random.split(key, 4)
        params = self._sample_params(k_par, level)
        kp = jax.random.split(k_pose, 3)
        tilt = cfg.init_tilt_rad
        roll = jax.random.uniform(kp[0], (), minval=-tilt, maxval=tilt)
        pitch = jax.random.uniform(kp[1], (), minval=-tilt, maxval=tilt)
        yaw = jax.random.uniform(kp[2], (), minval=-math.pi, maxval=math.pi)
        depth = -fk(self._nominal_motor, params.leg)[2]
        z = params.origin[2] + depth + rb.FOOT_RADIUS_M + cfg.init_height_m
        qpos = self._data0.qpos
        idx = self.index
        if idx.planar:
            qpos = qpos.at[idx.base_qpos].set(jnp.stack([params.origin[0], z, pitch]))
        else:
            qpos = qpos.at[idx.base_qpos[:3]].set(jnp.stack([params.origin[0], params.origin[1], z]))
            qpos = qpos.at[idx.base_qpos[3:7]].set(_rpy_to_quat(roll, pitch, yaw))
        qpos = self._set_leg_qpos(qpos, params)
        data = self._data0.replace(qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel))
        prev_target = self._initial_target
        zeros3 = jnp.zeros(3)
        obs_t, priv, target, extras = self._observe(data, params, jnp.int32(0), prev_target, zeros3, zeros3, k_obs)
        history = jnp.tile(obs_t[None], (cfg.history_len, 1))
        vel_mean = jnp.zeros(VEL_MEAN_SIZE)
        obs = self._obs_dict(obs_t, history, self._with_vel_mean(priv, vel_mean), target)
        zero = jnp.float32(0.0)
        metrics = {n: zero for n, _ in cfg.rewards.weights}
        metrics.update({UNIT_METRIC_PREFIX + n: zero for n in self._unit_terms})
        metrics.update({k: zero for k in ("speed_error", "contact", "clearance", "leg_invalid", "pushed")})
        info = {
            "truncation": zero,
            "failure": zero,
            "nonfinite": zero,
            "final_obs": obs,
            "vel_mean": vel_mean,
            CURRICULUM_INFO_KEY: jnp.asarray(level, jnp.float32),
            **extras,
        }
        return EnvState(
            data=data,
            obs=obs,
            reward=zero,
            done=zero,
            metrics=metrics,
            info=info,
            params=params,
            step_count=jnp.int32(0),
            prev_target=prev_target,
            tau_queue=jnp.zeros((self.tau_queue_len, 3)),
            history=history,
            rng=k_next,
        )

    def _set_leg_qpos(self, qpos, params: EpisodeParams):
        """``qpos`` with the leg at the nominal motor pose (the template joints from IK)."""
        qs = serial_ik(fk(self._nominal_motor, params.leg))
        return qpos.at[self.index.leg_qpos].set(qs - jnp.array([0.0, 0.0, NOMINAL_LENGTH_M]))

    def leg_readout(self, data, params: EpisodeParams):
        """What the leg's state says: motor angles q^P (3) [rad], the foot in the leg frame (3) [m],
        the template joints q^S (3) and a validity flag. On the template, q^S is simulated and
        q^P = IK^P(FK^S(q^S)) (valid: inside the parallel workspace and the motor range)."""
        qs, _ = self.serial_state(data.qpos, data.qvel)
        foot_leg = serial_fk(qs)
        # Motor angles only: no Jacobians, no PD (the observation needs neither).
        q_par, in_ws, in_rng = solve_ik(foot_leg, params.leg)
        return q_par, foot_leg, qs, jnp.all(in_ws & in_rng)

    def _with_vel_mean(self, priv, vel_mean):
        """The privileged part with v̄ appended where ``EnvConfig.critic_vel_mean`` asks for it."""
        return jnp.concatenate([priv, vel_mean]) if self.config.critic_vel_mean else priv

    def _obs_dict(self, obs_t, history, priv, target):
        return {
            "state": obs_t,
            "history": history,
            "privileged_state": jnp.concatenate([obs_t, priv]),
            "estimator_target": target,
        }

    def _observe(self, data, params, step_count, prev_target, tau_p, push_vel, key):
        """Observation, privileged state, estimator target and diagnostics (info extras)."""
        cfg = self.config
        pos, quat, lin_w, ang_b = self.base_pose(data.qpos, data.qvel)
        rot = _quat_to_mat(quat)
        rpy = _quat_to_rpy(quat)
        q_par, foot_leg, qs, leg_valid = self.leg_readout(data, params)
        cy, sy = jnp.cos(rpy[2]), jnp.sin(rpy[2])
        yaw_rot = jnp.array([[cy, sy, 0.0], [-sy, cy, 0.0], [0.0, 0.0, 1.0]])  # world → yaw frame
        lin_yaw = yaw_rot @ lin_w
        foot_w = pos + rot @ foot_leg
        ground_foot = self.terrain_height(foot_w[None, :2])[0]
        clearance = foot_w[2] - rb.FOOT_RADIUS_M - ground_foot
        contact = (clearance < CONTACT_TOLERANCE_M).astype(jnp.float32)
        base_height = pos[2] - self.terrain_height(pos[None, :2])[0]
        t = step_count.astype(jnp.float32) * cfg.control_dt
        phase = -2.0 * math.pi + 4.0 * math.pi * jnp.mod(t / params.period, 1.0)
        q_meas, rpy_meas, ang_meas = self.measure(q_par, quat, ang_b, params, key)
        obs_t = jnp.concatenate(
            [
                q_meas,
                rpy_meas,
                ang_meas,
                jnp.stack([jnp.cos(phase), jnp.sin(phase)]),
                params.command,
                params.period[None],
                prev_target,
            ]
        )
        priv = jnp.concatenate(
            [
                lin_yaw,
                base_height[None],
                contact[None],
                foot_leg,
                q_par,
                tau_p,
                push_vel,
                # the delays in one entry, target latency + motor delay [PD periods] (a policy file
                # from before the motor delay: its latency alone, as trained)
                jnp.stack(
                    [
                        params.mass_scale,
                        params.friction_value,
                        (params.latency + params.torque_delay).astype(jnp.float32),
                    ]
                ),
                params.motor_strength,
                params.kp / cfg.kp,
            ]
        )
        target = jnp.concatenate([lin_yaw, contact[None]])
        extras = {
            "base_pos": pos,
            "base_rpy": rpy,
            "base_lin_vel": lin_yaw,
            "base_lin_vel_world": lin_w,
            "base_ang_vel": ang_b,
            "base_height": base_height,
            "foot_clearance": clearance,
            "contact": contact,
            "phase": phase,
            "q_serial": qs,
            "q_parallel": q_par,
            "tau_parallel": tau_p,
            "leg_valid": leg_valid.astype(jnp.float32),
        }
        return obs_t, priv, target, extras

    def measure(self, q_par, quat, ang_b, params: EpisodeParams, key):
        """What the sensors report: motor angles q^P (3) [rad] with white noise, then rounded to
        the encoder's count (``noise.motor_pos_quantum_rad``; not for an ideal sensor, noise scale
        0); the IMU's roll, pitch, yaw (3) [rad] of its own frame, tilted on the base by the
        episode's mounting tilt (R_WS = R_WB R_BS, :func:`imu_mount_quat`), with white noise; its
        angular velocity in its own frame, R_BSᵀ ω_B (3) [rad/s], with white noise. ``quat`` is the
        base orientation (w, x, y, z) in the world, ``ang_b`` the base angular velocity in the body
        frame. Noise standard deviations: ``config.noise`` times the episode's noise scale."""
        n, s = self.config.noise, params.noise_scale
        kq, kr, kw = jax.random.split(key, 3)
        q_meas = q_par + s * n.motor_pos_rad * jax.random.normal(kq, (3,))
        if n.motor_pos_quantum_rad > 0:
            q_meas = jnp.where(s > 0, jnp.round(q_meas / n.motor_pos_quantum_rad) * n.motor_pos_quantum_rad, q_meas)
        mount = imu_mount_quat(params.imu_tilt)
        rpy_meas = _quat_to_rpy(_quat_mul(quat, mount)) + s * n.rpy_rad * jax.random.normal(kr, (3,))
        ang_meas = _quat_to_mat(mount).T @ ang_b + s * n.ang_vel_rad_s * jax.random.normal(kw, (3,))
        return q_meas, rpy_meas, ang_meas

    def motor_targets(self, action: jnp.ndarray) -> jnp.ndarray:
        """Raw policy action (3,) → the low level's target: desired motor angles [rad]
        (nominal + scale·action, clipped to the motor range) or, with ``low_level='serial_pd'``,
        desired serial joints (roll, pitch [rad], length [m]) clipped to the template's ranges."""
        if action.shape[-1:] != (ACTION_SIZE,):
            raise ValueError(f"action must have shape ({ACTION_SIZE},) (desired motor offsets), got {action.shape}")
        if self.serial_pd:
            return jnp.clip(self.serial_nominal + self.serial_scale * action, self.serial_low, self.serial_high)
        a = self._nominal_motor + self.config.action_scale_rad * action
        return jnp.clip(a, self._q_min, self._q_max)

    def pd_command(self, qs, qds, target, params: EpisodeParams):
        """The low level's motor torques τ^P [N·m] for one PD period, as commanded (before the
        motor delay and the envelope), and the :class:`ParallelState`. ``parallel_pd``: q^P, q̇^P
        from the template state and the PD in parallel space (Eq. (a)–(c)). ``serial_pd``:
        τ^S = K_S (q^S_des − q^S) − D_S q̇^S (gains scaled by the episode's kp/kd randomization) as
        the equivalent motor torques τ^P = M⁻ᵀτ^S (M = ∂q^P/∂q^S)."""
        if self.serial_pd:
            pst = serial_to_parallel(qs, qds, params.leg)
            kp = self.kp_serial * params.kp / self.config.kp
            kd = self.kd_serial * params.kd / self.config.kd
            tau_s = kp * (target - qs) - kd * qds
            m = pst.ik_jac @ pst.serial_jac  # ∂q^P/∂q^S; τ^S = Mᵀ τ^P
            return jnp.linalg.solve(m.T, tau_s), pst
        _, tau_p, pst = torque_map(qs, qds, target, PDGains(params.kp, params.kd), params.leg)
        return tau_p, pst

    def motor_output(self, tau_p, pst, params: EpisodeParams):
        """What the motors apply: ``tau_p`` [N·m] limited by the AK60-6 envelope at the current
        motor speed (times the episode's strength), and its template efforts
        τ^S = (J^S)ᵀ(J^P)⁻ᵀτ^P (Eq. (d)) at the current pose. Returns ``(tau_s, tau_p)``."""
        tau_p = rb.clip_motor_torque(tau_p, pst.qd, params.motor_strength)
        return parallel_to_serial_torque(tau_p, pst), tau_p

    def adopt_data(self, data):
        """This env's mjx.Data (its physics backend) at the physics state of ``data``, one env's
        Data of any backend: positions, velocities and the solver's warm start."""
        return self._data0.replace(qpos=data.qpos, qvel=data.qvel, qacc_warmstart=data.qacc_warmstart)

    def episode_model(self, params: EpisodeParams):
        """The mjx model with this episode's randomized masses, CoM, base inertia, armature and
        damping of the driven DoFs, friction and contact softness (:data:`EPISODE_MODEL_FIELDS`)."""
        return self.mjx_model.replace(**{f: getattr(params, f) for f in EPISODE_MODEL_FIELDS})

    def apply_leg_torque_and_step(self, model, data, tau_s):
        """One physics step with the template leg efforts τ^S [N·m, N·m, N] applied."""
        data = data.replace(qfrc_applied=jnp.zeros_like(data.qfrc_applied).at[self.index.leg_qvel].set(tau_s))
        return mjx.step(model, data)

    def failed(self, ex, leg_valid, finite):
        """The failure criteria: tilt beyond ``max_tilt_rad``, base below ``min_base_height_m``,
        the leg outside the parallel workspace, or a non-finite state."""
        rpy = ex["base_rpy"]
        tilt = jnp.arccos(jnp.clip(jnp.cos(rpy[0]) * jnp.cos(rpy[1]), -1.0, 1.0))
        return (
            (tilt > self.config.max_tilt_rad)
            | (ex["base_height"] < self.config.min_base_height_m)
            | (~leg_valid)
            | (~finite)
        )

    def physics(self, data, params: EpisodeParams, target, prev_target, tau_queue):
        """Run the PD substeps of one control step: in substep i < ``params.latency`` the PD
        tracks ``prev_target``, then ``target``; the motors apply the torque commanded
        ``params.torque_delay`` substeps earlier (``tau_queue``: see :class:`EnvState`). Returns
        (data, mean Σ τ_P² [N²m²], last applied τ^P, all-substeps leg-valid flag, tau_queue)."""
        cfg = self.config
        m = self.episode_model(params)

        def substep(carry, i):
            d, queue = carry
            qs, qds = self.serial_state(d.qpos, d.qvel)
            a = jnp.where(i < params.latency, prev_target, target)
            cmd, pst = self.pd_command(qs, qds, a, params)
            if self.motor_delay:
                cmd, queue = delay_line(queue, cmd, params.torque_delay)
            tau_s, tau_p = self.motor_output(cmd, pst, params)
            return (self.apply_leg_torque_and_step(m, d, tau_s), queue), (tau_p, pst.valid)

        (data, tau_queue), (taus, valid) = jax.lax.scan(substep, (data, tau_queue), jnp.arange(cfg.n_substeps))
        return data, jnp.mean(jnp.sum(taus**2, -1)), taus[-1], jnp.all(valid), tau_queue

    def _push(self, data, state: EnvState, key):
        cfg, pc = self.config, self.config.push
        t_step = state.step_count
        dv = jnp.zeros(3)
        if pc.random_interval_s > 0:
            k1, k2 = jax.random.split(key)
            hit = jax.random.uniform(k1) < cfg.control_dt / pc.random_interval_s
            kick = jax.random.uniform(k2, (3,), minval=-pc.random_max_m_s, maxval=pc.random_max_m_s)
            dv = dv + jnp.where(hit, kick * jnp.array([1.0, 1.0, 0.0]), 0.0)
        if pc.scheduled_time_s >= 0:
            at = jnp.int32(round(pc.scheduled_time_s / cfg.control_dt))
            _, quat, _, _ = self.base_pose(data.qpos, data.qvel)
            yaw = _quat_to_rpy(quat)[2]
            cy, sy = jnp.cos(yaw), jnp.sin(yaw)
            v = jnp.asarray(pc.scheduled_velocity_m_s, jnp.float32)  # yaw frame → world
            v_world = jnp.stack([cy * v[0] - sy * v[1], sy * v[0] + cy * v[1], v[2]])
            dv = dv + jnp.where(t_step == at, v_world, 0.0)
        if self.index.planar:
            dv = dv * jnp.array([1.0, 0.0, 1.0])
            qvel = data.qvel.at[self.index.base_qvel[0]].add(dv[0]).at[self.index.base_qvel[1]].add(dv[2])
        else:
            qvel = data.qvel.at[self.index.base_qvel[:3]].add(dv)
        return data.replace(qvel=qvel), dv

    def finish_step(self, state: EnvState, obs_t, priv, est_target, ex, failure, timeout, finite):
        """The observation dict, history and ``info`` after one control step from ``state``, given
        what :meth:`_observe` returned for the new physics state (``obs_t``, ``priv``,
        ``est_target``, ``ex``), the failure and timeout flags and whether the state is finite
        (non-finite values become 0). Shared by :meth:`step_no_reset` and the SLIP controller's
        step, so both give the same ``info``. ``info["vel_mean"]``: the exponential mean (time
        constant = the commanded period [s]) of the base's horizontal velocity [m/s, yaw frame]."""
        obs_t = jnp.where(finite, obs_t, 0.0)
        priv = jnp.where(jnp.all(jnp.isfinite(priv)), priv, 0.0)
        history = jnp.concatenate([state.history[1:], obs_t[None]], axis=0)
        prev_mean = state.info["vel_mean"]
        vel_mean = prev_mean + (self.config.control_dt / state.params.period) * (ex["base_lin_vel"][:2] - prev_mean)
        vel_mean = jnp.where(finite, vel_mean, 0.0)
        obs = self._obs_dict(obs_t, history, self._with_vel_mean(priv, vel_mean), jnp.where(finite, est_target, 0.0))
        ex = {k: jnp.where(finite, v, 0.0) for k, v in ex.items()}
        info = {
            "truncation": (timeout & ~failure).astype(jnp.float32),
            "failure": failure.astype(jnp.float32),
            "nonfinite": 1.0 - finite.astype(jnp.float32),
            "final_obs": obs,
            "vel_mean": vel_mean,
            CURRICULUM_INFO_KEY: state.info[CURRICULUM_INFO_KEY],
            **ex,
        }
        return obs, history, info

    def step_no_reset(self, state: EnvState, action: jnp.ndarray) -> EnvState:
        """One 50 Hz control step without the automatic reset (brax wrappers do their own)."""
        cfg, rw = self.config, self.config.rewards
        k_push, k_obs, k_next = jax.random.split(state.rng, 3)
        target = self.motor_targets(action)
        data, pushed = self._push(state.data, state, k_push)
        data, tau_sq, tau_last, leg_valid, tau_queue = self.physics(
            data, state.params, target, state.prev_target, state.tau_queue
        )
        step_count = state.step_count + 1
        obs_t, priv, est_target, ex = self._observe(data, state.params, step_count, target, tau_last, pushed, k_obs)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)) & jnp.all(jnp.isfinite(obs_t))

        # ---- reward terms (unweighted)
        stance = (ex["phase"] < 0).astype(jnp.float32)
        swing = 1.0 - stance
        speed_err2 = jnp.sum((ex["base_lin_vel"][:2] - state.params.command) ** 2)
        rpy = ex["base_rpy"]
        qp = ex["q_parallel"]
        margin = rw.soft_limit_margin_rad
        limit_violation = jnp.sum(jax.nn.relu(self._q_min + margin - qp) + jax.nn.relu(qp - (self._q_max - margin)))
        failure = self.failed(ex, leg_valid, finite)
        failure_f = failure.astype(jnp.float32)
        timeout = step_count >= cfg.episode_steps
        obs, history, info = self.finish_step(state, obs_t, priv, est_target, ex, failure, timeout, finite)
        mean_err2 = jnp.sum((info["vel_mean"] - state.params.command) ** 2)
        terms = {
            "tracking_lin_vel": jnp.exp(-speed_err2 / rw.tracking_sigma**2),
            "tracking_yaw_rate": jnp.exp(-(ex["base_ang_vel"][2] ** 2) / rw.yaw_rate_sigma**2),
            "tracking_mean_lin_vel": jnp.exp(-mean_err2 / rw.mean_tracking_sigma**2),
            "stance_contact": stance * ex["contact"],
            "swing_no_contact": swing * (1.0 - ex["contact"]),
            "swing_clearance": swing
            * jnp.clip(ex["foot_clearance"], 0.0, rw.clearance_target_m)
            / rw.clearance_target_m,
            "orientation": rpy[0] ** 2 + rpy[1] ** 2,
            "base_height": stance * (ex["base_height"] - rw.base_height_target_m) ** 2,
            "ang_vel_xy": jnp.sum(ex["base_ang_vel"][:2] ** 2),
            "lin_vel_z": ex["base_lin_vel"][2] ** 2,
            "torque": tau_sq,
            "action_rate": jnp.sum((target - state.prev_target) ** 2),
            "joint_limit": limit_violation,
            "termination": failure_f,
            "alive": jnp.float32(1.0),
            # contact changes on the wrong side of the schedule (the previous step's contact is in info)
            "off_schedule_contact": swing * jax.nn.relu(ex["contact"] - state.info["contact"])
            + stance * jax.nn.relu(state.info["contact"] - ex["contact"]),
        }
        contrib = {
            n: self._w[n] * (v if n in EVENT_TERMS else v * cfg.control_dt) for n, v in terms.items() if n in self._w
        }
        reward = sum(contrib.values())
        reward = jnp.where(finite & jnp.isfinite(reward), reward, 0.0)
        done = (failure | timeout).astype(jnp.float32)
        metrics = {n: jnp.where(finite, v, 0.0) for n, v in contrib.items()}
        # the terms weighted 0, at weight 1 (a training schedule may turn them on: omega.agents.train.Schedule)
        metrics.update(
            {
                UNIT_METRIC_PREFIX + n: terms[n] if n in EVENT_TERMS else terms[n] * cfg.control_dt
                for n in self._unit_terms
            }
        )
        metrics.update(
            speed_error=jnp.sqrt(speed_err2),
            contact=ex["contact"],
            clearance=ex["foot_clearance"],
            leg_invalid=1.0 - leg_valid.astype(jnp.float32),
            pushed=(jnp.sum(jnp.abs(pushed)) > 0).astype(jnp.float32),
        )
        metrics = {k: jnp.where(finite, v, 0.0).astype(jnp.float32) for k, v in metrics.items()}
        return state.replace(
            data=data,
            obs=obs,
            reward=reward.astype(jnp.float32),
            done=done,
            metrics=metrics,
            info=info,
            step_count=step_count,
            prev_target=target,
            tau_queue=tau_queue,
            history=history,
            rng=k_next,
        )

    def auto_reset(self, nxt: EnvState, fresh: EnvState) -> EnvState:
        """``nxt`` (a :meth:`step_no_reset` result) with the episode restarted from ``fresh`` (a
        :meth:`reset` result) where it ended: the MJX data, observations, episode parameters, step
        count, previous target, torque queue, history and the per-step ``info`` entries come from ``fresh``;
        ``reward``, ``done``, ``metrics``, ``info['truncation' | 'failure' | 'nonfinite' |
        'final_obs']`` stay those of the step that ended the episode. Where the episode goes on,
        the result is ``nxt`` (the rng always advances by a fold-in)."""
        done = nxt.done > 0
        keep = dict(
            obs=fresh.obs,
            params=fresh.params,
            step_count=fresh.step_count,
            prev_target=fresh.prev_target,
            tau_queue=fresh.tau_queue,
            history=fresh.history,
        )
        sel = {k: jax.tree.map(lambda a, b: jnp.where(done, a, b), v, getattr(nxt, k)) for k, v in keep.items()}
        # Data.where: the Warp backend's contact buffers are shared by all envs, never merged
        sel["data"] = nxt.data.where(done, fresh.data)
        info = dict(nxt.info)
        info.update(
            {
                k: jnp.where(done, fresh.info[k], nxt.info[k])
                for k in nxt.info
                if k not in ("truncation", "failure", "nonfinite", "final_obs")
            }
        )
        return nxt.replace(info=info, rng=jax.random.fold_in(nxt.rng, 1), **sel)

    def step(self, state: EnvState, action: jnp.ndarray) -> EnvState:
        """One control step with automatic reset: when the episode ends (failure or timeout), the
        returned state holds the new episode's first observation (a fresh :meth:`reset` from the
        env's rng, computed at every step and kept where the episode ended: see
        :meth:`auto_reset`, and TrainConfig.reset_mode for the cheaper form that the trainer can
        use instead); ``info['final_obs']`` keeps the last observation of the ended episode (for
        bootstrapping on timeouts)."""
        nxt = self.step_no_reset(state, action)
        return self.auto_reset(nxt, self.reset(nxt.rng, nxt.info[CURRICULUM_INFO_KEY]))
