"""Configuration of the hopping environment: rates, commands, rewards, randomization, pushes.

Every number is named here with its source: ``paper`` (learning_to_hop_paper.tex), ``ref``
(omega_robot.md) or ``chosen`` (ours). Configs are frozen dataclasses; change one field with
``dataclasses.replace(cfg, field=value)``. :func:`validate` rejects bad ones with a clear message.
"""

from __future__ import annotations

import dataclasses
import math

from omega.physics.terrain import TerrainConfig

REWARD_TERMS = (
    "tracking_lin_vel", "tracking_yaw_rate", "stance_contact", "swing_no_contact", "swing_clearance",
    "orientation", "base_height", "ang_vel_xy", "lin_vel_z", "torque", "action_rate",
    "joint_limit", "termination", "alive", "off_schedule_contact", "tracking_mean_lin_vel",
)
# Terms counted per event (once per step they happen), not as rates scaled by the control step.
EVENT_TERMS = ("termination", "off_schedule_contact")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Reward weights (per control step; the step reward is Σ weight·term·dt) and shapes (chosen;
    the paper names the three groups — tracking, phase schedule, auxiliary — but not values)."""

    weights: tuple = (
        # exp(−|v_xy − v_cmd|² / σ²). Chosen 2.0 for training from scratch; raised to 6.0 for a
        # second stage after the hop has locked to the clock, the speed error fell 0.21 → 0.16 m/s
        # in 300 it. (docs/results.md); 6.0 from the start is untried.
        ("tracking_lin_vel", 2.0),
        ("tracking_yaw_rate", 0.5),  # exp(−ω_z² / σ_ω²): hold heading
        # The three phase-schedule terms: chosen 3.0 (first choice 1.0). With 1.0 the GPU policies
        # shuffled (flight in 13-16 % of cycles); the reward audit found the best phase-locked hop
        # only +14 % above that shuffle per second alive, +44 % with 3.0; trained with 3.0 (H100,
        # 2026-12-16, same budget) the policy flew in 99.6 % of cycles (docs/results.md).
        ("stance_contact", 3.0),     # contact while φ < 0
        ("swing_no_contact", 3.0),   # no contact while φ > 0
        ("swing_clearance", 3.0),    # min(clearance, target)/target while φ > 0
        ("orientation", -5.0),       # roll² + pitch² [rad²]
        ("base_height", -2.0),       # (h − h_target)² during stance half only [m²]
        ("ang_vel_xy", -0.05),       # ω_x² + ω_y² [rad²/s²]
        ("lin_vel_z", 0.0),          # v_z² (off: hopping needs vertical speed)
        ("torque", -1e-3),           # Σ τ_P² [N²m²]
        ("action_rate", -0.05),      # |a_t − a_{t−1}|² [rad²]
        ("joint_limit", -2.0),       # Σ violation of the soft motor range [rad]
        ("termination", -20.0),      # 1 on a failure (not on a timeout); not scaled by dt
        ("alive", 0.5),              # 1 each step
        # 1 for a touchdown in the swing half or a lift-off in the stance half; not scaled by dt.
        # Chosen −0.5: small fast hops that ignore the phase clock make several such events per
        # cycle, a hop on the schedule none (experiments.reward_audit). Without it (0) the GPU
        # policy hopped at 0.142 s whatever T; with −0.5 (H100, 2026-12-16, 6 runs, 1,350 it.)
        # its hop period matched T in every cell of the grid, 0.32–0.48 s (docs/results.md).
        ("off_schedule_contact", -0.5),
        # exp(−|v̄_xy − v_cmd|² / σ̄²), v̄ the running mean of v_xy over about one commanded period
        # (omega/physics/env.py: info["vel_mean"]). Not in the paper; off (0) by default. Added to ask
        # whether the steady drift at a fixed command is a reward problem: the per-step term above
        # mixes it with the oscillation within a hop. Weight 6.0 for 200 it. after the preset's 800
        # (CPU, seed 0): speed error 0.131 → 0.110 m/s (0.098 after 400 it.), hop 0.294 → 0.244 s (docs/results.md,
        # "Three ways past the 0.13 m/s plateau").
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
    """Per-episode domain randomization ranges (chosen), as (min, max); a range (1, 1) or (0, 0)
    turns that item off."""

    base_mass_scale: tuple = (0.85, 1.15)
    link_mass_scale: tuple = (0.8, 1.2)
    com_offset_m: tuple = (-0.01, 0.01)  # each axis, base CoM
    friction: tuple = (0.4, 1.2)
    motor_strength: tuple = (0.85, 1.1)
    kp_scale: tuple = (0.85, 1.15)
    kd_scale: tuple = (0.7, 1.3)
    latency_substeps: tuple = (0, 2)  # integer range, inclusive: action applied this many PD periods late
    obs_noise_scale: tuple = (0.5, 1.5)
    leg_length_scale: tuple = (0.99, 1.01)  # D and d (manufacturing tolerance)

    @staticmethod
    def off() -> "RandomizationConfig":
        one, zero = (1.0, 1.0), (0.0, 0.0)
        return RandomizationConfig(one, one, zero, (0.8, 0.8), one, one, one, (0, 0), (0.0, 0.0), one)


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise standard deviations at obs_noise_scale = 1 (chosen)."""

    motor_pos_rad: float = 0.005
    rpy_rad: float = 0.01
    ang_vel_rad_s: float = 0.05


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


def validate(cfg: EnvConfig) -> EnvConfig:
    """Raise ``ValueError`` with a clear message for a bad configuration; return it otherwise."""
    ratio = cfg.pd_hz / cfg.policy_hz
    if cfg.policy_hz <= 0 or cfg.pd_hz <= 0 or abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
        raise ValueError(f"pd_hz ({cfg.pd_hz}) must be a positive integer multiple of policy_hz ({cfg.policy_hz})")
    ranges = {
        "cmd_vx_range": cfg.cmd_vx_range, "cmd_vy_range": cfg.cmd_vy_range, "period_range": cfg.period_range,
        **{f"randomization.{f.name}": getattr(cfg.randomization, f.name) for f in dataclasses.fields(cfg.randomization)},
    }
    for name, r in ranges.items():
        if len(r) != 2:
            raise ValueError(f"{name} must be a (min, max) pair, got {r}")
        if r[0] > r[1]:
            raise ValueError(f"{name} has min {r[0]} > max {r[1]}")
    if cfg.period_range[0] <= 0:
        raise ValueError("gait periods must be positive")
    if not isinstance(cfg.critic_vel_mean, bool):
        raise ValueError(f"critic_vel_mean must be True or False, got {cfg.critic_vel_mean!r}")
    if cfg.history_len < 1 or cfg.episode_length_s <= 0:
        raise ValueError("history_len and episode_length_s must be positive")
    unknown = [n for n, _ in cfg.rewards.weights if n not in REWARD_TERMS]
    if unknown:
        raise ValueError(f"unknown reward term(s) {unknown}; known: {REWARD_TERMS}")
    for name in ("tracking_sigma", "yaw_rate_sigma", "mean_tracking_sigma"):
        if not getattr(cfg.rewards, name) > 0:
            raise ValueError(f"rewards.{name} must be positive, got {getattr(cfg.rewards, name)}")
    if cfg.low_level not in LOW_LEVELS:
        raise ValueError(f"low_level must be one of {LOW_LEVELS}, got {cfg.low_level!r}")
    if len(cfg.serial_action_scale) != 3:
        raise ValueError(f"serial_action_scale must have 3 entries (roll, pitch, length), got {cfg.serial_action_scale}")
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
    if isinstance(old, bool) != isinstance(value, bool) or (
            isinstance(old, (int, float)) and not isinstance(value, (int, float))) or (
            isinstance(old, tuple) and not isinstance(value, tuple)) or (isinstance(old, str) and not isinstance(value, str)):
        raise ValueError(f"{full} is a {type(old).__name__} ({old!r}); got {value!r}")
    if isinstance(old, tuple) and len(old) != len(value):
        raise ValueError(f"{full} needs {len(old)} values like {old!r}; got {value!r}")
    if isinstance(old, float) and isinstance(value, int):
        value = float(value)
    return dataclasses.replace(obj, **{parts[0]: value})
