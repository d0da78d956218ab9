"""The hopping task simulated on the real 3-RSR closed chain in MJX (row 3 of the transfer
comparison, "training on the parallel simulation").

Same task, observations, rewards, randomization and pushes as :class:`HopperEnv`; only the body
changes: the leg is :mod:`omega.physics.parallel_model` (three hip hinges driven by the motors,
spherical knees, shanks closed onto the foot by ``connect`` equalities), and the low level is the
paper's PD on the motors with no conversion at all: τ^P = K_p (q^P_des − q^P) − K_d q̇^P through the
AK60-6 envelope into the hip actuators, q^P read from the hip joints. This is what runs on the
robot, and what the deployment loop runs on the CPU stand-in.

Differences from the template env, all explicit:

* Step: the closed chain needs ≤ 2 ms to stay assembled (docs/parallel_model.md), so
  ``config.physics_dt`` must be ≤ :data:`MAX_PHYSICS_DT_S`; :func:`closed_chain_config` sets the
  robot's 500 Hz PD rate (10 substeps per 50 Hz step).
* Geometry is the built leg's: ``randomization.leg_length_scale`` must be (1, 1) (the MJCF has
  fixed link lengths; :func:`closed_chain_config` sets it). Link-mass randomization scales the
  three thighs and three shanks; armature and damping randomization the three hip hinges.
* Validity: the template's "inside the parallel workspace" flag becomes "the chains are closed":
  the larger of the two closure gaps stays below :data:`MAX_CLOSURE_ERROR_M` at every substep
  (else the episode fails, like a non-finite state).
* The foot (for contact and clearance) is FK^P of the measured motor angles, which the chains
  match to their closure error (~2 mm under hopping loads); q^S in ``info`` is IK^S of that foot.
* ``low_level='serial_pd'`` is not available here (there is no serial joint to control).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from omega.kin.geometry import DEFAULT_LEG
from omega.kin.parallel import fk
from omega.kin.serial import serial_ik
from omega.physics import parallel_model as pm
from omega.physics import robot as rb
from omega.physics.config import EnvConfig
from omega.physics.env import EpisodeParams, HopperEnv, delay_line

MAX_PHYSICS_DT_S = pm.RECOMMENDED_TIMESTEP_S  # measured: the chains open by 15–28 mm at 5 ms
MAX_CLOSURE_ERROR_M = 0.01  # chosen: 2–5× the worst gap measured under random PD targets at 2 ms
ROBOT_PD_HZ = 500.0  # paper: the robot's motor PD rate


def closed_chain_config(config: EnvConfig = EnvConfig()) -> EnvConfig:
    """``config`` with what the closed chain needs: the robot's 500 Hz PD/physics rate and no
    link-length randomization (the MJCF's geometry is fixed)."""
    rz = dataclasses.replace(config.randomization, leg_length_scale=(1.0, 1.0))
    return dataclasses.replace(config, pd_hz=ROBOT_PD_HZ, randomization=rz)


class ClosedChainEnv(HopperEnv):
    """:class:`HopperEnv` on the closed-chain model (see the module docstring). Build with
    ``ClosedChainEnv(closed_chain_config(cfg))``; reset/step are the same pure functions."""

    def __init__(self, config: EnvConfig = closed_chain_config()):
        cfg = config
        if cfg.physics_dt > MAX_PHYSICS_DT_S + 1e-12:
            raise ValueError(
                f"the closed chain needs a physics step ≤ {MAX_PHYSICS_DT_S * 1e3:g} ms (pd_hz ≥ "
                f"{1 / MAX_PHYSICS_DT_S:g}); got pd_hz={cfg.pd_hz}. Use closed_chain_config(config)."
            )
        if tuple(cfg.randomization.leg_length_scale) != (1.0, 1.0):
            raise ValueError(
                "the closed-chain model has fixed link lengths: randomization.leg_length_scale must be "
                f"(1, 1), got {cfg.randomization.leg_length_scale}. Use closed_chain_config(config)."
            )
        if cfg.low_level != "parallel_pd":
            raise ValueError(
                f"the closed chain has no serial joints: low_level must be 'parallel_pd', got {cfg.low_level!r}"
            )
        super().__init__(cfg)
        ix = self.index
        q_nom = pm.assembled_qpos(self.mj_model, ix, np.full(3, cfg.nominal_motor_rad))
        self._leg_qpos_idx = np.concatenate([ix.motor_qpos, ix.knee_qpos.reshape(-1)])
        self._leg_qpos_nominal = jnp.asarray(q_nom[self._leg_qpos_idx], jnp.float32)
        self._nominal_foot = fk(self._nominal_motor, DEFAULT_LEG)  # stands in where FK^P is undefined

    def _build_model(self):
        """The closed-chain MJCF (omega.physics.parallel_model) and its index."""
        return pm.build_parallel_model(self.config.physics_dt, self.config.planar, self.hfield)

    def _link_body_ids(self) -> np.ndarray:
        """The three thighs and three shanks."""
        return np.concatenate([self.index.thigh_bodies, self.index.shank_bodies])

    def _driven_dof_ids(self) -> np.ndarray:
        """The three hip hinges (the knee balls' armature and damping keep the chains' idle DoFs
        benign and are not randomized)."""
        return np.asarray(self.index.motor_qvel)

    # ------------------------------------------------------------------ leg state

    def serial_state(self, qpos, qvel):
        raise NotImplementedError("the closed chain has no serial joints; use leg_readout (q^S = IK^S(FK^P(q^P)))")

    def motor_state(self, qpos, qvel):
        """Motor angles q^P (3) [rad] and rates (3) [rad/s], read from the hip hinges."""
        return qpos[self.index.motor_qpos], qvel[self.index.motor_qvel]

    def _set_leg_qpos(self, qpos, params: EpisodeParams):
        """``qpos`` with the leg assembled at the nominal motor pose (precomputed)."""
        return qpos.at[self._leg_qpos_idx].set(self._leg_qpos_nominal)

    def leg_readout(self, data, params: EpisodeParams):
        """q^P from the hips, the foot as FK^P(q^P) [m, leg frame], q^S = IK^S(foot), and validity:
        the motor angles inside the motor range (where FK^P is defined)."""
        q_par, _ = self.motor_state(data.qpos, data.qvel)
        foot = fk(q_par, DEFAULT_LEG)
        valid = (
            jnp.all(q_par >= DEFAULT_LEG.q_min - 1e-3)
            & jnp.all(q_par <= DEFAULT_LEG.q_max + 1e-3)
            & jnp.all(jnp.isfinite(foot))
        )
        foot = jnp.where(jnp.isfinite(foot), foot, self._nominal_foot)
        return q_par, foot, serial_ik(foot), valid

    def closure_error(self, data) -> jnp.ndarray:
        """The larger of the two closure gaps [m] at the configuration the last step started from."""
        return jnp.max(pm.closure_error(self.index, data.site_xpos))

    # ------------------------------------------------------------------ physics

    def physics(self, data, params: EpisodeParams, target, prev_target, tau_queue):
        """The PD substeps of one control step on the motors (no conversion), with the target
        latency and the motor delay of :meth:`HopperEnv.physics`. Returns (data, mean Σ τ_P²
        [N²m²], last applied τ^P, chains-closed-at-every-substep flag, tau_queue)."""
        m = self.episode_model(params)
        act = jnp.asarray(self.index.motor_actuators)

        def substep(carry, i):
            d, queue = carry
            q, qd = self.motor_state(d.qpos, d.qvel)
            a = jnp.where(i < params.latency, prev_target, target)
            cmd = params.kp * (a - q) - params.kd * qd
            if self.motor_delay:
                cmd, queue = delay_line(queue, cmd, params.torque_delay)
            tau = rb.clip_motor_torque(cmd, qd, params.motor_strength)
            d = mjx.step(m, d.replace(ctrl=d.ctrl.at[act].set(tau)))
            return (d, queue), (tau, self.closure_error(d) < MAX_CLOSURE_ERROR_M)

        (data, tau_queue), (taus, closed) = jax.lax.scan(substep, (data, tau_queue), jnp.arange(self.config.n_substeps))
        return data, jnp.mean(jnp.sum(taus**2, -1)), taus[-1], jnp.all(closed), tau_queue
