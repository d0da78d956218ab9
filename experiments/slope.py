"""The 10° slope comparison (the paper's robot experiment, here in simulation): the SLIP baseline
against the learned proposed policy, 2D mode, commanded to hold position.

    python -m experiments.slope [--out runs/slope] [--policy runs/ablation] [--trials 5] [--seconds 20]

Both controllers run through the same environment physics (serial template, torque map, AK60-6
envelope, 200 Hz PD periods, domain randomization as in training): the policy through
``HopperEnv.step_no_reset``, SLIP through :func:`omega.control.slip.slip_step`. Trial k of both
uses the same PRNG key, so the same initial state (pose on the slope, small pitch) and the same
sampled episode parameters (masses, friction, motor strength, latency, sensor noise).

* SLIP: command v = 0 with its position loop on (``v_des = 0.3 (x_hold − x̂)``, odometry).
* RL (``--policy``, an ablation output folder): its ``proposed`` run (seed ``--policy-seed``),
  command v = 0 and gait period ``--period``; the policy has no position input, so "hold
  position" is the zero-speed command. Without ``--policy`` the RL row is reported as "not run".

Metrics per trial (the paper's): along-slope displacement s(t) = Δx / cos θ of the base from its
start point (θ = 10°, 0 on flat ground).
* surviving time [s]: from the first lift-off (foot contact 1 → 0) until the first fall (the env's
  failure: tilt > 45°, base below 0.15 m, leg out of the parallel workspace) or the first exit from
  the safe zone |s| ≤ ``--radius`` (1.0 m), capped at the episode end (``--seconds`` after reset);
  0 if it never hops.
* position tracking error [m²]: mean of s(t)² over that surviving window.
Reported as mean ± std over trials (std with ddof = 0), slope and a flat-ground sanity row.

Outputs in --out: slope.csv (per trial), slope_summary.csv, slope.json, slope.md, slope_position.png
(s(t) for both controllers, slope and flat ground), trace.npz.
"""

from __future__ import annotations

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import argparse  # noqa: E402
import csv  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from omega.control.slip import SlipConfig, make_slip_step, slip_init  # noqa: E402
from omega.physics.config import EnvConfig, PushConfig  # noqa: E402
from omega.physics.env import HopperEnv  # noqa: E402
from omega.physics.terrain import TerrainConfig  # noqa: E402
from experiments.common import PRESETS, write_json  # noqa: E402

SLOPE_DEG = 10.0  # paper: 10° slope
SAFE_RADIUS_M = 1.0  # chosen: safe zone around the start point (the paper's boom has a 1 m arm)
PERIOD_S = 0.4  # chosen: gait period commanded to the policy (the paper's experiments use 0.38–0.4 s)
PAPER = {"slip": {"survival_s": (3.12, 0.48), "msd_m2": (0.0248, 0.0309)},
         "rl": {"survival_s": (8.04, 1.34), "msd_m2": (0.0039, 0.0034)}}
TRACE_KEYS = ("base_pos", "contact", "failure", "base_rpy", "base_height")


def make_env(terrain: str, seconds: float) -> HopperEnv:
    """The 2D-mode evaluation env on a 10° slope (``"slope"``) or flat ground (``"flat"``): no
    random pushes, domain randomization as in training."""
    tc = TerrainConfig(types=("slope",), slope_deg=(SLOPE_DEG, SLOPE_DEG)) if terrain == "slope" else TerrainConfig()
    return HopperEnv(EnvConfig(planar=True, terrain=tc, episode_length_s=seconds + 1.0,
                               push=PushConfig(random_interval_s=0.0)))


# ---------------------------------------------------------------------------------- metrics


def trial_metrics(t, disp, contact, failure, seconds: float, radius: float = SAFE_RADIUS_M) -> dict:
    """Surviving time and position tracking error of one trial (see the module docstring).

    Args:
      t: time after reset of each control step [s] (N,).
      disp: along-slope displacement from the start [m] (N,).
      contact: foot contact flag (N,); failure: the env's failure flag (N,).
      seconds: episode length [s] (the cap); radius: safe-zone radius [m].
    """
    t, disp = np.asarray(t, float), np.asarray(disp, float)
    contact = np.asarray(contact) > 0
    failure = np.maximum.accumulate(np.asarray(failure) > 0)  # a fall ends the trial for good
    lift = np.where(contact[:-1] & ~contact[1:] & ~failure[1:])[0] + 1  # lift-offs before any fall
    if len(lift) == 0:  # never hopped: end_s (for plots) is the fall, or the episode end
        end = float(t[np.argmax(failure)]) if failure.any() else min(float(t[-1]), seconds)
        return dict(survival_s=0.0, msd_m2=float("nan"), first_hop_s=float("nan"), fell=bool(failure.any()),
                    left_zone=bool((np.abs(disp) > radius).any()), end_s=end)
    i0 = int(lift[0])

    def first(mask):
        idx = np.where(mask[i0:])[0]
        return i0 + int(idx[0]) if len(idx) else None

    i_fall, i_zone = first(failure), first(np.abs(disp) > radius)
    i1 = min(i for i in (i_fall, i_zone, len(t)) if i is not None)
    t_end = min(float(t[i1]) if i1 < len(t) else float(t[-1]), seconds)
    window = disp[i0:max(i1, i0 + 1)]
    return dict(survival_s=max(t_end - float(t[i0]), 0.0), msd_m2=float(np.mean(window**2)), first_hop_s=float(t[i0]),
                fell=i_fall is not None and i1 == i_fall, left_zone=i_zone is not None and i1 == i_zone and i1 != i_fall,
                end_s=t_end)


def summarize(rows: list) -> dict:
    out = {}
    for k in ("survival_s", "msd_m2"):
        v = np.array([r[k] for r in rows], float)
        out[k] = (float(np.nanmean(v)), float(np.nanstd(v))) if np.isfinite(v).any() else (float("nan"), float("nan"))
    out["falls"] = int(sum(r["fell"] for r in rows))
    out["left_zone"] = int(sum(r["left_zone"] for r in rows))
    return out


# ---------------------------------------------------------------------------------- rollouts


def slip_rollouts(env: HopperEnv, keys, steps: int, cfg: SlipConfig = SlipConfig()):
    """SLIP episodes (one per key, vmapped), command 0 with position hold; per-step traces."""
    step = make_slip_step(env, cfg)

    def episode(key):
        s = env.with_command(env.reset(key), jnp.zeros(2), jnp.float32(PERIOD_S))
        c = slip_init(jax.random.fold_in(key, 7), cfg)

        def body(carry, _):
            s, c = carry
            s, c = step(s, c)
            return (s, c), {k: s.info[k] for k in TRACE_KEYS} | {"hops": c.hops}

        _, tr = jax.lax.scan(body, (s, c), None, length=steps)
        return tr, s.info["base_pos"]

    return jax.jit(jax.vmap(episode))(keys)


def load_proposed(policy_dir: str, preset_name: str, seed: int):
    """The proposed run of an ablation output folder (checkpoints or policies.npz) or policies file:
    (run with params / obs_stats / variant, policy fn, meta)."""
    from types import SimpleNamespace

    from omega.api import load_policy

    _, info = load_policy(policy_dir, run=("proposed", seed), preset=preset_name)
    run = SimpleNamespace(params=info["params"], obs_stats=info["obs_stats"], variant=info["variant"])
    meta = {"path": str(info["path"]), "run_index": info["run_index"], "iteration": info["iteration"]}
    return run, info["policy"], meta


def rl_rollouts(env: HopperEnv, keys, steps: int, run, policy):
    """Policy episodes through ``make_evaluator`` (record=True), command 0, period PERIOD_S."""
    from omega.evaluation import make_evaluator

    evaluate = make_evaluator(env, policy, steps, record=True)
    f = jax.jit(jax.vmap(lambda k: evaluate(run.params, run.obs_stats, run.variant, jnp.zeros(2), jnp.float32(PERIOD_S), k)))
    res = f(keys)
    tr = res["trace"]
    start = jax.vmap(lambda k: env.reset(k).info["base_pos"])(keys)
    failure = 1.0 - tr["alive"]
    return {"base_pos": tr["base_pos"], "contact": tr["contact"], "failure": failure, "base_rpy": tr["base_rpy"]}, start


def analyse(trace, start, terrain: str, seconds: float, radius: float, dt: float):
    cos_t = math.cos(math.radians(SLOPE_DEG if terrain == "slope" else 0.0))
    pos = np.asarray(trace["base_pos"])
    disp = (pos[..., 0] - np.asarray(start)[:, None, 0]) / cos_t
    n = pos.shape[1]
    t = np.arange(1, n + 1) * dt
    rows = [trial_metrics(t, disp[i], np.asarray(trace["contact"])[i], np.asarray(trace["failure"])[i], seconds, radius)
            for i in range(pos.shape[0])]
    return rows, t, disp


# ---------------------------------------------------------------------------------- outputs


def plot(out: Path, curves: dict, radius: float, seconds: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terrains = [t for t in ("slope", "flat") if any(k[1] == t for k in curves)]
    fig, axes = plt.subplots(len(terrains), 1, figsize=(9, 3.6 * len(terrains)), squeeze=False, sharex=True)
    colors = {"slip": "C1", "rl": "C0"}
    for ax, terrain in zip(axes[:, 0], terrains):
        for (ctrl, ter), (t, disp, rows) in curves.items():
            if ter != terrain:
                continue
            for i, (d, r) in enumerate(zip(disp, rows)):
                end = max(int(np.searchsorted(t, r["end_s"], side="right")), 1)
                ax.plot(t[:end], d[:end], color=colors[ctrl], lw=1.2, alpha=0.85,
                        label=f"{'SLIP' if ctrl == 'slip' else 'RL (proposed)'}" if i == 0 else None)
                if end < len(t):
                    ax.plot(t[end - 1], d[end - 1], "x", color=colors[ctrl], ms=7)
        ax.axhspan(-radius, radius, color="0.9", zorder=0)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylim(-1.6 * radius, 1.6 * radius)
        ax.set_ylabel("along-slope position [m]" if terrain == "slope" else "position [m]")
        ax.set_title(f"{'10° slope (uphill = +)' if terrain == 'slope' else 'flat ground'}: hold position, "
                     f"shaded = safe zone ±{radius:g} m, x = end of survival")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 0].set_xlim(0, seconds)
    path = out / "slope_position.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def fmt(ms, digits):
    m, s = ms
    return "n/a" if not np.isfinite(m) else f"{m:.{digits}f} ± {s:.{digits}f}"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/slope", help="output folder")
    p.add_argument("--policy", default=None, help="ablation output folder (checkpoints or policies.npz) or a policies file (RL row); none: 'not run'")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="preset the policy was trained with")
    p.add_argument("--policy-seed", type=int, default=0, help="which seed of the proposed variant")
    p.add_argument("--trials", type=int, default=5, help="trials per controller and terrain (paper: 5)")
    p.add_argument("--seconds", type=float, default=20.0, help="episode length [s]")
    p.add_argument("--radius", type=float, default=SAFE_RADIUS_M, help="safe-zone radius [m]")
    p.add_argument("--seed", type=int, default=0, help="base PRNG seed of the trials")
    p.add_argument("--no-flat", action="store_true", help="skip the flat-ground sanity row")
    a = p.parse_args(argv)
    enable_compilation_cache()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    keys = jax.random.split(jax.random.PRNGKey(a.seed), a.trials)  # the same trials for both controllers
    try:
        policy = load_proposed(a.policy, a.preset, a.policy_seed) if a.policy else None
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise SystemExit(f"[slope] --policy {a.policy}: {e}")
    terrains = ["slope"] + ([] if a.no_flat else ["flat"])
    results, curves, traces = {}, {}, {}
    for terrain in terrains:
        env = make_env(terrain, a.seconds)
        steps = int(round(a.seconds * env.config.policy_hz))
        dt = env.config.control_dt
        ctrls = ["slip"] + (["rl"] if policy else [])
        for ctrl in ctrls:
            ts = time.perf_counter()
            if ctrl == "slip":
                tr, start = slip_rollouts(env, keys, steps)
            else:
                tr, start = rl_rollouts(env, keys, steps, policy[0], policy[1])
            tr = jax.tree.map(np.asarray, tr)
            rows, t, disp = analyse(tr, np.asarray(start), terrain, a.seconds, a.radius, dt)
            results[(ctrl, terrain)] = rows
            curves[(ctrl, terrain)] = (t, disp, rows)
            traces[f"{ctrl}_{terrain}_disp"] = disp
            traces[f"{ctrl}_{terrain}_contact"] = tr["contact"]
            s = summarize(rows)
            print(f"[slope] {ctrl:4s} {terrain:5s}: surviving {fmt(s['survival_s'], 2)} s, "
                  f"MSD {fmt(s['msd_m2'], 4)} m², falls {s['falls']}/{a.trials}, left zone {s['left_zone']}/{a.trials} "
                  f"({time.perf_counter() - ts:.0f} s)", flush=True)
    total = time.perf_counter() - t0

    # ---- tables
    with open(out / "slope.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["controller", "terrain", "trial", "survival_s", "msd_m2", "first_hop_s", "fell", "left_zone"])
        for (ctrl, terrain), rows in results.items():
            for i, r in enumerate(rows):
                w.writerow([ctrl, terrain, i, f"{r['survival_s']:.3f}", f"{r['msd_m2']:.6f}", f"{r['first_hop_s']:.3f}",
                            int(r["fell"]), int(r["left_zone"])])
    summary = {f"{c}_{t}": summarize(rows) for (c, t), rows in results.items()}
    table = []
    for terrain in terrains:
        for ctrl in ("slip", "rl"):
            key = f"{ctrl}_{terrain}"
            name = "SLIP" if ctrl == "slip" else "RL (proposed)"
            if key in summary:
                s = summary[key]
                table.append(dict(controller=name, terrain=terrain, survival=fmt(s["survival_s"], 2), msd=fmt(s["msd_m2"], 4),
                                  falls=f"{s['falls']}/{a.trials}", left=f"{s['left_zone']}/{a.trials}", ran=True))
            else:
                table.append(dict(controller=name, terrain=terrain, survival="not run", msd="not run", falls="-", left="-", ran=False))
    with open(out / "slope_summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["controller", "terrain", "survival_s_mean", "survival_s_std", "msd_m2_mean", "msd_m2_std", "falls", "left_zone", "trials"])
        for terrain in terrains:
            for ctrl in ("slip", "rl"):
                s = summary.get(f"{ctrl}_{terrain}")
                if s is None:
                    w.writerow([ctrl, terrain, "not run", "", "", "", "", "", a.trials])
                else:
                    w.writerow([ctrl, terrain, *s["survival_s"], *s["msd_m2"], s["falls"], s["left_zone"], a.trials])
    def clean(obj):  # NaN (no hop: no tracking error) → null in JSON
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [clean(v) for v in obj]
        return None if isinstance(obj, float) and not math.isfinite(obj) else obj

    write_json(out / "slope.json", clean({
        "summary": summary, "per_trial": {f"{c}_{t}": rows for (c, t), rows in results.items()},
        "rl": "run" if policy else "not run", "policy": a.policy, "policy_seed": a.policy_seed, "trials": a.trials,
        "seconds": a.seconds, "safe_radius_m": a.radius, "slope_deg": SLOPE_DEG, "period_s": PERIOD_S,
        "paper": PAPER, "slip_config": {k: (v if isinstance(v, (int, float, bool)) else str(v))
                                        for k, v in SlipConfig().__dict__.items()},
        "wall_seconds": total, "device": jax.devices()[0].device_kind,
    }))
    np.savez(out / "trace.npz", t=curves[("slip", "slope")][0], **traces)
    fig = plot(out, curves, a.radius, a.seconds)
    lines = [f"# 10° slope, hold position (2D mode, {a.trials} trials, {a.seconds:g} s, safe zone ±{a.radius:g} m)", "",
             "| controller | terrain | surviving time [s] | position tracking error [m²] | falls | left safe zone |",
             "|---|---|---|---|---|---|"]
    for r in table:
        lines.append(f"| {r['controller']} | {r['terrain']} | {r['survival']} | {r['msd']} | {r['falls']} | {r['left']} |")
    lines += ["", "Paper (real robot, 10° slope, 5 trials): SLIP 3.12 ± 0.48 s, 0.0248 ± 0.0309 m²; "
              "RL 8.04 ± 1.34 s, 0.0039 ± 0.0034 m².", "",
              "Surviving time: from the first lift-off to the first fall or exit from the safe zone, capped at the "
              "episode end. Position tracking error: mean squared along-slope displacement from the start over that "
              "window. Mean ± std over trials; same PRNG keys (initial state, episode parameters) for both controllers.",
              f"Wall time {total / 60:.1f} min on {jax.devices()[0].device_kind}.", "", f"![slope]({fig.name})"]
    (out / "slope.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:4 + len(table)]))
    print(f"[slope] wrote {out}/slope.md, slope.csv, slope_summary.csv, slope.json, {fig.name}, trace.npz")


if __name__ == "__main__":
    main()
