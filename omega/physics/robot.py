"""Physical numbers of the OMEGA hopper used by the simulation models, each with its source.

Sources: ``ref`` = ../shared/reference/omega_robot.md (paper + public hardware package);
``estimate`` = not published, chosen here (randomized around in training).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

# --- mass (ref: total 2.73 kg; split: estimate, "most mass in the body and motors") ---
TOTAL_MASS_KG = 2.73  # ref
BASE_MASS_KG = 2.45  # estimate: drum, three AK60-6 motors, electronics, balance rods
ROLL_LINK_MASS_KG = 0.01  # estimate: template roll link (massless in the real leg; kept tiny)
UPPER_LEG_MASS_KG = 0.12  # estimate: template pitch link, stands for the three thighs
LOWER_LEG_MASS_KG = 0.15  # estimate: template prismatic link, stands for shanks + foot
# Base inertia about its CoM, diagonal [kg·m²] (estimate: drum of 0.381 m diameter with rods).
BASE_INERTIA = (0.020, 0.020, 0.030)
BASE_COM_OFFSET_M = (0.0, 0.0, 0.03)  # estimate: CoM above the hip plane
DRUM_RADIUS_M = 0.1905  # ref: 381 mm drum
DRUM_HALF_HEIGHT_M = 0.04  # estimate (visual only)
FOOT_RADIUS_M = 0.02  # estimate: point foot modelled as a small sphere

# --- template joint dynamics (estimate) ---
# Reflected rotor inertia of the AK60-6 at the output, mapped loosely to the template joints.
ROLL_PITCH_ARMATURE = 0.002  # [kg·m²]
SLIDE_ARMATURE = 0.05  # [kg]
JOINT_DAMPING = 0.01  # [N·m·s/rad] / [N·s/m], small passive damping

# --- AK60-6 motor envelope (ref: ±9 N·m up to 160 rpm, falling linearly to 0 at 280 rpm) ---
MOTOR_PEAK_TORQUE_NM = 9.0
MOTOR_KNEE_SPEED_RAD_S = 160.0 * 2.0 * math.pi / 60.0
MOTOR_MAX_SPEED_RAD_S = 280.0 * 2.0 * math.pi / 60.0


def motor_torque_limit(qd: jnp.ndarray, strength: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """Available torque magnitude [N·m] of an AK60-6 at output speed ``qd`` [rad/s].

    ``strength`` scales the whole envelope (domain randomization of motor strength).
    """
    w = jnp.abs(qd)
    frac = jnp.clip((MOTOR_MAX_SPEED_RAD_S - w) / (MOTOR_MAX_SPEED_RAD_S - MOTOR_KNEE_SPEED_RAD_S), 0.0, 1.0)
    return strength * MOTOR_PEAK_TORQUE_NM * frac


def clip_motor_torque(tau: jnp.ndarray, qd: jnp.ndarray, strength: jnp.ndarray | float = 1.0) -> jnp.ndarray:
    """Clip commanded motor torques to the speed–torque envelope."""
    lim = motor_torque_limit(qd, strength)
    return jnp.clip(tau, -lim, lim)
