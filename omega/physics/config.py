"""Configuration of the hopping environment: rates, commands, rewards, randomization, pushes.

Every number is named here with its source: ``paper`` (learning_to_hop_paper.tex), ``ref``
(omega_robot.md) or ``chosen`` (ours). Configs are frozen dataclasses; change one field with
``dataclasses.replace(cfg, field=value)``. :func:`validate` rejects bad ones with a clear message.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Dict

from omega.physics.terrain import TerrainConfig

REWARD_TERMS = (
    "tracking_lin_vel",
    "tracking_yaw_rate",
    "stance_contact",
    "swing_no_contact",
    "swing_clearance",
    "orientation",
    "base_height",
    "ang_vel_xy",
    "lin_vel_z",
    "torque",
    "action_rate",
    "joint_limit",
    "termination",
    "alive",
    "off_schedule_contact",
    "tracking_mean_lin_vel",
)
# Terms counted per event (once per step they happen), not as rates scaled by the control step.
EVENT_TERMS = ("termination", "off_schedule_contact")
# Env metrics "unit/<term>": the terms weighted 0, at weight 1 (dt-scaled like a weighted one).
UNIT_METRIC_PREFIX = "unit/"


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Reward weights (per control step; the step reward is Σ weight·term·dt) and shapes (chosen;
    the paper names the three groups — tracking, phase schedule, auxiliary — but not values)."""

    weights: tuple = (
        # exp(−|v_xy − v_cmd|² / σ²). Chosen 2.0 for training from scratch; the presets raise it to
        # 6.0 in a later stage, once the hop is on the clock (docs/results.md).
        ("tracking_lin_vel", 2.0),
        ("tracking_yaw_rate", 0.5),  # exp(−ω_z² / σ_ω²): hold heading
        # The three phase-schedule terms: chosen 3.0, so that a hop on the schedule pays clearly more
        # than a shuffle with short flights (experiments.reward_audit; docs/results.md).
        ("stance_contact", 3.0),  # contact while φ < 0
        ("swing_no_contact", 3.0),  # no contact while φ > 0
        ("swing_clearance", 3.0),  # min(clearance, target)/target while φ > 0
        ("orientation", -5.0),  # roll² + pitch² [rad²]
        ("base_height", -2.0),  # (h − h_target)² during stance half only [m²]
        ("ang_vel_xy", -0.05),  # ω_x² + ω_y² [rad²/s²]
        ("lin_vel_z", 0.0),  # v_z² (off: hopping needs vertical speed)
        ("torque", -1e-3),  # Σ τ_P² [N²m²]
        ("action_rate", -0.05),  # |a_t − a_{t−1}|² [rad²]
        ("joint_limit", -2.0),  # Σ violation of the soft motor range [rad]
        ("termination", -20.0),  # 1 on a failure (not on a timeout); not scaled by dt
        ("alive", 0.5),  # 1 each step
        # 1 for a touchdown in the swing half or a lift-off in the stance half; not scaled by dt.
        # Chosen −0.5: locks the hop to the clock; small fast hops that ignore the phase clock make
        # several such events per cycle, a hop on the schedule none (docs/results.md, "Findings").
        ("off_schedule_contact", -0.5),
        # exp(−|v̄_xy − v_cmd|² / σ̄²), v̄ the running mean of v_xy over about one commanded period
        # (omega/physics/env.py: info["vel_mean"]). Not in the paper; off (0) by default; the recipe's
        # later stages set 6.0 (docs/results.md). It singles out the steady drift at a fixed command,
        # which the per-step term above mixes with the oscillation within a hop.
        ("tracking_mean_lin_vel", 0.0),
    )
    tracking_sigma: float = 0.25  # [m/s] chosen
    yaw_rate_sigma: float = 0.5  # [rad/s] chosen
    # [m/s] chosen for tracking_mean_lin_vel: the mean has no within-hop oscillation, so a kernel
    # narrower than tracking_sigma; still > 0 gradient at the 0.1–0.2 m/s drifts measured.
    mean_tracking_sigma: float = 0.15
    clearance_target_m: float = 0.04  # chosen: the acceptance asks ≥ 2 cm at apex
    base_height_target_m: float = 0.40  # chosen: hip plane above ground during stance
    soft_limit_margin_rad: float = math.radians(5.0)  # chosen: penalty starts 5° inside the range

    def weight(self, name: str) -> float:
        return dict(self.weights)[name]


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Per-episode domain randomization ranges, as (min, max); a range (1, 1) or (0, 0) turns that
    item off (:meth:`off`: the modelled robot, friction 0.8).

    The defaults are the training ranges. They cover the family of plausible closed-chain robots
    that the robustness suite varies (base inertia ×0.2…×2, base CoM ±3 cm, masses ±30 %, hip
    armature and joint damping ×0.25…×4, friction 0.3…1.2, contact time constant 0.01…0.05 s, motor
    delay 0–10 ms, motor strength and PD gains ±20 %, IMU mounting tilt ±3°), since the mass split,
    inertias and CoM of the robot are estimates (omega_robot.md: "CAD exists, numbers not published").
    """

    base_mass_scale: tuple = (0.7, 1.3)  # chosen: ±30 %
    link_mass_scale: tuple = (0.7, 1.3)  # chosen: ±30 %, one factor per leg body
    com_offset_m: tuple = (-0.03, 0.03)  # [m] chosen: each axis, added to the base CoM (3 cm above the hip plane)
    # Chosen: each principal moment of the base (roll, pitch, yaw axes; the MJCF's diagonal inertia)
    # scaled by its own factor, the largest then clipped to the sum of the other two (a rigid body's
    # triangle inequality); the clip keeps every factor inside this range for the modelled base.
    base_inertia_scale: tuple = (0.2, 2.0)
    # Chosen: one factor per leg DoF on the armature (reflected rotor inertia) and on the passive
    # damping of the DoFs the motors drive: the template's roll, pitch and prismatic joints (their
    # armature stands for the three hips' rotor inertia reflected through the leg, linear in it),
    # the closed chain's three hip hinges. The base's free DoFs (none) and the closed chain's knee
    # balls (numerical stabilizers, omega.physics.parallel_model) are left alone.
    armature_scale: tuple = (0.25, 4.0)
    damping_scale: tuple = (0.25, 4.0)
    friction: tuple = (0.3, 1.2)  # chosen: foot–ground Coulomb coefficient
    # [s] chosen: the foot–ground contact's softness, MuJoCo's solref time constant (damping ratio
    # 1), on the foot and the floor alike. 0.01 is twice the template's 5 ms step (MuJoCo's floor
    # for a stable contact), 0.05 the robustness suite's softest; MuJoCo's default is 0.02 (a
    # policy file from before this item: trained at 0.02).
    contact_timeconst_s: tuple = dataclasses.field(default=(0.01, 0.05), metadata={"absent": (0.02, 0.02)})
    motor_strength: tuple = (0.8, 1.2)  # chosen: ±20 %, per motor, scales the AK60-6 envelope
    kp_scale: tuple = (0.8, 1.2)  # chosen: ±20 %, per motor
    kd_scale: tuple = (0.7, 1.3)  # chosen: ±30 %, per motor
    # Integer range, inclusive: the action applied this many PD periods late (chosen: 0–2, at the
    # default pd_hz = 200 that is 0–10 ms; at the closed chain's 500 Hz, 0–4 ms).
    latency_substeps: tuple = (0, 2)
    # Integer range, inclusive: the motor applies the torque the PD computed this many PD periods
    # earlier (the PD's own loop delayed, as the stand-in's MotorModelConfig.delay_ticks). Chosen
    # off: the template's PD loop goes unstable at one period of delay (5 ms at pd_hz = 200, 6 ms
    # at 500), where the closed chain's 500 Hz loop holds to 8 ms (docs/results.md, robustness).
    torque_delay_substeps: tuple = (0, 0)
    # [rad] chosen ±3°: the IMU's mounting tilt about the body's x and y axes, one fixed rotation
    # per episode; it rotates the measured attitude and the measured angular velocity.
    imu_tilt_rad: tuple = (-math.radians(3.0), math.radians(3.0))
    # Chosen: multiplies the NoiseConfig standard deviations; 0 is an ideal sensor (no noise and
    # no encoder quantization).
    obs_noise_scale: tuple = (0.5, 1.5)
    leg_length_scale: tuple = (0.99, 1.01)  # chosen: D and d (manufacturing tolerance)
    # Names of the ranges drawn log-uniformly (each factor's logarithm uniform on the range, so a
    # ×0.2 robot is as likely as a ×2 one, as the robustness suite draws its decade-wide factors);
    # the others are drawn uniformly. Chosen: none, every range uniform.
    log_uniform: tuple = ()

    def ranges(self) -> Dict[str, tuple]:
        """Every (min, max) range by field name (all fields but ``log_uniform``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "log_uniform"}

    @staticmethod
    def off() -> "RandomizationConfig":
        one, zero = (1.0, 1.0), (0.0, 0.0)
        return RandomizationConfig(
            base_mass_scale=one,
            link_mass_scale=one,
            com_offset_m=zero,
            base_inertia_scale=one,
            armature_scale=one,
            damping_scale=one,
            friction=(0.8, 0.8),
            contact_timeconst_s=(0.02, 0.02),
            motor_strength=one,
            kp_scale=one,
            kd_scale=one,
            latency_substeps=(0, 0),
            torque_delay_substeps=(0, 0),
            imu_tilt_rad=zero,
            obs_noise_scale=zero,
            leg_length_scale=one,
        )


# AS5047D joint encoders (omega_robot.md, hardware list), 14 bit per turn (omega.deploy.motor_model).
ENCODER_BITS = 14
# Datasheet figures of the sensors (white-noise standard deviations; NoiseConfig.datasheet()):
# AS5047D: RMS output noise 0.068° (1σ) (ams AS5047D datasheet, as quoted by its users; the primary
# table was not at hand).
AS5047D_NOISE_RAD = math.radians(0.068)
# LPMS-BE2: its own accuracy and noise figures were not found; those of its predecessor LPMS-ME1
# (LP-Research): orientation accuracy < 0.5° static, < 2° RMS dynamic; gyroscope noise density
# 0.007 °/s/√Hz, here over the band of the BE2's default 100 Hz stream (LPBus command list: 50 Hz).
LPMS_STATIC_ACCURACY_RAD = math.radians(0.5)
LPMS_DYNAMIC_ACCURACY_RAD = math.radians(2.0)
LPMS_GYRO_NOISE_RAD_S = math.radians(0.007) * math.sqrt(100.0 / 2.0)  # ≈ 8.6e-4 rad/s


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise at obs_noise_scale = 1: white-noise standard deviations and the encoders'
    quantization step.

    The standard deviations are chosen (the same values as the stand-in's sensor model,
    omega.deploy.motor_model), above the sensors' datasheet white noise (:meth:`datasheet`):
    encoder 4.2×, gyroscope 58× (impacts and vibration of a hopping base), orientation 1.1× the
    static accuracy (the dynamic accuracy, 2° RMS, is a slowly varying error, covered in part by
    the IMU mounting tilt of RandomizationConfig). The quantization step is the encoder's resolution.
    """

    motor_pos_rad: float = 0.005  # chosen
    # [rad] ref: one count of a 14-bit encoder, 2π/2¹⁴ ≈ 3.8e-4 rad (0.022°); 0 turns it off
    motor_pos_quantum_rad: float = 2.0 * math.pi / (1 << ENCODER_BITS)
    rpy_rad: float = 0.01  # chosen
    ang_vel_rad_s: float = 0.05  # chosen

    @staticmethod
    def datasheet() -> "NoiseConfig":
        """The sensors' datasheet white noise (AS5047D, LPMS static accuracy and gyroscope noise)."""
        return NoiseConfig(
            motor_pos_rad=AS5047D_NOISE_RAD, rpy_rad=LPMS_STATIC_ACCURACY_RAD, ang_vel_rad_s=LPMS_GYRO_NOISE_RAD_S
        )


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Pushes: random base-velocity kicks in training; one scheduled push for evaluation.

    The paper's evaluation push: +0.4 m/s on the base linear velocity at t = 5.7 s (paper).
    """

    random_interval_s: float = 4.0  # chosen: mean time between random kicks (0 = none)
    random_max_m_s: float = 0.3  # chosen: each horizontal component uniform in ±this
    scheduled_time_s: float = -1.0  # < 0: no scheduled push
    scheduled_velocity_m_s: tuple = (0.0, 0.0, 0.0)  # yaw (heading) frame, added to the base velocity


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The hopping task on the serial template.

    Rates: policy 50 Hz (paper); PD and physics at ``pd_hz`` = 200 Hz, the paper's simulator
    (the robot runs its PD at 500 Hz; set pd_hz=500 to match it).
    """

    policy_hz: float = 50.0  # paper
    pd_hz: float = 200.0  # paper (simulator)
    kp: float = 20.0  # paper
    kd: float = 0.5  # paper
    episode_length_s: float = 10.0  # chosen for training; evaluation uses 20 s
    history_len: int = 5  # paper: H = 5 (0.1 s)
    # Chosen: append info["vel_mean"] (2, yaw frame [m/s]) to the critic's privileged state, which
    # then has PRIVILEGED_SIZE + 2 entries. For runs with the reward term tracking_mean_lin_vel on:
    # that reward depends on v̄, which o_t and the rest of the privileged state do not hold. Off by
    # default, so that the saved critics (26 privileged entries) still load and continue.
    critic_vel_mean: bool = False
    planar: bool = False  # 2D mode: base in the world x–z plane (robot experiments)
    # commands (in-distribution ranges; evaluation may go beyond)
    cmd_vx_range: tuple = (-0.3, 0.3)  # [m/s] chosen
    cmd_vy_range: tuple = (-0.3, 0.3)  # [m/s] chosen
    period_range: tuple = (0.36, 0.44)  # [s] chosen around the paper's 0.38–0.4 s
    # action: a = nominal + scale·raw, clipped to the motor range
    nominal_motor_rad: float = 0.3  # chosen: foot ≈ 0.42 m below the hip plane
    action_scale_rad: float = 0.5  # chosen
    # Low-level controller. "parallel_pd" (the paper's): the action is a motor target, PD in motor
    # space, torque map to the template. "serial_pd" (the joint-target baseline of the transfer
    # comparison): the action is a serial joint target q^S = nominal^S + serial_action_scale·raw
    # (clipped to the template's ranges), PD in serial space with the motor gains reflected to the
    # serial joints at the nominal pose; the motor envelope still applies (through M = ∂q^P/∂q^S).
    low_level: str = "parallel_pd"
    serial_action_scale: tuple = (0.3, 0.3, 0.08)  # chosen: roll, pitch [rad], length [m]; ±1 ≈ ±0.5 rad on the motors
    # initial state
    init_height_m: float = 0.05  # chosen: foot this far above the ground at reset
    init_tilt_rad: float = 0.05  # chosen: roll/pitch uniform in ±this
    # failure detection
    max_tilt_rad: float = math.radians(45.0)  # chosen
    min_base_height_m: float = 0.15  # chosen: the drum would touch the ground below this
    # Physics backend of mujoco-mjx: "jax" (chosen default; every device) or "warp" (MuJoCo Warp,
    # for NVIDIA GPUs; needs the warp-lang package: pip install "mujoco-mjx[warp]"). Warp's contact
    # buffer is shared by all envs of one program: ``warp_naconmax`` contacts in all (0: enough for
    # WARP_DEFAULT_WORLDS envs; the studies size it with :func:`for_worlds`); ``warp_njmax``
    # constraint rows per env.
    physics_impl: str = "jax"
    warp_naconmax: int = 0
    warp_njmax: int = 32  # chosen: 4 contacts x 4 pyramid rows + the template's joint limits, doubled
    terrain: TerrainConfig = TerrainConfig()
    rewards: RewardConfig = RewardConfig()
    randomization: RandomizationConfig = RandomizationConfig()
    noise: NoiseConfig = NoiseConfig()
    push: PushConfig = PushConfig()

    @property
    def n_substeps(self) -> int:
        return int(round(self.pd_hz / self.policy_hz))

    @property
    def control_dt(self) -> float:
        return 1.0 / self.policy_hz

    @property
    def physics_dt(self) -> float:
        return 1.0 / self.pd_hz

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_length_s * self.policy_hz))


LOW_LEVELS = ("parallel_pd", "serial_pd")
PHYSICS_IMPLS = ("jax", "warp")
# Warp backend: contact slots per env (chosen; the foot sphere on a heightfield makes at most 4),
# and the envs of one program that warp_naconmax = 0 makes room for (chosen).
WARP_CONTACTS_PER_ENV = 8
WARP_DEFAULT_WORLDS = 65536


def warp_naconmax(cfg: "EnvConfig") -> int:
    """The Warp contact buffer's size for ``cfg`` (see EnvConfig.warp_naconmax)."""
    return cfg.warp_naconmax or WARP_CONTACTS_PER_ENV * WARP_DEFAULT_WORLDS


def for_worlds(cfg: "EnvConfig", worlds: int) -> "EnvConfig":
    """``cfg`` for one program stepping ``worlds`` envs in all (runs x envs per run): on the Warp
    backend with ``warp_naconmax`` 0 and more than WARP_DEFAULT_WORLDS envs, the shared contact
    buffer sized to ``WARP_CONTACTS_PER_ENV`` per env; otherwise ``cfg`` unchanged."""
    if cfg.physics_impl != "warp" or cfg.warp_naconmax > 0 or worlds <= WARP_DEFAULT_WORLDS:
        return cfg
    return dataclasses.replace(cfg, warp_naconmax=WARP_CONTACTS_PER_ENV * int(worlds))


def validate(cfg: EnvConfig) -> EnvConfig:
    """Raise ``ValueError`` with a clear message for a bad configuration; return it otherwise."""
    for name in ("policy_hz", "pd_hz", "episode_length_s"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    h = cfg.history_len
    if isinstance(h, bool) or not isinstance(h, numbers.Integral) or h < 1:
        raise ValueError(f"history_len must be an integer >= 1, got {h!r}")
    for name in ("latency_substeps", "torque_delay_substeps"):
        lat = getattr(cfg.randomization, name)
        if len(lat) != 2 or any(isinstance(x, bool) or not isinstance(x, numbers.Integral) or x < 0 for x in lat):
            raise ValueError(f"randomization.{name} must be a pair of integers >= 0 (PD periods), got {lat!r}")
    if not isinstance(cfg.planar, bool):
        raise ValueError(f"planar must be True or False, got {cfg.planar!r}")
    ratio = cfg.pd_hz / cfg.policy_hz
    if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
        raise ValueError(f"pd_hz ({cfg.pd_hz}) must be a positive integer multiple of policy_hz ({cfg.policy_hz})")
    ranges = {
        "cmd_vx_range": cfg.cmd_vx_range,
        "cmd_vy_range": cfg.cmd_vy_range,
        "period_range": cfg.period_range,
        **{f"randomization.{n}": r for n, r in cfg.randomization.ranges().items()},
    }
    for name, r in ranges.items():
        if len(r) != 2:
            raise ValueError(f"{name} must be a (min, max) pair, got {r}")
        if r[0] > r[1]:
            raise ValueError(f"{name} has min {r[0]} > max {r[1]}")
    if cfg.period_range[0] <= 0:
        raise ValueError("gait periods must be positive")
    if (
        cfg.randomization.base_inertia_scale[0] <= 0
        or min(cfg.randomization.armature_scale[0], cfg.randomization.damping_scale[0]) < 0
    ):
        raise ValueError(
            "randomization.base_inertia_scale must be positive and armature_scale, damping_scale non-negative"
        )
    rz = cfg.randomization
    integer = ("latency_substeps", "torque_delay_substeps")
    bad = [n for n in rz.log_uniform if n not in rz.ranges() or n in integer or min(rz.ranges()[n]) <= 0]
    if bad or len(set(rz.log_uniform)) != len(rz.log_uniform):
        raise ValueError(
            f"randomization.log_uniform: {list(rz.log_uniform)} must name distinct ranges of positive "
            f"values (bad: {bad}); real-valued ranges: {sorted(set(rz.ranges()) - set(integer))}"
        )
    if cfg.noise.motor_pos_quantum_rad < 0:
        raise ValueError(f"noise.motor_pos_quantum_rad must be ≥ 0, got {cfg.noise.motor_pos_quantum_rad}")
    if not isinstance(cfg.critic_vel_mean, bool):
        raise ValueError(f"critic_vel_mean must be True or False, got {cfg.critic_vel_mean!r}")
    if cfg.episode_steps < 1:
        raise ValueError(
            f"episode_length_s ({cfg.episode_length_s}) must be at least one control step "
            f"(1/policy_hz = {cfg.control_dt:g} s)"
        )
    unknown = [n for n, _ in cfg.rewards.weights if n not in REWARD_TERMS]
    if unknown:
        raise ValueError(f"unknown reward term(s) {unknown}; known: {REWARD_TERMS}")
    for name in ("tracking_sigma", "yaw_rate_sigma", "mean_tracking_sigma"):
        if not getattr(cfg.rewards, name) > 0:
            raise ValueError(f"rewards.{name} must be positive, got {getattr(cfg.rewards, name)}")
    if cfg.low_level not in LOW_LEVELS:
        raise ValueError(f"low_level must be one of {LOW_LEVELS}, got {cfg.low_level!r}")
    if cfg.physics_impl not in PHYSICS_IMPLS:
        raise ValueError(f"physics_impl must be one of {PHYSICS_IMPLS}, got {cfg.physics_impl!r}")
    for name, least in (("warp_naconmax", 0), ("warp_njmax", 1)):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
    if cfg.physics_impl == "warp":
        import importlib.util

        if importlib.util.find_spec("warp") is None:
            raise ValueError('physics_impl="warp" needs the warp-lang package: pip install "mujoco-mjx[warp]"')
    if len(cfg.serial_action_scale) != 3:
        raise ValueError(
            f"serial_action_scale must have 3 entries (roll, pitch, length), got {cfg.serial_action_scale}"
        )
    if len(cfg.push.scheduled_velocity_m_s) != 3:
        raise ValueError("push.scheduled_velocity_m_s must have 3 components (world x, y, z)")
    return cfg


def parse_assignment(item: str, option: str = "--env"):
    """``"dotted.name=value"`` -> (["dotted", "name"], value): ``value`` is a Python literal
    (``0.5``, ``(0.2, 1.0)``, ``True``; a list becomes a tuple; a bare word is a string)."""
    import ast

    if "=" not in item:
        raise ValueError(f"{option} expects NAME=VALUE, got {item!r}")
    name, text = (x.strip() for x in item.split("=", 1))
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    if isinstance(value, list):
        value = tuple(value)
    return name.split("."), value


def assign_fields(obj, assignments, option: str = "--set"):
    """A copy of the (nested, frozen) dataclass ``obj`` with ``"dotted.name=value"`` assignments
    applied, each checked against the field's type (e.g. a ``TrainConfig`` with
    ``ppo.num_epochs=1``). Raises ValueError naming the bad part."""
    for item in assignments or ():
        parts, value = parse_assignment(item, option)
        obj = _set_path(obj, parts, value, ".".join(parts))
    return obj


def override(cfg: EnvConfig, assignments) -> EnvConfig:
    """A copy of ``cfg`` with ``"dotted.name=value"`` assignments applied (the experiments'
    ``--env`` option), validated.

    ``value`` is a Python literal (``0.5``, ``(0.2, 1.0)``, ``'serial_pd'``, ``True``; a bare word
    is taken as a string). ``rewards.weights.<term>=w`` sets one reward weight (0 turns a term off).
    Examples: ``rewards.weights.alive=1.0``, ``randomization.friction=(0.3,1.0)``,
    ``low_level=serial_pd``, ``push.random_interval_s=0``. Raises ValueError naming the bad part.
    """
    for item in assignments or ():
        parts, value = parse_assignment(item)
        name = ".".join(parts)
        if parts[:2] == ["rewards", "weights"] and len(parts) == 3:
            if parts[2] not in REWARD_TERMS:
                raise ValueError(f"unknown reward term {parts[2]!r}; known: {REWARD_TERMS}")
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ValueError(f"{name} must be a number, got {value!r}")
            w = dict(cfg.rewards.weights)
            w[parts[2]] = float(value)
            cfg = dataclasses.replace(cfg, rewards=dataclasses.replace(cfg.rewards, weights=tuple(w.items())))
            continue
        cfg = _set_path(cfg, parts, value, name)
    return validate(cfg)


def _set_path(obj, parts, value, full):
    if not dataclasses.is_dataclass(obj):
        raise ValueError(f"{full}: {type(obj).__name__} has no fields")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    if parts[0] not in fields:
        raise ValueError(f"{full}: no field {parts[0]!r} in {type(obj).__name__}; fields: {sorted(fields)}")
    old = getattr(obj, parts[0])
    if len(parts) > 1:
        return dataclasses.replace(obj, **{parts[0]: _set_path(old, parts[1:], value, full)})
    if dataclasses.is_dataclass(old):
        raise ValueError(f"{full} is a group of settings; set one of its fields ({full}.<field>=...)")
    if (
        isinstance(old, bool) != isinstance(value, bool)
        or (isinstance(old, (int, float)) and not isinstance(value, (int, float)))
        or (isinstance(old, tuple) and not isinstance(value, tuple))
        or (isinstance(old, str) and not isinstance(value, str))
    ):
        raise ValueError(f"{full} is a {type(old).__name__} ({old!r}); got {value!r}")
    names = isinstance(old, tuple) and all(isinstance(x, str) for x in old)  # a list of names: any length
    if isinstance(old, tuple) and not names and len(old) != len(value):
        raise ValueError(f"{full} needs {len(old)} values like {old!r}; got {value!r}")
    if isinstance(old, float) and isinstance(value, int):
        value = float(value)
    return dataclasses.replace(obj, **{parts[0]: value})
