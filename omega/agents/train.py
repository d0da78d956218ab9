"""Whole-training-in-one-jit PPO with the β-VAE estimator (purejaxrl-style structure).

``make_trainer(config, env)`` returns pure functions

* ``init(key, variant) -> TrainState``
* ``train_chunk(state) -> (state, metrics)``: ``config.iterations_per_chunk`` iterations as
  one ``lax.scan``; each iteration = rollout scan (num_steps × vmapped num_envs) -> GAE ->
  num_epochs × num_minibatches updates of actor, critic, encoder and decoder -> running
  observation statistics update. Metrics have a leading (iterations_per_chunk,) axis.
* ``train(key, variant) -> (state, metrics)``: init + ``config.num_chunks`` chunks.

A :class:`Schedule` changes PPO coefficients and reward weights at given iterations inside the
same program (the stage is read from ``state.iteration``), so a staged run compiles once.

All are jittable and vmappable: ``jax.jit(jax.vmap(train_chunk))`` over a batch of states
(seeds × variants) runs an ablation sweep as one program. The variant is data in the state.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from omega.agents.config import CURRICULUM_INFO_KEY, TrainConfig
from omega.agents.gae import compute_gae
from omega.agents.losses import MirrorInputs, masked_mean, total_loss
from omega.agents.networks import Networks, init_params, make_networks
from omega.agents.normalization import ObsStats, init_obs_stats, update_obs_stats
from omega.agents.rollout import EpisodeTracker, make_rollout
from omega.agents.types import Batch
from omega.agents.variants import variant_array

Metrics = Dict[str, jax.Array]

POLICY_KEYS = ("actor", "critic")
ESTIMATOR_KEYS = ("encoder", "decoder")


@struct.dataclass
class TrainState:
    """Everything that evolves during training (a pytree; checkpointed as a whole).

    params: {'encoder', 'decoder', 'actor', 'critic'} flax variables.
    policy_opt_state / estimator_opt_state: optax states of the actor+critic and the
      encoder+decoder optimisers (clip_by_global_norm -> scale_by_adam; the learning rate is
      applied separately so it can adapt).
    obs_stats: running observation statistics.  env_state: batched (num_envs) env state.
    tracker: running episode return/length per env.  rng: raw uint32 PRNG key (2,).
    iteration: () int32 completed iterations.  learning_rate: () float32 actor/critic lr.
    variant: (2,) float32 [use_latent, use_estimate].
    """

    params: Dict[str, Any]
    policy_opt_state: Any
    estimator_opt_state: Any
    obs_stats: ObsStats
    env_state: Any
    tracker: EpisodeTracker
    rng: jax.Array
    iteration: jax.Array
    learning_rate: jax.Array
    variant: jax.Array


class Trainer(NamedTuple):
    """Pure functions built by make_trainer (see module docstring)."""

    init: Callable[[jax.Array, Any], TrainState]
    train_chunk: Callable[[TrainState], Tuple[TrainState, Metrics]]
    train: Callable[[jax.Array, Any], Tuple[TrainState, Metrics]]
    networks: Networks
    config: TrainConfig


# PPOConfig fields a Schedule may change: used only arithmetically inside the update.
SCHEDULED_PPO_FIELDS = (
    "entropy_coef",
    "desired_kl",
    "max_lr",
    "min_lr",
    "lr_factor",
    "clip_eps",
    "value_clip_eps",
    "value_coef",
)


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Settings that change during one training program, by iteration.

    Stage i runs from iteration ``starts[i]`` (``starts[0] == 0``, increasing) on.
    ``ppo``: ``(field, (value per stage, ...))`` for fields of SCHEDULED_PPO_FIELDS (replacing the
    TrainConfig's). ``reward``: ``(metric, (coefficient per stage, ...))``: the reward the update
    sees is the env's plus Σ coefficient × the env's per-step metric (HopperEnv: a reward term's
    weighted contribution ``<term>``, or ``unit/<term>`` for a term weighted 0), i.e. reward
    weights changed by stage. Episode returns in the logs stay the env's own reward.
    """

    starts: Tuple[int, ...]
    ppo: Tuple[Tuple[str, Tuple[float, ...]], ...] = ()
    reward: Tuple[Tuple[str, Tuple[float, ...]], ...] = ()

    def validate(self) -> "Schedule":
        n = len(self.starts)
        if n < 1 or self.starts[0] != 0 or any(b <= a for a, b in zip(self.starts, self.starts[1:])):
            raise ValueError(f"schedule starts must begin at 0 and increase, got {self.starts}")
        for name, values in self.ppo:
            if name not in SCHEDULED_PPO_FIELDS:
                raise ValueError(f"schedule: ppo.{name} cannot change inside a program; only {SCHEDULED_PPO_FIELDS}")
            if len(values) != n:
                raise ValueError(f"schedule: ppo.{name} has {len(values)} values for {n} stages")
        for name, values in self.reward:
            if len(values) != n:
                raise ValueError(f"schedule: reward metric {name} has {len(values)} coefficients for {n} stages")
        return self


def _raw_key(key: jax.Array) -> jax.Array:
    """Accept both typed keys and raw uint32 keys; store raw (orbax-friendly)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def _strong(x: Any) -> jax.Array:
    x = jnp.asarray(x)
    return jnp.asarray(x, dtype=x.dtype)


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(x.astype(jnp.float32) ** 2) for x in jax.tree_util.tree_leaves(tree)))


def _subtree(tree: Dict[str, Any], keys) -> Dict[str, Any]:
    return {k: tree[k] for k in keys}


def _all_finite(tree) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def adapt_learning_rate(
    lr: jax.Array, kl: jax.Array, desired_kl: float, factor: float, min_lr: float, max_lr: float, allow_increase=True
) -> jax.Array:
    """rsl_rl's KL-adaptive rule: lr /= factor if kl > 2·desired, lr *= factor if
    kl < desired/2 (only where ``allow_increase``, a bool or bool array), clamped to
    [min_lr, max_lr]."""
    lr = jnp.where(kl > 2.0 * desired_kl, lr / factor, lr)
    lr = jnp.where((kl < 0.5 * desired_kl) & allow_increase, lr * factor, lr)
    return jnp.clip(lr, min_lr, max_lr)


def make_trainer(config: TrainConfig, env: Any, batch_constraint=None, schedule: Optional[Schedule] = None) -> Trainer:
    """Build init / train_chunk / train for an env with the documented interface.

    ``batch_constraint(tree, axis)``, optional: a sharding constraint applied to the minibatches
    (axis 1 = samples), e.g. ``omega.agents.sharding.batch_constraint(mesh)``, so that each device
    computes the gradient of its share of a minibatch (see docs/multi_device.md).
    ``schedule``, optional: PPO coefficients and reward weights by iteration (:class:`Schedule`);
    the metric ``schedule_stage`` is the stage each iteration trained with. ``config.curriculum``
    (:class:`omega.agents.config.CurriculumConfig`) raises the env's difficulty level by the runs'
    survival; the metric ``curriculum_level`` is each iteration's.
    """
    config.validate()
    if schedule is not None:
        schedule.validate()
    constrain = batch_constraint or (lambda tree, axis: tree)
    ppo, est = config.ppo, config.estimator
    nets = make_networks(config.network, env.observation_size, env.privileged_size, env.history_len, env.action_size)
    rollout = make_rollout(env, nets, config)
    policy_tx = optax.chain(optax.clip_by_global_norm(ppo.max_grad_norm), optax.scale_by_adam(eps=ppo.adam_eps))
    estimator_tx = optax.chain(optax.clip_by_global_norm(ppo.max_grad_norm), optax.scale_by_adam(eps=ppo.adam_eps))
    N, T = config.num_envs, config.num_steps
    B, M = config.batch_size, ppo.num_minibatches
    grad_fn = jax.value_and_grad(total_loss, has_aux=True)
    mirror = getattr(env, "mirror", None)
    if ppo.symmetry_coef > 0 and mirror is None:
        raise ValueError(
            f"ppo.symmetry_coef = {ppo.symmetry_coef} needs an env with a `mirror` "
            f"(omega.physics.mirror); {type(env).__name__} has none"
        )
    use_sym = ppo.symmetry_coef > 0
    curriculum = config.curriculum
    if curriculum.enabled and CURRICULUM_INFO_KEY not in jax.eval_shape(env.reset, jax.random.PRNGKey(0)).info:
        raise ValueError(
            f"curriculum.step = {curriculum.step} needs an env that keeps a difficulty level in "
            f"info[{CURRICULUM_INFO_KEY!r}] and takes it in reset(key, level); {type(env).__name__} has none"
        )

    def init(key: jax.Array, variant) -> TrainState:
        key = _raw_key(key)
        k_params, k_env, k_rng = jax.random.split(key, 3)
        params = init_params(nets, k_params)
        if curriculum.enabled:
            level = jnp.full((N,), curriculum.start, jnp.float32)
            env_state = jax.vmap(env.reset)(jax.random.split(k_env, N), level)
        else:
            env_state = jax.vmap(env.reset)(jax.random.split(k_env, N))
        state = TrainState(
            params=params,
            policy_opt_state=policy_tx.init(_subtree(params, POLICY_KEYS)),
            estimator_opt_state=estimator_tx.init(_subtree(params, ESTIMATOR_KEYS)),
            obs_stats=init_obs_stats(env.observation_size, env.privileged_size),
            env_state=env_state,
            tracker=EpisodeTracker.zeros(N),
            rng=k_rng,
            iteration=jnp.zeros((), jnp.int32),
            learning_rate=jnp.asarray(ppo.learning_rate, jnp.float32),
            variant=variant_array(variant),
        )
        # No weak types and no Python scalars: a state restored from a checkpoint then has
        # exactly the same avals, so the jitted train_chunk is not recompiled after resume.
        return jax.tree_util.tree_map(_strong, state)

    def stage_settings(iteration_done: jax.Array):
        """(stage index, the PPOConfig of that stage, reward coefficients {env metric: coefficient})."""
        if schedule is None:
            return jnp.zeros((), jnp.int32), ppo, {}
        k = jnp.sum(iteration_done >= jnp.asarray(schedule.starts, jnp.int32)).astype(jnp.int32) - 1
        pick = lambda values: jnp.asarray(values, jnp.float32)[k]  # noqa: E731
        ppo_k = dataclasses.replace(ppo, **{name: pick(v) for name, v in schedule.ppo})
        return k, ppo_k, {name: pick(v) for name, v in schedule.reward}

    def sgd_step(carry, xs, ppo):
        params, p_opt, e_opt, lr, variant, norm = carry
        batch, key = xs
        sym = MirrorInputs(mirror, *norm) if use_sym else None
        (loss, aux), grads = grad_fn(params, nets, batch, variant, ppo, est, key, sym)
        if ppo.lr_schedule == "adaptive":
            warm = optax.tree_utils.tree_get(p_opt, "count") >= ppo.lr_warmup_steps
            lr = adapt_learning_rate(
                lr, aux["kl"], ppo.desired_kl, ppo.lr_factor, ppo.min_lr, ppo.max_lr, allow_increase=warm
            )
        p_grads, e_grads = _subtree(grads, POLICY_KEYS), _subtree(grads, ESTIMATOR_KEYS)
        p_upd, p_opt = policy_tx.update(p_grads, p_opt)
        e_upd, e_opt = estimator_tx.update(e_grads, e_opt)
        p_upd = jax.tree_util.tree_map(lambda u: -lr * u, p_upd)
        e_upd = jax.tree_util.tree_map(lambda u: -est.learning_rate * u, e_upd)
        params = {
            **optax.apply_updates(_subtree(params, POLICY_KEYS), p_upd),
            **optax.apply_updates(_subtree(params, ESTIMATOR_KEYS), e_upd),
        }
        aux = {**aux, "total": loss, "grad_norm": _global_norm(grads), "learning_rate": lr}
        return (params, p_opt, e_opt, lr, variant, norm), aux

    def iteration(state: TrainState, _) -> Tuple[TrainState, Metrics]:
        rng, k_roll, k_sgd = jax.random.split(state.rng, 3)
        env_state, tracker, traj, stats = rollout(
            state.params, state.obs_stats, state.variant, state.env_state, state.tracker, k_roll
        )
        stage, ppo_k, scales = stage_settings(state.iteration)
        if scales:  # reward weights of this stage: the env's metrics added with their coefficients
            extra = sum(c * stats["env/" + name] for name, c in scales.items())
            traj = traj.replace(reward=traj.reward + extra)
        valid = traj.valid
        adv, ret = compute_gae(
            traj.reward, traj.value, traj.next_value, traj.done, traj.truncation, ppo.gamma, ppo.gae_lambda, valid
        )
        if ppo.normalize_advantages:
            mu = masked_mean(adv, valid)
            var = masked_mean((adv - mu) ** 2, valid)
            adv = (adv - mu) / (jnp.sqrt(var) + 1e-8)
        flat = jax.tree_util.tree_map(
            lambda x: x.reshape((B,) + x.shape[2:]), Batch(transition=traj, advantage=adv, ret=ret)
        )

        def epoch(carry, key):
            k_perm, k_mb = jax.random.split(key)
            perm = jax.random.permutation(k_perm, B)
            mbs = jax.tree_util.tree_map(lambda x: jnp.take(x, perm, axis=0).reshape((M, B // M) + x.shape[1:]), flat)
            mbs = constrain(mbs, 1)
            return jax.lax.scan(lambda c, xs: sgd_step(c, xs, ppo_k), carry, (mbs, jax.random.split(k_mb, M)))

        # the statistics that normalised this rollout, for the symmetry loss only (it un-normalises with them)
        norm = (
            ()
            if not use_sym
            else (
                (state.obs_stats.mean["state"], state.obs_stats.std["state"])
                if config.normalize_observations
                else (jnp.zeros(env.observation_size), jnp.ones(env.observation_size))
            )
        )
        carry = (
            state.params,
            state.policy_opt_state,
            state.estimator_opt_state,
            state.learning_rate,
            state.variant,
            norm,
        )
        (params, p_opt, e_opt, lr, _, _), aux = jax.lax.scan(epoch, carry, jax.random.split(k_sgd, ppo.num_epochs))

        obs_stats = state.obs_stats
        if config.normalize_observations:
            obs_stats = update_obs_stats(
                obs_stats, traj.raw_state.reshape(B, -1), traj.raw_privileged_state.reshape(B, -1), valid.reshape(B)
            )

        losses = jax.tree_util.tree_map(jnp.mean, aux)
        finite = _all_finite(losses) & _all_finite(params)
        done = stats["done"]
        n_done = jnp.sum(done)
        undefined = jnp.where(n_done > 0, 1.0, jnp.nan)
        metrics: Metrics = {
            "iteration": state.iteration + 1,
            "env_steps": (state.iteration + 1) * (N * T),
            "mean_reward": masked_mean(stats["reward"], valid),
            "episodes_finished": n_done,
            "episode_return": jnp.sum(stats["episode_return"]) / jnp.maximum(n_done, 1) * undefined,
            "episode_length": jnp.sum(stats["episode_length"]) / jnp.maximum(n_done, 1) * undefined,
            "survival_rate": jnp.sum(stats["truncation"]) / jnp.maximum(n_done, 1) * undefined,
            "nonfinite_count": jnp.sum(1.0 - valid),
            "loss/total": losses["total"],
            "loss/policy": losses["policy"],
            "loss/value": losses["value"],
            "loss/entropy": losses["entropy"],
            "loss/velocity": losses["velocity"],
            "loss/contact": losses["contact"],
            "loss/reconstruction": losses["reconstruction"],
            "loss/kl_latent": losses["kl_latent"],
            "loss/estimator": losses["estimator"],
            "loss/symmetry": losses["symmetry"],
            "approx_kl": losses["kl"],
            "clip_fraction": losses["clip_fraction"],
            "grad_norm": losses["grad_norm"],
            "learning_rate": lr,
            "action_std": jnp.mean(jnp.exp(params["actor"]["params"]["log_std"])),
            "finite": finite,
            "schedule_stage": stage,
        }
        if curriculum.enabled:  # the next rollout's level: raised where this one survived enough
            level = env_state.info[CURRICULUM_INFO_KEY]
            metrics["curriculum_level"] = jnp.mean(level)
            up = (n_done > 0) & (metrics["survival_rate"] >= curriculum.survival)
            level = jnp.where(up, jnp.minimum(level + curriculum.step, 1.0), level)
            env_state = env_state.replace(info={**env_state.info, CURRICULUM_INFO_KEY: level})
        for k, v in stats.items():
            if k.startswith("env/"):
                metrics[k] = masked_mean(v, valid)
        new_state = state.replace(
            params=params,
            policy_opt_state=p_opt,
            estimator_opt_state=e_opt,
            obs_stats=obs_stats,
            env_state=env_state,
            tracker=tracker,
            rng=rng,
            iteration=state.iteration + 1,
            learning_rate=lr,
        )
        return new_state, metrics

    def train_chunk(state: TrainState) -> Tuple[TrainState, Metrics]:
        return jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)

    def train(key: jax.Array, variant) -> Tuple[TrainState, Metrics]:
        state = init(key, variant)
        state, metrics = jax.lax.scan(lambda s, _: train_chunk(s), state, None, length=config.num_chunks)
        metrics = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), metrics)
        return state, metrics

    return Trainer(init=init, train_chunk=train_chunk, train=train, networks=nets, config=config)


def make_train(config: TrainConfig, env: Any) -> Callable[[jax.Array, Any], Tuple[TrainState, Metrics]]:
    """``train(key, variant) -> (final TrainState, metrics)``; see make_trainer for the
    chunked form (init / train_chunk) used with checkpointing."""
    return make_trainer(config, env).train
