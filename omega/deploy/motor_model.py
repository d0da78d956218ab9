"""Actuator and sensor imperfections of the stand-in robot (NumPy, host side).

What the simulation backend puts between the deployment loop and the closed-chain MuJoCo model:

* **Control delay**: a torque command reaches the motor ``delay_ticks`` PD periods after it was
  sent (a FIFO of zeros at start). Covers the Pi → CAN → driver path (estimate: 2 ticks = 4 ms
  at 500 Hz; the training env randomizes 0–10 ms of target latency and can delay its PD the
  same way, ``RandomizationConfig.torque_delay_substeps``, off by default).
* **AK60-6 speed–torque envelope** at the *true* motor speed: ±9 N·m up to 160 rpm, falling
  linearly to 0 at 280 rpm (ref: omega_robot.md), times ``strength``.
* **Encoder**: AS5047D, 14 bit per turn (ref: on-board hardware list): angles are quantized to
  2π/2¹⁴ ≈ 0.022° (``encoder_bits = 0`` turns it off), plus an optional constant offset.
* **IMU** (LPMS-BE2): white noise on the orientation (a small random rotation, std per axis) and
  on the body-frame angular rate (estimates: 0.01 rad, 0.05 rad/s — the training env's
  observation noise at scale 1), plus an optional constant gyro bias and a mounting rotation
  (the sensor's frame tilted against the body frame: it reports its own orientation and its own
  frame's angular rate).

The same envelope formula is used by :mod:`omega.physics.robot` (JAX); this module restates it in
NumPy so the loop runs without JAX on the robot.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

# --- AK60-6 envelope (ref: ±9 N·m up to 160 rpm, linearly to 0 at 280 rpm) ---
PEAK_TORQUE_NM = 9.0
KNEE_SPEED_RAD_S = 160.0 * 2.0 * math.pi / 60.0
MAX_SPEED_RAD_S = 280.0 * 2.0 * math.pi / 60.0

# --- AS5047D magnetic encoder (ref: 14-bit) ---
ENCODER_BITS = 14


def encoder_lsb_rad(bits: int = ENCODER_BITS) -> float:
    """Angle of one encoder count [rad] (2π / 2^bits); 0 for an ideal encoder (bits = 0)."""
    return 0.0 if bits <= 0 else 2.0 * math.pi / (1 << bits)


def envelope_limit(qd, strength: float = 1.0) -> np.ndarray:
    """Available torque magnitude [N·m] of an AK60-6 at output speed ``qd`` [rad/s]."""
    w = np.abs(np.asarray(qd, dtype=np.float64))
    frac = np.clip((MAX_SPEED_RAD_S - w) / (MAX_SPEED_RAD_S - KNEE_SPEED_RAD_S), 0.0, 1.0)
    return strength * PEAK_TORQUE_NM * frac


def clamp_to_envelope(tau, qd, strength: float = 1.0) -> np.ndarray:
    """Clip torques [N·m] to the speed–torque envelope at speeds ``qd`` [rad/s]."""
    lim = envelope_limit(qd, strength)
    return np.clip(np.asarray(tau, dtype=np.float64), -lim, lim)


def quantize_angle(q, bits: int = ENCODER_BITS) -> np.ndarray:
    """Angles [rad] as an encoder of ``bits`` bits per turn reports them (round to the nearest
    count); unchanged for ``bits = 0``."""
    q = np.asarray(q, dtype=np.float64)
    lsb = encoder_lsb_rad(bits)
    return q if lsb == 0.0 else np.round(q / lsb) * lsb


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def small_rotation_quat(rotvec) -> np.ndarray:
    """Unit quaternion of the rotation vector ``rotvec`` [rad]."""
    v = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = v / angle
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _quat_conj(q) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _quat_rotate(q, v) -> np.ndarray:
    """R(q) v for a unit quaternion q (w, x, y, z)."""
    return quat_mul(quat_mul(q, np.concatenate([[0.0], np.asarray(v, np.float64)])), _quat_conj(q))[1:]


def _rpy_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of Z-Y-X Euler angles [rad] (R = R_z(yaw) R_y(pitch) R_x(roll))."""
    return quat_mul(
        quat_mul(small_rotation_quat([0.0, 0.0, yaw]), small_rotation_quat([0.0, pitch, 0.0])),
        small_rotation_quat([roll, 0.0, 0.0]),
    )


@dataclasses.dataclass(frozen=True)
class MotorModelConfig:
    """Imperfections of the stand-in's motors and sensors (see the module docstring).

    ``ideal()`` turns everything off (no delay, no quantization, no noise; the envelope stays,
    since it is physics, unless ``envelope=False``).
    """

    delay_ticks: int = 2  # estimate: PD periods between sending a torque and the motor applying it
    envelope: bool = True  # apply the AK60-6 speed–torque envelope at the true speed
    strength: float = 1.0  # scale of the envelope (motor strength)
    encoder_bits: int = ENCODER_BITS  # 0 = ideal encoder
    encoder_offset_rad: tuple = (0.0, 0.0, 0.0)  # calibration error of each motor's zero
    imu_orientation_noise_rad: float = 0.01  # estimate: std of a random rotation about each axis
    imu_gyro_noise_rad_s: float = 0.05  # estimate: std of the angular-rate noise per axis
    imu_gyro_bias_rad_s: tuple = (0.0, 0.0, 0.0)
    driver_velocity_noise_rad_s: float = 0.0  # noise of the driver's velocity reading, if used
    # IMU mounting error: roll, pitch, yaw [rad] (Z-Y-X) of the sensor frame in the body frame.
    imu_mount_rpy_rad: tuple = (0.0, 0.0, 0.0)
    seed: int = 0

    @staticmethod
    def ideal(envelope: bool = True) -> "MotorModelConfig":
        return MotorModelConfig(
            delay_ticks=0, envelope=envelope, encoder_bits=0, imu_orientation_noise_rad=0.0, imu_gyro_noise_rad_s=0.0
        )

    def validate(self) -> "MotorModelConfig":
        if self.delay_ticks < 0:
            raise ValueError(f"delay_ticks must be ≥ 0, got {self.delay_ticks}")
        if self.strength <= 0:
            raise ValueError("strength must be positive")
        if len(self.imu_mount_rpy_rad) != 3:
            raise ValueError(f"imu_mount_rpy_rad must be (roll, pitch, yaw), got {self.imu_mount_rpy_rad}")
        return self


class DelayLine:
    """A FIFO of ``n`` samples: ``push(x)`` returns what was pushed ``n`` calls earlier (zeros at
    the start); ``n = 0`` passes ``x`` straight through."""

    def __init__(self, n: int, size: int = 3):
        self.n, self.size = int(n), size
        self.reset()

    def reset(self) -> None:
        self._q = collections.deque([np.zeros(self.size) for _ in range(self.n)])

    def push(self, x) -> np.ndarray:
        x = np.array(x, dtype=np.float64).reshape(self.size)
        if self.n == 0:
            return x
        self._q.append(x)
        return self._q.popleft()


class MotorModel:
    """The three motors and the sensors of the stand-in (state: delay line and noise generator).

    ``actuate(tau_cmd, qd_true)`` → torques the motors apply at this tick; ``encoders(q_true)``,
    ``imu(quat, gyro)`` and ``driver_velocity(qd_true)`` → sensor readings.
    """

    def __init__(self, config: MotorModelConfig = MotorModelConfig()):
        self.config = config.validate()
        self.delay = DelayLine(config.delay_ticks, 3)
        r, p, y = (float(v) for v in config.imu_mount_rpy_rad)
        self._mount = None if (r, p, y) == (0.0, 0.0, 0.0) else _rpy_quat(r, p, y)
        self.reset()

    def reset(self) -> None:
        self.delay.reset()
        self.rng = np.random.default_rng(self.config.seed)

    def actuate(self, tau_cmd, qd_true) -> np.ndarray:
        """Delay the command, then limit it by the envelope at the true speed [N·m]."""
        tau = self.delay.push(tau_cmd)
        if self.config.envelope:
            tau = clamp_to_envelope(tau, qd_true, self.config.strength)
        return tau

    def encoders(self, q_true) -> np.ndarray:
        c = self.config
        return quantize_angle(np.asarray(q_true, dtype=np.float64) + np.asarray(c.encoder_offset_rad), c.encoder_bits)

    def driver_velocity(self, qd_true) -> np.ndarray:
        s = self.config.driver_velocity_noise_rad_s
        qd = np.asarray(qd_true, dtype=np.float64)
        return qd + (s * self.rng.standard_normal(3) if s > 0 else 0.0)

    def imu(self, quat_true, gyro_true):
        """Orientation (w, x, y, z) and body-frame angular rate [rad/s] as the IMU reports them."""
        c = self.config
        q = np.asarray(quat_true, dtype=np.float64)
        g = np.asarray(gyro_true, dtype=np.float64)
        if self._mount is not None:  # the sensor frame: orientation q ⊗ m, rate R(m)ᵀ ω
            q = quat_mul(q, self._mount)
            g = _quat_rotate(_quat_conj(self._mount), g)
        if c.imu_orientation_noise_rad > 0:
            q = quat_mul(q, small_rotation_quat(c.imu_orientation_noise_rad * self.rng.standard_normal(3)))
        g = g + np.asarray(c.imu_gyro_bias_rad_s)
        if c.imu_gyro_noise_rad_s > 0:
            g = g + c.imu_gyro_noise_rad_s * self.rng.standard_normal(3)
        return q / np.linalg.norm(q), g
