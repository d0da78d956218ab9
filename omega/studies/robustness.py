"""The closed-chain robustness suite: trained policies deployed through :mod:`omega.deploy.loop`
on a family of plausible robots they were not trained on.

Every episode is the robot-side program as it would run on the hopper: the 50 Hz policy (its
NumPy export, :class:`omega.deploy.export.NumpyPolicy`), the 500 Hz motor PD with its torque clamp
and safety stops, the motor and sensor model (:class:`omega.deploy.motor_model.MotorModelConfig`,
defaults: 4 ms delay, 14-bit encoders, IMU noise), on the closed-chain stand-in
(:class:`omega.deploy.loop.StandInBackend`) with a free (3D) or a planar base. The robot's physical
parameters (:data:`PARAMETERS`) are varied one at a time and in random joint draws (each a
uniform draw of every parameter within its range):

==================  ================================================  =====================
parameter           what                                              range
==================  ================================================  =====================
inertia_roll/       base principal moment about x / y / z, factor      ×0.2 … ×2
pitch/yaw           (then the largest clipped to the sum of the
                    other two, a rigid body's triangle inequality)
com_x/y/z           base CoM offset from the nominal (3 cm above       ±3 cm
                    the hip plane) [m]
base_mass           base mass, factor                                  ±30 %
link_mass           thighs, shanks and foot, mass and inertia factor   ±30 %
hip_armature        motor hinges' reflected rotor inertia, factor      ×0.25 … ×4
joint_damping       motor hinges' viscous damping, factor              ×0.25 … ×4
friction            foot–ground Coulomb coefficient                    0.3 … 1.2
contact_timeconst   foot contact solref time constant [s] (softness)   0.005 … 0.05
motor_delay_ms      torque command delay [ms] (whole PD ticks)         0 … 10
motor_strength      AK60-6 envelope factor                             ±20 %
pd_gain             factor on the loop's Kp and Kd                     ±20 %
imu_tilt_x/y        IMU mounting tilt about the body x / y axis [°]    ±3°
==================  ================================================  =====================

Episode measures (20 s by default; the loop's control samples at the end of each 20 ms period):
survival (no stop: a safety stop of the loop, e.g. tilt beyond 45°, or the base below the env's
``min_base_height_m`` from the simulator's truth), speed error (mean |v_xy − v_cmd| [m/s] in the
heading frame over the samples alive, as :mod:`omega.evaluation`), period speed error (per whole
window of one period T), hop period (mean time between touchdowns; touchdown = foot clearance
falling below :data:`CONTACT_CLEARANCE_M`), peak torque (largest |τ| the loop sent [N·m]) and the
fraction of PD ticks on the torque clamp (any motor's PD torque limited by the loop's clamp:
±9 N·m and the AK60-6 envelope at the measured speed).

Each random draw's motor PD loop is also checked alone (:func:`pd_loop_oscillation`: base welded,
a constant target): where it does not settle, no policy (which only sets the PD's target) keeps
that robot up, and the acceptance reports the survival on the other draws beside the bar.

``run_robustness(...)`` writes ``robustness.csv``, ``robustness.md``, ``robustness.json`` and
``robustness_survival.png`` and returns the JSON's content.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import dataclasses
import json
import math
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

# --------------------------------------------------------------------------------------------
# The family of robots
# --------------------------------------------------------------------------------------------

# Foot clearance below which the foot counts as on the ground [m] (chosen: as experiments.transfer).
CONTACT_CLEARANCE_M = 0.002
# The stand-in's motor delay at the nominal MotorModelConfig (2 PD ticks of 2 ms) [ms].
NOMINAL_DELAY_MS = 4.0


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One varied parameter: its range (lo, hi), nominal value, unit and what it is."""

    name: str
    lo: float
    hi: float
    nominal: float
    unit: str
    what: str


# Ranges: robustness issue (#48), the family the robot's unknown mass distribution spans.
# The contact time-constant range is chosen (MuJoCo clamps it to ≥ 2·timestep = 4 ms; the default 20 ms).
PARAMETERS: Dict[str, Parameter] = {
    p.name: p
    for p in (
        Parameter("inertia_roll", 0.2, 2.0, 1.0, "×", "base roll moment of inertia"),
        Parameter("inertia_pitch", 0.2, 2.0, 1.0, "×", "base pitch moment of inertia"),
        Parameter("inertia_yaw", 0.2, 2.0, 1.0, "×", "base yaw moment of inertia"),
        Parameter("com_x", -0.03, 0.03, 0.0, "m", "base CoM offset, x"),
        Parameter("com_y", -0.03, 0.03, 0.0, "m", "base CoM offset, y"),
        Parameter("com_z", -0.03, 0.03, 0.0, "m", "base CoM offset, z"),
        Parameter("base_mass", 0.7, 1.3, 1.0, "×", "base mass"),
        Parameter("link_mass", 0.7, 1.3, 1.0, "×", "leg link masses"),
        Parameter("hip_armature", 0.25, 4.0, 1.0, "×", "hip armature"),
        Parameter("joint_damping", 0.25, 4.0, 1.0, "×", "hip joint damping"),
        Parameter("friction", 0.3, 1.2, 1.0, "", "foot friction"),
        Parameter("contact_timeconst", 0.005, 0.05, 0.02, "s", "contact softness (solref time constant)"),
        Parameter("motor_delay_ms", 0.0, 10.0, NOMINAL_DELAY_MS, "ms", "motor delay"),
        Parameter("motor_strength", 0.8, 1.2, 1.0, "×", "motor strength"),
        Parameter("pd_gain", 0.8, 1.2, 1.0, "×", "PD gains"),
        Parameter("imu_tilt_x", -3.0, 3.0, 0.0, "°", "IMU mounting tilt about x"),
        Parameter("imu_tilt_y", -3.0, 3.0, 0.0, "°", "IMU mounting tilt about y"),
    )
}
# Log-uniform draws for the factors whose range spans a decade.
_LOG_DRAWN = ("inertia_roll", "inertia_pitch", "inertia_yaw", "hip_armature", "joint_damping", "contact_timeconst")

# Commands of the grid: v_x [m/s] × T [s] (issue #48).
SPEEDS = (0.0, 0.2, 0.4)
PERIODS = (0.36, 0.40, 0.44)
ALL_COMMANDS = tuple((v, t) for v in SPEEDS for t in PERIODS)
# A cross through the grid: every speed at T = 0.40 s, every period at 0.2 m/s.
CROSS_COMMANDS = ((0.0, 0.40), (0.2, 0.40), (0.4, 0.40), (0.2, 0.36), (0.2, 0.44))
ONE_COMMAND = ((0.2, 0.40),)
COMMAND_SETS = {"all": ALL_COMMANDS, "cross": CROSS_COMMANDS, "one": ONE_COMMAND}
BASES = ("3d", "planar")

# Acceptance (issue #48, item 3), on the random joint draws, 3D, motor model on, and the nominal stand-in in 3D.
ACCEPT_SURVIVAL = 0.95
ACCEPT_SPEED_ERROR_M_S = 0.10
ACCEPT_PERIOD_TOLERANCE = 0.10  # hop period within 10 % of T
ACCEPT_NOMINAL_SPEED_ERROR_M_S = 0.06
ACCEPT_CLAMP_FRACTION = 0.20


def nominal_values() -> Dict[str, float]:
    return {k: p.nominal for k, p in PARAMETERS.items()}


def base_inertia(values: Dict[str, float]) -> Tuple[float, float, float]:
    """The base's principal moments [kg·m²] for the factors in ``values``: the nominal moments
    scaled, then the largest clipped to the sum of the other two (triangle inequality)."""
    from omega.physics import robot as rb

    m = np.asarray(rb.BASE_INERTIA, np.float64) * [
        values["inertia_roll"],
        values["inertia_pitch"],
        values["inertia_yaw"],
    ]
    i = int(np.argmax(m))
    m[i] = min(m[i], (m.sum() - m[i]) * (1.0 - 1e-9))  # (strictly inside: MuJoCo's check rounds)
    return tuple(float(x) for x in m)


def physical_params(values: Dict[str, float]):
    """:class:`omega.physics.parallel_model.PhysicalParams` of the robot ``values`` describes."""
    from omega.physics import parallel_model as pm
    from omega.physics import robot as rb

    com = np.asarray(rb.BASE_COM_OFFSET_M, np.float64) + [values["com_x"], values["com_y"], values["com_z"]]
    return pm.PhysicalParams(
        base_mass_kg=rb.BASE_MASS_KG * values["base_mass"],
        base_inertia_kgm2=base_inertia(values),
        base_com_m=tuple(float(x) for x in com),
        link_mass_scale=values["link_mass"],
        hip_armature_kgm2=pm.HIP_ARMATURE_KGM2 * values["hip_armature"],
        hip_damping=pm.HIP_DAMPING * values["joint_damping"],
        foot_friction=values["friction"],
        contact_solref=(values["contact_timeconst"], pm.CONTACT_SOLREF[1]),
    )


def motor_config(values: Dict[str, float], seed: int, pd_dt: float):
    """The stand-in's :class:`MotorModelConfig` (defaults otherwise) for ``values``; the delay
    rounded to whole PD ticks of ``pd_dt`` [s]."""
    from omega.deploy.motor_model import MotorModelConfig

    return MotorModelConfig(
        delay_ticks=int(round(values["motor_delay_ms"] * 1e-3 / pd_dt)),
        strength=values["motor_strength"],
        imu_mount_rpy_rad=(math.radians(values["imu_tilt_x"]), math.radians(values["imu_tilt_y"]), 0.0),
        seed=seed,
    )


# The PD loop check (chosen): a constant target off the nominal pose [rad], the check's length [s]
# and the largest standard deviation of a motor angle over its second half that counts as settled.
PD_CHECK_TARGET_RAD = (0.5, 0.1, 0.3)
PD_CHECK_SECONDS = 1.0
PD_LOOP_SETTLED_RAD = 0.005


def pd_loop_oscillation(values: Dict[str, float], kp: float, kd: float, seconds: float = PD_CHECK_SECONDS) -> float:
    """The motor PD loop of the robot ``values`` describes, alone: the stand-in with its base
    welded (``fixed_base``), ideal sensors, the draw's motor delay and strength, the loop's PD
    (``kp`` [N·m/rad], ``kd`` [N·m·s/rad], both × ``pd_gain``) at ``LoopConfig.pd_hz``, holding
    :data:`PD_CHECK_TARGET_RAD`. Returns the largest standard deviation [rad] of a motor angle over
    the second half of ``seconds`` (inf if the backend stopped); above :data:`PD_LOOP_SETTLED_RAD`
    the loop does not settle."""
    from omega.deploy.loop import LoopConfig, StandInBackend
    from omega.deploy.motor_model import MotorModelConfig

    values = check_values(values)
    pd_dt = 1.0 / LoopConfig().pd_hz  # the deploy loop's PD period, as in run_episode
    ideal = MotorModelConfig.ideal()
    motor = dataclasses.replace(
        ideal, delay_ticks=motor_config(values, 0, pd_dt).delay_ticks, strength=values["motor_strength"]
    )
    backend = StandInBackend(planar=True, fixed_base=True, motor=motor, pd_dt=pd_dt, physics=physical_params(values))
    target = np.asarray(PD_CHECK_TARGET_RAD)
    g = values["pd_gain"]
    q = []
    for _ in range(int(round(seconds / pd_dt))):
        s = backend.read_sensors()
        backend.send_torques(g * (kp * (target - s.motor_pos) - kd * s.motor_vel))
        backend.step()
        if backend.stop_reason is not None:
            return math.inf
        q.append(np.asarray(s.motor_pos, np.float64))
    return float(np.max(np.std(np.asarray(q)[len(q) // 2 :], axis=0)))


def check_values(values: Dict[str, float]) -> Dict[str, float]:
    """``values`` completed with the nominal ones; ValueError naming an unknown parameter."""
    unknown = sorted(set(values) - set(PARAMETERS))
    if unknown:
        raise ValueError(f"unknown robustness parameter(s) {unknown}; known: {sorted(PARAMETERS)}")
    return dict(nominal_values(), **{k: float(v) for k, v in values.items()})


def random_draws(n: int, seed: int) -> List[Dict[str, float]]:
    """``n`` robots, every parameter drawn independently within its range (uniform; log-uniform
    for the inertia, armature, damping and contact-time factors); the delay in whole 2 ms ticks."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        v = {}
        for k, p in PARAMETERS.items():
            if k in _LOG_DRAWN:
                v[k] = float(math.exp(rng.uniform(math.log(p.lo), math.log(p.hi))))
            elif k == "motor_delay_ms":
                v[k] = float(2.0 * rng.integers(0, int(p.hi // 2) + 1))
            else:
                v[k] = float(rng.uniform(p.lo, p.hi))
        out.append(v)
    return out


# --------------------------------------------------------------------------------------------
# Grids
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SuiteGrid:
    """What to run, per policy.

    nominal_bases / nominal_commands: episodes on the nominal stand-in; oat_parameters (names of
    :data:`PARAMETERS`), oat_values (values per parameter: 2 = the ends of its range, k > 2 = k
    evenly spaced values including the ends, the nominal left out), oat_bases, oat_commands: one
    at a time; draws: random robots per base ({'3d': n, 'planar': m}), each run on the commands
    ``draw_commands`` in turn (draw j of run k gets command (j + k) mod len); seconds: episode
    length [s]; draw_seed: the draws' random seed (the same robots for every policy).
    """

    nominal_bases: Tuple[str, ...] = ("3d", "planar")
    nominal_commands: Dict[str, Tuple[Tuple[float, float], ...]] = dataclasses.field(
        default_factory=lambda: {"3d": ALL_COMMANDS, "planar": CROSS_COMMANDS}
    )
    oat_parameters: Tuple[str, ...] = tuple(PARAMETERS)
    oat_values: int = 2
    oat_bases: Tuple[str, ...] = ("3d",)
    oat_commands: Tuple[Tuple[float, float], ...] = ONE_COMMAND
    draws: Dict[str, int] = dataclasses.field(default_factory=lambda: {"3d": 20, "planar": 8})
    draw_commands: Tuple[Tuple[float, float], ...] = ALL_COMMANDS
    seconds: float = 20.0
    draw_seed: int = 0

    def validate(self) -> "SuiteGrid":
        for b in tuple(self.nominal_bases) + tuple(self.oat_bases) + tuple(self.draws) + tuple(self.nominal_commands):
            if b not in BASES:
                raise ValueError(f"base {b!r}: choose from {BASES}")
        check_values({k: 0.0 for k in self.oat_parameters})
        if self.oat_values < 2:
            raise ValueError(f"oat_values must be ≥ 2 (the ends of each range), got {self.oat_values}")
        if not self.seconds > 0:
            raise ValueError(f"seconds must be positive, got {self.seconds}")
        if any(n < 0 for n in self.draws.values()):
            raise ValueError(f"draws must be ≥ 0, got {self.draws}")
        for c in (
            tuple(self.oat_commands) + tuple(self.draw_commands) + sum(map(tuple, self.nominal_commands.values()), ())
        ):
            if len(c) != 2 or not c[1] > 0:
                raise ValueError(f"a command is (v_x [m/s], T > 0 [s]), got {c}")
        return self

    def oat_grid(self) -> List[Tuple[str, float]]:
        out = []
        for k in self.oat_parameters:
            p = PARAMETERS[k]
            vals = np.linspace(p.lo, p.hi, self.oat_values)
            out += [(k, float(v)) for v in vals if not math.isclose(v, p.nominal, abs_tol=1e-12)]
        return out

    def describe(self) -> Dict[str, Any]:
        return dict(dataclasses.asdict(self), oat_grid=self.oat_grid())


# Default: fits 15 min on 2 cores for five policies (see docs/deploy.md for the measured wall time).
DEFAULT_GRID = SuiteGrid()
# The full grid of the issue: one at a time at 4 values, both bases, every command; 50 draws per base.
FULL_GRID = SuiteGrid(
    nominal_commands={"3d": ALL_COMMANDS, "planar": ALL_COMMANDS},
    oat_values=4,
    oat_bases=BASES,
    oat_commands=ALL_COMMANDS,
    draws={"3d": 50, "planar": 50},
)
# A tiny grid for tests: 2 s episodes.
QUICK_GRID = SuiteGrid(
    nominal_bases=("3d",),
    nominal_commands={"3d": ONE_COMMAND},
    oat_parameters=("inertia_roll", "friction"),
    oat_commands=ONE_COMMAND,
    draws={"3d": 1},
    draw_commands=ONE_COMMAND,
    seconds=2.0,
)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode to run: policy index, group ('nominal', 'oat', 'draw'), the varied parameter
    and value (oat), the draw index (draw), base, command, robot values, motor-model seed."""

    policy: int
    group: str
    parameter: str
    value: float
    draw: int
    base: str
    vx: float
    period: float
    values: Tuple[Tuple[str, float], ...]
    seed: int


def plan_episodes(grid: SuiteGrid, n_policies: int) -> List[Episode]:
    """Every episode of ``grid`` for ``n_policies`` policies."""
    grid.validate()
    nom = tuple(sorted(nominal_values().items()))
    eps: List[Episode] = []
    for k in range(n_policies):
        for base in grid.nominal_bases:
            for vx, per in grid.nominal_commands.get(base, ONE_COMMAND):
                eps.append(Episode(k, "nominal", "", math.nan, -1, base, vx, per, nom, 0))
        for name, val in grid.oat_grid():
            vals = tuple(sorted(check_values({name: val}).items()))
            for base in grid.oat_bases:
                for vx, per in grid.oat_commands:
                    eps.append(Episode(k, "oat", name, val, -1, base, vx, per, vals, 0))
        for base, n in grid.draws.items():
            draws = random_draws(n, grid.draw_seed + (0 if base == "3d" else 1))
            for j, d in enumerate(draws):
                vx, per = grid.draw_commands[(j + k) % len(grid.draw_commands)]
                eps.append(Episode(k, "draw", "", math.nan, j, base, vx, per, tuple(sorted(d.items())), j + 1))
    for i, e in enumerate(eps):  # a distinct sensor-noise stream per episode
        eps[i] = dataclasses.replace(e, seed=1000 * e.policy + i)
    return eps


# --------------------------------------------------------------------------------------------
# Policies
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DeploySettings:
    """What the loop takes from the policy's training configuration (EnvConfig when the file
    records it, else EnvConfig's defaults): history H, PD gains, action map, failure limits."""

    history_len: int = 5
    kp: float = 20.0
    kd: float = 0.5
    nominal_motor_rad: float = 0.3
    action_scale_rad: float = 0.5
    max_tilt_rad: float = math.radians(45.0)
    min_base_height_m: float = 0.15
    policy_hz: float = 50.0

    @staticmethod
    def from_env_config(cfg) -> "DeploySettings":
        return DeploySettings(
            history_len=int(cfg.history_len),
            kp=float(cfg.kp),
            kd=float(cfg.kd),
            nominal_motor_rad=float(cfg.nominal_motor_rad),
            action_scale_rad=float(cfg.action_scale_rad),
            max_tilt_rad=float(cfg.max_tilt_rad),
            min_base_height_m=float(cfg.min_base_height_m),
            policy_hz=float(cfg.policy_hz),
        )


def _load_one(path: str, run, preset: Optional[str]):
    from omega.api import load_policy

    try:
        return load_policy(path, run=run)
    except ValueError as e:
        if preset is None or "preset" not in str(e):
            raise
        return load_policy(path, run=run, preset=preset)


def load_policies(
    path: str,
    runs: Optional[Sequence[int]] = None,
    seeds: Optional[Sequence[int]] = None,
    variant: str = "proposed",
    preset: Optional[str] = "paper",
) -> List[Dict[str, Any]]:
    """The policies to test from any file or folder :func:`omega.api.load_policy` reads, as NumPy
    exports: ``runs`` (indices along the file's run axis), else ``seeds`` of ``variant``, else
    every run of ``variant``. ``preset`` is used only for a file that does not record its
    configuration. Each entry: label, weights (:class:`PolicyWeights`), settings (:class:`DeploySettings`)."""
    from omega.api import RunNotFoundError
    from omega.deploy.export import PolicyWeights
    from omega.physics.config import EnvConfig

    if runs is not None and seeds is not None:
        raise ValueError("give runs or seeds, not both")
    picks: List[Any] = list(runs) if runs is not None else [(variant, s) for s in seeds] if seeds is not None else None
    out = []
    k = 0
    while True:
        if picks is not None:
            if k >= len(picks):
                break
            pick = picks[k]
        else:
            pick = (variant, k)
        try:
            _, info = _load_one(str(path), pick, preset)
        except RunNotFoundError:
            if picks is None and k > 0:
                break
            raise
        cfg = info["config"]
        w = PolicyWeights.from_params(
            info["params"],
            info["obs_stats"],
            info["variant"],
            activation=cfg.network.activation,
            normalize=cfg.normalize_observations,
            obs_clip=cfg.obs_clip,
        )
        env = info.get("env_config")
        settings = DeploySettings.from_env_config(env if env is not None else EnvConfig())
        if settings.history_len != w.history_len:
            raise ValueError(
                f"{path} run {pick}: the encoder reads {w.history_len} steps, its EnvConfig says {settings.history_len}"
            )
        label = f"run{pick}" if isinstance(pick, (int, np.integer)) else f"{pick[0]}{pick[1]}"
        out.append(
            dict(
                label=label,
                run=pick if isinstance(pick, (int, np.integer)) else list(pick),
                weights=w,
                settings=settings,
                run_index=info.get("run_index"),
                env_config_recorded=env is not None,
            )
        )
        k += 1
    if not out:
        raise ValueError(f"no runs picked from {path}")
    return out


# --------------------------------------------------------------------------------------------
# One episode
# --------------------------------------------------------------------------------------------


def gait_measures(
    t: np.ndarray, v_xy: np.ndarray, clearance: np.ndarray, command, period: float, dt: float
) -> Dict[str, float]:
    """Speed error, period speed error and hop period of one episode's control samples.

    t (n,) [s]: sample times; v_xy (n, 2) [m/s, heading frame]; clearance (n,) [m]; command
    (v_x, v_y) [m/s]; period T [s]; dt: the sample spacing [s]. Touchdown = clearance below
    :data:`CONTACT_CLEARANCE_M` at a sample after one above it; hop period = mean interval between
    consecutive touchdowns (NaN with fewer than two)."""
    c = np.asarray(command, np.float64)
    n = len(t)
    if n == 0:
        return dict(speed_error=math.nan, period_speed_error=math.nan, hop_period_s=math.nan, touchdowns=0)
    err = np.linalg.norm(v_xy - c, axis=1)
    w = max(int(round(period / dt)), 1)
    whole = n // w
    win = [float(np.linalg.norm(v_xy[i * w : (i + 1) * w].mean(0) - c)) for i in range(whole)]
    contact = clearance < CONTACT_CLEARANCE_M
    td = np.flatnonzero(contact[1:] & ~contact[:-1]) + 1
    hop = float(np.mean(np.diff(t[td]))) if len(td) >= 2 else math.nan
    return dict(
        speed_error=float(err.mean()),
        period_speed_error=float(np.mean(win)) if win else math.nan,
        hop_period_s=hop,
        touchdowns=int(len(td)),
    )


def run_episode(weights, settings: DeploySettings, ep: Episode, seconds: float) -> Dict[str, Any]:
    """One episode of the suite (module docstring); returns its measures and the episode's keys."""
    from omega.deploy.export import NumpyPolicy
    from omega.deploy.loop import DeploymentLoop, LoopConfig, StandInBackend, TorqueMappingActions

    t_cpu = time.process_time()
    values = dict(ep.values)
    loop_cfg = LoopConfig(
        kp=settings.kp * values["pd_gain"],
        kd=settings.kd * values["pd_gain"],
        history_len=settings.history_len,
        policy_hz=settings.policy_hz,
        max_tilt_rad=settings.max_tilt_rad,
    )
    pd_dt = 1.0 / loop_cfg.pd_hz
    backend = StandInBackend(
        planar=ep.base == "planar",
        motor=motor_config(values, ep.seed, pd_dt),
        pd_dt=pd_dt,
        init_motor_rad=settings.nominal_motor_rad,
        physics=physical_params(values),
    )
    policy = NumpyPolicy(weights)
    loop = DeploymentLoop(
        policy.action,
        backend,
        loop_cfg,
        command=(ep.vx, 0.0),
        period=ep.period,
        action_map=TorqueMappingActions(settings.nominal_motor_rad, settings.action_scale_rad),
    )
    dec = loop_cfg.decimation
    n_ticks = int(round(seconds * loop_cfg.pd_hz))
    ts, vs, cl = [], [], []
    peak, clamped_ticks, ticks, closure = 0.0, 0, 0, 0.0
    max_speed = 0.0
    for i in range(n_ticks):
        out = loop.tick()
        if out["sent"]:
            ticks += 1
            peak = max(peak, float(np.max(np.abs(out["tau"]))))
            clamped_ticks += bool(np.any(out["clamped"]))
        if (i + 1) % dec == 0 and loop.stopped is None:
            tr = backend.truth()
            yaw = tr["base_rpy"][2]
            cy, sy = math.cos(yaw), math.sin(yaw)
            vw = tr["base_lin_vel_world"]
            ts.append(tr["time_s"])
            vs.append((cy * vw[0] + sy * vw[1], -sy * vw[0] + cy * vw[1]))
            cl.append(tr["foot_clearance"])
            closure = max(closure, tr["closure_error"])
            max_speed = max(max_speed, float(np.max(np.abs(tr["motor_vel"]))))
            if tr["base_height"] < settings.min_base_height_m:
                loop.stop("fall", (i + 1) * pd_dt)
        if loop.stopped is not None:
            break
    survived = loop.stopped is None
    g = gait_measures(
        np.asarray(ts), np.asarray(vs).reshape(-1, 2), np.asarray(cl), (ep.vx, 0.0), ep.period, dec * pd_dt
    )
    return dict(
        policy=ep.policy,
        group=ep.group,
        parameter=ep.parameter,
        value=ep.value,
        draw=ep.draw,
        base=ep.base,
        vx=ep.vx,
        period=ep.period,
        survived=survived,
        survival_time_s=seconds if survived else float(loop.stop_time),
        stop_reason=loop.stopped,
        peak_torque_nm=peak,
        clamp_fraction=clamped_ticks / max(ticks, 1),
        max_closure_error_m=closure,
        max_motor_speed_rad_s=max_speed,
        cpu_time_s=time.process_time() - t_cpu,
        **g,
    )


_WORKER: Dict[str, Any] = {}


def _worker_init(policies, seconds) -> None:
    from omega.utils import quiet_mujoco_warp

    quiet_mujoco_warp()
    _WORKER.update(policies=policies, seconds=seconds)


def _worker_run(ep: Episode) -> Dict[str, Any]:
    w, s = _WORKER["policies"][ep.policy]
    return run_episode(w, s, ep, _WORKER["seconds"])


# --------------------------------------------------------------------------------------------
# Aggregation and outputs
# --------------------------------------------------------------------------------------------

_MEASURES = (
    "survival",
    "survival_time_s",
    "speed_error",
    "period_speed_error",
    "hop_period_s",
    "hop_period_ratio",
    "hop_within_10pct",
    "peak_torque_nm",
    "peak_torque_max_nm",
    "clamp_fraction",
    "clamp_fraction_max",
)


def _nanmean(x) -> float:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def aggregate(rows: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Measures of a set of episodes: survival rate, mean survival time; over the surviving
    episodes: speed error, period speed error, hop period, hop period / T and the fraction within
    10 % of T; over all: peak torque (mean and max), clamp fraction (mean and max)."""
    n = len(rows)
    surv = [r for r in rows if r["survived"]]
    ratio = [r["hop_period_s"] / r["period"] for r in surv]
    reasons: Dict[str, int] = {}
    for r in rows:
        if not r["survived"]:
            reasons[str(r["stop_reason"])] = reasons.get(str(r["stop_reason"]), 0) + 1
    return dict(
        episodes=n,
        survived=len(surv),
        survival=len(surv) / n if n else math.nan,
        survival_time_s=_nanmean([r["survival_time_s"] for r in rows]),
        speed_error=_nanmean([r["speed_error"] for r in surv]),
        period_speed_error=_nanmean([r["period_speed_error"] for r in surv]),
        hop_period_s=_nanmean([r["hop_period_s"] for r in surv]),
        hop_period_ratio=_nanmean(ratio),
        hop_within_10pct=(
            float(np.mean([abs(x - 1.0) <= ACCEPT_PERIOD_TOLERANCE for x in ratio if np.isfinite(x)]))
            if any(np.isfinite(ratio))
            else math.nan
        ),
        peak_torque_nm=_nanmean([r["peak_torque_nm"] for r in rows]),
        peak_torque_max_nm=float(max((r["peak_torque_nm"] for r in rows), default=math.nan)),
        clamp_fraction=_nanmean([r["clamp_fraction"] for r in rows]),
        clamp_fraction_max=float(max((r["clamp_fraction"] for r in rows), default=math.nan)),
        stop_reasons=reasons,
    )


def summarize(rows: Sequence[Dict[str, Any]]) -> List[Dict[str, Any]]:
    """One aggregate per (group, parameter, value, base), pooled over policies and commands."""
    keys: Dict[Tuple, List] = {}
    for r in rows:
        key = (r["group"], r["parameter"], None if r["group"] != "oat" else r["value"], r["base"])
        keys.setdefault(key, []).append(r)
    order = {"nominal": 0, "oat": 1, "draw": 2}
    pnames = list(PARAMETERS)
    out = []
    for (g, p, v, b), rs in sorted(
        keys.items(),
        key=lambda kv: (
            order[kv[0][0]],
            pnames.index(kv[0][1]) if kv[0][1] else -1,
            kv[0][2] if kv[0][2] is not None else 0,
            kv[0][3],
        ),
    ):
        out.append(dict(group=g, parameter=p, value=v, base=b, **aggregate(rs)))
    return out


def acceptance(rows: Sequence[Dict[str, Any]], unsettled_draws: Sequence[int] = ()) -> Dict[str, Any]:
    """The issue's acceptance measures and whether each is met: random draws in 3D (survival,
    speed error, hop period within 10 % of T, clamp fraction) and the nominal stand-in in 3D
    (speed error); per policy and pooled. ``unsettled_draws``: the 3D draws whose PD loop does not
    settle (:func:`pd_loop_oscillation`); ``survival_pd_settled`` is the survival on the others,
    ``survival_ceiling`` the share of draws a policy can reach at all."""
    unsettled = {int(i) for i in unsettled_draws}

    def block(rs_draw, rs_nom):
        d, nom = aggregate(rs_draw), aggregate(rs_nom)
        settled = [r for r in rs_draw if r["draw"] not in unsettled]
        allr = list(rs_draw) + list(rs_nom)
        clamp = aggregate(allr)["clamp_fraction"] if allr else math.nan
        m = dict(
            draw_episodes=d["episodes"],
            survival=d["survival"],
            survival_pd_settled=aggregate(settled)["survival"] if settled else math.nan,
            survival_ceiling=len(settled) / len(rs_draw) if rs_draw else math.nan,
            speed_error=d["speed_error"],
            hop_period_ratio=d["hop_period_ratio"],
            hop_within_10pct=d["hop_within_10pct"],
            nominal_episodes=nom["episodes"],
            nominal_speed_error=nom["speed_error"],
            clamp_fraction=clamp,
            clamp_fraction_max=aggregate(allr)["clamp_fraction_max"] if allr else math.nan,
        )
        m["pass"] = dict(
            survival=bool(m["survival"] >= ACCEPT_SURVIVAL),
            speed_error=bool(m["speed_error"] <= ACCEPT_SPEED_ERROR_M_S),
            hop_period=bool(m["hop_within_10pct"] == 1.0),
            nominal_speed_error=bool(m["nominal_speed_error"] <= ACCEPT_NOMINAL_SPEED_ERROR_M_S),
            clamp_fraction=bool(m["clamp_fraction"] <= ACCEPT_CLAMP_FRACTION),
        )
        return m

    draw = [r for r in rows if r["group"] == "draw" and r["base"] == "3d"]
    nom = [r for r in rows if r["group"] == "nominal" and r["base"] == "3d"]
    pols = sorted({r["policy"] for r in rows})
    return dict(
        thresholds=dict(
            survival=ACCEPT_SURVIVAL,
            speed_error_m_s=ACCEPT_SPEED_ERROR_M_S,
            hop_period_tolerance=ACCEPT_PERIOD_TOLERANCE,
            nominal_speed_error_m_s=ACCEPT_NOMINAL_SPEED_ERROR_M_S,
            clamp_fraction=ACCEPT_CLAMP_FRACTION,
        ),
        pooled=block(draw, nom),
        per_policy={
            int(k): block([r for r in draw if r["policy"] == k], [r for r in nom if r["policy"] == k]) for k in pols
        },
    )


_CSV_FIELDS = ("group", "parameter", "value", "base", "episodes", "survived") + _MEASURES + ("stop_reasons",)


def _fmt(x, nd=3) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return "–" if not math.isfinite(x) else f"{x:.{nd}f}"
    return str(x)


def _label(r: Dict[str, Any]) -> str:
    if r["group"] == "nominal":
        return "nominal"
    if r["group"] == "draw":
        return "random joint draws"
    p = PARAMETERS[r["parameter"]]
    v = r["value"]
    if p.unit == "×":
        return f"{r['parameter']} ×{v:g}"
    return f"{r['parameter']} = {v:g}{' ' + p.unit if p.unit else ''}"


def markdown_table(summary: Sequence[Dict[str, Any]]) -> str:
    """The summary as a markdown table (speed error, its per-period value and the hop period over
    the surviving episodes)."""
    head = (
        "| robot | base | episodes | survival | speed error [m/s] | per-period speed error [m/s] | hop period / T | "
        "hop within 10 % | peak torque [N·m] (mean / max) | PD ticks on the clamp (mean / max) | stops |"
    )
    lines = [head, "|" + " --- |" * 11]
    for r in summary:
        stops = ", ".join(f"{k} {v}" for k, v in sorted(r["stop_reasons"].items()))
        lines.append(
            f"| {_label(r)} | {r['base']} | {r['episodes']} | {_fmt(r['survival'], 2)} | {_fmt(r['speed_error'])} | "
            f"{_fmt(r['period_speed_error'])} | "
            f"{_fmt(r['hop_period_ratio'])} | {_fmt(r['hop_within_10pct'], 2)} | {_fmt(r['peak_torque_nm'], 2)} / "
            f"{_fmt(r['peak_torque_max_nm'], 2)} | {_fmt(r['clamp_fraction'])} / {_fmt(r['clamp_fraction_max'])} | {stops} |"
        )
    return "\n".join(lines) + "\n"


def plot_survival(summary: Sequence[Dict[str, Any]], path: Path, nominal: Optional[Dict[str, float]] = None) -> None:
    """Survival vs each parameter's value (one panel per parameter, a line per base; the
    nominal point ``nominal[base]``, default: the nominal rows of ``summary``), and the random
    draws' survival in the last panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [p for p in PARAMETERS if any(r["parameter"] == p for r in summary)]
    n = len(names) + 1
    cols = min(5, n)
    rows_ = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(3.0 * cols, 2.4 * rows_), squeeze=False)
    colors = {"3d": "tab:blue", "planar": "tab:orange"}
    if nominal is None:
        nominal = {r["base"]: r["survival"] for r in summary if r["group"] == "nominal"}
    for ax, name in zip(axes.flat, names):
        p = PARAMETERS[name]
        for base in BASES:
            pts = sorted((r["value"], r["survival"]) for r in summary if r["parameter"] == name and r["base"] == base)
            if not pts:
                continue
            if base in nominal:
                pts = sorted(pts + [(p.nominal, nominal[base])])
            x, y = zip(*pts)
            ax.plot(x, y, "o-", color=colors[base], label=base, ms=4)
        ax.axvline(p.nominal, color="0.7", lw=0.8)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(p.what, fontsize=8)
        ax.set_xlabel(p.unit or "value", fontsize=7)
        ax.tick_params(labelsize=7)
    ax = axes.flat[len(names)]
    dr = [r for r in summary if r["group"] == "draw"]
    ax.bar([r["base"] for r in dr], [r["survival"] for r in dr], color=[colors[r["base"]] for r in dr])
    ax.set_ylim(0, 1.05)
    ax.set_title("random joint draws", fontsize=8)
    ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].set_ylabel("survival", fontsize=8)
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def run_robustness(
    policy: str,
    out: str | os.PathLike,
    *,
    grid: SuiteGrid = DEFAULT_GRID,
    runs: Optional[Sequence[int]] = None,
    seeds: Optional[Sequence[int]] = None,
    variant: str = "proposed",
    preset: Optional[str] = "paper",
    workers: int = 2,
    print_fn: Optional[Callable[[str], None]] = print,
) -> Dict[str, Any]:
    """Run the suite for the policies of ``policy`` (see :func:`load_policies` for ``runs``,
    ``seeds``, ``variant``, ``preset``) over ``grid``, on ``workers`` processes (1: in this process),
    and write ``out``/robustness.{csv,md,json} and robustness_survival.png.

    Returns the JSON's content: 'policies', 'grid', 'summary' (:func:`summarize`), 'acceptance'
    (:func:`acceptance`), 'episodes' (every episode's measures), 'wall_time_s', 'workers'.
    """
    grid.validate()
    if workers < 1:
        raise ValueError(f"workers must be ≥ 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".robustness_write_test"
    probe.write_text("")  # unwritable output: fail before any long work
    probe.unlink()
    say = print_fn or (lambda s: None)
    t_start = time.perf_counter()
    pols = load_policies(policy, runs=runs, seeds=seeds, variant=variant, preset=preset)
    episodes = plan_episodes(grid, len(pols))
    say(
        f"robustness: {len(pols)} policies x {len(episodes) // len(pols)} episodes of {grid.seconds:g} s on {workers} process(es)"
    )
    payload = [(p["weights"], p["settings"]) for p in pols]
    rows: List[Dict[str, Any]] = []
    t_run = time.perf_counter()
    if workers == 1:
        for i, ep in enumerate(episodes):
            rows.append(run_episode(*payload[ep.policy], ep, grid.seconds))
    else:
        ctx = mp.get_context("spawn")  # the parent has JAX threads: no fork
        with cf.ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_worker_init, initargs=(payload, grid.seconds)
        ) as pool:
            futures = [pool.submit(_worker_run, ep) for ep in episodes]
            step = max(len(futures) // 10, 1)
            for i, f in enumerate(cf.as_completed(futures)):
                rows.append(f.result())
                if (i + 1) % step == 0:
                    say(f"  {i + 1}/{len(futures)} episodes, {time.perf_counter() - t_run:.0f} s")
    rows.sort(
        key=lambda r: (
            r["policy"],
            r["group"],
            r["parameter"],
            r["value"] if r["group"] == "oat" else 0,
            r["draw"],
            r["base"],
            r["vx"],
            r["period"],
        )
    )
    draws = {b: random_draws(n, grid.draw_seed + (0 if b == "3d" else 1)) for b, n in grid.draws.items()}
    kp, kd = pols[0]["settings"].kp, pols[0]["settings"].kd
    pd_loop = {b: [pd_loop_oscillation(v, kp, kd) for v in vs] for b, vs in draws.items()}
    unsettled = [i for i, x in enumerate(pd_loop.get("3d", [])) if not x <= PD_LOOP_SETTLED_RAD]
    summary = summarize(rows)
    acc = acceptance(rows, unsettled)
    wall = time.perf_counter() - t_start
    result = dict(
        policy_file=str(policy),
        policies=[
            dict(
                label=p["label"],
                run=p["run"],
                run_index=p["run_index"],
                env_config_recorded=p["env_config_recorded"],
                settings=dataclasses.asdict(p["settings"]),
            )
            for p in pols
        ],
        grid=grid.describe(),
        parameters={k: dataclasses.asdict(p) for k, p in PARAMETERS.items()},
        draws=draws,
        draws_pd_loop_oscillation_rad=pd_loop,
        summary=summary,
        acceptance=acc,
        episodes=rows,
        wall_time_s=wall,
        episode_time_s=time.perf_counter() - t_run,
        workers=workers,
    )
    with open(out / "robustness.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=_CSV_FIELDS)
        wr.writeheader()
        for r in summary:
            wr.writerow({k: (json.dumps(r[k], sort_keys=True) if k == "stop_reasons" else r[k]) for k in _CSV_FIELDS})
    (out / "robustness.md").write_text(markdown_table(summary))
    (out / "robustness.json").write_text(json.dumps(_jsonable(result), indent=1))
    oat_cmds = {(float(v), float(t)) for v, t in grid.oat_commands}
    nominal_at_oat = {}
    for base in BASES:  # the nominal robot on the commands of the one-at-a-time episodes
        rs_ = [r for r in rows if r["group"] == "nominal" and r["base"] == base and (r["vx"], r["period"]) in oat_cmds]
        if rs_:
            nominal_at_oat[base] = aggregate(rs_)["survival"]
    plot_survival(summary, out / "robustness_survival.png", nominal_at_oat)
    p = acc["pooled"]
    say(
        f"robustness: random draws 3D survival {_fmt(p['survival'], 2)} ({_fmt(p['survival_pd_settled'], 2)} on the "
        f"{len(draws.get('3d', [])) - len(unsettled)} of {len(draws.get('3d', []))} whose PD loop settles), "
        f"speed error {_fmt(p['speed_error'])} m/s, hop "
        f"within 10 % of T {_fmt(p['hop_within_10pct'], 2)}, nominal 3D speed error {_fmt(p['nominal_speed_error'])} m/s, "
        f"clamp fraction {_fmt(p['clamp_fraction'])}; {wall:.0f} s; written to {out}"
    )
    return result
