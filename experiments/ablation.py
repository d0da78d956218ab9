"""The paper's ablation: proposed (latent + estimation) vs estimation-only vs latent-only.

    python -m experiments.ablation                   # small CPU default, ~10 minutes on 2 cores
    python -m experiments.ablation --preset paper    # the full study on one GPU

Trains every (variant, seed) in ONE vmapped XLA program on an accelerator (on the CPU one run after
another, see --sweep), chunked and checkpointed after every chunk (
starting again with the same --out resumes), then evaluates each policy on a grid of commanded
speed × gait period, inside the training ranges and beyond them (out of distribution).

Outputs in --out: train/ (checkpoints, metrics.jsonl), eval.csv, eval.json, heatmap_speed_error.png,
heatmap_survived.png, summary.md, for the randomized robot (every episode a draw from the training
randomization) and, by default (--eval-robot), the same for the nominal robot (no randomization:
eval_nominal.csv, heatmap_speed_error_nominal.png, heatmap_survived_nominal.png; both in summary.md
and eval.json).
"""

from __future__ import annotations

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import argparse  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from omega.agents.critic_input import widen_critic_input  # noqa: E402
from omega.agents.history_input import encoder_history_len, widen_encoder_history  # noqa: E402
from omega.agents.runner import run_stages  # noqa: E402
from omega.agents.train import make_trainer  # noqa: E402
from omega.agents.variants import VARIANTS  # noqa: E402
from omega.api import POLICIES_FILE, save_policies  # noqa: E402
from omega.evaluation import make_evaluator, make_policy  # noqa: E402
from omega.physics.env import OBS_COMMAND, VEL_MEAN_SIZE  # noqa: E402
from experiments.common import (  # noqa: E402
    EVAL_ROBOTS, add_common_args, add_integrator_arg, eval_env, integrator_from_args, integrator_reference_from_args, init_sweep, load_policy_or_exit, preset_env_from, time_budget_s, make_sweep_chunk, resolve, run_list, run_slice, stack_trees, train_config,
    training_env, with_train_settings, write_json,
)

# Evaluation grid (chosen): training ranges are vx ∈ [−0.3, 0.3] m/s, T ∈ [0.36, 0.44] s.
GRID_SPEEDS = (-0.5, -0.3, -0.15, 0.0, 0.15, 0.3, 0.5)
GRID_PERIODS = (0.32, 0.36, 0.40, 0.44, 0.48)
CPU_GRID_SPEEDS = (-0.3, 0.0, 0.3, 0.5)
CPU_GRID_PERIODS = (0.36, 0.40, 0.48)


def evaluate_sweep(trainer, state, preset, speeds, periods, seed: int = 123, overrides=(), robot: str = "randomized",
                   integrator=None, integrator_reference: str = "estimate"):
    """Evaluate every run on every (speed, period) cell with ``eval_episodes`` fixed-seed episodes,
    on the ``robot`` of experiments.common.EVAL_ROBOTS (the same episode keys for both robots),
    through the outer command loop ``integrator`` if given, integrating ``integrator_reference``
    (omega.evaluation.make_evaluator).
    Returns dict of arrays with shape (runs, len(periods), len(speeds), episodes)."""
    env = eval_env(preset, overrides=overrides, robot=robot)
    policy = make_policy(trainer.networks, trainer.config.normalize_observations, trainer.config.obs_clip)
    steps = int(round(preset["eval_seconds"] * env.config.policy_hz))
    evaluate = make_evaluator(env, policy, steps, integrator=integrator, integrator_reference=integrator_reference)
    n_ep = preset["eval_episodes"]
    pp, ss = np.meshgrid(np.asarray(periods), np.asarray(speeds), indexing="ij")
    cmd = np.stack([ss, np.zeros_like(ss)], -1).reshape(-1, 2)
    per = pp.reshape(-1)
    cmd = jnp.asarray(np.repeat(cmd, n_ep, 0), jnp.float32)
    per = jnp.asarray(np.repeat(per, n_ep), jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(seed), cmd.shape[0])  # same episodes for every run

    def one_run(params, obs_stats, variant):
        return jax.vmap(evaluate, in_axes=(None, None, None, 0, 0, 0))(params, obs_stats, variant, cmd, per, keys)

    if jax.default_backend() == "cpu":  # one run at a time on the CPU (see make_sweep_chunk)
        f = jax.jit(one_run)
        n = state.variant.shape[0]
        out = stack_trees([f(*(run_slice(x, i) for x in (state.params, state.obs_stats, state.variant))) for i in range(n)])
    else:
        out = jax.jit(jax.vmap(one_run))(state.params, state.obs_stats, state.variant)
    return {k: np.asarray(v).reshape(v.shape[0], len(periods), len(speeds), n_ep) for k, v in out.items()}


METRICS = ("speed_error", "period_speed_error", "survived", "hop_period_s", "flight_fraction", "command_correction_x")
# Output names and headings per evaluation robot (experiments.common.EVAL_ROBOTS): the randomized
# robot's files keep the names they had before the nominal robot was added.
ROBOT_SUFFIX = {"randomized": "", "nominal": "_nominal"}
ROBOT_TITLE = {"randomized": "Randomized robot (each episode a draw from the training randomization)",
               "nominal": "Nominal robot (no randomization: nominal parameters, no latency, no sensor noise)"}
ROBOTS_NOTE = ("Randomized robot: every episode draws the training ranges of RandomizationConfig (masses, CoM, "
               "friction, motor strength, PD gains, latency, sensor noise, leg lengths); nominal robot: "
               "RandomizationConfig.off(), the modelled robot of omega_robot.md with friction 0.8. Same episodes "
               "(keys, commands, initial states) on both.")


def tabulate(res, runs, variants, speeds, periods, env_cfg):
    """The tables of one robot's evaluation ``res`` (evaluate_sweep's arrays): ``(rows, per_variant,
    summary, ranking)``: one CSV row per (variant, cell) with the mean over seeds and episodes and
    the std across seeds; per variant the (periods, speeds) grid of each metric (mean over seeds);
    per variant the ID and OOD means ± std across seeds; the variants by ID speed error, best first."""
    rows, per_variant, summary = [], {}, {}
    id_mask = np.array([[in_distribution(s, p_, env_cfg) for s in speeds] for p_ in periods])
    for v in variants:
        idx = [i for i, (rv, _) in enumerate(runs) if rv == v]
        seed_means = {k: np.nanmean(res[k][idx], axis=-1) for k in METRICS}
        per_variant[v] = {k: np.nanmean(x, axis=0) for k, x in seed_means.items()}
        for i, per in enumerate(periods):
            for j, spd in enumerate(speeds):
                rows.append({
                    "variant": v, "speed": spd, "period": per, "in_distribution": bool(id_mask[i, j]),
                    **{f"{k}_mean": float(np.nanmean(seed_means[k][:, i, j])) for k in seed_means},
                    **{f"{k}_std_seeds": float(np.nanstd(seed_means[k][:, i, j])) for k in seed_means},
                })

        def agg(key, mask):
            per_seed = [float(np.nanmean(res[key][i][mask])) for i in idx]
            return {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)), "per_seed": per_seed}
        summary[v] = {"id": {k: agg(k, id_mask) for k in METRICS},
                      "ood": {k: agg(k, ~id_mask) for k in ("speed_error", "period_speed_error", "survived")}}
    ranking = sorted(variants, key=lambda v: summary[v]["id"]["speed_error"]["mean"])
    return rows, per_variant, summary, ranking


def state_from_policies(state, file: Path, runs, preset_name: str, widen_critic: bool = False,
                        widen_history: bool = False):
    """``state`` (an initial sweep state of ``runs``) with the params, observation statistics,
    variant and iteration of each run replaced by those saved in ``file`` (policies.npz): for
    --eval-only where the checkpoints did not travel (a GPU run brought back without them), and
    for --init-from (also the adapted learning rate where the file holds it, which --init-from
    then replaces: ``fresh_optimiser_rate``; the optimiser and env states stay those of
    ``state``). ``widen_critic``, ``widen_history``: as in ``saved_policies``, which loads and
    checks the file against the input sizes of ``state``'s networks."""
    mean = state.obs_stats.mean  # the critic's input is o_t + the privileged part
    obs_size = int(np.shape(mean["state"])[-1])
    privileged_size = int(np.shape(mean["privileged_state"])[-1]) - obs_size
    history_len = encoder_history_len(jax.tree.map(lambda x: x[0], state.params), obs_size)
    return with_saved_policies(state, saved_policies(file, runs, preset_name, obs_size, privileged_size, history_len,
                                                     widen_critic=widen_critic, widen_history=widen_history))


def saved_policies(file: Path, runs, preset_name: str, obs_size: int, privileged_size: int, history_len: int,
                   widen_critic: bool = False, widen_history: bool = False):
    """Each run's saved policy in ``file`` (``load_policy``'s dict), checked against the network
    inputs of the env it is to continue in, before anything is compiled: o_t of ``obs_size``
    entries, a privileged part of ``privileged_size`` and an encoder window of ``history_len``
    steps. A mismatch stops with a message saying which setting to match. ``widen_critic``: a
    saved critic without the 2 entries of ``EnvConfig.critic_vel_mean`` is widened to take them
    (omega.agents.critic_input: same values, v̄'s statistics start from those of the command it
    tracks). ``widen_history``: a saved encoder with a shorter window than ``history_len`` is
    lengthened to it (omega.agents.history_input: zero weights on the older frames, so the same
    outputs)."""
    got = [load_policy_or_exit(file, (v, seed), preset_name, "ablation") for v, seed in runs]
    for (v, seed), g in zip(runs, got):
        have = g["networks"].privileged_size  # as load_policy read it off the saved statistics
        if widen_critic and privileged_size - have == VEL_MEAN_SIZE:
            cmd = OBS_COMMAND  # v_x, v_y of o_t: the command that v̄ tracks
            st = g["obs_stats"]
            g["params"], g["obs_stats"] = widen_critic_input(g["params"], st, np.asarray(st.mean["state"])[cmd],
                                                             np.asarray(st.std["state"])[cmd])
        elif have != privileged_size:  # e.g. a critic trained without EnvConfig.critic_vel_mean into an env with it
            raise SystemExit(f"[ablation] {file}: run ({v!r}, {seed})'s critic takes a privileged state of {have} "
                             f"entries, this env's has {privileged_size} (--env critic_vel_mean must match the saved "
                             "run's, or --widen-critic to add v̄ to a saved critic)")
    for (v, seed), g in zip(runs, got):
        have_h = encoder_history_len(g["params"], obs_size)
        if widen_history and have_h < history_len:
            g["params"] = widen_encoder_history(g["params"], obs_size, history_len)
        elif have_h != history_len:
            raise SystemExit(f"[ablation] {file}: run ({v!r}, {seed})'s encoder reads a history of {have_h} steps, "
                             f"this env's is {history_len} (--env history_len must match the saved run's, or "
                             "--widen-history to lengthen a saved encoder's window)")
    return got


def with_saved_policies(state, got):
    """``state`` with each run's params, observation statistics, variant, iteration and (where
    saved) adapted learning rate replaced by those of ``got`` (``saved_policies``, in run order)."""
    lr = np.asarray(state.learning_rate).copy()
    for i, g in enumerate(got):  # the adapted learning rate where the file has it (files since 2026-12-16)
        if g.get("learning_rate") is not None:
            lr[i] = g["learning_rate"]
    return state.replace(params=stack_trees([g["params"] for g in got]), obs_stats=stack_trees([g["obs_stats"] for g in got]),
                         variant=stack_trees([g["variant"] for g in got]),
                         iteration=jnp.asarray([g["iteration"] or 0 for g in got], state.iteration.dtype),
                         learning_rate=jnp.asarray(lr, state.learning_rate.dtype))


def init_from_warmup(tcfg, init_from: bool, train_assignments=()):
    """``tcfg`` for a continuation: with --init-from the optimisers start fresh, so the
    adaptive learning rate is held from rising for the first iteration's steps
    (``ppo.lr_warmup_steps = num_epochs * num_minibatches``; PPOConfig says why). The --train
    assignments that built ``tcfg`` are applied again on top, so one that sets
    ``ppo.lr_warmup_steps`` itself wins."""
    if not init_from:
        return tcfg
    steps = tcfg.ppo.num_epochs * tcfg.ppo.num_minibatches
    held = dataclasses.replace(tcfg, ppo=dataclasses.replace(tcfg.ppo, lr_warmup_steps=steps))
    return with_train_settings(held, train_assignments, "--train")


def fresh_optimiser_rate(state, ppo):
    """--init-from starts fresh optimisers: with the KL-adaptive schedule the learning rate
    restarts at ``ppo.min_lr`` (a saved, adapted rate was tuned to a warm Adam; a fresh one
    moves every weight by the full rate) and ``init_from_warmup`` holds it there for the
    first iteration; the schedule then raises it by ``lr_factor`` per minibatch. Measured on
    the 1,650-iteration GPU policy (docs/results.md): a first-iteration KL of 9.3 from the
    initial 1e-3, 2.0 with the hold alone, 0.004 from min_lr. A fixed schedule keeps its rate."""
    if ppo.lr_schedule != "adaptive":
        return state
    return state.replace(learning_rate=jnp.full_like(state.learning_rate, ppo.min_lr))


def chunks_trained(iterations, iterations_per_chunk: int, num_chunks: int) -> int:
    """The chunks of the run that a policy saved at ``iterations`` (one per run) has already
    trained, for --init-from: training continues from that chunk (the preset's stages stay on
    their chunks: a continuation from iteration 400 of the paper preset trains chunks 9..16, its
    tracking stage from chunk 13 on), not from chunk 0. Raises SystemExit where the runs differ,
    where the count is not a whole number of chunks, or where it passes the budget."""
    its = sorted({int(i) for i in np.ravel(np.asarray(iterations))})
    if len(its) != 1:
        raise SystemExit(f"--init-from: the runs were saved at different iterations {its}; continue them separately")
    it = its[0]
    if it % iterations_per_chunk:
        raise SystemExit(f"--init-from: iteration {it} is not a whole number of chunks of {iterations_per_chunk} "
                         "iterations (set --iterations-per-chunk to a divisor)")
    if it // iterations_per_chunk > num_chunks:
        raise SystemExit(f"--init-from: iteration {it} is past the budget of {num_chunks} chunks x "
                         f"{iterations_per_chunk} iterations (raise --chunks)")
    return it // iterations_per_chunk


def in_distribution(speed, period, env_cfg):
    return env_cfg.cmd_vx_range[0] <= speed <= env_cfg.cmd_vx_range[1] and env_cfg.period_range[0] <= period <= env_cfg.period_range[1]


def plot_heatmaps(out_dir: Path, per_variant: dict, speeds, periods, env_cfg, suffix: str = "", robot: str = "randomized"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    files = []
    for metric, label, cmap, vrange in (("speed_error", "mean speed tracking error [m/s]", "Reds_r", None),
                                        ("survived", "survival rate", "Reds", (0.0, 1.0))):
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
            for i, p in enumerate(periods):
                for j, s in enumerate(speeds):
                    ax.text(j, i, f"{v[i, j]:.2f}", ha="center", va="center", fontsize=7)
            ids = [j for j, s in enumerate(speeds) if env_cfg.cmd_vx_range[0] <= s <= env_cfg.cmd_vx_range[1]]
            ips = [i for i, p in enumerate(periods) if env_cfg.period_range[0] <= p <= env_cfg.period_range[1]]
            if ids and ips:
                ax.add_patch(Rectangle((min(ids) - 0.5, min(ips) - 0.5), len(ids), len(ips), fill=False, lw=2, ec="k", ls="--"))
        fig.colorbar(im, ax=axes[0].tolist(), label=label, shrink=0.9)
        fig.suptitle(f"Ablation: {label}, {robot} robot (mean over seeds; dashed = training range)")
        path = out_dir / f"heatmap_{metric}{suffix}.png"
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        files.append(path)
    return files


TIMING_FILE = "timing.jsonl"
EVAL_FILE = "eval.json"  # the evaluation's tables and summaries (experiments.recipe looks for it)


def parse_env_from(specs, num_chunks: int):
    """``--env-from CHUNK:NAME=VALUE`` options -> [(chunk, [NAME=VALUE, ...])] sorted by chunk,
    one entry per distinct chunk; SystemExit for a malformed spec or a chunk outside 1..num_chunks-1."""
    stages = {}
    for spec in specs:
        head, sep, assignment = spec.partition(":")
        if not sep or not head.strip().isdigit() or "=" not in assignment:
            raise SystemExit(f"--env-from {spec!r}: expected CHUNK:NAME=VALUE, e.g. 27:rewards.weights.tracking_lin_vel=6.0")
        c = int(head)
        if not 0 < c < num_chunks:
            raise SystemExit(f"--env-from {spec!r}: CHUNK must be in 1..{num_chunks - 1} (chunk 0 is --env; the run has {num_chunks} chunks)")
        stages.setdefault(c, []).append(assignment.strip())
    return sorted(stages.items())


def _append_timing(out: Path, row: dict) -> None:
    """One line per call of this command: the study's wall time is the sum over calls."""
    with open(out / TIMING_FILE, "a") as f:
        f.write(json.dumps(row) + "\n")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p, "runs/ablation")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma list of variants (default: all three)")
    p.add_argument("--sweep", choices=("auto", "vmap", "sequential"), default="auto",
                   help="vmap: all runs in one XLA program; sequential: one run at a time (auto: vmap on GPU, sequential on CPU)")
    p.add_argument("--eval-only", action="store_true", help="skip training; evaluate the latest checkpoint")
    p.add_argument("--train-only", action="store_true", help="train (or resume) and stop before the evaluation")
    p.add_argument("--env-from", action="append", default=[], metavar="CHUNK:NAME=VALUE",
                   help="from chunk CHUNK (0-based, > 0) on, train with this EnvConfig setting on top of --env (repeatable; "
                        "a stage per distinct CHUNK, each keeping the settings of the stages before it), e.g. "
                        "27:rewards.weights.tracking_lin_vel=6.0 (docs/results.md: raise the tracking weight once the hop is locked)")
    p.add_argument("--init-from", default=None, metavar="POLICIES_NPZ",
                   help="start each run from the params and observation statistics of the same (variant, seed) in this "
                        "policies file (e.g. the policies.npz of a --train-only call whose checkpoints are gone) and its "
                        "adapted learning rate where saved; the optimisers and environments start fresh, the iteration "
                        "count goes on from the file's; a checkpoint in --out wins (resume)")
    p.add_argument("--widen-critic", action="store_true",
                   help="with --init-from and --env critic_vel_mean=True: give a saved critic that lacks the running "
                        "mean velocity its 2 inputs (zero weights at first, so the same values)")
    p.add_argument("--widen-history", action="store_true",
                   help="with --init-from and a longer --env history_len: lengthen a saved encoder's window to it "
                        "(zero weights on the older frames at first, so the same estimates and actions)")
    p.add_argument("--eval-robot", choices=(*EVAL_ROBOTS, "both"), default="both",
                   help="evaluate on the randomized robot (each episode a draw from the training randomization), on "
                        "the nominal robot (no randomization, latency or sensor noise), or both (default; a table, "
                        "CSV and heatmaps each: eval.csv / eval_nominal.csv)")
    p.add_argument("--single-stage", action="store_true",
                   help="train with --env only, without the preset's later stages (the paper preset raises the "
                        "tracking weight x3 for its last quarter; an explicit --env-from replaces those stages)")
    add_integrator_arg(p)
    a = p.parse_args(argv)
    enable_compilation_cache()
    preset = resolve(a)
    integrator = integrator_from_args(a)
    integrator_reference = integrator_reference_from_args(a)
    if a.init_from and not Path(a.init_from).is_file():
        raise SystemExit(f"--init-from: no policies file {a.init_from!r}")
    if not a.env_from and not a.single_stage:
        a.env_from = preset_env_from(preset)
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; choose from {list(VARIANTS)}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = run_list(variants, preset["seeds"])
    env_from = parse_env_from(a.env_from, preset["num_chunks"])
    t_start = time.perf_counter()
    env = training_env(preset, overrides=a.env)
    tcfg = init_from_warmup(train_config(preset), bool(a.init_from) and not a.eval_only, preset.get("train", ()))
    trainer = make_trainer(tcfg, env)
    stage_envs, final_env = [], list(a.env)
    for start, assignments in env_from:  # later stages: the same networks and state, another env
        final_env += assignments
        stage_env = training_env(preset, overrides=final_env)
        if stage_env.privileged_size != env.privileged_size:  # the critic's input size is fixed at chunk 0
            raise SystemExit(f"--env-from {start}:{' '.join(assignments)}: the privileged state would change size "
                             f"({env.privileged_size} -> {stage_env.privileged_size}); set critic_vel_mean with --env")
        if stage_env.history_len != env.history_len:  # so is the encoder's
            raise SystemExit(f"--env-from {start}:{' '.join(assignments)}: the history window would change length "
                             f"({env.history_len} -> {stage_env.history_len}); set history_len with --env")
        stage_envs.append((start, assignments, stage_env))
    saved = None  # --init-from: loaded and checked against this env before anything is compiled
    if a.init_from and not a.eval_only:
        saved = saved_policies(Path(a.init_from), runs, a.preset, env.observation_size, env.privileged_size,
                               env.history_len, widen_critic=a.widen_critic, widen_history=a.widen_history)
    state = init_sweep(trainer, runs)
    print(f"[ablation] {len(runs)} runs ({', '.join(variants)} x {preset['seeds']} seeds), {tcfg.num_envs} envs each, "
          f"{preset['num_chunks']} chunks x {tcfg.iterations_per_chunk} iterations, device {jax.devices()[0].device_kind}", flush=True)
    chunk, mode = make_sweep_chunk(trainer, a.sweep)
    print(f"[ablation] sweep mode: {mode}", flush=True)
    stages = [(0, chunk)]
    for start, assignments, stage_env in stage_envs:
        stages.append((start, make_sweep_chunk(make_trainer(tcfg, stage_env), a.sweep)[0]))
        print(f"[ablation] from chunk {start + 1} on: --env {' --env '.join(assignments)}", flush=True)
    start_chunk = 0
    if saved is not None:
        state = fresh_optimiser_rate(with_saved_policies(state, saved), tcfg.ppo)
        start_chunk = chunks_trained(state.iteration, tcfg.iterations_per_chunk, preset["num_chunks"])
        print(f"[ablation] runs start from {a.init_from} (iteration {start_chunk * tcfg.iterations_per_chunk}, "
              f"i.e. from chunk {start_chunk + 1}; fresh optimisers and environments, the learning rate from "
              f"{tcfg.ppo.min_lr:g}, held for {tcfg.ppo.lr_warmup_steps} steps) unless --out holds a checkpoint", flush=True)
    if not a.eval_only:
        state, _ = run_stages(stages, state, preset["num_chunks"], str(out / "train"), print_fn=lambda s: print(s, flush=True),
                              time_budget_s=time_budget_s(a), start_chunk=start_chunk)
    else:
        from omega.agents import checkpoint as ckpt

        mgr = ckpt.make_manager(str(out / "train" / ckpt.CHECKPOINT_SUBDIR))
        got = ckpt.restore_latest(mgr, state)
        if got is not None:
            state = got[1]
        elif (out / POLICIES_FILE).is_file():
            print(f"[ablation] --eval-only: no checkpoint in {out / 'train'}; evaluating {out / POLICIES_FILE}", flush=True)
            state = state_from_policies(state, out / POLICIES_FILE, runs, a.preset)
        else:
            raise SystemExit(f"--eval-only: no checkpoint in {out / 'train'} and no {POLICIES_FILE} in {out}")
    t_train = time.perf_counter() - t_start
    _append_timing(out, {"train_seconds": t_train, "eval": not a.train_only, "device": jax.devices()[0].device_kind,
                         "iterations_after": int(np.max(np.asarray(state.iteration)))})
    if a.train_only:
        save_policies(out / POLICIES_FILE, state)  # small (no env state): usable before the evaluation
        print(f"[ablation] --train-only: stopping after {t_train:.0f} s; checkpoints in {out / 'train'}, policies in {out / POLICIES_FILE}")
        return
    iterations = int(np.max(np.asarray(state.iteration)))
    env_steps = iterations * tcfg.num_envs * tcfg.num_steps
    speeds = CPU_GRID_SPEEDS if a.preset == "cpu" else GRID_SPEEDS
    periods = CPU_GRID_PERIODS if a.preset == "cpu" else GRID_PERIODS
    robots = EVAL_ROBOTS if a.eval_robot == "both" else (a.eval_robot,)
    tables = {}
    for robot in robots:
        print(f"[ablation] evaluating {len(runs)} policies on the {robot} robot: {len(speeds)}x{len(periods)} cells x "
              f"{preset['eval_episodes']} episodes", flush=True)
        res = evaluate_sweep(trainer, state, preset, speeds, periods, overrides=final_env, robot=robot,
                             integrator=integrator, integrator_reference=integrator_reference)
        tables[robot] = tabulate(res, runs, variants, speeds, periods, env.config)
    save_policies(out / POLICIES_FILE, state)
    t_total = time.perf_counter() - t_start
    calls = [json.loads(x) for x in (out / TIMING_FILE).read_text().splitlines() if x.strip()]
    # every call's training on this kind of device + this evaluation (an --eval-only on the CPU of a
    # GPU-trained sweep does not add the GPU's training time to a CPU wall time)
    dev = jax.devices()[0].device_kind
    calls = [c for c in calls if c.get("device", dev) == dev]
    t_study = sum(c["train_seconds"] for c in calls) + (t_total - t_train)

    files, figs = [], []
    for robot, (rows, per_variant, _, _) in tables.items():
        with open(out / f"eval{ROBOT_SUFFIX[robot]}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        files.append(f"eval{ROBOT_SUFFIX[robot]}.csv")
        figs += plot_heatmaps(out, per_variant, speeds, periods, env.config, ROBOT_SUFFIX[robot], robot)
    first = robots[0]  # the top-level summary of eval.json: the randomized robot's unless only the nominal ran
    write_json(out / EVAL_FILE, {"speeds": speeds, "periods": periods, "runs": runs, "summary_robot": first,
                                   "summary": tables[first][2], "ranking_by_id_speed_error": tables[first][3],
                                   "by_robot": {r: {"summary": t[2], "ranking_by_id_speed_error": t[3]} for r, t in tables.items()},
                                   "train_seconds": t_train, "total_seconds": t_total, "study_seconds_all_calls": t_study,
                                   "calls": len(calls), "preset": preset, "env_overrides": a.env, "env_from": a.env_from,
                                   "iterations_trained": iterations, "env_steps_per_run": env_steps, "init_from": a.init_from,
                                   "device": jax.devices()[0].device_kind,
                                   "command_integrator": None if integrator is None else dataclasses.asdict(integrator),
                                   "command_integrator_reference": None if integrator is None else integrator_reference})
    lines = [f"# Ablation ({a.preset} preset)", "",
             f"{len(runs)} runs, {preset['num_envs']} envs each, {iterations} PPO iterations ({env_steps / 1e6:.1f} M env steps per run; "
             f"preset budget {preset['num_chunks'] * preset['iterations_per_chunk']}); "
             f"device {jax.devices()[0].device_kind}; wall time {t_study / 60:.1f} min over {len(calls)} call(s) of this command "
             f"(this call {t_total / 60:.1f} min, its training {t_train / 60:.1f} min; compile included)."
             + (f" Continued (--init-from) from {a.init_from}: the env-step count and the wall time are this "
                "batch's and this folder's; the saved policy's own training is not in them." if a.init_from else "")
             + (f" Training env: --env {a.env}" if a.env else "")
             + (f" Training config: --train {a.train}" if a.train else "")
             + "".join(f"; from chunk {c + 1} on also {x}" for c, x in env_from)
             + ("" if integrator is None else
                f" Evaluated through the outer command integrator (not in the paper; omega.control.command_integrator): "
                f"k_i = {integrator.gain_per_s} 1/s, correction bounded by {integrator.max_correction_mps} m/s, "
                f"integrating from {integrator.settle_s} s, per axis while |v_est - c| <= {integrator.integrate_below_mps} m/s; "
                "errors against the user's command."
                + (" The loop integrated the simulator's TRUE base velocity (--integrator-reference true), a diagnostic "
                   "bound that no robot has." if integrator_reference == "true" else ""))]
    for robot, (_, _, summary, ranking) in tables.items():
        lines += ["", f"## {ROBOT_TITLE[robot]}", "",
                  "| variant | ID speed error [m/s] | ID period-mean speed error [m/s] | ID survival | OOD speed error | OOD survival | "
                  "hop period (ID) [s] | cycles with flight (ID) |",
                  "|---|---|---|---|---|---|---|---|"]
        for v in variants:
            s = summary[v]
            f = lambda d: f"{d['mean']:.3f} ± {d['std']:.3f}"  # noqa: E731
            lines.append(f"| {v} | {f(s['id']['speed_error'])} | {f(s['id']['period_speed_error'])} | {f(s['id']['survived'])} | "
                         f"{f(s['ood']['speed_error'])} | {f(s['ood']['survived'])} | {f(s['id']['hop_period_s'])} | "
                         f"{f(s['id']['flight_fraction'])} |")
        lines += ["", f"Ranking by in-distribution speed error (best first): {' > '.join(ranking)}."]
    shown = len(lines)
    lines += ["", "Spread is ± std across seeds. Speed error: mean |v_xy − v_cmd| per step; period-mean: the same for the "
              "mean velocity of each whole window of one commanded period T (omega.evaluation). " + ROBOTS_NOTE,
              "", *[f"![{p.stem}]({p.name})" for p in figs]]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:shown]))  # the tables, without the notes and figure links
    print(f"[ablation] wrote {out}/summary.md, {', '.join(files)}, eval.json, {', '.join(p.name for p in figs)}")


if __name__ == "__main__":
    main()
