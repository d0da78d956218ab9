"""The paper's ablation: proposed (latent + estimation) vs estimation-only vs latent-only.

``run_ablation(preset, out)`` trains every (variant, seed) of the preset in one vmapped XLA program
on an accelerator (one run after another on the CPU, see ``sweep``), chunk by chunk with a
checkpoint after each (the same ``out`` resumes), then evaluates each policy on the preset's grid
of commanded speed x gait period, inside the training ranges and beyond them (out of distribution),
on the randomized and the nominal robot.

Outputs in ``out``: ``run.json`` (the recorded settings), ``train/`` (checkpoints, metrics.jsonl,
TensorBoard), ``policies.npz`` (self-describing), ``eval.json``, ``eval.csv`` /
``eval_nominal.csv``, ``heatmap_{speed_error,survived}{,_nominal}.png``, ``summary.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from omega.agents.critic_input import widen_critic_input
from omega.agents.history_input import encoder_history_len, widen_encoder_history
from omega.agents.runner import METRICS_FILE, PROGRESS_FILE, run_stages
from omega.agents.train import make_trainer
from omega.api import POLICIES_FILE, load_policy, policy_meta, read_policy_meta, save_policies
from omega.evaluation import make_evaluator, make_policy
from omega.physics.config import EnvConfig, for_worlds
from omega.physics.env import OBS_COMMAND, VEL_MEAN_SIZE, HopperEnv
from omega.presets import Preset, preset_to_dict, program_schedule, stage_plan
from omega.studies.acceptance import (
    HOP_PERIOD_ERROR_MAX,
    NOMINAL_SPEED_ERROR_MEAN_MAX,
    SURVIVAL_MIN,
    ablation_acceptance,
    acceptance_lines,
)
from omega.studies.common import (
    EVAL_ROBOTS,
    eval_env,
    init_sweep,
    make_sweep_chunk,
    run_list,
    run_slice,
    stack_trees,
    sweep_mode,
    write_json,
)

TIMING_FILE = "timing.jsonl"  # one line per call: the study's wall time is the sum over calls
EVAL_FILE = "eval.json"
SUMMARY_FILE = "summary.md"
METRICS = ("speed_error", "period_speed_error", "survived", "hop_period_s", "flight_fraction", "command_correction_x")
ROBOT_SUFFIX = {"randomized": "", "nominal": "_nominal"}
ROBOT_TITLE = {
    "randomized": "Randomized robot (each episode a draw from the training randomization)",
    "nominal": "Nominal robot (no randomization: nominal parameters, no latency, no sensor noise)",
}
ROBOTS_NOTE = (
    "Randomized robot: every episode draws the training ranges of RandomizationConfig; nominal robot: "
    "RandomizationConfig.off(), the modelled robot of omega_robot.md with friction 0.8. Same episodes "
    "(keys, commands, initial states) on both."
)
# A variant "hops" when it meets all three (chosen: the CPU first run's bar); ranked only when its
# in-distribution survival reaches RANK_MIN_SURVIVAL (a falling robot's speed error measures its falls).
HOP_MIN_SURVIVAL = 0.9
HOP_MIN_FLIGHT = 0.9
HOP_MAX_PERIOD_ERROR = 0.10
RANK_MIN_SURVIVAL = 0.5


class StudyError(ValueError):
    """A study's input is wrong (a file, a setting); the message is one line for the user."""


# -- evaluation ------------------------------------------------------------------------------------


def make_sweep_evaluator(
    trainer,
    train_env: EnvConfig,
    preset: Preset,
    *,
    robot: str = "randomized",
    seed: int = 123,
    overrides: Sequence[str] = (),
    integrator=None,
    integrator_reference: str = "estimate",
    speeds: Optional[Sequence[float]] = None,
    periods: Optional[Sequence[float]] = None,
    episodes: Optional[int] = None,
    seconds: Optional[float] = None,
) -> Callable:
    """``evaluate(state) -> arrays of shape (runs, len(periods), len(speeds), episodes)``: every
    run of a sweep state on every (speed, period) cell (default: ``preset.eval``'s grid) with
    fixed-seed episodes (the same keys for every run and robot), on ``robot``, through the outer
    command loop ``integrator`` if given (omega.evaluation.make_evaluator). Compiled once, at the
    first call."""
    speeds = tuple(preset.eval.speeds if speeds is None else speeds)
    periods = tuple(preset.eval.periods if periods is None else periods)
    seconds = preset.eval.seconds if seconds is None else seconds
    n_ep = preset.eval.episodes if episodes is None else episodes
    env = eval_env(train_env, seconds, overrides=overrides, robot=robot)
    policy = make_policy(trainer.networks, trainer.config.normalize_observations, trainer.config.obs_clip)
    steps = int(round(seconds * env.config.policy_hz))
    evaluate = make_evaluator(env, policy, steps, integrator=integrator, integrator_reference=integrator_reference)
    pp, ss = np.meshgrid(np.asarray(periods), np.asarray(speeds), indexing="ij")
    cmd = np.stack([ss, np.zeros_like(ss)], -1).reshape(-1, 2)
    cmd = jnp.asarray(np.repeat(cmd, n_ep, 0), jnp.float32)
    per = jnp.asarray(np.repeat(pp.reshape(-1), n_ep), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(seed), cmd.shape[0])

    def one_run(params, obs_stats, variant):
        return jax.vmap(evaluate, in_axes=(None, None, None, 0, 0, 0))(params, obs_stats, variant, cmd, per, keys)

    single, sweep = jax.jit(one_run), jax.jit(jax.vmap(one_run))

    def run(state) -> Dict[str, np.ndarray]:
        if jax.default_backend() == "cpu":  # one run at a time on the CPU (see make_sweep_chunk)
            n = state.variant.shape[0]
            out = stack_trees(
                [single(*(run_slice(x, i) for x in (state.params, state.obs_stats, state.variant))) for i in range(n)]
            )
        else:
            out = sweep(state.params, state.obs_stats, state.variant)
        return {k: np.asarray(v).reshape(v.shape[0], len(periods), len(speeds), n_ep) for k, v in out.items()}

    return run


def evaluate_sweep(trainer, state, train_env: EnvConfig, preset: Preset, **kwargs) -> Dict[str, np.ndarray]:
    """:func:`make_sweep_evaluator`'s evaluation of ``state``, once."""
    return make_sweep_evaluator(trainer, train_env, preset, **kwargs)(state)


# Criteria whose first iteration is reported from the evaluation during training (the paper
# preset's acceptance on the nominal robot; chosen thresholds of the issue): name -> (metric, bound, "min"/"max").
PROGRESS_CRITERIA = {
    f"survival >= {SURVIVAL_MIN:g}": ("survival", SURVIVAL_MIN, "min"),
    f"hop within {100 * HOP_PERIOD_ERROR_MAX:g} % of T": ("hop_period_error", HOP_PERIOD_ERROR_MAX, "max"),
    f"speed error <= {NOMINAL_SPEED_ERROR_MEAN_MAX:g} m/s": ("speed_error", NOMINAL_SPEED_ERROR_MEAN_MAX, "max"),
}


def progress_metrics(res: Dict[str, np.ndarray], periods: Sequence[float]) -> Dict[str, np.ndarray]:
    """Per run, from an evaluation's arrays: survival, speed error and flight fraction (means over
    cells and episodes) and hop_period_error (the worst cell's |mean hop period − T| / T; inf where
    a cell had no full cycle)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        T = np.asarray(periods)[None, :, None]
        err = np.abs(np.nanmean(res["hop_period_s"], axis=-1) - T) / T
        return {
            "survival": np.nanmean(res["survived"], axis=(1, 2, 3)),
            "speed_error": np.nanmean(res["speed_error"], axis=(1, 2, 3)),
            "flight_fraction": np.nanmean(res["flight_fraction"], axis=(1, 2, 3)),
            "hop_period_error": np.max(np.where(np.isnan(err), np.inf, err), axis=(1, 2)),
        }


def criteria_first_met(rows: Sequence[dict], runs) -> Dict[str, Dict[str, Optional[int]]]:
    """For each variant and criterion of PROGRESS_CRITERIA, the first iteration at which every seed
    of the variant had met it (rows of the progress file; None: not met)."""
    out: Dict[str, Dict[str, Optional[int]]] = {}
    for v in dict.fromkeys(r[0] for r in runs):
        idx = [i for i, r in enumerate(runs) if r[0] == v]
        out[v] = {}
        for name, (key, bound, kind) in PROGRESS_CRITERIA.items():
            firsts = []
            for i in idx:
                ok = [
                    r["iteration"]
                    for r in rows
                    if r.get("run") == i
                    and r.get(key) is not None
                    and (r[key] >= bound if kind == "min" else r[key] <= bound)
                ]
                firsts.append(min(ok) if ok else None)
            out[v][name] = None if None in firsts or not firsts else max(firsts)
    return out


def curriculum_levels(rows: Sequence[dict], runs) -> Dict[str, Dict[str, Any]]:
    """Per run (``variant/seed``), the curriculum level of its last logged iteration and the first
    iteration trained at level 1 (None: never), from the training metrics' rows; {} without a
    curriculum."""
    out: Dict[str, Dict[str, Any]] = {}
    for i, (v, seed) in enumerate(runs):
        mine = [r for r in rows if r.get("run") == i and r.get("curriculum_level") is not None]
        if mine:
            full = [r["iteration"] for r in mine if r["curriculum_level"] >= 1.0 - 1e-6]
            last = max(mine, key=lambda r: r["iteration"])
            out[f"{v}/{seed}"] = {"final": last["curriculum_level"], "full_at": min(full) if full else None}
    return out


def in_distribution(speed: float, period: float, env_cfg: EnvConfig) -> bool:
    return (
        env_cfg.cmd_vx_range[0] <= speed <= env_cfg.cmd_vx_range[1]
        and env_cfg.period_range[0] <= period <= env_cfg.period_range[1]
    )


def tabulate(res, runs, variants, speeds, periods, env_cfg):
    """:func:`_tabulate` with NumPy's all-NaN warnings silenced: a cell without a full hop cycle
    has no hop period, which the tables show as "none"."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _tabulate(res, runs, variants, speeds, periods, env_cfg)


def _tabulate(res, runs, variants, speeds, periods, env_cfg):
    """The tables of one robot's evaluation ``res`` (evaluate_sweep's arrays): ``(rows, per_variant,
    summary, ranking)``: one CSV row per (variant, cell) with the mean over seeds and episodes and
    the std across seeds; per variant the (periods, speeds) grid of each metric (mean over seeds);
    per variant the ID and OOD means ± std across seeds (and ``hop_period_error``: per seed the
    worst ID cell's |mean hop period − T| / T); the ranking (see :func:`rank`)."""
    rows, per_variant, summary = [], {}, {}
    id_mask = np.array([[in_distribution(s, p_, env_cfg) for s in speeds] for p_ in periods])
    T = np.asarray(periods)[:, None]
    for v in variants:
        idx = [i for i, (rv, _) in enumerate(runs) if rv == v]
        seed_means = {k: np.nanmean(res[k][idx], axis=-1) for k in METRICS}
        per_variant[v] = {k: np.nanmean(x, axis=0) for k, x in seed_means.items()}
        for i, per in enumerate(periods):
            for j, spd in enumerate(speeds):
                rows.append(
                    {
                        "variant": v,
                        "speed": spd,
                        "period": per,
                        "in_distribution": bool(id_mask[i, j]),
                        **{f"{k}_mean": float(np.nanmean(seed_means[k][:, i, j])) for k in seed_means},
                        **{f"{k}_std_seeds": float(np.nanstd(seed_means[k][:, i, j])) for k in seed_means},
                    }
                )

        def agg(key, mask):
            per_seed = [float(np.nanmean(res[key][i][mask])) for i in idx]
            return {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)), "per_seed": per_seed}

        hop_err = np.abs(seed_means["hop_period_s"] - T) / T  # (seeds, periods, speeds); NaN: no full cycle
        worst = [float(np.max(np.where(np.isnan(e[id_mask]), np.inf, e[id_mask]))) for e in hop_err]
        summary[v] = {
            "id": {k: agg(k, id_mask) for k in METRICS},
            "ood": {k: agg(k, ~id_mask) for k in ("speed_error", "period_speed_error", "survived")},
        }
        summary[v]["id"]["hop_period_error"] = {
            "mean": float(np.mean(worst)),
            "std": float(np.std(worst)),
            "per_seed": worst,
        }
    return rows, per_variant, summary, rank(summary, variants)


def rank(summary: dict, variants: Sequence[str]) -> List[str]:
    """The variants whose ID survival reaches RANK_MIN_SURVIVAL, by ID speed error, best first."""
    ok = [v for v in variants if summary[v]["id"]["survived"]["mean"] >= RANK_MIN_SURVIVAL]
    return sorted(ok, key=lambda v: summary[v]["id"]["speed_error"]["mean"])


def hop_verdict(s: dict) -> str:
    """ "yes" when the variant's summary ``s`` meets the HOP_* bars, "partly" when its ID survival
    reaches RANK_MIN_SURVIVAL, else "no"."""
    i = s["id"]
    if (
        i["survived"]["mean"] >= HOP_MIN_SURVIVAL
        and i["flight_fraction"]["mean"] >= HOP_MIN_FLIGHT
        and i["hop_period_error"]["mean"] <= HOP_MAX_PERIOD_ERROR
    ):
        return "yes"
    return "partly" if i["survived"]["mean"] >= RANK_MIN_SURVIVAL else "no"


# -- continuing from saved policies ----------------------------------------------------------------


def saved_policies(
    file: Path,
    runs,
    preset: Preset,
    obs_size: int,
    privileged_size: int,
    history_len: int,
    widen_critic: bool = False,
    widen_history: bool = False,
) -> List[dict]:
    """Each run's saved policy in ``file`` (``load_policy``'s info), checked against the network
    inputs of the env it is to continue in, before anything is compiled: o_t of ``obs_size``
    entries, a privileged part of ``privileged_size`` and an encoder window of ``history_len``
    steps. ``widen_critic``: a saved critic without the 2 entries of ``EnvConfig.critic_vel_mean``
    is widened to take them (omega.agents.critic_input: same values). ``widen_history``: a saved
    encoder with a shorter window is lengthened (omega.agents.history_input: same outputs).
    Raises StudyError naming the setting to match."""
    legacy = read_policy_meta(file) is None  # a file without its configuration: the preset's networks
    got = []
    for v, seed in runs:
        try:
            got.append(load_policy(str(file), (v, seed), preset=preset.name if legacy else None)[1])
        except (KeyError, ValueError, IndexError) as e:
            raise StudyError(f"{file} does not hold run ({v!r}, {seed}): {e}") from None
    for (v, seed), g in zip(runs, got):
        have = g["networks"].privileged_size
        if widen_critic and privileged_size - have == VEL_MEAN_SIZE:
            st = g["obs_stats"]
            g["params"], g["obs_stats"] = widen_critic_input(
                g["params"], st, np.asarray(st.mean["state"])[OBS_COMMAND], np.asarray(st.std["state"])[OBS_COMMAND]
            )
        elif have != privileged_size:
            raise StudyError(
                f"{file}: run ({v!r}, {seed})'s critic takes a privileged state of {have} entries, this "
                f"env's has {privileged_size} (critic_vel_mean must match the saved run's, or widen_critic)"
            )
        have_h = encoder_history_len(g["params"], obs_size)
        if widen_history and have_h < history_len:
            g["params"] = widen_encoder_history(g["params"], obs_size, history_len)
        elif have_h != history_len:
            raise StudyError(
                f"{file}: run ({v!r}, {seed})'s encoder reads a history of {have_h} steps, this env's is "
                f"{history_len} (history_len must match the saved run's, or widen_history)"
            )
    return got


def with_saved_policies(state, got):
    """``state`` with each run's params, observation statistics, variant, iteration and (where
    saved) adapted learning rate replaced by those of ``got`` (``saved_policies``, in run order)."""
    lr = np.asarray(state.learning_rate).copy()
    for i, g in enumerate(got):
        if g.get("learning_rate") is not None:
            lr[i] = g["learning_rate"]
    return state.replace(
        params=stack_trees([g["params"] for g in got]),
        obs_stats=stack_trees([g["obs_stats"] for g in got]),
        variant=stack_trees([g["variant"] for g in got]),
        iteration=jnp.asarray([g["iteration"] or 0 for g in got], state.iteration.dtype),
        learning_rate=jnp.asarray(lr, state.learning_rate.dtype),
    )


def init_from_warmup(tcfg):
    """``tcfg`` for a continuation: the optimisers start fresh, so the adaptive learning rate is
    held from rising for the first iteration's steps (``ppo.lr_warmup_steps``; PPOConfig says why),
    unless the config sets its own hold."""
    if tcfg.ppo.lr_warmup_steps:
        return tcfg
    steps = tcfg.ppo.num_epochs * tcfg.ppo.num_minibatches
    return dataclasses.replace(tcfg, ppo=dataclasses.replace(tcfg.ppo, lr_warmup_steps=steps))


def fresh_optimiser_rate(state, ppo):
    """A continuation starts fresh optimisers: with the KL-adaptive schedule the learning rate
    restarts at ``ppo.min_lr`` (a saved, adapted rate was tuned to a warm Adam; a fresh one moves
    every weight by the full rate; docs/agents.md). A fixed schedule keeps its rate."""
    if ppo.lr_schedule != "adaptive":
        return state
    return state.replace(learning_rate=jnp.full_like(state.learning_rate, ppo.min_lr))


def chunks_trained(iterations, iterations_per_chunk: int, num_chunks: int) -> int:
    """The chunks of the run that a policy saved at ``iterations`` (one per run) has already
    trained: a continuation goes on from that chunk (the preset's stages stay on their chunks).
    StudyError where the runs differ, the count is not a whole number of chunks, or it passes the budget."""
    its = sorted({int(i) for i in np.ravel(np.asarray(iterations))})
    if len(its) != 1:
        raise StudyError(f"init_from: the runs were saved at different iterations {its}; continue them separately")
    it = its[0]
    if it % iterations_per_chunk:
        raise StudyError(
            f"init_from: iteration {it} is not a whole number of chunks of {iterations_per_chunk} "
            "iterations (choose iterations per chunk that divide it)"
        )
    if it // iterations_per_chunk > num_chunks:
        raise StudyError(
            f"init_from: iteration {it} is past the budget of {num_chunks} chunks x "
            f"{iterations_per_chunk} iterations (raise the chunks)"
        )
    return it // iterations_per_chunk


# -- figures and the summary -----------------------------------------------------------------------


def plot_heatmaps(
    out_dir: Path, per_variant: dict, speeds, periods, env_cfg, suffix: str = "", robot: str = "randomized"
):
    """Speed-error and survival heatmaps (variants side by side, dashed box = training ranges)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    files = []
    for metric, label, cmap, vrange in (
        ("speed_error", "mean speed tracking error [m/s]", "Reds_r", None),
        ("survived", "survival rate", "Reds", (0.0, 1.0)),
    ):
        names = list(per_variant)
        vals = np.stack([per_variant[n][metric] for n in names])
        lo, hi = vrange or (float(np.nanmin(vals)), float(np.nanmax(vals)))
        fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 3.8), squeeze=False)
        fig.subplots_adjust(wspace=0.35)
        for ax, name, v in zip(axes[0], names, vals):
            im = ax.imshow(v, origin="lower", cmap=cmap, vmin=lo, vmax=hi, aspect="auto")
            ax.set_xticks(range(len(speeds)), [f"{s:g}" for s in speeds])
            ax.set_yticks(range(len(periods)), [f"{p:g}" for p in periods])
            ax.set_xlabel("commanded v_x [m/s]")
            ax.set_ylabel("gait period T [s]")
            ax.set_title(name.replace("_", " "))
            for i in range(len(periods)):
                for j in range(len(speeds)):
                    ax.text(j, i, f"{v[i, j]:.2f}", ha="center", va="center", fontsize=7)
            ids = [j for j, s in enumerate(speeds) if env_cfg.cmd_vx_range[0] <= s <= env_cfg.cmd_vx_range[1]]
            ips = [i for i, p in enumerate(periods) if env_cfg.period_range[0] <= p <= env_cfg.period_range[1]]
            if ids and ips:
                ax.add_patch(
                    Rectangle((min(ids) - 0.5, min(ips) - 0.5), len(ids), len(ips), fill=False, lw=2, ec="k", ls="--")
                )
        fig.colorbar(im, ax=axes[0].tolist(), label=label, shrink=0.9)
        fig.suptitle(f"Ablation: {label}, {robot} robot (mean over seeds; dashed = training range)")
        path = out_dir / f"heatmap_{metric}{suffix}.png"
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        files.append(path)
    return files


def _fmt(d: dict, seeds: int, pct: bool = False) -> str:
    """``mean ± std`` across seeds (``± std`` only with 2 or more seeds); "none" for no value
    (e.g. a hop period where a seed had no full cycle)."""
    if not np.isfinite(d["mean"]):
        return "none"
    m = f"{100 * d['mean']:.0f} %" if pct else f"{d['mean']:.3f}"
    if seeds < 2:
        return m
    return m + (f" ± {100 * d['std']:.0f}" if pct else f" ± {d['std']:.3f}")


def summary_lines(
    preset: Preset, tables: dict, variants: Sequence[str], head: str, integrator_note: str = ""
) -> List[str]:
    """The Markdown summary: whether the policies hop, then per robot the survival and gait
    columns before the error columns, the ranking (or why there is none)."""
    first = next(iter(tables))
    summ = tables[first][2]
    verdicts = {v: hop_verdict(summ[v]) for v in variants}

    def hop_error(v):
        e = summ[v]["id"]["hop_period_error"]["mean"]
        return f"worst ID hop period {100 * e:.0f} % off T" if np.isfinite(e) else "no full hop cycle in some ID cell"

    hop_line = "; ".join(
        f"{v} {verdicts[v]} (ID survival {100 * summ[v]['id']['survived']['mean']:.0f} %, flight in "
        f"{100 * summ[v]['id']['flight_fraction']['mean']:.0f} % of cycles, {hop_error(v)})"
        for v in variants
    )
    lines = [
        f"# Ablation ({preset.name} preset)",
        "",
        f"**Do the policies hop ({first} robot)?** {hop_line}.",
        "",
        head,
    ]
    if preset.reductions:
        lines += ["", "Reduced from the paper's setup: " + "; ".join(preset.reductions) + "."]
    if integrator_note:
        lines += ["", integrator_note]
    seeds = preset.seeds
    for robot, (_, _, summary, ranking) in tables.items():
        lines += [
            "",
            f"## {ROBOT_TITLE[robot]}",
            "",
            "| variant | ID survival | OOD survival | cycles with flight (ID) | hop period (ID) [s] | worst ID hop vs T | "
            "ID speed error [m/s] | ID period-mean speed error [m/s] | OOD speed error [m/s] |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for v in variants:
            s = summary[v]
            lines.append(
                f"| {v} | {_fmt(s['id']['survived'], seeds, True)} | {_fmt(s['ood']['survived'], seeds, True)} | "
                f"{_fmt(s['id']['flight_fraction'], seeds, True)} | {_fmt(s['id']['hop_period_s'], seeds)} | "
                f"{_fmt(s['id']['hop_period_error'], seeds, True)} | {_fmt(s['id']['speed_error'], seeds)} | "
                f"{_fmt(s['id']['period_speed_error'], seeds)} | {_fmt(s['ood']['speed_error'], seeds)} |"
            )
        unranked = [v for v in variants if v not in ranking]
        if len(ranking) >= 2:
            lines += [
                "",
                f"Ranking by in-distribution speed error (best first): {' > '.join(ranking)}."
                + ("" if seeds >= 2 else " One seed per variant: no spread, so the order may be noise."),
            ]
        else:
            lines += ["", "No ranking: fewer than two variants survive half of their in-distribution episodes."]
        if unranked:
            lines.append(
                "Not ranked (a falling robot's speed error measures its falls, not its tracking): "
                + ", ".join(f"{v} (ID survival {100 * summary[v]['id']['survived']['mean']:.0f} %)" for v in unranked)
                + "."
            )
    return lines


# -- the study -------------------------------------------------------------------------------------


def run_ablation(
    preset: Preset,
    out,
    *,
    sweep: str = "auto",
    eval_only: bool = False,
    train_only: bool = False,
    init_from: Optional[str] = None,
    widen_critic: bool = False,
    widen_history: bool = False,
    eval_robots: Sequence[str] = EVAL_ROBOTS,
    integrator=None,
    integrator_reference: str = "estimate",
    time_budget_s: Optional[float] = None,
    print_fn: Callable[[str], None] = print,
) -> Dict[str, Any]:
    """Train (or resume) and evaluate the preset's variants x seeds into ``out``.

    The folder records its settings in ``run.json`` at the first call; a later call with other
    settings is refused (omega.runs.SettingsMismatch, listing the differences) before anything
    compiles, and one process at a time may write it (omega.runs.run_lock).

    Args:
      preset: the study (omega.presets: ``customize(get_preset("paper"), ...)``).
      out: the run folder.
      sweep: "vmap" (all runs one XLA program), "sequential" (one run at a time), "auto" (vmap on
        an accelerator, sequential on the CPU).
      eval_only: evaluate the folder's latest checkpoint (or its policies.npz) without training.
      train_only: stop after training (policies.npz written).
      init_from: a policies file to start each run from (fresh optimisers and envs; fine-tuning).
      widen_critic, widen_history: with ``init_from``, widen a saved critic / encoder window.
      eval_robots: the robots of omega.studies.common.EVAL_ROBOTS to evaluate on.
      integrator, integrator_reference: evaluate through the outer command loop (not in the paper).
      time_budget_s: wall-clock budget of this call's training [s] (checkpointed; call again to resume).
      print_fn: where progress lines go.

    Returns:
      ``eval.json``'s content (``{"trained": ...}`` alone with ``train_only``).
    """
    from omega.runs import check_writable, record_settings, run_lock

    out = Path(out)
    preset.validate()
    if init_from and not Path(init_from).is_file():
        raise StudyError(f"init_from: no policies file {init_from!r}")
    bad = [r for r in eval_robots if r not in EVAL_ROBOTS]
    if bad or not eval_robots:
        raise StudyError(f"eval_robots {list(eval_robots)}: choose from {EVAL_ROBOTS}")
    check_writable(out)
    plans = stage_plan(preset)
    final_env = plans[-1].env
    runs = run_list(preset.variants, preset.seeds)
    meta = policy_meta(final_env, preset.train, runs, preset)
    settings = {
        "preset": preset_to_dict(preset),
        "init_from": init_from,
        "widen_critic": widen_critic,
        "widen_history": widen_history,
        "policy_meta": meta,
    }
    with run_lock(out):
        record_settings(out, settings, compare=("preset", "init_from", "widen_critic", "widen_history"))
        return _run_locked(
            preset,
            out,
            plans,
            runs,
            meta,
            sweep=sweep,
            eval_only=eval_only,
            train_only=train_only,
            init_from=init_from,
            widen_critic=widen_critic,
            widen_history=widen_history,
            eval_robots=tuple(eval_robots),
            integrator=integrator,
            integrator_reference=integrator_reference,
            time_budget_s=time_budget_s,
            print_fn=print_fn,
        )


def _run_locked(
    preset,
    out,
    plans,
    runs,
    meta,
    *,
    sweep,
    eval_only,
    train_only,
    init_from,
    widen_critic,
    widen_history,
    eval_robots,
    integrator,
    integrator_reference,
    time_budget_s,
    print_fn,
):
    t_start = time.perf_counter()
    mode = sweep_mode(sweep)
    tcfg0 = init_from_warmup(plans[0].train) if init_from and not eval_only else plans[0].train
    worlds = len(runs) * plans[0].train.num_envs  # envs of one program (Warp's shared contact buffer)

    def env_of(plan) -> HopperEnv:
        return HopperEnv(for_worlds(plan.env, worlds))

    env = env_of(plans[0])
    schedule = program_schedule(plans)  # the stages inside one compiled program where they allow it
    trainer = make_trainer(tcfg0, env, schedule=schedule)
    saved = None  # init_from: loaded and checked against this env before anything is compiled
    if init_from and not eval_only:
        saved = saved_policies(
            Path(init_from),
            runs,
            preset,
            env.observation_size,
            env.privileged_size,
            env.history_len,
            widen_critic=widen_critic,
            widen_history=widen_history,
        )
    n_chunks = preset.train.num_chunks
    device = jax.devices()[0].device_kind
    print_fn(
        f"[ablation] {preset.name} preset: {len(runs)} runs ({', '.join(preset.variants)} x {preset.seeds} seeds), "
        f"{preset.train.num_envs} envs each, {n_chunks} chunks x {preset.train.iterations_per_chunk} iterations, "
        f"device {device}, sweep {mode}"
    )
    state = init_sweep(trainer, runs)
    stages = [(0, make_sweep_chunk(trainer, mode)[0])]
    for plan in plans[1:]:
        if schedule is None:
            tcfg = init_from_warmup(plan.train) if init_from else plan.train
            stages.append((plan.first_chunk, make_sweep_chunk(make_trainer(tcfg, env_of(plan)), mode)[0]))
        print_fn(
            f"[ablation] from chunk {plan.first_chunk + 1} on: {' '.join(plan.assignments)}"
            + (" (in the same program)" if schedule is not None else " (its own program)")
        )
    start_chunk = 0
    if saved is not None:
        state = fresh_optimiser_rate(with_saved_policies(state, saved), tcfg0.ppo)
        start_chunk = chunks_trained(state.iteration, tcfg0.iterations_per_chunk, n_chunks)
        print_fn(
            f"[ablation] runs start from {init_from} (iteration {start_chunk * tcfg0.iterations_per_chunk}; "
            "fresh optimisers and environments) unless the folder holds a checkpoint"
        )
    progress = None
    if preset.eval.progress_every > 0 and not eval_only:
        cells = [
            (s, p) for p in preset.eval.periods for s in preset.eval.speeds if in_distribution(s, p, plans[-1].env)
        ]
        grid = dict(speeds=sorted({c[0] for c in cells}), periods=sorted({c[1] for c in cells}))
        ev = make_sweep_evaluator(
            trainer, plans[-1].env, preset, robot="nominal", episodes=1, seconds=preset.eval.progress_seconds, **grid
        )
        progress = lambda st: progress_metrics(ev(st), grid["periods"])  # noqa: E731
    if not eval_only:
        state, _ = run_stages(
            stages,
            state,
            n_chunks,
            str(out / "train"),
            print_fn=print_fn,
            time_budget_s=time_budget_s,
            start_chunk=start_chunk,
            progress_eval=progress,
            progress_every=preset.eval.progress_every,
        )
    else:
        state = _restore_for_eval(state, out, runs, preset, print_fn)
    t_train = time.perf_counter() - t_start
    iterations = int(np.max(np.asarray(state.iteration)))
    with open(out / TIMING_FILE, "a") as f:
        f.write(
            json.dumps(
                {"train_seconds": t_train, "eval": not train_only, "device": device, "iterations_after": iterations}
            )
            + "\n"
        )
    meta = dict(meta, iteration=iterations)
    if not eval_only:  # an evaluation keeps the file it read (its recorded commit is the training code's)
        save_policies(out / POLICIES_FILE, state, meta)  # small (no env state): usable before the evaluation
    if train_only:
        print_fn(
            f"[ablation] trained {t_train:.0f} s; checkpoints in {out / 'train'}, policies in {out / POLICIES_FILE}"
        )
        return {"trained": {"iterations": iterations, "train_seconds": t_train}}
    if iterations < preset.iterations:
        print_fn(
            f"[ablation] evaluating after {iterations} of {preset.iterations} iterations (the same call "
            "again resumes the training)"
        )

    final_env = plans[-1].env
    speeds, periods = preset.eval.speeds, preset.eval.periods
    tables = {}
    for robot in eval_robots:
        print_fn(
            f"[ablation] evaluating {len(runs)} policies on the {robot} robot: {len(speeds)} x {len(periods)} "
            f"cells x {preset.eval.episodes} episodes of {preset.eval.seconds:g} s"
        )
        res = evaluate_sweep(
            trainer,
            state,
            final_env,
            preset,
            robot=robot,
            integrator=integrator,
            integrator_reference=integrator_reference,
        )
        tables[robot] = tabulate(res, runs, preset.variants, speeds, periods, final_env)
    t_total = time.perf_counter() - t_start
    calls = [json.loads(x) for x in (out / TIMING_FILE).read_text().splitlines() if x.strip()]
    calls = [c for c in calls if c.get("device", device) == device]  # this kind of device's training calls
    t_study = sum(c["train_seconds"] for c in calls) + (t_total - t_train)
    env_steps = iterations * preset.train.num_envs * preset.train.num_steps

    files, figs = [], []
    for robot, (rows, per_variant, _, _) in tables.items():
        with open(out / f"eval{ROBOT_SUFFIX[robot]}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        files.append(f"eval{ROBOT_SUFFIX[robot]}.csv")
        figs += plot_heatmaps(out, per_variant, speeds, periods, final_env, ROBOT_SUFFIX[robot], robot)
    first = eval_robots[0]
    result = {
        "speeds": speeds,
        "periods": periods,
        "runs": runs,
        "episodes": preset.eval.episodes,
        "seconds": preset.eval.seconds,
        "summary_robot": first,
        "summary": tables[first][2],
        "ranking_by_id_speed_error": tables[first][3],
        "hops": {v: hop_verdict(tables[first][2][v]) for v in preset.variants},
        "by_robot": {r: {"summary": t[2], "ranking_by_id_speed_error": t[3]} for r, t in tables.items()},
        "figures": [p.name for p in figs],
        "train_seconds": t_train,
        "total_seconds": t_total,
        "study_seconds_all_calls": t_study,
        "calls": len(calls),
        "preset": preset_to_dict(preset),
        "iterations_trained": iterations,
        "env_steps_per_run": env_steps,
        "init_from": init_from,
        "device": device,
        "commit": meta.get("commit"),
        "command_integrator": None if integrator is None else dataclasses.asdict(integrator),
        "command_integrator_reference": None if integrator is None else integrator_reference,
    }
    progress_file = out / "train" / PROGRESS_FILE
    if progress_file.is_file():
        rows = [json.loads(x) for x in progress_file.read_text().splitlines() if x.strip()]
        result["criteria_first_met"] = criteria_first_met(rows, runs)
    metrics_file = out / "train" / METRICS_FILE
    if metrics_file.is_file() and preset.train.curriculum.enabled:
        rows = [json.loads(x) for x in metrics_file.read_text().splitlines() if x.strip()]
        result["curriculum"] = curriculum_levels(rows, runs)
    if "proposed" in preset.variants:
        result["acceptance"] = ablation_acceptance(result)
    write_json(out / EVAL_FILE, result)
    head = (
        f"{len(runs)} runs, {preset.train.num_envs} envs each, {iterations} PPO iterations of the preset's "
        f"{preset.iterations} ({env_steps / 1e6:.1f} M env steps per run); device {device}; wall time "
        f"{t_study / 60:.1f} min over {len(calls)} call(s) (this call {t_total / 60:.1f} min, its training "
        f"{t_train / 60:.1f} min; compile included)."
        + (f" Continued from {init_from}: the env steps and wall time are this folder's only." if init_from else "")
    )
    paragraphs = []
    if integrator is not None:
        paragraphs.append(
            f"Evaluated through the outer command integrator (not in the paper; omega.control.command_integrator): "
            f"k_i = {integrator.gain_per_s} 1/s, integrating {integrator_reference}; errors against the user's command."
        )
    if result.get("criteria_first_met"):
        paragraphs.append(
            "First iteration at which every seed met each criterion (evaluation during "
            "training, nominal robot, ID cells): "
            + "; ".join(
                f"{v}: " + ", ".join(f"{c} at {it if it is not None else 'never'}" for c, it in cm.items())
                for v, cm in result["criteria_first_met"].items()
            )
            + "."
        )
    if result.get("curriculum"):
        paragraphs.append(
            "Randomization curriculum (level 1: the full training ranges), per run, the level at the end "
            "and the first iteration at level 1: "
            + "; ".join(
                f"{r} {c['final']:.2f} ({'never' if c['full_at'] is None else 'it ' + str(c['full_at'])})"
                for r, c in result["curriculum"].items()
            )
            + "."
        )
    note = "\n\n".join(paragraphs)
    lines = summary_lines(preset, tables, preset.variants, head, note)
    shown = len(lines)
    if "acceptance" in result:
        lines += [
            "",
            "## Acceptance (push recovery: `python -m experiments.paper --from` this folder)",
            "",
            *acceptance_lines(result["acceptance"]),
        ]
    lines += [
        "",
        "Spread is ± std across seeds. Speed error: mean |v_xy − v_cmd| per step; period-mean: the same for "
        "the mean velocity of each whole window of one commanded period T (omega.evaluation). " + ROBOTS_NOTE,
        "",
        *[f"![{p.stem}]({p.name})" for p in figs],
    ]
    (out / SUMMARY_FILE).write_text("\n".join(lines) + "\n")
    for line in lines[:shown]:
        print_fn(line)
    print_fn(
        f"[ablation] wrote {out}/: {SUMMARY_FILE}, {', '.join(files)}, {EVAL_FILE}, "
        f"{', '.join(p.name for p in figs)}, {POLICIES_FILE}"
    )
    print_fn(f"[ablation] next: python -m experiments.plot_training {out}    (training curves)")
    print_fn(
        f"[ablation] next: MUJOCO_GL=egl python -m experiments.video --policy {out}    (GIFs; MUJOCO_GL=osmesa "
        "and libosmesa6 on a CPU)"
    )
    return result


def _restore_for_eval(state, out: Path, runs, preset: Preset, print_fn):
    """The folder's latest checkpoint, else its policies.npz, in ``state``'s structure."""
    from omega.agents import checkpoint as ckpt

    mgr = ckpt.make_manager(str(out / "train" / ckpt.CHECKPOINT_SUBDIR))
    try:
        got = ckpt.restore_latest(mgr, state)
    finally:
        mgr.close()
    if got is not None:
        return got[1]
    if (out / POLICIES_FILE).is_file():
        print_fn(f"[ablation] eval only: no checkpoint in {out / 'train'}; evaluating {out / POLICIES_FILE}")
        obs_size = int(np.shape(state.obs_stats.mean["state"])[-1])
        priv = int(np.shape(state.obs_stats.mean["privileged_state"])[-1]) - obs_size
        hist = encoder_history_len(jax.tree.map(lambda x: x[0], state.params), obs_size)
        return with_saved_policies(state, saved_policies(out / POLICIES_FILE, runs, preset, obs_size, priv, hist))
    raise StudyError(f"eval only: no checkpoint in {out / 'train'} and no {POLICIES_FILE} in {out}")
