"""What the studies share: the evaluation robots and envs, the sweep of (variant, seed) runs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Callable, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from omega.agents.variants import VARIANTS, variant_array
from omega.physics.config import EnvConfig, PushConfig, RandomizationConfig, override
from omega.physics.env import HopperEnv, shared_physics_field
from omega.physics.terrain import TerrainConfig

# The robots an evaluation can run on: "randomized", every episode a draw from the training ranges
# of RandomizationConfig; "nominal", the robot of omega_robot.md as modelled,
# RandomizationConfig.off(): nominal masses, CoM, gains, leg lengths and motor strength, friction
# 0.8, no actuation latency and no sensor noise.
EVAL_ROBOTS = ("randomized", "nominal")


def with_robot(cfg: EnvConfig, robot: str) -> EnvConfig:
    """``cfg`` on the evaluation ``robot`` of ``EVAL_ROBOTS``: unchanged for "randomized", with
    ``RandomizationConfig.off()`` for "nominal"; ValueError for another name."""
    if robot not in EVAL_ROBOTS:
        raise ValueError(f"robot {robot!r}: choose from {EVAL_ROBOTS}")
    return dataclasses.replace(cfg, randomization=RandomizationConfig.off()) if robot == "nominal" else cfg


def eval_env_config(
    train_env: EnvConfig,
    seconds: float,
    *,
    robot: str = "randomized",
    push: Optional[PushConfig] = None,
    terrain: Optional[TerrainConfig] = None,
    overrides: Sequence[str] = (),
) -> EnvConfig:
    """The evaluation env of a policy trained in ``train_env``: the same settings on flat ground
    (unless ``terrain``), no random pushes (unless ``push``), episodes of ``seconds`` [s] (+1 s,
    so that a run of that length never times out), ``overrides`` applied, on ``robot``."""
    cfg = dataclasses.replace(
        train_env,
        terrain=terrain or TerrainConfig(),
        push=push or PushConfig(random_interval_s=0.0),
        episode_length_s=seconds + 1.0,
    )
    return with_robot(override(cfg, overrides), robot)


def eval_env(train_env: EnvConfig, seconds: float, **kwargs: Any) -> HopperEnv:
    """:func:`eval_env_config` as a HopperEnv."""
    return HopperEnv(eval_env_config(train_env, seconds, **kwargs))


def nominal_2d_config(seconds: float) -> EnvConfig:
    """The env for controlled comparisons: 2D, flat, nominal parameters (no domain randomization;
    foot friction 1.0 like both MJCF models), no pushes, no initial tilt, episodes of ``seconds``
    (+1 s so that a run of that length never times out)."""
    rz = dataclasses.replace(RandomizationConfig.off(), friction=(1.0, 1.0))
    return EnvConfig(
        planar=True,
        randomization=rz,
        push=PushConfig(random_interval_s=0.0),
        init_tilt_rad=0.0,
        episode_length_s=seconds + 1.0,
    )


def run_list(variants: Sequence[str], seeds: int) -> List[Tuple[str, int]]:
    """[(variant name, seed)] in run order (variants outer, seeds inner)."""
    return [(v, s) for v in variants for s in range(seeds)]


def run_key(variant: str, seed: int, base_seed: int = 0) -> jax.Array:
    """The PRNG key of one (variant, seed) run: the same whether it trains alone or in a sweep."""
    return jax.random.PRNGKey(base_seed + 1000 * list(VARIANTS).index(variant) + seed)


def stack_trees(trees):
    """``trees`` stacked along a new leading (run) axis; the fields that MJX's Warp backend shares
    among all envs of a program (its contact buffer and sizes) are taken from the first tree."""
    return jax.tree_util.tree_map_with_path(
        lambda path, *xs: xs[0] if shared_physics_field(path) else jnp.stack(xs), *trees
    )


def run_slice(tree, i: int):
    """Run ``i`` of a :func:`stack_trees` result."""
    return jax.tree_util.tree_map_with_path(lambda path, x: x if shared_physics_field(path) else x[i], tree)


def init_sweep(trainer, runs, base_seed: int = 0):
    """Initial states of all runs, stacked along a leading run axis.

    Each run is initialised by the same jitted ``init`` and the results stacked, rather than by
    ``vmap(init)``: a vmapped orthogonal initialiser becomes a batched LAPACK QR, which can
    deadlock XLA's CPU thread pool on small machines.
    """
    init = jax.jit(trainer.init)
    return stack_trees([init(run_key(v, s, base_seed), variant_array(v)) for v, s in runs])


def sweep_mode(mode: str = "auto") -> str:
    """``auto`` -> ``sequential`` on the CPU, ``vmap`` elsewhere; other values unchanged."""
    if mode == "auto":
        return "sequential" if jax.default_backend() == "cpu" else "vmap"
    if mode not in ("vmap", "sequential"):
        raise ValueError(f"sweep mode must be auto, vmap or sequential, got {mode!r}")
    return mode


def make_sweep_chunk(trainer, mode: str = "auto") -> Tuple[Callable, str]:
    """``chunk(stacked_state) -> (stacked_state, stacked_metrics)`` for a sweep of runs.

    ``vmap``: all runs in one XLA program (the design; used on accelerators). ``sequential``:
    one program per run, called in turn — the CPU default, because nested batched LAPACK calls
    inside MJX (Cholesky) can deadlock XLA's CPU thread pool on 2-core machines. Both give each
    run the result of training it alone.
    """
    mode = sweep_mode(mode)
    if mode == "vmap":
        return jax.jit(jax.vmap(trainer.train_chunk)), mode
    single = jax.jit(trainer.train_chunk)

    def chunk(state):
        n = jax.tree.leaves(state)[0].shape[0]
        outs = [single(run_slice(state, i)) for i in range(n)]
        return stack_trees([o[0] for o in outs]), stack_trees([o[1] for o in outs])

    return chunk, mode


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON (arrays as lists), written atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=lambda o: np.asarray(o).tolist()))
    tmp.replace(path)
