"""Sim-to-sim transfer (the paper's "Comparison on Handling Sim-to-Real Gaps"), with the closed-chain
MuJoCo model as the stand-in robot, in 2D mode (planar base) on flat ground.

    python -m experiments.transfer --policy runs/ablation [--out runs/transfer]
    python -m experiments.transfer --policy runs/ablation --train-joint-target   # also trains row 2
    python -m experiments.transfer --train-joint-target --train-parallel-sim --train-only --preset paper  # rows 2, 3 on a GPU

Rows:
1. **Torque mapping (proposed)**: the policy trained on the serial template with the torque map
   (--policy, its proposed seed-0 run) deployed as is through :mod:`omega.deploy` (PD in motor
   space, Kp 20, Kd 0.5, 500 Hz, motor/sensor model). Metrics in the training simulation
   (HopperEnv, 2D, no randomization) and on the stand-in, and the motor torque traces of both:
   ``info['tau_parallel']`` vs the torque the loop sends, sampled at the last PD tick of every
   20 ms control period; similarity = Pearson correlation per motor after the first 1.2 s.
2. **Joint-target mapping** (Gu et al.): a policy trained on the template whose action is a desired
   *serial* joint position tracked by a PD in serial joint space (HopperEnv with
   ``EnvConfig.low_level='serial_pd'``); on the stand-in the serial
   targets go through IK^P(FK^S(·)) to motor targets, tracked by a motor PD whose gains are chosen
   empirically (a grid, best survival then speed error). Needs --joint-target-policy DIR or
   --train-joint-target (trains one with the --preset budget into OUT/joint_target/); without
   either the row is reported as not run.
3. **Parallel simulation**: a policy trained directly on the closed chain in MJX
   (:class:`omega.physics.closed_chain_env.ClosedChainEnv`: same task, motor PD at 500 Hz on a
   2 ms step, no conversion), deployed as is like row 1. Needs --parallel-sim-policy DIR or
   --train-parallel-sim (trains into OUT/parallel_sim/); without either the row reports only the
   evidence. Either way a short MJX check is run (random PD targets on the free-pitch 2D model at
   the template's training step 5 ms and at 2 ms: closure error, foot vs FK, NaN, cost per
   control step vs the template) next to the measurements of docs/parallel_model.md.

Outputs in --out: transfer.json, transfer.csv, summary.md, torque_traces.png,
torque_similarity.png, speed_traces.png, traces.npz.
"""

from __future__ import annotations

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import argparse  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from omega.deploy import (  # noqa: E402
    DeploymentLoop, JointTargetActions, LoopConfig, MotorModelConfig, StandInBackend, TorqueMappingActions,
    load_checkpoint_policy,
)
from omega.kin import fk  # noqa: E402
from omega.physics import robot as rb  # noqa: E402
from omega.physics.config import EnvConfig  # noqa: E402
from omega.physics.env import HopperEnv  # noqa: E402
from experiments.common import PRESETS, nominal_2d_config, time_budget_s, write_json  # noqa: E402

# The experiment (chosen; the paper's 2D flat-ground robot test ran T = 0.38 s, 0.2 m/s).
COMMAND_M_S = (0.2, 0.0)  # along world x: the planar base moves in the x–z plane
PERIOD_S = 0.38
SECONDS = 10.0
SIMILARITY_AFTER_S = 1.2  # paper: torque patterns align after the first 1.2 s
MIN_SIMILARITY_SAMPLES = 25  # 0.5 s at 50 Hz: fewer overlapping samples → no correlation reported
FALL_BASE_HEIGHT_M = EnvConfig().min_base_height_m  # the stand-in counts as fallen below this, as HopperEnv does
# Motor PD gains tried for the joint-target mapping on the stand-in (empirical choice).
JT_KP_GRID = (5.0, 10.0, 20.0, 40.0)
JT_KD_GRID = (0.2, 0.5, 1.0)


# --------------------------------------------------------------------------------------------
# Row 2's training env: HopperEnv with the PD in serial joint space
# --------------------------------------------------------------------------------------------


def joint_target_env(config: EnvConfig = EnvConfig()) -> HopperEnv:
    """HopperEnv whose action is a desired serial joint position tracked by a PD in serial joint
    space (``EnvConfig.low_level='serial_pd'``; gains: the paper's motor PD reflected to the serial
    joints at the nominal pose, roll/pitch ≈ 39 N·m/rad, length ≈ 1986 N/m for Kp 20)."""
    return HopperEnv(dataclasses.replace(config, low_level="serial_pd"))


def joint_target_actions(env: HopperEnv) -> JointTargetActions:
    """The deployment-side action map of a ``low_level='serial_pd'`` env: same nominal, scale and
    joint bounds as the env's ``motor_targets``."""
    return JointTargetActions(np.asarray(env.serial_nominal), np.asarray(env.serial_scale),
                              np.asarray(env.serial_low), np.asarray(env.serial_high))


ROW_POLICIES = ("joint_target", "parallel_sim")  # the rows that train their own policy


def parallel_sim_env(config: EnvConfig = EnvConfig()):
    """Row 3's training env: the same task on the closed chain in MJX, motor PD at the robot's
    500 Hz, no conversion (:class:`omega.physics.closed_chain_env.ClosedChainEnv`)."""
    from omega.physics.closed_chain_env import ClosedChainEnv, closed_chain_config

    return ClosedChainEnv(closed_chain_config(config))


def train_row_policy(kind: str, out_dir: Path, preset_name: str, overrides: dict | None = None,
                     time_budget_s: float | None = None) -> Path:
    """Train row ``kind``'s policy ("joint_target": template + serial PD; "parallel_sim": the
    closed chain) as the proposed variant, seed 0, with the preset's budget (and ``overrides`` of
    num_envs / num_chunks / iterations_per_chunk), within ``time_budget_s`` seconds if given;
    resumes from OUT/<kind>/train. Returns that folder (holding policies.npz)."""
    from omega.agents.runner import run_training
    from omega.agents.train import make_trainer
    from omega.agents.variants import variant_array
    from omega.api import POLICIES_FILE, save_policies
    from omega.physics.terrain import TerrainConfig
    from experiments.common import ALL_TERRAINS, run_key, train_config

    if kind not in ROW_POLICIES:
        raise ValueError(f"kind must be one of {ROW_POLICIES}, got {kind!r}")
    preset = {**PRESETS[preset_name], **{k: v for k, v in (overrides or {}).items() if v is not None}}
    terrain = ALL_TERRAINS if preset["terrain"] == "mixed" else TerrainConfig()
    env = (joint_target_env if kind == "joint_target" else parallel_sim_env)(EnvConfig(terrain=terrain))
    trainer = make_trainer(train_config(preset), env)
    state = jax.jit(trainer.init)(run_key("proposed", 0), variant_array("proposed"))
    run_dir = out_dir / kind / "train"
    print(f"[transfer] training the {kind} policy ({preset_name} preset: {preset['num_envs']} envs, "
          f"{preset['num_chunks']} x {preset['iterations_per_chunk']} iterations) into {run_dir}", flush=True)
    state, _ = run_training(jax.jit(trainer.train_chunk), state, preset["num_chunks"], str(run_dir),
                            print_fn=lambda s: print(s, flush=True), time_budget_s=time_budget_s)
    save_policies(run_dir / POLICIES_FILE, state)
    return run_dir


# --------------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------------


def run_training_sim(env: HopperEnv, policy, seconds: float, command, period, seed: int = 0) -> dict:
    """One episode in the training simulation with any ``obs_dict -> raw action`` policy: the
    jitted ``env.step_no_reset`` stepped from Python, the command and period set with
    ``env.with_command`` (as omega.evaluation does)."""
    steps = int(round(seconds * env.config.policy_hz))
    strong = lambda t: jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), t)  # noqa: E731
    state = strong(jax.jit(env.with_command)(jax.jit(env.reset)(jax.random.PRNGKey(seed)),
                                             jnp.asarray(command, jnp.float32), jnp.float32(period)))
    step = jax.jit(env.step_no_reset)
    keys = ("tau_parallel", "base_lin_vel", "base_rpy", "base_pos", "contact", "failure")
    rec = {k: [] for k in keys}
    alive, n_alive = True, 0
    for _ in range(steps):
        obs = {"state": np.asarray(state.obs["state"]), "history": np.asarray(state.obs["history"])}
        action = np.asarray(policy(obs), np.float32)
        state = step(state, jnp.asarray(action))
        info = jax.device_get({k: state.info[k] for k in keys})
        alive = alive and float(info["failure"]) <= 0
        n_alive += int(alive)
        for k in keys:
            rec[k].append(np.asarray(info[k]))
        if not alive:
            break
    tr = {k: np.asarray(v) for k, v in rec.items()}
    n = len(tr["failure"])
    pad = lambda a: np.concatenate([a, np.full((steps - n,) + a.shape[1:], np.nan)]) if n < steps else a  # noqa: E731
    alive_mask = np.arange(steps) < n_alive
    return dict(t=np.arange(1, steps + 1) * env.config.control_dt, tau=pad(tr["tau_parallel"]), vx=pad(tr["base_lin_vel"][:, 0]),
                pitch=pad(tr["base_rpy"][:, 1]), height=pad(tr["base_pos"][:, 2]), contact=pad(tr["contact"]), alive=alive_mask,
                survival_time_s=n_alive * env.config.control_dt, survived=n_alive == steps)


def run_stand_in(policy, seconds: float, command, period, kp: float = 20.0, kd: float = 0.5, action_map=None,
                 motor: MotorModelConfig = MotorModelConfig(), nominal_motor: float = 0.3) -> dict:
    """One episode on the closed-chain stand-in through the deployment loop, sampled at the ends
    of the 20 ms control periods (as the training-simulation trace)."""
    backend = StandInBackend(planar=True, motor=motor, init_motor_rad=nominal_motor)
    cfg = LoopConfig(kp=kp, kd=kd)
    loop = DeploymentLoop(policy, backend, cfg, command=command, period=period, action_map=action_map)

    def fell(tr):
        return "fall" if tr["base_height"] < FALL_BASE_HEIGHT_M else None

    log = loop.run(seconds, truth=backend.truth, stop_when=fell)
    dec = cfg.decimation
    n_ctrl = int(round(seconds * cfg.policy_hz))
    idx = np.arange(1, n_ctrl + 1) * dec - 1  # last PD tick of control period k
    n_ticks = len(log["tau"])
    t = (idx + 1) * backend.pd_dt
    alive = idx < n_ticks
    if log["stopped"]:
        alive &= t <= log["survival_time_s"] + 1e-9
    safe = np.minimum(idx, n_ticks - 1)
    pad = lambda a: np.where(alive.reshape((-1,) + (1,) * (a.ndim - 1)), a[safe], np.nan)  # noqa: E731
    contact = (log["truth/foot_clearance"] < 0.002).astype(float)
    return dict(t=t, tau=pad(log["tau"]), tau_applied=pad(log["truth/applied_torque"]), vx=pad(log["truth/base_lin_vel_world"][:, 0]),
                pitch=pad(log["truth/base_rpy"][:, 1]), height=pad(log["truth/base_height"]), contact=pad(contact),
                closure_error_max=float(np.max(log["truth/closure_error"])), alive=alive,
                survival_time_s=float(log["survival_time_s"]), survived=log["stopped"] is None,
                stop_reason=log["stopped"], invalid_targets=int(getattr(action_map, "invalid", 0)))


def episode_metrics(ep: dict, command) -> dict:
    a = ep["alive"]
    vx = ep["vx"][a]
    contact = np.nan_to_num(ep["contact"][a])
    touchdowns = int(np.sum((contact[1:] > 0) & (contact[:-1] <= 0)))
    return dict(survival_time_s=ep["survival_time_s"], survived=bool(ep["survived"]),
                speed_error=float(np.mean(np.abs(vx - command[0]))) if vx.size else float("nan"),
                mean_vx=float(np.mean(vx)) if vx.size else float("nan"), touchdowns=touchdowns)


def torque_similarity(sim: dict, real: dict, after_s: float = SIMILARITY_AFTER_S) -> dict:
    """Pearson correlation and RMS difference per motor of the two 50 Hz torque traces over the
    time both are alive after ``after_s``; also over the whole common window."""
    both = sim["alive"] & real["alive"]

    def stats(mask):
        n = int(mask.sum())
        if n < MIN_SIMILARITY_SAMPLES:
            return dict(samples=n, correlation=[float("nan")] * 3, mean_correlation=float("nan"), rms_diff_nm=[float("nan")] * 3,
                        rms_sim_nm=[float("nan")] * 3)
        a, b = sim["tau"][mask], real["tau"][mask]
        corr = [float(np.corrcoef(a[:, i], b[:, i])[0, 1]) if np.std(a[:, i]) > 1e-9 and np.std(b[:, i]) > 1e-9 else float("nan")
                for i in range(3)]
        return dict(samples=n, correlation=corr, mean_correlation=float(np.nanmean(corr)) if np.isfinite(corr).any() else float("nan"),
                    rms_diff_nm=np.sqrt(np.mean((a - b) ** 2, 0)).tolist(), rms_sim_nm=np.sqrt(np.mean(a**2, 0)).tolist())

    return {"after": stats(both & (sim["t"] > after_s)), "whole": stats(both), "after_s": after_s}


# --------------------------------------------------------------------------------------------
# Row 3: can MJX simulate the closed chain?
# --------------------------------------------------------------------------------------------


def parallel_sim_check(seconds: float = 2.0, dts=(0.005, 0.002), seed: int = 0) -> dict:
    """Free-pitch 2D closed-chain model in float32 MJX (one env, jitted scan), the paper's PD to
    random motor targets in the motor range every 20 ms through the AK60-6 envelope (exploration-
    like actions), dropped from 5 cm: closure error, |foot − FK^P(q)|, NaN; and the physics cost
    of one 50 Hz control step (PD + mjx.step only) vs the serial template at its 5 ms step."""
    from mujoco import mjx

    from omega.kin import DEFAULT_LEG
    from omega.physics import parallel_model as pm
    from omega.physics.template_model import build_template_model

    out = {}
    q0 = np.full(3, 0.3)
    z0 = -float(np.asarray(fk(q0))[2]) + rb.FOOT_RADIUS_M + 0.05
    rng = np.random.default_rng(seed)
    n_ctrl = int(round(seconds * 50))
    targets = jnp.asarray(rng.uniform(DEFAULT_LEG.q_min, DEFAULT_LEG.q_max, (n_ctrl, 3)), jnp.float32)

    def timed(f, x):
        jax.block_until_ready(f(x))  # compile
        t0 = time.perf_counter()
        r = jax.block_until_ready(f(x))
        return r, time.perf_counter() - t0

    for dt in dts:
        m, ix = pm.build_parallel_model(dt, planar=True)
        mx = mjx.put_model(m)
        d0 = mjx.make_data(m).replace(qpos=jnp.asarray(pm.assembled_qpos(m, ix, q0, base_pos=[0, 0, z0]), jnp.float32))
        sub = int(round(0.02 / dt))
        mq, mv = jnp.asarray(ix.motor_qpos), jnp.asarray(ix.motor_qvel)

        def pd_step(d, tgt, mx=mx, mq=mq, mv=mv):
            q, qd = d.qpos[mq], d.qvel[mv]
            return mjx.step(mx, d.replace(ctrl=rb.clip_motor_torque(20.0 * (tgt - q) - 0.5 * qd, qd)))

        def control_step(d, tgt, sub=sub, ix=ix, m=m, mq=mq, pd_step=pd_step):
            def phys(d, _):
                q_before = d.qpos[mq]
                d = pd_step(d, tgt)
                # mjx.step leaves xpos/site_xpos at the configuration it started from (q_before)
                foot = pm.foot_position_leg_frame(m, d)
                return d, (jnp.max(pm.closure_error(ix, d.site_xpos)), jnp.linalg.norm(foot - fk(q_before)))
            d, (ce, fe) = jax.lax.scan(phys, d, None, length=sub)
            return d, (ce, fe, jnp.all(jnp.isfinite(d.qpos)))

        def physics_only(d, sub=sub, pd_step=pd_step):
            return jax.lax.scan(lambda d, tgt: (jax.lax.fori_loop(0, sub, lambda _, d: pd_step(d, tgt), d), None), d, targets)[0]

        (_, (ce, fe, fin)) = jax.block_until_ready(jax.jit(lambda d: jax.lax.scan(control_step, d, targets))(d0))
        _, wall = timed(jax.jit(physics_only), d0)
        ce, fe, fin = np.asarray(ce), np.asarray(fe), np.asarray(fin)
        first_bad = int(np.argmin(fin)) if not fin.all() else None
        ok = fin if first_bad is None else np.arange(len(fin)) < first_bad
        ce, fe = ce[ok].reshape(-1) * 1e3, fe[ok].reshape(-1) * 1e3
        fe = fe[np.isfinite(fe)]  # NaN where a hip is past its range (FK^P undefined there)
        pct = lambda x, q: float(np.percentile(x, q)) if x.size else float("nan")  # noqa: E731
        out[f"closed_chain_dt_{dt * 1e3:g}ms"] = dict(
            timestep_s=dt, substeps_per_control_step=sub, finite=bool(fin.all()), first_nonfinite_control_step=first_bad,
            closure_error_mm=dict(median=pct(ce, 50), p95=pct(ce, 95), max=pct(ce, 100)),
            foot_vs_fk_mm=dict(median=pct(fe, 50), p95=pct(fe, 95), max=pct(fe, 100)),
            physics_control_steps_per_s_one_env=n_ctrl / wall)
    mt, _ = build_template_model(0.005, planar=True)
    mtx = mjx.put_model(mt)
    dt0 = mjx.make_data(mt)
    dt0 = dt0.replace(qpos=dt0.qpos.at[1].set(z0))  # base_z slide
    run_t = jax.jit(lambda d: jax.lax.scan(lambda d, _: (jax.lax.fori_loop(0, 4, lambda _, d: mjx.step(mtx, d), d), None), d, None, length=n_ctrl)[0])
    _, wall = timed(run_t, dt0)
    out["template_dt_5ms"] = dict(timestep_s=0.005, substeps_per_control_step=4, physics_control_steps_per_s_one_env=n_ctrl / wall)
    out["cost_ratio_closed_chain_2ms_vs_template"] = (out["template_dt_5ms"]["physics_control_steps_per_s_one_env"]
                                                     / out["closed_chain_dt_2ms"]["physics_control_steps_per_s_one_env"])
    m2, _ = pm.build_parallel_model(0.002, planar=True)
    out["model_size"] = dict(closed_chain=dict(nq=int(m2.nq), nv=int(m2.nv), neq=int(m2.neq), equality_rows=6),
                             template=dict(nq=int(mt.nq), nv=int(mt.nv), neq=int(mt.neq)))
    return out


DOC_EVIDENCE = (
    "docs/parallel_model.md (CPU MuJoCo float64 / MJX float32): at 2 ms the chains stay closed to ~0.6 mm "
    "through drops and hops (MJX 0.56–0.62 mm) and to 2–5 mm under random PD targets (MJX 1.7–4.0 mm); at 5 ms "
    "(the template's 200 Hz training step) random targets open them by 15–28 mm; without knee armature/damping "
    "random targets blow the simulation up (MJX: NaN); fixed-base FK match ≤ 0.1 mm; the free base tips over "
    "~1.5 s after landing without a controller. Stable only with added (non-physical) knee armature/damping, "
    "a stiffer hip-limit solref and a ≤ 2 ms step."
)


# --------------------------------------------------------------------------------------------
# Plots and tables
# --------------------------------------------------------------------------------------------


def _similarity_span(sims):
    """The 'after 1.2 s' statistics if there are enough samples, else the whole common window."""
    if sims is None:
        return {"correlation": [float("nan")] * 3, "samples": 0}, "no data"
    if sims["after"]["samples"] >= MIN_SIMILARITY_SAMPLES:
        return sims["after"], f"after {SIMILARITY_AFTER_S} s"
    return sims["whole"], f"whole common window (< {MIN_SIMILARITY_SAMPLES} samples after {SIMILARITY_AFTER_S} s)"


def plot_torques(path: Path, sim: dict, real: dict, sim_label: str, real_label: str, sims, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st, span = _similarity_span(sims)
    fig, ax = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for i in range(3):
        ax[i].plot(sim["t"], np.where(sim["alive"], sim["tau"][:, i], np.nan), label=sim_label, color="C0")
        ax[i].plot(real["t"], real["tau"][:, i], label=real_label, color="C3", alpha=0.8)
        ax[i].axvline(SIMILARITY_AFTER_S, color="k", ls=":", lw=1)
        ax[i].set_ylabel(f"τ motor {i + 1} [N·m]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[-1].set_xlabel("time [s]")
    fig.suptitle(f"{title}\ncorrelation {span}: " + ", ".join(f"{x:.2f}" for x in st["correlation"]))
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_all(out: Path, sim: dict, real: dict, sim_label: str, real_label: str, sim_jt=None, real_jt=None, sims=None, sims_jt=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = [plot_torques(out / "torque_traces.png", sim, real, sim_label, real_label, sims,
                          "Torque mapping: motor torques τ^P, training simulation vs closed-chain stand-in")]
    if sim_jt is not None and real_jt is not None:
        files.append(plot_torques(out / "torque_traces_joint_target.png", sim_jt, real_jt, "training simulation (serial PD, τ^P equivalent)",
                                  "stand-in (IK^P(FK^S) targets, motor PD)", sims_jt, "Joint-target mapping: motor torques"))
    st, span = _similarity_span(sims)
    c = st["correlation"]
    fig, ax = plt.subplots(1, 3, figsize=(11, 3.6))
    m = sim["alive"] & real["alive"] & ((sim["t"] > SIMILARITY_AFTER_S) if span.startswith("after") else True)
    for i in range(3):
        if m.any():
            ax[i].scatter(sim["tau"][m, i], real["tau"][m, i], s=6, alpha=0.6)
            lo = float(np.nanmin([sim["tau"][m, i].min(), real["tau"][m, i].min()]))
            hi = float(np.nanmax([sim["tau"][m, i].max(), real["tau"][m, i].max()]))
            ax[i].plot([lo, hi], [lo, hi], "k--", lw=1)
        ax[i].set_xlabel(f"simulation τ{i + 1} [N·m]")
        ax[i].set_ylabel(f"stand-in τ{i + 1} [N·m]")
        ax[i].set_title(f"r = {c[i]:.2f} ({int(m.sum())} samples)")
    fig.suptitle(f"Torque mapping: similarity {span} (50 Hz samples, both alive)")
    fig.tight_layout()
    p = out / "torque_similarity.png"
    fig.savefig(p, dpi=120, bbox_inches="tight")
    plt.close(fig)
    files.append(p)

    fig, ax = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    series = [("torque mapping, training sim", sim, "C0", "-"), ("torque mapping, stand-in", real, "C3", "-")]
    if sim_jt is not None:
        series.append(("joint-target, training sim", sim_jt, "C2", "--"))
    if real_jt is not None:
        series.append(("joint-target, stand-in", real_jt, "C1", "--"))
    for name, ep, col, ls in series:
        ax[0].plot(ep["t"], np.where(ep["alive"], ep["vx"], np.nan), color=col, ls=ls, label=name)
        ax[1].plot(ep["t"], np.where(ep["alive"], ep["height"], np.nan), color=col, ls=ls, label=name)
    ax[0].axhline(COMMAND_M_S[0], color="k", ls=":", lw=1)
    ax[0].set_ylabel("base v_x [m/s]")
    ax[1].set_ylabel("base height [m]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend(fontsize=8, loc="upper right")
    fig.suptitle("Speed tracking (dotted: command) and base height, until failure")
    p = out / "speed_traces.png"
    fig.savefig(p, dpi=120, bbox_inches="tight")
    plt.close(fig)
    files.append(p)
    return files


def _fmt(x, f="{:.3f}"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f.format(x)


AGG_KEYS = ("survival_time_s", "speed_error", "mean_vx", "touchdowns", "torque_corr_after_1_2s", "torque_corr_whole")


def stand_in_trials(policy, seconds, command, period, trials: int, sim: dict, kp: float = 20.0, kd: float = 0.5,
                    action_map_fn=None, motor: MotorModelConfig = MotorModelConfig()):
    """``trials`` stand-in episodes that differ in the sensor-noise seed. Returns (episodes,
    per-trial metrics, {key: (mean, std)})."""
    eps, per = [], []
    for i in range(trials):
        ep = run_stand_in(policy, seconds, command, period, kp=kp, kd=kd, action_map=action_map_fn() if action_map_fn else None,
                          motor=dataclasses.replace(motor, seed=motor.seed + i))
        ts = torque_similarity(sim, ep)
        per.append(dict(**episode_metrics(ep, command), stop_reason=ep["stop_reason"], invalid_targets=ep["invalid_targets"],
                        closure_error_max_mm=ep["closure_error_max"] * 1e3,
                        torque_corr_after_1_2s=ts["after"]["mean_correlation"], torque_corr_whole=ts["whole"]["mean_correlation"],
                        torque_similarity=ts))
        eps.append(ep)
    agg = {}
    for k in AGG_KEYS:
        v = np.array([m[k] for m in per], float)
        agg[k] = (float(np.nanmean(v)), float(np.nanstd(v))) if np.isfinite(v).any() else (float("nan"), float("nan"))
    agg["survived"] = (float(np.mean([m["survived"] for m in per])), 0.0)
    return eps, per, agg


def _row(method, status, where, kp=None, kd=None, single=None, agg=None, notes="", trials=1):
    r = dict(method=method, status=status, where=where, kp=kp, kd=kd, trials=trials, notes=notes)
    for k in AGG_KEYS + ("survived",):
        if agg is not None:
            r[k], r[k + "_std"] = agg[k]
        elif single is not None and k in single:
            r[k], r[k + "_std"] = single[k], None
    return r


def _pm(r, k, f):
    m, sd = r.get(k), r.get(k + "_std")
    if m is None or (isinstance(m, float) and not math.isfinite(m)):
        return "—"
    return f.format(m) + (f" ± {f.format(sd)}" if sd is not None and r.get("trials", 1) > 1 and math.isfinite(sd) else "")


# --------------------------------------------------------------------------------------------


def _load_policy(label: str, path) -> object:
    """load_checkpoint_policy with a clear exit for a missing or wrong policy."""
    try:
        return load_checkpoint_policy(path)
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise SystemExit(f"[transfer] {label} {path}: {e}")


def _row_policy_dir(kind: str, given, train: bool, out: Path, preset: str, sizes: dict, budget) -> Path | None:
    """Row ``kind``'s policy folder: the one given, else a fresh training (``train``), else an
    earlier training in OUT/<kind>/train; None if there is none."""
    if given:
        return Path(given)
    if train:
        return train_row_policy(kind, out, preset, sizes, budget)
    d = out / kind / "train"
    return d if d.is_dir() else None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=None, help="folder of a trained torque-mapping policy (ablation output, uses proposed seed 0); "
                                                  "required unless --train-only")
    p.add_argument("--out", default="runs/transfer", help="output folder")
    p.add_argument("--seconds", type=float, default=SECONDS, help="episode length [s]")
    p.add_argument("--command", type=float, default=COMMAND_M_S[0], help="commanded forward speed [m/s]")
    p.add_argument("--period", type=float, default=PERIOD_S, help="gait period T [s]")
    p.add_argument("--trials", type=int, default=5, help="stand-in episodes per setting (sensor-noise seeds; the paper ran 5 robot trials)")
    p.add_argument("--joint-target-policy", default=None, help="folder of a trained joint-target policy (low_level='serial_pd')")
    p.add_argument("--train-joint-target", action="store_true", help="train a joint-target policy with the --preset budget if none is given")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="budget for --train-joint-target")
    p.add_argument("--envs", type=int, default=None, help="--train-joint-target: environments (preset default)")
    p.add_argument("--chunks", type=int, default=None, help="--train-joint-target: chunks (preset default)")
    p.add_argument("--iterations-per-chunk", type=int, default=None, help="--train-joint-target: PPO iterations per chunk")
    p.add_argument("--train-minutes", type=float, default=None, help="--train-joint-target: wall-clock budget [min] (resumable)")
    p.add_argument("--train-only", action="store_true", help="--train-joint-target: stop after training")
    p.add_argument("--parallel-sim-policy", default=None, help="folder of a policy trained on the closed chain in MJX (row 3)")
    p.add_argument("--train-parallel-sim", action="store_true", help="train row 3's policy on the closed chain in MJX with the --preset budget")
    p.add_argument("--skip-parallel-check", action="store_true", help="row 3: only the documented measurements, no MJX check")
    a = p.parse_args(argv)
    enable_compilation_cache()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = time_budget_s(a)
    sizes = dict(num_envs=a.envs, num_chunks=a.chunks, iterations_per_chunk=a.iterations_per_chunk)
    to_train = [k for k, flag in (("joint_target", a.train_joint_target), ("parallel_sim", a.train_parallel_sim)) if flag]
    if a.train_only:
        if not to_train:
            raise SystemExit("--train-only needs --train-joint-target and/or --train-parallel-sim")
        t0 = time.perf_counter()
        for i, kind in enumerate(to_train):  # the budget is shared: each gets its share of what is left
            left = None if budget is None else (budget - (time.perf_counter() - t0)) / (len(to_train) - i)
            train_row_policy(kind, out, a.preset, sizes, left)
        return
    if a.policy is None:
        raise SystemExit("--policy DIR is required (a trained torque-mapping policy, e.g. an ablation output folder)")
    command, period, n = (a.command, 0.0), a.period, a.trials
    t_start = time.perf_counter()
    result = {"command_m_s": command, "period_s": period, "seconds": a.seconds, "trials": n, "device": jax.devices()[0].device_kind,
              "stand_in": {"model": "omega.physics.parallel_model (planar: base x, z, pitch), 2 ms step",
                           "motor_model": dataclasses.asdict(MotorModelConfig()), "loop": dataclasses.asdict(LoopConfig()),
                           "fall": f"base height < {FALL_BASE_HEIGHT_M} m (simulator truth) or a safety stop"}}
    rows = []

    # ---- row 1: torque mapping
    pol = _load_policy("--policy", a.policy)
    print(f"[transfer] torque-mapping policy: {pol.info['path']} run {pol.info['run_index']} (iteration {pol.info['iteration']})", flush=True)
    env = HopperEnv(nominal_2d_config(a.seconds))
    tm_map = lambda: TorqueMappingActions.from_env_config(env.config)  # noqa: E731
    sim = run_training_sim(env, pol, a.seconds, command, period)
    m_sim = episode_metrics(sim, command)
    eps, per, agg = stand_in_trials(pol, a.seconds, command, period, n, sim, action_map_fn=tm_map)
    real, sim_tm = eps[0], per[0]["torque_similarity"]
    eps_i, per_i, agg_i = stand_in_trials(pol, a.seconds, command, period, 1, sim, action_map_fn=tm_map, motor=MotorModelConfig.ideal())
    result["torque_mapping"] = {"policy": pol.info, "training_sim": m_sim, "stand_in": {"mean_std": agg, "trials": per},
                                "stand_in_ideal_sensors": per_i[0]}
    rows.append(_row("torque_mapping", "ran", "training sim (template + torque map, PD 200 Hz, nominal)", 20.0, 0.5, single=m_sim))
    stops = ", ".join(sorted({str(m["stop_reason"]) for m in per}))
    rows.append(_row("torque_mapping", "ran", "stand-in (closed chain, loop 500 Hz, motor model)", 20.0, 0.5, agg=agg, trials=n, notes=f"stops: {stops}"))
    rows.append(_row("torque_mapping", "ran", "stand-in, ideal motor/sensors (no delay, no noise)", 20.0, 0.5, single=per_i[0],
                     notes=f"stop: {per_i[0]['stop_reason']}"))
    # control: the nominal pose held (raw action 0) through the same two paths — no policy chaos
    hold = lambda obs: np.zeros(3)  # noqa: E731
    sim_h = run_training_sim(env, hold, a.seconds, command, period)
    _, per_h, _ = stand_in_trials(hold, a.seconds, command, period, 1, sim_h, action_map_fn=tm_map)
    result["torque_mapping"]["control_nominal_hold"] = {"training_sim": episode_metrics(sim_h, command), "stand_in": per_h[0]}
    rows.append(_row("control: nominal hold", "ran", "training sim", 20.0, 0.5, single=episode_metrics(sim_h, command),
                     notes="raw action 0 (no policy): lands, stands, tips over"))
    rows.append(_row("control: nominal hold", "ran", "stand-in (motor model)", 20.0, 0.5, single=per_h[0], notes=f"stop: {per_h[0]['stop_reason']}"))
    print(f"[transfer] torque mapping: sim survival {m_sim['survival_time_s']:.2f} s; stand-in {agg['survival_time_s'][0]:.2f} ± "
          f"{agg['survival_time_s'][1]:.2f} s ({stops}); ideal {per_i[0]['survival_time_s']:.2f} s; torque correlation after 1.2 s "
          f"{agg['torque_corr_after_1_2s'][0]:.2f}, whole {agg['torque_corr_whole'][0]:.2f}", flush=True)

    # ---- row 2: joint-target mapping
    jt_dir = _row_policy_dir("joint_target", a.joint_target_policy, a.train_joint_target, out, a.preset, sizes, budget)
    sim_jt = real_jt = sims_jt = None
    if jt_dir is None:
        why = ("no joint-target policy: pass --joint-target-policy DIR or --train-joint-target (trains HopperEnv with "
               "EnvConfig(low_level='serial_pd')).")
        result["joint_target"] = {"status": "not run", "reason": why}
        rows.append(_row("joint_target", "not run", "—", notes=why))
        print(f"[transfer] joint-target mapping: not run ({why})", flush=True)
    else:
        pol_jt = _load_policy("joint-target policy", jt_dir)
        env_jt = joint_target_env(nominal_2d_config(a.seconds))
        sim_jt = run_training_sim(env_jt, pol_jt, a.seconds, command, period)
        m_sim_jt = episode_metrics(sim_jt, command)
        jt_map = lambda: joint_target_actions(env_jt)  # noqa: E731
        grid = []
        for kp in JT_KP_GRID:
            for kd in JT_KD_GRID:
                e, pt, ag = stand_in_trials(pol_jt, a.seconds, command, period, n, sim_jt, kp=kp, kd=kd, action_map_fn=jt_map)
                grid.append(dict(kp=kp, kd=kd, mean_std=ag, trials=pt, _ep=e[0]))
                print(f"[transfer] joint-target stand-in kp {kp:g} kd {kd:g}: survival {ag['survival_time_s'][0]:.2f} s, "
                      f"speed error {ag['speed_error'][0]:.3f}", flush=True)
        best = max(grid, key=lambda g: (g["mean_std"]["survival_time_s"][0], -np.nan_to_num(g["mean_std"]["speed_error"][0], nan=1e9)))
        real_jt = best["_ep"]
        sims_jt = best["trials"][0]["torque_similarity"]
        for g in grid:
            g.pop("_ep")
        result["joint_target"] = {"status": "ran", "policy": pol_jt.info, "training_sim": m_sim_jt, "gain_grid": grid,
                                  "best_gains": {"kp": best["kp"], "kd": best["kd"]},
                                  "serial_pd_gains_training": {"kp": np.asarray(env_jt.kp_serial).tolist(), "kd": np.asarray(env_jt.kd_serial).tolist()},
                                  "serial_action_scale": list(env_jt.config.serial_action_scale)}
        paper = next(g for g in grid if g["kp"] == 20.0 and g["kd"] == 0.5)
        rows.append(_row("joint_target", "ran", "training sim (template + serial PD, nominal)", single=m_sim_jt,
                         notes="PD^S = motor PD reflected to the serial joints at the nominal pose"))
        rows.append(_row("joint_target", "ran", "stand-in (IK^P(FK^S) targets, motor PD, best gains)", best["kp"], best["kd"], agg=best["mean_std"],
                         trials=n, notes=f"best of {len(grid)} gain pairs (survival, then speed error)"))
        rows.append(_row("joint_target", "ran", "stand-in (IK^P(FK^S) targets, motor PD, paper gains)", 20.0, 0.5, agg=paper["mean_std"], trials=n))
        print(f"[transfer] joint-target: sim survival {m_sim_jt['survival_time_s']:.2f} s; stand-in best (kp {best['kp']:g}, kd {best['kd']:g}) "
              f"{best['mean_std']['survival_time_s'][0]:.2f} s", flush=True)

    # ---- row 3: parallel simulation
    check = None if a.skip_parallel_check else parallel_sim_check()
    note3 = "see parallel_simulation.mjx_check in transfer.json"
    if check:
        c5, c2 = check["closed_chain_dt_5ms"], check["closed_chain_dt_2ms"]
        note3 = (f"MJX, random PD targets, 2 s: closure error p95/max {c5['closure_error_mm']['p95']:.1f}/{c5['closure_error_mm']['max']:.1f} mm "
                 f"at 5 ms (finite {c5['finite']}), {c2['closure_error_mm']['p95']:.1f}/{c2['closure_error_mm']['max']:.1f} mm at 2 ms "
                 f"(finite {c2['finite']}); foot vs FK^P max {c5['foot_vs_fk_mm']['max']:.1f} / {c2['foot_vs_fk_mm']['max']:.1f} mm; "
                 f"physics cost per control step {check['cost_ratio_closed_chain_2ms_vs_template']:.1f}x the template's")
    ps_dir = _row_policy_dir("parallel_sim", a.parallel_sim_policy, a.train_parallel_sim, out, a.preset, sizes, budget)
    result["parallel_simulation"] = {"documented": DOC_EVIDENCE, "mjx_check": check}
    if ps_dir is None:
        result["parallel_simulation"]["status"] = "not trained (evidence only)"
        rows.append(_row("parallel_simulation", "not trained", "MJX closed chain",
                         notes=f"no policy: pass --parallel-sim-policy DIR or --train-parallel-sim; {note3}"))
    else:
        pol_ps = _load_policy("parallel-simulation policy", ps_dir)
        env_ps = parallel_sim_env(nominal_2d_config(a.seconds))
        sim_ps = run_training_sim(env_ps, pol_ps, a.seconds, command, period)
        m_sim_ps = episode_metrics(sim_ps, command)
        ps_map = lambda: TorqueMappingActions.from_env_config(env_ps.config)  # noqa: E731  (same motor-target action)
        _, per_ps, agg_ps = stand_in_trials(pol_ps, a.seconds, command, period, n, sim_ps, action_map_fn=ps_map)
        result["parallel_simulation"].update(status="ran", policy=pol_ps.info, training_sim=m_sim_ps,
                                             stand_in={"mean_std": agg_ps, "trials": per_ps})
        rows.append(_row("parallel_simulation", "ran", "training sim (closed chain in MJX, motor PD 500 Hz, nominal)", 20.0, 0.5,
                         single=m_sim_ps, notes=note3))
        rows.append(_row("parallel_simulation", "ran", "stand-in (closed chain, loop 500 Hz, motor model)", 20.0, 0.5, agg=agg_ps, trials=n))
        print(f"[transfer] parallel simulation: sim survival {m_sim_ps['survival_time_s']:.2f} s; stand-in "
              f"{agg_ps['survival_time_s'][0]:.2f} ± {agg_ps['survival_time_s'][1]:.2f} s, speed error {agg_ps['speed_error'][0]:.3f}", flush=True)

    # ---- outputs
    result["total_seconds"] = time.perf_counter() - t_start
    write_json(out / "transfer.json", result)
    keys = ["method", "status", "where", "kp", "kd", "trials"] + [x for k in AGG_KEYS + ("survived",) for x in (k, k + "_std")] + ["notes"]
    with open(out / "transfer.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in keys})
    np.savez(out / "traces.npz", **{f"tm_sim_{k}": v for k, v in sim.items() if isinstance(v, np.ndarray)},
             **{f"tm_standin_{k}": v for k, v in real.items() if isinstance(v, np.ndarray)},
             **({f"jt_sim_{k}": v for k, v in sim_jt.items() if isinstance(v, np.ndarray)} if sim_jt else {}),
             **({f"jt_standin_{k}": v for k, v in real_jt.items() if isinstance(v, np.ndarray)} if real_jt else {}))
    figs = plot_all(out, sim, real, "training simulation (HopperEnv τ^P)", "stand-in (closed chain, loop τ^P), trial 0", sim_jt, real_jt,
                    sim_tm, sims_jt)
    lines = [f"# Transfer to the closed-chain stand-in (2D, flat; command {command[0]} m/s, T = {period} s, {a.seconds:g} s episodes)", "",
             f"Stand-in rows: mean ± std over {n} trials (sensor-noise seeds). Torque correlation: Pearson, per motor then averaged, of "
             f"the 50 Hz τ^P traces (training sim vs stand-in), over the time both are alive, after {SIMILARITY_AFTER_S} s and over the whole window.", "",
             "| method | status | where | Kp | Kd | survival [s] | speed error [m/s] | mean v_x [m/s] | touchdowns | torque corr. after 1.2 s | torque corr. whole | notes |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['status']} | {r['where']} | {_fmt(r.get('kp'), '{:g}')} | {_fmt(r.get('kd'), '{:g}')} | "
                     f"{_pm(r, 'survival_time_s', '{:.2f}')} | {_pm(r, 'speed_error', '{:.3f}')} | {_pm(r, 'mean_vx', '{:.3f}')} | "
                     f"{_pm(r, 'touchdowns', '{:.1f}')} | {_pm(r, 'torque_corr_after_1_2s', '{:.2f}')} | "
                     f"{_pm(r, 'torque_corr_whole', '{:.2f}')} | {r.get('notes', '')} |")
    s, span = _similarity_span(sim_tm)
    lines += ["", f"Torque similarity (torque mapping, trial 0, {span}, {s['samples']} common 50 Hz samples): correlation per motor "
              + ", ".join(_fmt(x, "{:.2f}") for x in s["correlation"]) + "; RMS difference [N·m] "
              + ", ".join(_fmt(x, "{:.2f}") for x in s["rms_diff_nm"]) + " (RMS of the simulated torque "
              + ", ".join(_fmt(x, "{:.2f}") for x in s["rms_sim_nm"]) + ").",
              "", f"Parallel simulation, evidence on the MJX model: {DOC_EVIDENCE}", "",
              f"Policy: {pol.info['path']} (iteration {pol.info['iteration']}). Wall time {result['total_seconds'] / 60:.1f} min.", "",
              *[f"![{f.stem}]({f.name})" for f in figs]]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:6 + len(rows)]))
    print(f"[transfer] wrote {out}/summary.md, transfer.json, transfer.csv, {', '.join(f.name for f in figs)}")


if __name__ == "__main__":
    main()
