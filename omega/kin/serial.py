"""Kinematics of the serial template S: roll (about x), pitch (about the rolled y), prismatic.

``q^S = [roll, pitch, length]`` in [rad, rad, m]; the foot is
``FK^S(q^S) = R_x(roll) R_y(pitch) [0, 0, −length]`` in the leg frame (z up), that is
``[−l sin(pitch), l cos(pitch) sin(roll), −l cos(pitch) cos(roll)]``.
Positive roll swings the foot toward +y, positive pitch toward −x (right-hand rule about the axes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from omega.kin.geometry import DEFAULT_TEMPLATE, SerialTemplate


def serial_fk(qs: jnp.ndarray) -> jnp.ndarray:
    """FK^S: template joints (..., 3) [rad, rad, m] → foot position (..., 3) [m, leg frame]."""
    qs = jnp.asarray(qs)
    roll, pitch, length = qs[..., 0], qs[..., 1], qs[..., 2]
    return jnp.stack(
        [
            -length * jnp.sin(pitch),
            length * jnp.cos(pitch) * jnp.sin(roll),
            -length * jnp.cos(pitch) * jnp.cos(roll),
        ],
        axis=-1,
    )


def serial_ik(x: jnp.ndarray) -> jnp.ndarray:
    """IK^S: foot position (..., 3) [m] → template joints (..., 3), the branch with the foot below
    the hip (cos pitch > 0). NaN at the hip centre itself (x = 0), where no direction exists."""
    x = jnp.asarray(x)
    length = jnp.linalg.norm(x, axis=-1)
    lat = jnp.sqrt(x[..., 1] ** 2 + x[..., 2] ** 2)
    roll = jnp.arctan2(x[..., 1], -x[..., 2])
    pitch = jnp.arctan2(-x[..., 0], lat)
    q = jnp.stack([roll, pitch, length], axis=-1)
    return jnp.where((length > 0.0)[..., None], q, jnp.nan)


def serial_jacobian(qs: jnp.ndarray) -> jnp.ndarray:
    """J^S = ∂FK^S/∂q^S (..., 3, 3) [m/rad | 1] by ``jax.jacfwd``."""
    qs = jnp.asarray(qs)
    flat = qs.reshape(-1, 3)
    jac = jax.vmap(jax.jacfwd(serial_fk))(flat)
    return jac.reshape(qs.shape[:-1] + (3, 3))


def serial_in_range(qs: jnp.ndarray, template: SerialTemplate = DEFAULT_TEMPLATE) -> jnp.ndarray:
    """Per-joint mask (..., 3): each template joint inside its configured range."""
    lo = jnp.array([template.roll_range[0], template.pitch_range[0], template.length_range[0]])
    hi = jnp.array([template.roll_range[1], template.pitch_range[1], template.length_range[1]])
    return (qs >= lo) & (qs <= hi)
