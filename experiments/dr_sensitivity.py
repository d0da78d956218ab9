"""Which domain-randomization item drives a policy's speed error? One item on at a time.

    python -m experiments.dr_sensitivity --policy docs/policies/ablation_paper1300_recipe_gpu_proposed_5runs.npz

Evaluates one policy (flat ground, no pushes, 3D unless ``--planar``) with the randomization
off (``RandomizationConfig.off()``: nominal masses, gains, no latency, no sensor noise, friction
0.8), with all of it on (the training ranges of ``RandomizationConfig()``; ``--ranges policy``: the
randomization the policy file was trained with), and with each item of
``RandomizationConfig`` on alone at that range (``--leave-one-out``: also each item
off alone, the rest on). Per item and command: the mean speed error
|v_xy − v_cmd| per step (omega.evaluation), and the steady offsets of v_x − v_cmd and v_y (mean
over the episode after the first ``--settle`` seconds, in the yaw frame; mean ± std across
episodes, i.e. across the random draws of that item), and the same offsets of the policy's own
velocity estimate (an offset that the estimate shows too is one the policy sees and leaves
uncorrected; one it does not show is the estimator's), and the per-step error after settling split
by time scale (``error_split``: the error of each period's mean velocity, and the swing of the
velocity within each period about that mean). ``--command-integrator`` and ``--integrator-reference``
evaluate through the outer command loop (as in experiments.ablation); with ``--integrator-reference
true`` each episode's steady offset is removed, so what each item leaves is the hop-to-hop and
within-hop variation that no velocity reference can remove. ``--env NAME=VALUE`` changes one
EnvConfig setting for every item (omega.physics.config.override), e.g. ``noise.rpy_rad=0`` to take
one sensor's noise out; the randomization ranges are the items' own. ``--log-uniform NAMES`` draws
those ranges log-uniformly in every item (``RandomizationConfig.log_uniform``). Writes ``dr_sensitivity.json``, ``.csv`` and
a bar chart ``dr_sensitivity.png`` into ``--out``.
"""

from __future__ import annotations

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import argparse  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Dict, Optional  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments.common import (
    add_integrator_arg,
    integrator_from_args,
    integrator_reference_from_args,
    load_policy_or_exit,
    writable_out_or_exit,
)
from omega.evaluation import make_evaluator  # noqa: E402
from omega.physics.config import EnvConfig, PushConfig, RandomizationConfig, override, validate  # noqa: E402
from omega.physics.env import HopperEnv  # noqa: E402
from omega.studies.common import write_json  # noqa: E402

DEFAULT_COMMANDS = (-0.3, 0.0, 0.3)  # [m/s] forward commands, chosen: both ends and the middle of the training range
DEFAULT_PERIOD_S = 0.4  # the paper's push-recovery period
DEFAULT_EPISODES = 8  # chosen: random draws per item and command
DEFAULT_SECONDS = 12.0  # chosen
DEFAULT_SETTLE_S = 2.0  # chosen: the start from standing is left out of the offsets


def item_configs(
    full: RandomizationConfig, nominal: RandomizationConfig, leave_one_out: bool = False
) -> Dict[str, RandomizationConfig]:
    """``{"none": nominal, "all": full, <field>: nominal with that field at full's range, ...}``;
    a field whose range is the same in both is left out (turning it on would change nothing).
    With ``leave_one_out`` also ``"all but <field>"``: full with that field at nominal."""
    out = {"none": nominal, "all": full}
    names = [n for n, r in full.ranges().items() if r != getattr(nominal, n)]
    for name in names:
        out[name] = dataclasses.replace(nominal, **{name: getattr(full, name)})
    if leave_one_out:
        for name in names:
            out[f"all but {name}"] = dataclasses.replace(full, **{name: getattr(nominal, name)})
    return out


def item_ranges(ranges: str, env_config: Optional[EnvConfig], policy: str) -> RandomizationConfig:
    """The randomization whose ranges the items take: ``"default"`` RandomizationConfig()'s, ``"policy"``
    the one ``env_config`` (the policy file's training environment) was trained with."""
    if ranges == "default":
        return RandomizationConfig()
    if env_config is None:
        raise SystemExit(f"[dr_sensitivity] --ranges policy: {policy} records no environment configuration")
    return env_config.randomization


def offsets(
    base_lin_vel: np.ndarray, alive: np.ndarray, command: np.ndarray, settle_steps: int
) -> Dict[str, np.ndarray]:
    """Per-episode steady offsets from a recorded trace: ``base_lin_vel`` (episodes, steps, 3) [m/s]
    yaw frame, ``alive`` (episodes, steps); the mean over the alive steps after ``settle_steps`` of
    v_x − command_x and of v_y − command_y."""
    v = base_lin_vel[:, settle_steps:, :2]
    w = alive[:, settle_steps:].astype(np.float64)
    n = np.maximum(w.sum(1), 1.0)
    mean = (v * w[..., None]).sum(1) / n[:, None]
    return {"vx_offset": mean[:, 0] - command[0], "vy_offset": mean[:, 1] - command[1]}


def error_split(
    base_lin_vel: np.ndarray, alive: np.ndarray, command: np.ndarray, window: int, settle_steps: int
) -> Dict[str, float]:
    """The per-step speed error split by time scale, from a recorded trace (``base_lin_vel``
    (episodes, steps, 3) [m/s] yaw frame, ``alive`` (episodes, steps)), over the whole windows of
    ``window`` steps (one commanded period) after ``settle_steps`` in which the robot is alive
    throughout: ``step`` the mean |v_xy − v_cmd| per step; ``period_mean`` the mean |v̄_w − v_cmd|
    of the window means v̄_w (the steady part); ``within_period`` the mean |v_xy − v̄_w| (the swing
    within each hop, which a policy with no steady offset at all would still show in ``step``)."""
    v = base_lin_vel[:, settle_steps:, :2]
    a = alive[:, settle_steps:].astype(bool)
    n = (v.shape[1] // window) * window
    vw = v[:, :n].reshape(v.shape[0], -1, window, 2)
    ok = a[:, :n].reshape(a.shape[0], -1, window).all(-1)  # (episodes, windows)
    if not ok.any():
        return {"step": float("nan"), "period_mean": float("nan"), "within_period": float("nan")}
    vbar = vw.mean(2, keepdims=True)
    cmd = np.asarray(command, np.float64)[:2]
    return {
        "step": float(np.linalg.norm(vw - cmd, axis=-1).mean(-1)[ok].mean()),
        "period_mean": float(np.linalg.norm(vbar[:, :, 0] - cmd, axis=-1)[ok].mean()),
        "within_period": float(np.linalg.norm(vw - vbar, axis=-1).mean(-1)[ok].mean()),
    }


def plot(rows, path: Path, title: str) -> Path:
    """Bar chart of ``rows`` (the JSON's): speed error per item (x, in row order), one bar per command."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = list(dict.fromkeys(x["item"] for x in rows))
    commands = list(dict.fromkeys(x["command"] for x in rows))
    err = {(x["item"], x["command"]): x["speed_error"] for x in rows}
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * len(items), 3.6))
    width = 0.8 / len(commands)
    for k, c in enumerate(commands):
        ax.bar(
            np.arange(len(items)) + (k - (len(commands) - 1) / 2) * width,
            [err[(it, c)] for it in items],
            width,
            label=f"v_cmd = {c:+.2f} m/s",
        )
    ax.set_xticks(range(len(items)), items, rotation=35, ha="right")
    ax.set_ylabel("mean speed error [m/s]")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="a policies file or an ablation folder")
    p.add_argument("--variant", default="proposed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--commands", default=",".join(f"{c:g}" for c in DEFAULT_COMMANDS), help="forward commands [m/s], comma list"
    )
    p.add_argument("--period", type=float, default=DEFAULT_PERIOD_S, help="gait period T [s]")
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES)
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS)
    p.add_argument("--settle", type=float, default=DEFAULT_SETTLE_S, help="seconds left out of the offsets")
    p.add_argument("--planar", action="store_true", help="the 2D mode (x–z plane)")
    p.add_argument(
        "--leave-one-out", action="store_true", help="also every item off alone, the rest on ('all but ITEM')"
    )
    p.add_argument(
        "--items", default=None, help="comma list of the settings to run (e.g. none,all; default: every one)"
    )
    p.add_argument(
        "--ranges",
        choices=("default", "policy"),
        default="default",
        help="the items' ranges: RandomizationConfig()'s (default) or the policy file's own training randomization",
    )
    p.add_argument(
        "--log-uniform",
        default=None,
        metavar="NAMES",
        help="comma list of the ranges every item draws log-uniformly (RandomizationConfig.log_uniform; "
        "'none': every range uniform; default: as --ranges has them)",
    )
    p.add_argument("--out", default="runs/dr_sensitivity")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="change one EnvConfig setting for every item (repeatable), e.g. noise.rpy_rad=0; "
        "randomization.* is refused (the items set it)",
    )
    add_integrator_arg(p)
    a = p.parse_args(argv)
    writable_out_or_exit(a.out, "dr_sensitivity")
    integrator = integrator_from_args(a)
    reference = integrator_reference_from_args(a)
    if any(x.strip().startswith("randomization.") for x in a.env):
        raise SystemExit("[dr_sensitivity] --env randomization.* is set per item; use --items instead")
    try:  # every item's env but its randomization (and the policy's history window, set below)
        base = override(
            EnvConfig(planar=a.planar, push=PushConfig(random_interval_s=0.0), episode_length_s=a.seconds + 1.0), a.env
        )
    except ValueError as e:
        raise SystemExit(f"[dr_sensitivity] --env: {e}")
    log_uniform = None
    if a.log_uniform is not None:
        log_uniform = () if a.log_uniform == "none" else tuple(x.strip() for x in a.log_uniform.split(",") if x.strip())
        try:
            validate(dataclasses.replace(base, randomization=RandomizationConfig(log_uniform=log_uniform)))
        except ValueError as e:
            raise SystemExit(f"[dr_sensitivity] --log-uniform: {e}")
    if a.episodes < 1 or a.seconds <= a.settle:
        raise SystemExit("[dr_sensitivity] needs --episodes >= 1 and --seconds > --settle")
    enable_compilation_cache()
    info = load_policy_or_exit(a.policy, (a.variant, a.seed), None, "dr_sensitivity")
    commands = [float(c) for c in a.commands.split(",")]
    full = item_ranges(a.ranges, info.get("env_config"), a.policy)
    if log_uniform is not None:
        full = dataclasses.replace(full, log_uniform=log_uniform)
    # every item draws as full does: the nominal robot carries full's log-uniform names too
    configs = item_configs(
        full, dataclasses.replace(RandomizationConfig.off(), log_uniform=full.log_uniform), a.leave_one_out
    )
    if a.items:
        wanted = [x.strip() for x in a.items.split(",") if x.strip()]
        unknown = [x for x in wanted if x not in configs]
        if unknown:
            raise SystemExit(f"[dr_sensitivity] unknown --items {unknown}; choose from {list(configs)}")
        configs = {k: configs[k] for k in wanted}
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(a.episodes)])
    rows = []
    for item, rz in configs.items():
        t0 = time.perf_counter()
        env = HopperEnv(dataclasses.replace(base, randomization=rz, history_len=info["networks"].history_len))
        dt = env.config.control_dt
        steps = int(round(a.seconds / dt))
        ev = jax.jit(
            jax.vmap(
                make_evaluator(
                    env, info["policy"], steps, record=True, integrator=integrator, integrator_reference=reference
                ),
                in_axes=(None,) * 5 + (0,),
            )
        )
        for c in commands:
            cmd = np.array([c, 0.0], np.float32)
            r = ev(info["params"], info["obs_stats"], info["variant"], jnp.asarray(cmd), jnp.float32(a.period), keys)
            tr = r["trace"]
            alive, settle = np.asarray(tr["alive"]), int(round(a.settle / dt))
            off = offsets(np.asarray(tr["base_lin_vel"]), alive, cmd, settle)
            est = offsets(np.asarray(tr["velocity_estimate"]), alive, cmd, settle)  # the offsets the policy itself sees
            split = error_split(np.asarray(tr["base_lin_vel"]), alive, cmd, int(round(a.period / dt)), settle)
            rows.append(
                {
                    "item": item,
                    "command": c,
                    "speed_error": float(np.mean(r["speed_error"])),
                    "survived": float(np.mean(r["survived"])),
                    "vx_offset_mean": float(np.mean(off["vx_offset"])),
                    "vx_offset_std": float(np.std(off["vx_offset"])),
                    "vy_offset_mean": float(np.mean(off["vy_offset"])),
                    "vy_offset_std": float(np.std(off["vy_offset"])),
                    "vx_est_offset_mean": float(np.mean(est["vx_offset"])),
                    "vy_est_offset_mean": float(np.mean(est["vy_offset"])),
                    "step_error_settled": split["step"],
                    "period_mean_error": split["period_mean"],
                    "within_period_error": split["within_period"],
                }
            )
        mine = [x for x in rows if x["item"] == item]
        print(
            f"[dr_sensitivity] {item:26s} speed error "
            + " ".join(f"{x['command']:+.2f}:{x['speed_error']:.3f}" for x in mine)
            + " | v_x offset "
            + " ".join(f"{x['vx_offset_mean']:+.3f}±{x['vx_offset_std']:.3f}" for x in mine)
            + " | v_y "
            + " ".join(f"{x['vy_offset_mean']:+.3f}±{x['vy_offset_std']:.3f}" for x in mine)
            + " | estimated v_x, v_y offsets "
            + " ".join(f"{x['vx_est_offset_mean']:+.3f},{x['vy_est_offset_mean']:+.3f}" for x in mine)
            + " | period-mean / within-period error "
            + " ".join(f"{x['period_mean_error']:.3f}/{x['within_period_error']:.3f}" for x in mine)
            + f" ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "dr_sensitivity.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    write_json(
        out / "dr_sensitivity.json",
        {
            "policy": str(info["path"]),
            "variant": a.variant,
            "seed": a.seed,
            "iteration": info["iteration"],
            "period": a.period,
            "episodes": a.episodes,
            "seconds": a.seconds,
            "settle": a.settle,
            "planar": a.planar,
            "command_integrator": None if integrator is None else dataclasses.asdict(integrator),
            "command_integrator_reference": None if integrator is None else reference,
            "env_overrides": a.env,
            "ranges_from": a.ranges,
            "ranges": {k: dataclasses.asdict(v) for k, v in configs.items()},
            "rows": rows,
        },
    )
    loop = "" if integrator is None else f", loop on {reference}"
    plot(
        rows,
        out / "dr_sensitivity.png",
        f"speed error per randomization setting ({a.variant}, it. {info['iteration']}, T = {a.period} s{loop})",
    )
    print(f"[dr_sensitivity] wrote {out}/dr_sensitivity.json, .csv, .png")


if __name__ == "__main__":
    main()
