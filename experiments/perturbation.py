"""Push recovery (the paper's simulation figure): the proposed policy commanded at 0.2 m/s forward
with T = 0.4 s, a +0.4 m/s push on the base linear velocity at t = 5.7 s.

    python -m experiments.perturbation --policy runs/ablation [--out runs/perturbation]

Plots the template joint positions and the estimated against the true base velocity, and reports
the recovery time. Definition (docs/results.md): the speed error |v_x − v_cmd| and the phase
schedule error (contact ≠ scheduled stance) are averaged over each hop period T; the pre-push band
is mean + 2·std of these period averages over the 3 s before the push; the robot has recovered at
the first period end after the push from which the periods of the next 2 s stay inside both bands
(``recovery_time_s``). The strict variant (``recovery_time_strict_s``) asks every later period
of the trace to stay inside: over a 20 s trace it also counts excursions that the gait makes
without any push (the band holds ~95 % of the pre-push periods), so it is reported next to it.
"""

from __future__ import annotations

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from omega.evaluation import make_evaluator  # noqa: E402
from omega.physics.config import EnvConfig, PushConfig  # noqa: E402
from omega.physics.env import HopperEnv  # noqa: E402
from experiments.common import PRESETS, write_json  # noqa: E402

# The paper's experiment (Simulation Setup): 0.2 m/s forward, T = 0.4 s, +0.4 m/s at 5.7 s.
PAPER_COMMAND_M_S = (0.2, 0.0)
PAPER_PERIOD_S = 0.4
PAPER_PUSH_TIME_S = 5.7
PAPER_PUSH_M_S = 0.4
PRE_PUSH_WINDOW_S = 3.0  # chosen: band estimated from the 3 s before the push
BAND_SIGMAS = 2.0  # chosen
RECOVERY_HOLD_S = 2.0  # chosen: inside both bands for 2 s (5 periods at T = 0.4 s) counts as recovered


def period_means(t, x, period):
    """(period end times, mean of ``x`` over each whole period) for a trace sampled at ``t``."""
    n_per = int(round(period / (t[1] - t[0])))
    m = len(t) // n_per
    return t[: m * n_per].reshape(m, n_per)[:, -1], x[: m * n_per].reshape(m, n_per).mean(1)


def pre_push_bands(t, speed_err, sched_err, period, push_t):
    """The bands of the module docstring: (speed band [m/s], schedule band [fraction of the
    period]), mean + BAND_SIGMAS·std of the period means in the PRE_PUSH_WINDOW_S before the push
    (+1e-3 so that a constant error is inside its own band); NaNs with fewer than 2 periods."""
    tt, se = period_means(t, speed_err, period)
    _, pe = period_means(t, sched_err, period)
    pre = (tt <= push_t) & (tt > push_t - PRE_PUSH_WINDOW_S)
    if pre.sum() < 2:
        return float("nan"), float("nan")
    return (float(se[pre].mean() + BAND_SIGMAS * se[pre].std() + 1e-3),
            float(pe[pre].mean() + BAND_SIGMAS * pe[pre].std() + 1e-3))


def recovery_time(t, speed_err, sched_err, period, push_t, alive=None, hold_s: float | None = RECOVERY_HOLD_S):
    """Recovery time [s] after ``push_t`` by the band definition in the module docstring: the
    first period end after the push from which every period ending within ``hold_s`` seconds
    (``None``: every later period) is inside both bands; near the end of the trace the window is
    what is left of it. NaN if it never recovers within the trace; a period in which the robot has
    fallen is never inside the band."""
    band_s, band_p = pre_push_bands(t, speed_err, sched_err, period, push_t)
    if not np.isfinite(band_s):
        return float("nan")
    tt, se = period_means(t, speed_err, period)
    _, pe = period_means(t, sched_err, period)
    inside = (se <= band_s) & (pe <= band_p)
    if alive is not None:
        inside &= period_means(t, alive, period)[1] >= 1.0  # alive in every step of the period
    for k in np.where(tt > push_t)[0]:
        later = tt[k:] if hold_s is None else tt[k:][tt[k:] <= tt[k] + hold_s + 1e-9]
        if inside[k:k + len(later)].all():
            return float(tt[k] - push_t)
    return float("nan")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="runs/ablation",
                   help="an ablation output folder (checkpoints or policies.npz; uses its proposed run) or a policies file")
    p.add_argument("--seed", type=int, default=0, help="which seed of the proposed variant")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="preset the policy was trained with (network config)")
    p.add_argument("--out", default="runs/perturbation", help="output folder")
    p.add_argument("--seconds", type=float, default=10.0, help="episode length [s]")
    a = p.parse_args(argv)
    enable_compilation_cache()
    from omega.api import load_policy

    try:
        _, info = load_policy(a.policy, run=("proposed", a.seed), preset=a.preset)
    except (FileNotFoundError, KeyError, ValueError) as e:
        raise SystemExit(f"[perturbation] {e}")
    meta = {"path": str(info["path"]), "run_index": info["run_index"], "iteration": info["iteration"]}
    env = HopperEnv(EnvConfig(episode_length_s=a.seconds + 1.0, push=PushConfig(
        random_interval_s=0.0, scheduled_time_s=PAPER_PUSH_TIME_S, scheduled_velocity_m_s=(PAPER_PUSH_M_S, 0.0, 0.0))))
    policy = info["policy"]
    steps = int(round(a.seconds * env.config.policy_hz))
    evaluate = jax.jit(make_evaluator(env, policy, steps, record=True))
    # The push is along world x; start with yaw 0 so that "forward" is world x.
    res = evaluate(info["params"], info["obs_stats"], info["variant"], jnp.asarray(PAPER_COMMAND_M_S), jnp.float32(PAPER_PERIOD_S), jax.random.PRNGKey(0))
    tr = {k: np.asarray(v) for k, v in res["trace"].items()}
    t = tr["t"]
    speed_err = np.abs(tr["base_lin_vel"][:, 0] - PAPER_COMMAND_M_S[0])
    stance = tr["phase"] < 0
    sched_err = (stance != (tr["contact"] > 0)).astype(float)
    rec = recovery_time(t, speed_err, sched_err, PAPER_PERIOD_S, PAPER_PUSH_TIME_S, tr["alive"])
    rec_strict = recovery_time(t, speed_err, sched_err, PAPER_PERIOD_S, PAPER_PUSH_TIME_S, tr["alive"], hold_s=None)
    band_s, band_p = pre_push_bands(t, speed_err, sched_err, PAPER_PERIOD_S, PAPER_PUSH_TIME_S)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    survived = bool(res["survived"])
    write_json(out / "perturbation.json", {"recovery_time_s": rec, "recovery_hold_s": RECOVERY_HOLD_S,
                                           "recovery_time_strict_s": rec_strict,
                                           "speed_band_m_s": band_s, "schedule_band": band_p, "survived": survived, "paper_recovery_s": 2.0,
                                           "command": PAPER_COMMAND_M_S, "period": PAPER_PERIOD_S, "push_time": PAPER_PUSH_TIME_S,
                                           "push": PAPER_PUSH_M_S, "checkpoint": meta})
    np.savez(out / "trace.npz", **tr)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i, name in enumerate(("roll [rad]", "pitch [rad]", "length [m]")):
        ax[0].plot(t, tr["q_serial"][:, i], label=name)
    ax[0].set_ylabel("template joints")
    ax[0].legend(loc="upper right", fontsize=8)
    for i, c in enumerate("xyz"):
        ax[1].plot(t, tr["base_lin_vel"][:, i], label=f"true v_{c}", color=f"C{i}")
        ax[1].plot(t, tr["velocity_estimate"][:, i], "--", label=f"estimated v_{c}", color=f"C{i}")
    ax[1].set_ylabel("base velocity [m/s]")
    ax[1].legend(loc="upper right", fontsize=8, ncol=2)
    ax[2].plot(t, tr["contact"], label="contact")
    ax[2].plot(t, stance.astype(float) * 0.9, label="scheduled stance", alpha=0.6)
    ax[2].set_ylabel("contact")
    ax[2].set_xlabel("time [s]")
    for x in ax:
        x.axvline(PAPER_PUSH_TIME_S, color="k", ls=":")
        if np.isfinite(rec):
            x.axvline(PAPER_PUSH_TIME_S + rec, color="g", ls=":")
    fig.suptitle(f"Push +{PAPER_PUSH_M_S} m/s at {PAPER_PUSH_TIME_S} s; recovery {rec:.2f} s "
                 f"(inside the bands for {RECOVERY_HOLD_S:g} s; for the rest of the trace: {rec_strict:.2f} s; paper ≈ 2.0 s)")
    fig.savefig(out / "perturbation.png", dpi=120, bbox_inches="tight")
    print(f"[perturbation] survived={survived} recovery_time={rec:.2f} s (strict {rec_strict:.2f} s); wrote {out}/perturbation.png, perturbation.json, trace.npz")


if __name__ == "__main__":
    main()
