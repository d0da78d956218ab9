"""Training on several devices (one host, or many through ``jax.distributed``) with GSPMD.

The single-device program of :func:`omega.agents.train.make_trainer` is run unchanged under
``jax.jit`` with *sharded inputs*: the environment batch (``TrainState.env_state`` and
``TrainState.tracker``, leading axis ``num_envs``) is split across the mesh axis ``"envs"``,
everything else (parameters, optimiser states, observation statistics, PRNG key, learning
rate) is replicated. XLA's SPMD partitioner then

* steps each device's slice of the environments (the MJX physics, which dominates the cost)
  and evaluates the policy on it without any communication,
* turns every reduction over the batch (advantage normalisation, the masked means of the
  losses, hence the gradients, and the observation statistics) into an all-reduce, i.e. the
  gradients are averaged across devices and every device applies the same Adam update to its
  replica of the parameters,
* moves transitions between devices where the program needs them elsewhere (the minibatch
  permutation over the whole batch).

Because the partitioned program *is* the single-device program, a sharded run gives the
single-device result for the same seeds up to float rounding (reduction order of the
all-reduces and of the partitioned matmuls); ``jax_threefry_partitionable`` (the default since
JAX 0.5) makes the random numbers independent of the sharding.

A sweep of independent runs (seeds × variants, stacked along a leading run axis as by
``experiments.common.init_sweep``) can also be split over a mesh axis ``"runs"``: with
``stacked=True`` the chunk is ``vmap(train_chunk)`` and its run axis is sharded over ``"runs"``
(no communication between runs) while each run's environments are sharded over ``"envs"``.

API::

    mesh = make_mesh()                                  # all devices on "envs"
    init = make_sharded_init(trainer, mesh)             # init(key, variant) -> sharded state
    chunk = make_sharded_train_chunk(trainer, mesh)     # chunk(state) -> (state, metrics)
    state = init(jax.random.PRNGKey(0), "proposed")     # or shard_state(state, mesh)
    state, metrics = chunk(state)

Multi-host: call ``jax.distributed.initialize()`` in every process before building the mesh;
``make_mesh()`` then spans all processes' devices and the same code runs in every process
(see docs/multi_device.md). Metrics are returned replicated, so every process can read them.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence, Tuple

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

RUNS = "runs"
ENVS = "envs"

# TrainState fields whose leaves carry the environment batch as their (first non-run) axis.
ENV_FIELDS = ("env_state", "tracker")


def make_mesh(runs: int = 1, envs: Optional[int] = None,
              devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """A 2-D ``(runs, envs)`` device mesh over ``devices`` (default: all devices of all
    processes, ``jax.devices()``). ``envs`` defaults to ``len(devices) // runs``."""
    devices = list(jax.devices() if devices is None else devices)
    if envs is None:
        if len(devices) % runs:
            raise ValueError(f"{len(devices)} devices are not divisible into runs={runs}")
        envs = len(devices) // runs
    if runs * envs > len(devices):
        raise ValueError(f"mesh runs x envs = {runs} x {envs} needs more than {len(devices)} devices")
    if runs * envs < len(devices):
        devices = devices[: runs * envs]
    try:  # topology-aware device order (NVLink / ICI neighbours on the envs axis)
        from jax.experimental import mesh_utils

        arr = mesh_utils.create_device_mesh((runs, envs), devices=devices,
                                            allow_split_physical_axes=True)
    except Exception:  # noqa: BLE001 - e.g. CPU or a subset of devices: plain order
        arr = np.asarray(devices, dtype=object).reshape(runs, envs)
    # Auto (GSPMD) axes: shardings are given at the jit boundary and propagated by XLA.
    return Mesh(arr, (RUNS, ENVS), axis_types=(AxisType.Auto, AxisType.Auto))


def _check_divisible(n: int, mesh: Mesh, axis: str, what: str) -> None:
    size = mesh.shape[axis]
    if n % size:
        raise ValueError(f"{what} = {n} is not divisible by the mesh axis {axis!r} of size {size}")


def state_sharding(state: Any, mesh: Mesh, stacked: bool = False) -> Any:
    """The NamedSharding of every leaf of a TrainState (or of its ``jax.eval_shape``).

    Env-batched leaves (``env_state``, ``tracker``) are sharded on their env axis over
    ``"envs"``; all others are replicated over ``"envs"``. With ``stacked=True`` every leaf has
    a leading run axis, sharded over ``"runs"``; otherwise the state is replicated over
    ``"runs"`` (use ``runs=1`` meshes for single runs).
    """
    lead = (RUNS,) if stacked else ()

    def env_spec(x):
        return NamedSharding(mesh, P(*lead, ENVS))

    def rep_spec(x):
        return NamedSharding(mesh, P(*lead))

    shardings = jax.tree.map(rep_spec, state)
    updates = {f: jax.tree.map(env_spec, getattr(state, f)) for f in ENV_FIELDS}
    return shardings.replace(**updates)


def _num_envs(state: Any, stacked: bool) -> int:
    leaf = jax.tree.leaves(state.tracker)[0]
    return leaf.shape[1] if stacked else leaf.shape[0]


def shard_state(state: Any, mesh: Mesh, stacked: bool = False) -> Any:
    """Place a (host or single-device) TrainState onto ``mesh`` (see :func:`state_sharding`).

    In a multi-process run every process must pass the same ``state`` (e.g. restored from the
    same checkpoint or built from the same key); prefer :func:`make_sharded_init` there.
    """
    _check_divisible(_num_envs(state, stacked), mesh, ENVS, "num_envs")
    if stacked:
        _check_divisible(jax.tree.leaves(state.rng)[0].shape[0], mesh, RUNS, "runs in the sweep")
    return jax.device_put(state, state_sharding(state, mesh, stacked))


def _abstract_state(trainer) -> Any:
    from omega.agents.variants import VARIANTS

    variant = next(iter(VARIANTS.values()))
    return jax.eval_shape(trainer.init, jax.random.PRNGKey(0), variant)


def _stack_abstract(tree: Any, n: int) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((n,) + x.shape, x.dtype), tree)


def make_sharded_init(trainer, mesh: Mesh, stacked: bool = False,
                      compiler_options: Optional[dict] = None) -> Callable:
    """``init(key, variant) -> TrainState`` computed directly into the sharded layout (each
    device resets only its own environments; works in multi-process runs). With
    ``stacked=True`` it takes stacked keys (R, 2) and variants (R, 2) and returns a stacked
    state; note this is ``vmap(init)``, whose batched orthogonal initialiser (a batched QR)
    can deadlock XLA's CPU thread pool on small machines: on CPU stack per-run ``init``
    results and use :func:`shard_state` instead."""
    _check_divisible(trainer.config.num_envs, mesh, ENVS, "num_envs")
    abstract = _abstract_state(trainer)
    fn = trainer.init
    if stacked:
        fn = jax.vmap(trainer.init)
        abstract = _stack_abstract(abstract, mesh.shape[RUNS])
    out = state_sharding(abstract, mesh, stacked)
    jitted = jax.jit(fn, out_shardings=out, compiler_options=compiler_options)

    def init(key, variant):
        from omega.agents.variants import variant_array

        if stacked:
            variant = np.asarray(variant, np.float32)
        else:
            variant = variant_array(variant)
        return jitted(key, variant)

    return init


def make_sharded_train_chunk(trainer, mesh: Mesh, stacked: bool = False,
                             num_runs: Optional[int] = None, donate: bool = False,
                             compiler_options: Optional[dict] = None
                             ) -> Callable[[Any], Tuple[Any, Any]]:
    """``chunk(state) -> (state, metrics)``: ``trainer.train_chunk`` (``vmap`` of it with
    ``stacked=True``) jitted for a state laid out by :func:`state_sharding` on ``mesh``.

    The returned state keeps that layout; metrics are replicated (readable in every process).
    ``num_runs`` (stacked only) is the length of the run axis, default ``mesh.shape['runs']``.
    ``donate=True`` donates the input state's buffers (halves peak memory; the input state is
    invalid afterwards).
    """
    cfg = trainer.config
    _check_divisible(cfg.num_envs, mesh, ENVS, "num_envs")
    abstract = _abstract_state(trainer)
    fn = trainer.train_chunk
    if stacked:
        num_runs = mesh.shape[RUNS] if num_runs is None else num_runs
        _check_divisible(num_runs, mesh, RUNS, "num_runs")
        fn = jax.vmap(trainer.train_chunk)
        abstract = _stack_abstract(abstract, num_runs)
    sh = state_sharding(abstract, mesh, stacked)
    replicated = NamedSharding(mesh, P())
    return jax.jit(fn, in_shardings=(sh,), out_shardings=(sh, replicated),
                   donate_argnums=(0,) if donate else (), compiler_options=compiler_options)


def gather_state(state: Any) -> Any:
    """Host (numpy) copy of a sharded state, e.g. for comparison or a single-device restart.
    Multi-process: needs a fully addressable state; use orbax to checkpoint sharded states."""
    return jax.device_get(state)
