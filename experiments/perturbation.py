"""Push recovery (the paper's simulation figure): the proposed policy (or another variant's run,
``--variant``) commanded at 0.2 m/s forward with T = 0.4 s, a +0.4 m/s push on the base linear
velocity at t = 5.7 s, on the randomized robot (or the nominal one, ``--robot nominal``).

    python -m experiments.perturbation --policy runs/ablation [--out runs/perturbation]

Plots the template joint positions and the estimated against the true base velocity, and reports
the recovery time. Definition (docs/results.md): the speed error |v_x − v_cmd| and the phase
schedule error (contact ≠ scheduled stance) are averaged over each hop period T; the pre-push band
is mean + 2·std of these period averages over the 3 s before the push; the robot has recovered at
the first period end after the push from which the periods of the next 2 s stay inside both bands
(``recovery_time_s``). The strict variant (``recovery_time_strict_s``) asks every later period
of the trace to stay inside: over a 20 s trace it also counts excursions that the gait makes
without any push (the band holds ~95 % of the pre-push periods), so it is reported next to it.
The tolerance variant (``recovery_time_tolerance_s``) is the band definition with the speed band
at least SPEED_TOLERANCE_M_S (0.05 m/s, the ablation issue's speed target): on a quiet robot the
pre-push band alone can be far tighter than the tolerance the policy is judged by.

``--trials N`` (default 8) runs N episodes that differ in their random draws (domain
randomization, sensor noise, initial state; trial i uses PRNGKey(i)) and reports the median
recovery time (a trial that never recovers counts as longer than any that does), the fraction of
trials recovered within the paper's 2.0 s and the survival rate; the figure and ``trace.npz``
show trial 0.
"""

from __future__ import annotations

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from omega.evaluation import make_evaluator  # noqa: E402
from omega.physics.config import EnvConfig, PushConfig  # noqa: E402
from omega.physics.env import HopperEnv  # noqa: E402
from experiments.common import (  # noqa: E402
    EVAL_ROBOTS, PRESETS, add_integrator_arg, integrator_from_args, integrator_reference_from_args, load_policy_or_exit, with_robot, write_json,
)

# The paper's experiment (Simulation Setup): 0.2 m/s forward, T = 0.4 s, +0.4 m/s at 5.7 s.
PAPER_COMMAND_M_S = (0.2, 0.0)
PAPER_PERIOD_S = 0.4
PAPER_PUSH_TIME_S = 5.7
PAPER_PUSH_M_S = 0.4
PAPER_RECOVERY_S = 2.0  # the paper's simulation figure: back to the pre-push gait after about 2 s
DEFAULT_TRIALS = 8  # chosen
DEFAULT_SECONDS = 20.0  # chosen: tells recoveries up to 12.3 s after the push (10 s tells up to 2.3 s)
PRE_PUSH_WINDOW_S = 3.0  # chosen: band estimated from the 3 s before the push
BAND_SIGMAS = 2.0  # chosen
RECOVERY_HOLD_S = 2.0  # chosen: inside both bands for 2 s (5 periods at T = 0.4 s) counts as recovered
# The second definition's floor on the speed band [m/s]: the ablation issue's speed-error target
# (0.05 m/s). A quiet robot (the nominal one) has a pre-push band of ~0.02 m/s, tighter than the
# speed tolerance the policy is judged by, so the band definition alone asks more of it than of a noisy one.
SPEED_TOLERANCE_M_S = 0.05
# The figure's label for the loop's reference where it is not one of the lines already drawn (v̂, the true velocity).
OWN_REFERENCE_LABELS = {"odometry": "leg odometry v_x (the loop's reference)",
                        "blend": "blend v_x, v̂ − b (the loop's reference)"}


def period_means(t, x, period):
    """(period end times, mean of ``x`` over each whole period) for a trace sampled at ``t``."""
    n_per = int(round(period / (t[1] - t[0])))
    m = len(t) // n_per
    return t[: m * n_per].reshape(m, n_per)[:, -1], x[: m * n_per].reshape(m, n_per).mean(1)


def _bands(tt, se, pe, push_t):
    pre = (tt <= push_t) & (tt > push_t - PRE_PUSH_WINDOW_S)
    if pre.sum() < 2:
        return float("nan"), float("nan")
    return (float(se[pre].mean() + BAND_SIGMAS * se[pre].std() + 1e-3),
            float(pe[pre].mean() + BAND_SIGMAS * pe[pre].std() + 1e-3))


def pre_push_bands(t, speed_err, sched_err, period, push_t):
    """The bands of the module docstring: (speed band [m/s], schedule band [fraction of the
    period]), mean + BAND_SIGMAS·std of the period means in the PRE_PUSH_WINDOW_S before the push
    (+1e-3 so that a constant error is inside its own band); NaNs with fewer than 2 periods."""
    tt, se = period_means(t, speed_err, period)
    return _bands(tt, se, period_means(t, sched_err, period)[1], push_t)


def recovery_time(t, speed_err, sched_err, period, push_t, alive=None, hold_s: float | None = RECOVERY_HOLD_S,
                  min_speed_band: float = 0.0):
    """Recovery time [s] after ``push_t`` by the band definition in the module docstring: the
    first period end after the push from which every period ending within ``hold_s`` seconds
    (``None``: every later period) is inside both bands. NaN if it never recovers within the
    trace, or only where less than ``hold_s`` of trace is left to tell (a 10 s trace with the push
    at 5.7 s can tell recoveries up to 2.3 s); a period in which the robot has fallen is never
    inside the band. ``min_speed_band`` [m/s] is a floor on the speed band (SPEED_TOLERANCE_M_S for
    the tolerance variant)."""
    tt, se = period_means(t, speed_err, period)
    pe = period_means(t, sched_err, period)[1]
    band_s, band_p = _bands(tt, se, pe, push_t)
    if not np.isfinite(band_s):
        return float("nan")
    band_s = max(band_s, min_speed_band)
    inside = (se <= band_s) & (pe <= band_p)
    if alive is not None:
        inside &= period_means(t, alive, period)[1] >= 1.0  # alive in every step of the period
    for k in np.where(tt > push_t)[0]:
        if hold_s is not None and tt[-1] < tt[k] + hold_s - 1e-9:
            break  # not enough trace left to tell
        later = tt[k:] if hold_s is None else tt[k:][tt[k:] <= tt[k] + hold_s + 1e-9]
        if inside[k:k + len(later)].all():
            return float(tt[k] - push_t)
    return float("nan")


def summarize_recoveries(times, target_s: float = PAPER_RECOVERY_S) -> dict:
    """Median recovery time over trials (NaN = never recovered, ranked after every finite time;
    the median is NaN when half or more never recovered) and the fractions recovered at all and
    within ``target_s``."""
    r = np.asarray(times, dtype=float)
    ranked = np.sort(np.where(np.isfinite(r), r, np.inf))
    med = float(np.median(ranked)) if ranked.size else float("nan")
    return {"median_s": med if np.isfinite(med) else float("nan"),
            "recovered_fraction": float(np.isfinite(r).mean()),
            "within_target_fraction": float((np.isfinite(r) & (r <= target_s + 1e-9)).mean()),
            "target_s": target_s}


def trial_recovery(tr: dict) -> dict:
    """Recovery numbers of one recorded trial (numpy traces of the evaluator)."""
    t = tr["t"]
    speed_err = np.abs(tr["base_lin_vel"][:, 0] - PAPER_COMMAND_M_S[0])
    sched_err = ((tr["phase"] < 0) != (tr["contact"] > 0)).astype(float)
    args = (t, speed_err, sched_err, PAPER_PERIOD_S, PAPER_PUSH_TIME_S)
    band_s, band_p = pre_push_bands(*args)
    return {"recovery_time_s": recovery_time(*args, tr["alive"]),
            "recovery_time_strict_s": recovery_time(*args, tr["alive"], hold_s=None),
            "recovery_time_tolerance_s": recovery_time(*args, tr["alive"], min_speed_band=SPEED_TOLERANCE_M_S),
            "speed_band_m_s": band_s, "schedule_band": band_p}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="runs/ablation",
                   help="an ablation output folder (checkpoints or policies.npz; uses the run of --variant and --seed) or a policies file")
    p.add_argument("--seed", type=int, default=0, help="which seed of the variant")
    p.add_argument("--variant", default="proposed", help="which variant's run (default: proposed, the paper's)")
    p.add_argument("--robot", choices=EVAL_ROBOTS, default="randomized",
                   help="randomized: each trial a draw from the training randomization (default); nominal: none, "
                        "no latency, no sensor noise (experiments.common.with_robot)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="preset the policy was trained with (network config)")
    p.add_argument("--out", default="runs/perturbation", help="output folder")
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS,
                   help="episode length [s]; recoveries are told up to (seconds - 5.7 - 2) s after the push")
    p.add_argument("--trials", type=int, default=DEFAULT_TRIALS,
                   help="episodes with different random draws (randomization, noise); the figure shows trial 0")
    add_integrator_arg(p)
    a = p.parse_args(argv)
    integrator = integrator_from_args(a)
    reference = integrator_reference_from_args(a)
    if a.trials < 1:
        raise SystemExit("[perturbation] --trials must be >= 1")
    enable_compilation_cache()
    info = load_policy_or_exit(a.policy, (a.variant, a.seed), a.preset, "perturbation")
    meta = {"path": str(info["path"]), "run_index": info["run_index"], "iteration": info["iteration"],
            "variant": a.variant, "seed": a.seed, "robot": a.robot}
    env = HopperEnv(with_robot(EnvConfig(episode_length_s=a.seconds + 1.0, history_len=info["networks"].history_len, push=PushConfig(
        random_interval_s=0.0, scheduled_time_s=PAPER_PUSH_TIME_S, scheduled_velocity_m_s=(PAPER_PUSH_M_S, 0.0, 0.0))), a.robot))
    policy = info["policy"]
    steps = int(round(a.seconds * env.config.policy_hz))
    evaluate = jax.jit(jax.vmap(make_evaluator(env, policy, steps, record=True, integrator=integrator,
                                                       integrator_reference=reference), in_axes=(None, None, None, None, None, 0)))
    # The scheduled push is applied along the base's heading (yaw frame), like the command.
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(a.trials)])
    res = evaluate(info["params"], info["obs_stats"], info["variant"], jnp.asarray(PAPER_COMMAND_M_S), jnp.float32(PAPER_PERIOD_S), keys)
    traces = {k: np.asarray(v) for k, v in res["trace"].items()}
    trials = [dict(trial_recovery({k: v[i] for k, v in traces.items()}), survived=bool(res["survived"][i]))
              for i in range(a.trials)]
    summary = summarize_recoveries([x["recovery_time_s"] for x in trials])
    summary_tol = summarize_recoveries([x["recovery_time_tolerance_s"] for x in trials])
    tr = {k: v[0] for k, v in traces.items()}
    t, stance = tr["t"], tr["phase"] < 0
    rec, rec_strict = trials[0]["recovery_time_s"], trials[0]["recovery_time_strict_s"]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    survived = float(np.mean([x["survived"] for x in trials]))
    write_json(out / "perturbation.json", {"recovery_time_median_s": summary["median_s"], "recovered_fraction": summary["recovered_fraction"],
                                           "recovered_within_paper_fraction": summary["within_target_fraction"],
                                           "recovery_time_tolerance_median_s": summary_tol["median_s"],
                                           "recovered_within_paper_fraction_tolerance": summary_tol["within_target_fraction"],
                                           "speed_tolerance_m_s": SPEED_TOLERANCE_M_S,
                                           "survived_fraction": survived, "paper_recovery_s": PAPER_RECOVERY_S,
                                           "recovery_hold_s": RECOVERY_HOLD_S, "trials": trials,
                                           "command": PAPER_COMMAND_M_S, "period": PAPER_PERIOD_S, "push_time": PAPER_PUSH_TIME_S,
                                           "push": PAPER_PUSH_M_S, "seconds": a.seconds, "checkpoint": meta,
                                           "command_integrator": None if integrator is None else dataclasses.asdict(integrator),
                                           "command_integrator_reference": None if integrator is None else reference})
    np.savez(out / "trace.npz", **tr)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Horizontal and vertical velocity in separate panels: the hop's v_z (±1.5 m/s) would hide the push on v_x.
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True, gridspec_kw=dict(height_ratios=(1.0, 1.2, 0.8, 0.6)))
    for i, name in enumerate(("roll [rad]", "pitch [rad]", "length [m]")):
        ax[0].plot(t, tr["q_serial"][:, i], label=name)
    ax[0].set_ylabel("template joints")
    for i, c in enumerate("xy"):
        ax[1].plot(t, tr["base_lin_vel"][:, i], label=f"true v_{c}", color=f"C{i}")
        ax[1].plot(t, tr["velocity_estimate"][:, i], "--", label=f"estimated v_{c}", color=f"C{i}")
    ax[1].axhline(PAPER_COMMAND_M_S[0], color="0.5", lw=0.8, label="v_x command")
    if integrator is not None:  # what the outer loop showed the policy instead of the 0.2 m/s command
        ax[1].plot(t, tr["policy_command"][:, 0], ":", color="k", label="v_x command shown (integrator)")
    if reference in OWN_REFERENCE_LABELS:  # a reference that is not already drawn (v̂, the true velocity)
        ax[1].plot(t, tr["loop_reference"][:, 0], "-.", color="C0", alpha=0.6, label=OWN_REFERENCE_LABELS[reference])
    ax[1].set_ylabel("horizontal base velocity\n[m/s, yaw frame]")
    ax[2].plot(t, tr["base_lin_vel"][:, 2], label="true v_z", color="C2")
    ax[2].plot(t, tr["velocity_estimate"][:, 2], "--", label="estimated v_z", color="C2")
    ax[2].set_ylabel("v_z [m/s]")
    ax[3].plot(t, tr["contact"], label="contact")
    ax[3].plot(t, stance.astype(float) * 0.9, label="scheduled stance", alpha=0.6)
    ax[3].set_ylabel("contact")
    ax[3].set_xlabel("time [s]")
    for x in ax:
        x.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)  # outside the axes: the push peak stays visible
        x.axvline(PAPER_PUSH_TIME_S, color="k", ls=":")
        if np.isfinite(rec):
            x.axvline(PAPER_PUSH_TIME_S + rec, color="g", ls=":")
    fig.suptitle(f"{a.variant} seed {a.seed}, {a.robot} robot. Push +{PAPER_PUSH_M_S} m/s at {PAPER_PUSH_TIME_S} s, trial 0: recovery {rec:.2f} s "
                 f"(inside the bands for {RECOVERY_HOLD_S:g} s; for the rest of the trace: {rec_strict:.2f} s)\n"
                 f"{a.trials} trials: median {summary['median_s']:.2f} s, within {PAPER_RECOVERY_S:g} s (paper): "
                 f"{summary['within_target_fraction']:.0%}, survived {survived:.0%}")
    fig.savefig(out / "perturbation.png", dpi=120, bbox_inches="tight")
    print(f"[perturbation] {a.trials} trials: survived {survived:.0%}, recovery median {summary['median_s']:.2f} s, "
          f"within {PAPER_RECOVERY_S:g} s {summary['within_target_fraction']:.0%}, recovered {summary['recovered_fraction']:.0%}; "
          f"per trial {[round(x['recovery_time_s'], 2) for x in trials]}; with the speed band at least "
          f"{SPEED_TOLERANCE_M_S:g} m/s: median {summary_tol['median_s']:.2f} s, within {PAPER_RECOVERY_S:g} s "
          f"{summary_tol['within_target_fraction']:.0%}, per trial {[round(x['recovery_time_tolerance_s'], 2) for x in trials]}; wrote {out}/perturbation.png, perturbation.json, trace.npz")


if __name__ == "__main__":
    main()
