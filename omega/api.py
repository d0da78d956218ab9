"""One-call access to a trained policy.

    from omega.api import load_policy
    policy, info = load_policy("runs/ablation", run=("proposed", 0))
    action = policy(obs)          # obs: the env's observation dict; action: raw actor mean (3,)

``policy`` is jitted (and can be jitted / vmapped again); it is
:func:`omega.evaluation.make_policy` with the restored parameters, observation statistics and
variant bound in. Only ``obs['state']`` (o_t) and ``obs['history']`` (H, obs) are read.
"""

from __future__ import annotations

import os
import re
from typing import Any, Callable, Dict, Optional, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from omega.agents import checkpoint as ckpt
from omega.agents.history_input import encoder_history_len
from omega.agents.networks import init_params, make_networks
from omega.agents.normalization import init_obs_stats
from omega.agents.variants import VARIANTS
from omega.evaluation import make_policy

Run = Union[Tuple[str, int], int]

# The policies alone (what ``experiments.ablation`` writes after its evaluation): params, observation
# statistics, variant and iteration of every run, keyed by pytree path. A few MB, where a training
# checkpoint also holds every environment's state (hundreds of MB for a GPU sweep).
POLICIES_FILE = "policies.npz"
_POLICY_FIELDS = ("params", "obs_stats", "variant", "iteration", "learning_rate")  # (files before 2026-12-16 lack the last)
_KEY = re.compile(r"\.(\w+)|\['([^']*)'\]|\[(\d+)\]")


class RunNotFoundError(KeyError, ValueError):
    """The saved policies do not hold the requested (variant, seed) run."""


def save_policies(path: Union[str, os.PathLike], state: Any) -> None:
    """Write the policies of a TrainState (batched or not) to ``path`` (``.npz``)."""
    flat = {}
    for name in _POLICY_FIELDS:
        for kp, x in jax.tree_util.tree_flatten_with_path(getattr(state, name))[0]:
            flat[name + jax.tree_util.keystr(kp)] = np.asarray(x)
    np.savez_compressed(path, **flat)


def _read_policies(file: str) -> Dict[str, Any]:
    """:data:`POLICIES_FILE` back as the nested dicts that a raw checkpoint restore gives."""
    tree: Dict[str, Any] = {}
    with np.load(file) as z:
        for key in z.files:
            head = re.match(r"\w+", key).group(0)
            parts = [head] + [a or b or c for a, b, c in _KEY.findall(key[len(head):])]
            node = tree
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = z[key]
    missing = [f for f in ("params", "obs_stats", "variant") if f not in tree]
    if missing:
        raise ValueError(f"{file} is not an omega policies file: it lacks {missing}")
    return tree


def _load_raw(path: str) -> Tuple[Dict[str, Any], Dict[str, Any], str]:
    """(raw tree, meta, where) from a checkpoint (preferred: the latest state) or a policies file."""
    if path.endswith(".npz"):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no policies file {path!r}")
        return _read_policies(path), {}, path
    root = _checkpoint_root(path)
    try:
        raw, meta = ckpt.load_checkpoint(root)  # raw pytree: no target needed, so no env is built
        return raw, meta, root
    except FileNotFoundError as e:
        for cand in (os.path.join(path, POLICIES_FILE), os.path.join(path, "train", POLICIES_FILE)):
            if os.path.isfile(cand):
                return _read_policies(cand), {}, cand
        raise FileNotFoundError(
            f"no trained policy at {path!r}: {e}. Expected an experiment output folder with train/checkpoints/ "
            f"or {POLICIES_FILE} (e.g. after `python -m experiments.ablation --out {path}`), a run folder, "
            f"a checkpoint folder or a .npz policies file.") from e


def _checkpoint_root(path: str) -> str:
    """An experiment output (``<out>/train/checkpoints``) or anything ``load_checkpoint`` takes."""
    train = os.path.join(path, "train")
    return train if os.path.isdir(os.path.join(train, ckpt.CHECKPOINT_SUBDIR)) else path


def _run_index(variants: np.ndarray, run: Run, seeds: Optional[int]) -> int:
    """Index of ``run`` along the checkpoint's run axis. Sweeps store runs in ``run_list`` order
    (variants outer, seeds inner), so seed k of a variant is the k-th run carrying its mask."""
    n = variants.shape[0]
    if isinstance(run, (int, np.integer)):
        if not 0 <= run < n:
            raise IndexError(f"run index {run} out of range: the checkpoint holds {n} runs")
        return int(run)
    name, seed = run
    if name not in VARIANTS:
        raise KeyError(f"unknown variant {name!r}; known: {sorted(VARIANTS)}")
    hits = [i for i in range(n) if np.array_equal(variants[i], VARIANTS[name])]
    if seeds is not None and len(hits) != seeds:
        raise ValueError(f"the checkpoint holds {len(hits)} runs of {name!r}, not seeds={seeds}")
    if not 0 <= seed < len(hits):
        raise RunNotFoundError(f"no run ({name!r}, seed {seed}) in the checkpoint: it holds {len(hits)} seed(s) of {name!r}")
    return hits[seed]


def load_policy(path: str, run: Run = ("proposed", 0), preset: str = "cpu", envs: Optional[int] = None,
                seeds: Optional[int] = None) -> Tuple[Callable[[Dict[str, jax.Array]], jax.Array], Dict[str, Any]]:
    """Restore one trained policy from a checkpoint.

    Args:
      path: an experiment output folder (``runs/ablation``, holding ``train/checkpoints`` or
        ``policies.npz``), a run folder (holding ``checkpoints/``), a checkpoint folder, one step
        folder, or a policies file (``.npz``, :func:`save_policies`). A checkpoint wins over a
        policies file in the same folder (it is the newest state).
      run: ``(variant name, seed)`` or a plain index along the checkpoint's run axis. A checkpoint of
        a single (unbatched) TrainState holds one run; the variant name must then match its mask.
      preset: the ``experiments.common.PRESETS`` entry the run was trained with; it fixes the training
        config (network activation, observation normalisation and clip). Network sizes are read from
        the checkpoint itself.
      envs, seeds: optional checks that the checkpoint is the sweep you mean (environments per run,
        seeds of ``run``'s variant); a mismatch raises ValueError.

    Returns:
      ``(policy_fn, info)``: ``policy_fn(obs_dict) -> raw action`` (jitted; any leading batch axes);
      ``info`` has 'params', 'obs_stats', 'variant', 'networks', 'config' (TrainConfig), 'policy' (the
      ``make_policy`` function: (params, obs_stats, variant, obs) -> (action, velocity, contact)),
      'run_index', 'step', 'meta', 'path', 'iteration', 'learning_rate' (the actor/critic's adapted
      learning rate when saved, else None).

    Raises:
      FileNotFoundError: no complete checkpoint under ``path``.
      RunNotFoundError (a KeyError and a ValueError) / ValueError / IndexError: the checkpoint
        doesn't hold the requested run.
    """
    from experiments.common import PRESETS, train_config  # experiments/ ships with the package

    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    config = train_config(dict(PRESETS[preset], **({"num_envs": envs} if envs else {})))
    raw, meta, root = _load_raw(os.path.abspath(str(path)))

    variants = np.asarray(raw["variant"], np.float32)
    batched = variants.ndim == 2
    if batched:
        idx = _run_index(variants, run, seeds)
    else:
        idx = None
        if not isinstance(run, (int, np.integer)) and not np.array_equal(variants, VARIANTS[run[0]]):
            raise RunNotFoundError(f"the checkpoint holds one run with variant mask {variants.tolist()}, not {run[0]!r}")
    pick = (lambda x: jnp.asarray(np.asarray(x)[idx])) if batched else (lambda x: jnp.asarray(x))
    if envs is not None and "tracker" in raw:  # a policies file has no env state to check against
        n_env = np.asarray(raw["tracker"]["ret"]).shape[-1]
        if n_env != envs:
            raise ValueError(f"the checkpoint's runs have {n_env} environments, not envs={envs}")

    params = jax.tree.map(pick, raw["params"])
    st = raw["obs_stats"]
    obs_size = int(np.shape(st["mean"]["state"])[-1])
    priv_size = int(np.shape(st["mean"]["privileged_state"])[-1]) - obs_size
    action_size = int(np.shape(params["actor"]["params"]["mean"]["kernel"])[-1])
    nets = make_networks(config.network, obs_size, priv_size, encoder_history_len(params, obs_size), action_size)
    expected = jax.eval_shape(lambda: init_params(nets, jax.random.PRNGKey(0)))
    got = jax.tree.map(lambda x: x.shape, params)
    if jax.tree.map(lambda x: x.shape, expected) != got:
        raise ValueError(f"the checkpoint's networks do not match preset {preset!r}'s network config "
                         f"{config.network}")
    obs_stats = init_obs_stats(obs_size, priv_size)
    obs_stats = obs_stats.replace(
        mean=jax.tree.map(pick, st["mean"]), std=jax.tree.map(pick, st["std"]),
        summed_variance=jax.tree.map(pick, st["summed_variance"]))
    if "count" in st:  # (the actor needs only mean and std)
        obs_stats = obs_stats.replace(count=type(obs_stats.count)(hi=pick(st["count"]["hi"]), lo=pick(st["count"]["lo"])),
                                      std_eps=pick(st["std_eps"]))
    variant = pick(raw["variant"])
    policy = make_policy(nets, config.normalize_observations, config.obs_clip)

    def policy_fn(obs: Dict[str, jax.Array]) -> jax.Array:  # 'state' and 'history'; the robot has no privileged state
        return policy(params, obs_stats, variant, obs)[0]

    iteration = int(np.max(pick(raw["iteration"]))) if "iteration" in raw else None
    learning_rate = float(pick(raw["learning_rate"])) if "learning_rate" in raw else None
    info = dict(params=params, obs_stats=obs_stats, variant=variant, networks=nets, config=config, policy=policy,
                run_index=idx, step=meta.get("chunk"), meta=meta, path=root, iteration=iteration,
                learning_rate=learning_rate)
    return jax.jit(policy_fn), info
