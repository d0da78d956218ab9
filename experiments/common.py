"""Shared pieces of the experiment entry points: presets, the trained sweep, option conventions."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from omega.agents.config import PPOConfig, TrainConfig
from omega.agents.variants import VARIANTS, variant_array
from omega.control.command_integrator import CommandIntegratorConfig
from omega.evaluation import INTEGRATOR_REFERENCES
from omega.physics.config import EnvConfig, PushConfig, RandomizationConfig, assign_fields, override
from omega.physics.env import HopperEnv
from omega.physics.terrain import TerrainConfig

# Presets. "cpu": real but small, about ten minutes on a 2-core CPU. "paper": the full study on one GPU.
PRESETS = {
    "cpu": dict(num_envs=64, num_steps=24, iterations_per_chunk=10, num_chunks=6, seeds=1,
                eval_episodes=4, eval_seconds=6.0, terrain="flat"),
    # 800 iterations (79 M env steps per run, about the 81 M of the best 2,048-env runs of
    # docs/results.md), the last quarter with the tracking weight x3: the two-stage recipe of those runs.
    "paper": dict(num_envs=4096, num_steps=24, iterations_per_chunk=50, num_chunks=16, seeds=5,
                  eval_episodes=32, eval_seconds=20.0, terrain="mixed",
                  stages=((0.75, ("rewards.weights.tracking_lin_vel=6.0",)),)),
}
ALL_TERRAINS = TerrainConfig(types=("flat", "slope", "rough_slope", "stairs"), proportions=(0.4, 0.2, 0.2, 0.2))


def nominal_2d_config(seconds: float) -> EnvConfig:
    """The training env for controlled comparisons: 2D, flat, nominal parameters (no domain
    randomization; foot friction 1.0 like both MJCF models), no pushes, no initial tilt, episodes
    of ``seconds`` (+1 s so that a run of that length never times out)."""
    rz = dataclasses.replace(RandomizationConfig.off(), friction=(1.0, 1.0))
    return EnvConfig(planar=True, randomization=rz, push=PushConfig(random_interval_s=0.0), init_tilt_rad=0.0,
                     episode_length_s=seconds + 1.0)


def add_common_args(p: argparse.ArgumentParser, default_out: str) -> None:
    """The option convention shared by every experiment."""
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="size of the run (default: cpu)")
    p.add_argument("--out", default=default_out, help="output folder (checkpoints, metrics, figures); reused to resume")
    p.add_argument("--seeds", type=int, default=None, help="seeds per variant (preset default)")
    p.add_argument("--envs", type=int, default=None, help="environments per training run (preset default)")
    p.add_argument("--chunks", type=int, default=None, help="training chunks (budget = chunks x iterations per chunk)")
    p.add_argument("--iterations-per-chunk", type=int, default=None, help="PPO iterations per chunk (one XLA program)")
    p.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                   help="change one EnvConfig setting of the training env (repeatable), e.g. rewards.weights.alive=1.0, "
                        "randomization.friction=(0.3,1.0), low_level=serial_pd (omega.physics.config.override)")
    p.add_argument("--train", action="append", default=[], metavar="NAME=VALUE",
                   help="change one TrainConfig setting (repeatable), e.g. reset_mode=per_rollout, ppo.num_epochs=3 "
                        "(omega.agents.config.TrainConfig; applied after the preset and --envs)")
    p.add_argument("--train-minutes", type=float, default=None,
                   help="wall-clock budget of this call's training [min], compile included: stops after the chunk "
                        "that would overrun it (checkpointed; the same --out resumes). Default: no budget")


def resolve(args) -> dict:
    cfg = dict(PRESETS[args.preset])
    for k, a in (("seeds", "seeds"), ("num_envs", "envs"), ("num_chunks", "chunks"), ("iterations_per_chunk", "iterations_per_chunk")):
        if getattr(args, a, None) is not None:
            cfg[k] = getattr(args, a)
    cfg["train"] = tuple(getattr(args, "train", None) or ())
    return cfg


def preset_env_from(preset: dict) -> list:
    """The preset's training stages as ``--env-from CHUNK:NAME=VALUE`` specs: each stage starts at
    a fraction of the preset's chunks (rounded), so ``--chunks`` scales it; a stage that would
    start at chunk 0 or after the last chunk is dropped."""
    n = preset["num_chunks"]
    specs = []
    for frac, assignments in preset.get("stages", ()):
        c = int(round(frac * n))
        if 0 < c < n:
            specs += [f"{c}:{x}" for x in assignments]
    return specs


def load_policy_or_exit(path: str, run, preset: str, tag: str) -> dict:
    """``omega.api.load_policy(path, run, preset)``'s info dict; a missing file or run is a
    one-line SystemExit prefixed with ``[tag]`` (the experiments' boundary for --policy,
    --init-from and --eval-only's policies file)."""
    from omega.api import load_policy

    try:
        return load_policy(str(path), run=run, preset=preset)[1]
    except FileNotFoundError as e:
        raise SystemExit(f"[{tag}] {path}: {e}")
    except (KeyError, ValueError, IndexError) as e:
        raise SystemExit(f"[{tag}] {path} does not hold run {run}: {e}")


def add_integrator_arg(p: argparse.ArgumentParser) -> None:
    """``--command-integrator K_I[,MAX[,SETTLE]]``: evaluate through the outer integral loop on the command."""
    p.add_argument("--command-integrator", default=None, metavar="K_I[,MAX[,SETTLE[,BELOW]]]",
                   help="evaluate with an outer integral loop on the velocity command (omega.control.command_integrator; "
                        "not in the paper): the policy is shown c - K_I * integral(v_est - c) dt, the correction bounded "
                        "by MAX m/s (default 0.15), integrating from SETTLE s (default 1.0), per axis only while |v_est - c| <= BELOW m/s "
                        "(default 0.25; inf: always); errors are still against c")
    p.add_argument("--integrator-reference", default="estimate", choices=INTEGRATOR_REFERENCES,
                   help="what the --command-integrator loop integrates: the policy's own velocity estimate (default), "
                        "leg odometry from the measured motor angles, attitude and contact estimate (omega.control.leg_odometry), "
                        "or blend: the estimate less its slow offset from the odometry (all three are what a robot has), or the simulator's true base velocity (a diagnostic only: the bound "
                        "for any better velocity reference)")


def integrator_from_args(args) -> CommandIntegratorConfig | None:
    """The --command-integrator option as a config (None when absent); a malformed value is a SystemExit."""
    spec = getattr(args, "command_integrator", None)
    if spec is None:
        return None
    parts = [x.strip() for x in str(spec).split(",")]
    names = ("gain_per_s", "max_correction_mps", "settle_s", "integrate_below_mps")
    if not 1 <= len(parts) <= len(names):
        raise SystemExit(f"--command-integrator {spec!r}: expected K_I[,MAX[,SETTLE[,BELOW]]], e.g. 1.0 or 1.0,0.15,1.0,0.25")
    try:
        return CommandIntegratorConfig(**{n: float(x) for n, x in zip(names, parts)})
    except ValueError as e:
        raise SystemExit(f"--command-integrator {spec!r}: {e}")


def integrator_reference_from_args(args) -> str:
    """--integrator-reference (omega.evaluation.INTEGRATOR_REFERENCES); any but "estimate" without
    --command-integrator is a SystemExit."""
    ref = getattr(args, "integrator_reference", "estimate")
    if ref != "estimate" and getattr(args, "command_integrator", None) is None:
        raise SystemExit(f"--integrator-reference {ref} needs --command-integrator")
    return ref


def time_budget_s(args) -> float | None:
    """--train-minutes in seconds (None: no budget)."""
    m = getattr(args, "train_minutes", None)
    if m is not None and m <= 0:
        raise SystemExit(f"--train-minutes must be > 0, got {m}")
    return None if m is None else 60.0 * m


def training_env(preset: dict, planar: bool = False, overrides=()) -> HopperEnv:
    """The preset's training env, with ``--env NAME=VALUE`` overrides applied."""
    terrain = ALL_TERRAINS if preset["terrain"] == "mixed" else TerrainConfig()
    try:
        cfg = override(EnvConfig(terrain=terrain, planar=planar), overrides)
    except ValueError as e:
        raise SystemExit(f"--env: {e}")
    return HopperEnv(cfg)


# The robots an evaluation can run on (``eval_env``'s ``robot``): "randomized", every episode a draw
# from the training ranges of RandomizationConfig (with any --env change to them); "nominal", the
# robot of omega_robot.md as modelled, RandomizationConfig.off(): nominal masses, CoM, gains, leg
# lengths and motor strength, friction 0.8, no actuation latency and no sensor noise.
EVAL_ROBOTS = ("randomized", "nominal")


def with_robot(cfg: EnvConfig, robot: str) -> EnvConfig:
    """``cfg`` on the evaluation ``robot`` of ``EVAL_ROBOTS``: unchanged for "randomized", with
    ``RandomizationConfig.off()`` for "nominal"; ValueError for another name."""
    if robot not in EVAL_ROBOTS:
        raise ValueError(f"robot {robot!r}: choose from {EVAL_ROBOTS}")
    return dataclasses.replace(cfg, randomization=RandomizationConfig.off()) if robot == "nominal" else cfg


def eval_env(preset: dict, planar: bool = False, push: PushConfig | None = None, terrain: TerrainConfig | None = None,
             overrides=(), robot: str = "randomized") -> HopperEnv:
    """The evaluation env (flat unless ``terrain``, no random pushes), ``--env`` overrides applied on
    top; ``robot`` one of ``EVAL_ROBOTS`` (``with_robot``, after the overrides)."""
    cfg = EnvConfig(terrain=terrain or TerrainConfig(), planar=planar, episode_length_s=preset["eval_seconds"] + 1.0,
                    push=push or PushConfig(random_interval_s=0.0))
    return HopperEnv(with_robot(override(cfg, overrides), robot))


def train_config(preset: dict) -> TrainConfig:
    """The preset's TrainConfig with its ``train`` assignments (the ``--train`` option) applied;
    SystemExit naming a bad one."""
    cfg = TrainConfig(num_envs=preset["num_envs"], num_steps=preset["num_steps"],
                      iterations_per_chunk=preset["iterations_per_chunk"], num_chunks=preset["num_chunks"],
                      ppo=PPOConfig())
    return with_train_settings(cfg, preset.get("train", ()), "--train")


def with_train_settings(cfg: TrainConfig, assignments, option: str) -> TrainConfig:
    """``cfg`` with ``"dotted.name=value"`` assignments applied and validated; a bad one is a
    SystemExit prefixed with ``option`` (the experiments' boundary for TrainConfig settings)."""
    try:
        cfg = assign_fields(cfg, assignments, option)
        cfg.validate()
    except ValueError as e:
        raise SystemExit(f"{option}: {e}")
    return cfg


def run_list(variants, seeds: int):
    """[(variant name, seed)] in run order."""
    return [(v, s) for v in variants for s in range(seeds)]


def run_key(variant: str, seed: int, base_seed: int = 0):
    """The PRNG key of one (variant, seed) run: the same whether it trains alone or in a sweep."""
    return jax.random.PRNGKey(base_seed + 1000 * list(VARIANTS).index(variant) + seed)


def init_sweep(trainer, runs, base_seed: int = 0):
    """Initial states of all runs, stacked along a leading run axis.

    Each run is initialised by the same jitted ``init`` and the results stacked, rather than by
    ``vmap(init)``: a vmapped orthogonal initialiser becomes a batched LAPACK QR, which can
    deadlock XLA's CPU thread pool on small machines (seen on 2 cores).
    """
    init = jax.jit(trainer.init)
    states = [init(run_key(v, s, base_seed), variant_array(v)) for v, s in runs]
    return stack_trees(states)


def stack_trees(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def make_sweep_chunk(trainer, mode: str = "auto"):
    """``chunk(stacked_state) -> (stacked_state, stacked_metrics)`` for a sweep of runs.

    ``vmap``: all runs in one XLA program (the design; used on accelerators). ``sequential``:
    one program per run, called in turn — the CPU default, because nested batched LAPACK calls
    inside MJX (Cholesky) can deadlock XLA's CPU thread pool on 2-core machines. Both give each
    run the result of training it alone.
    """
    if mode == "auto":
        mode = "sequential" if jax.default_backend() == "cpu" else "vmap"
    if mode == "vmap":
        return jax.jit(jax.vmap(trainer.train_chunk)), mode
    single = jax.jit(trainer.train_chunk)

    def chunk(state):
        n = jax.tree.leaves(state)[0].shape[0]
        outs = [single(run_slice(state, i)) for i in range(n)]
        return stack_trees([o[0] for o in outs]), stack_trees([o[1] for o in outs])

    return chunk, mode


def run_slice(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, default=lambda o: np.asarray(o).tolist()))
