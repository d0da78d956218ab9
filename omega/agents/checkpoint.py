"""Orbax checkpoints of the (possibly batched) TrainState.

Layout: ``<dir>/<step>/{state,meta}`` managed by ``orbax.checkpoint.CheckpointManager``;
``step`` is the number of completed chunks. Saves are synchronous and atomic: orbax writes
into ``<step>.orbax-checkpoint-tmp-*`` and renames it when complete, and the manager never
treats such a temporary directory as a checkpoint, so an interrupted save leaves the last
good checkpoint as the latest one (tests/test_agents_checkpoint.py checks this).
"""

from __future__ import annotations

import os
from typing import Any, Dict, Optional, Tuple

import jax
import numpy as np
import orbax.checkpoint as ocp

CHECKPOINT_SUBDIR = "checkpoints"


def _pack(tree: Any) -> Any:
    """Orbax refuses zero-size arrays (MJX data has some, e.g. ``act`` for a model without
    activations): store a one-element placeholder of the same dtype instead."""
    return jax.tree.map(lambda x: np.zeros((1,), np.asarray(x).dtype) if np.size(x) == 0 else x, tree)


def _unpack(restored: Any, target: Any) -> Any:
    """Put the target's zero-size arrays back in place of the placeholders."""
    if target is None:
        return restored
    return jax.tree.map(lambda r, t: t if np.size(t) == 0 else r, restored, target)


def make_manager(directory: str, max_to_keep: Optional[int] = 3,
                 writable: bool = True) -> ocp.CheckpointManager:
    """A synchronous CheckpointManager on ``directory`` with items 'state' and 'meta'.

    ``writable=False`` (for reading) neither creates the directory, nor deletes leftover
    temporary directories, nor prunes old checkpoints.
    """
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep if writable else None, enable_async_checkpointing=False,
        create=writable, cleanup_tmp_directories=writable)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                                 item_names=("state", "meta"))


def save_checkpoint(manager: ocp.CheckpointManager, step: int, state: Any,
                    meta: Dict[str, Any]) -> None:
    """Save ``state`` (any pytree of arrays) and JSON ``meta`` as ``step``; blocks until done."""
    manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_pack(state)),
                                               meta=ocp.args.JsonSave(meta)))
    manager.wait_until_finished()


def _restore(manager: ocp.CheckpointManager, step: int, target: Any) -> Tuple[Any, Dict]:
    where = os.path.join(str(manager.directory), str(step))
    try:
        state_arg = ocp.args.StandardRestore(_pack(target)) if target is not None else ocp.args.StandardRestore()
        out = manager.restore(step, args=ocp.args.Composite(state=state_arg,
                                                            meta=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many types for damaged files
        raise ValueError(
            f"checkpoint {where} is corrupt or does not match the expected TrainState "
            f"structure ({type(e).__name__}: {e}). Delete it to fall back to an older one.") from e
    return _unpack(out["state"], target), dict(out["meta"] or {})


def latest_step(directory: str) -> Optional[int]:
    """Latest complete checkpoint step in ``directory`` or None (also if it doesn't exist)."""
    if not os.path.isdir(directory):
        return None
    return make_manager(directory, writable=False).latest_step()


def restore_latest(manager: ocp.CheckpointManager, target: Any) -> Optional[Tuple[int, Any, Dict]]:
    """(step, state, meta) of the latest checkpoint, or None if there is none.

    Raises ValueError if the latest checkpoint cannot be read into ``target``.
    """
    step = manager.latest_step()
    if step is None:
        return None
    state, meta = _restore(manager, step, target)
    return step, state, meta


def load_checkpoint(path: str, target: Any = None, step: Optional[int] = None) -> Tuple[Any, Dict]:
    """Load a checkpoint written by ``run_training``.

    Args:
      path: a run directory (containing ``checkpoints/``), a checkpoint directory (containing
        step subdirectories) or one step directory.
      target: a TrainState (e.g. from ``init``) giving structure, shapes and dtypes; without
        it the raw saved pytree (nested dicts of arrays) is returned.
      step: which step to load (default: the latest).

    Returns:
      (state, meta) with meta e.g. {'chunk': ..., 'iteration': ...}.

    Raises:
      FileNotFoundError: path missing or holding no complete checkpoint.
      ValueError: the checkpoint exists but is corrupt or doesn't match ``target``.
    """
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint: {path} does not exist")
    if os.path.isdir(os.path.join(path, CHECKPOINT_SUBDIR)):
        path = os.path.join(path, CHECKPOINT_SUBDIR)
    base = os.path.basename(path.rstrip("/"))
    if step is None and base.isdigit() and not make_manager(path, writable=False).all_steps():
        step, path = int(base), os.path.dirname(path)  # a step directory itself
    manager = make_manager(path, writable=False)
    steps = manager.all_steps()
    if step is None:
        if not steps:
            raise FileNotFoundError(f"no complete checkpoint in {path}")
        step = max(steps)
    elif step not in steps:
        raise FileNotFoundError(f"no checkpoint for step {step} in {path} (have {sorted(steps)})")
    return _restore(manager, step, target)
