"""Evaluating trained policies: a deterministic policy function and batched evaluation episodes.

Everything here is jittable and vmappable: one call evaluates many episodes (commands × periods
× repeats) for one policy, and ``jax.vmap`` over the training runs evaluates a whole sweep.

Gait measures, per episode (foot clearance = foot sphere bottom above the terrain, in metres):
  * survival: no failure (fall, tilt, leg out of the parallel workspace) within the episode;
  * speed error: mean |v_xy − v_cmd| [m/s] over the steps alive, yaw frame;
  * hop period: mean time between consecutive touchdowns [s] (touchdown = contact 0 → 1);
  * flight: fraction of hop cycles (touchdown to touchdown) whose highest clearance reaches
    ``FLIGHT_CLEARANCE_M`` (the acceptance criterion: ≥ 2 cm at apex).
"""

from __future__ import annotations

from typing import Any, Callable, Dict

import jax
import jax.numpy as jnp

from omega.agents.networks import Networks, policy_forward
from omega.agents.normalization import normalize_obs

FLIGHT_CLEARANCE_M = 0.02  # acceptance: foot clearance ≥ 2 cm at apex in every cycle


def make_policy(nets: Networks, normalize: bool = True, obs_clip: float | None = 10.0) -> Callable:
    """``policy(params, obs_stats, variant, obs) -> (action, velocity_estimate, contact_prob)``:
    the actor's mean action (deterministic) and the encoder's explicit estimates (yaw frame,
    m/s; contact probability)."""

    def policy(params, obs_stats, variant, obs):
        n = normalize_obs(obs_stats, obs, obs_clip, normalize)
        mean, _, enc = policy_forward(nets, params, n["history"], n["state"], variant)
        return mean, enc.velocity, jax.nn.sigmoid(enc.contact_logit)

    return policy


def make_evaluator(env: Any, policy: Callable, num_steps: int, record: bool = False) -> Callable:
    """Build ``evaluate(params, obs_stats, variant, command (2,), period (), key) -> dict``, one
    episode of ``num_steps`` control steps without auto-reset (vmap it over episodes).

    With ``record`` the result also holds per-step traces (time, base velocity, estimate, serial
    joints, motor torques, contact, phase, clearance).
    """
    dt = env.config.control_dt

    def evaluate(params, obs_stats, variant, command, period, key):
        state = env.with_command(env.reset(key), command, period)
        obs0 = dict(state.obs)
        obs0["state"] = obs0["state"].at[11:14].set(jnp.concatenate([jnp.asarray(command, jnp.float32), jnp.asarray(period, jnp.float32)[None]]))
        obs0["history"] = jnp.tile(obs0["state"][None], (obs0["history"].shape[0], 1))
        state = state.replace(obs=obs0, history=obs0["history"])
        init = dict(alive=jnp.bool_(True), steps=jnp.int32(0), err=jnp.float32(0.0), prev_contact=jnp.float32(1.0),
                    touchdowns=jnp.int32(0), last_td=jnp.float32(0.0), interval_sum=jnp.float32(0.0),
                    cycle_max=jnp.float32(0.0), cycles=jnp.int32(0), flight_cycles=jnp.int32(0))

        def body(carry, k):
            s, acc = carry
            action, v_est, c_est = policy(params, obs_stats, variant, s.obs)
            s = env.step_no_reset(s, action)
            alive_now = acc["alive"] & (s.info["failure"] <= 0)
            a = alive_now.astype(jnp.float32)
            t = (k + 1).astype(jnp.float32) * dt
            err = jnp.linalg.norm(s.info["base_lin_vel"][:2] - command)
            contact = s.info["contact"]
            td = (contact > 0) & (acc["prev_contact"] <= 0) & alive_now
            cycle_done = td & (acc["touchdowns"] > 0)
            new = dict(
                alive=alive_now,
                steps=acc["steps"] + alive_now.astype(jnp.int32),
                err=acc["err"] + a * err,
                prev_contact=contact,
                touchdowns=acc["touchdowns"] + td.astype(jnp.int32),
                last_td=jnp.where(td, t, acc["last_td"]),
                interval_sum=acc["interval_sum"] + jnp.where(cycle_done, t - acc["last_td"], 0.0),
                cycle_max=jnp.where(td, 0.0, jnp.maximum(acc["cycle_max"], s.info["foot_clearance"])),
                cycles=acc["cycles"] + cycle_done.astype(jnp.int32),
                flight_cycles=acc["flight_cycles"] + (cycle_done & (acc["cycle_max"] >= FLIGHT_CLEARANCE_M)).astype(jnp.int32),
            )
            trace = {}
            if record:
                trace = dict(t=t, base_lin_vel=s.info["base_lin_vel"], velocity_estimate=v_est, contact_estimate=c_est,
                             q_serial=s.info["q_serial"], q_parallel=s.info["q_parallel"], tau_parallel=s.info["tau_parallel"],
                             contact=contact, phase=s.info["phase"], clearance=s.info["foot_clearance"],
                             base_pos=s.info["base_pos"], base_rpy=s.info["base_rpy"], alive=a, qpos=s.data.qpos)
            return (s, new), trace

        (_, acc), trace = jax.lax.scan(body, (state, init), jnp.arange(num_steps))
        steps = jnp.maximum(acc["steps"], 1)
        cycles = jnp.maximum(acc["cycles"], 1)
        out: Dict[str, jnp.ndarray] = dict(
            survived=acc["alive"].astype(jnp.float32),
            survival_time_s=acc["steps"].astype(jnp.float32) * dt,
            speed_error=acc["err"] / steps,
            hop_period_s=jnp.where(acc["cycles"] > 0, acc["interval_sum"] / cycles, jnp.nan),
            flight_fraction=jnp.where(acc["cycles"] > 0, acc["flight_cycles"] / cycles, 0.0),
            hops=acc["cycles"].astype(jnp.float32),
        )
        if record:
            out["trace"] = trace
        return out

    return evaluate
