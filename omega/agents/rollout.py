"""Rollout of the current policy over vmapped environments as one lax.scan."""

from __future__ import annotations

from typing import Any, Callable, Dict

import jax
import jax.numpy as jnp
from flax import struct

from omega.agents import distributions
from omega.agents.config import CURRICULUM_INFO_KEY, TrainConfig
from omega.agents.networks import Networks, policy_forward
from omega.agents.normalization import ObsStats, normalize_leaf, normalize_obs
from omega.agents.types import Transition


@struct.dataclass
class EpisodeTracker:
    """Running return and length of the episode in progress in each env, shape (N,)."""

    ret: jax.Array
    length: jax.Array

    @classmethod
    def zeros(cls, num_envs: int) -> "EpisodeTracker":
        return cls(ret=jnp.zeros((num_envs,)), length=jnp.zeros((num_envs,), jnp.int32))


def _finite(x: jax.Array) -> jax.Array:
    """True per env where all entries beyond the leading (env) axis are finite."""
    return jnp.all(jnp.isfinite(x).reshape(x.shape[0], -1), axis=-1)


def _sanitize(x: jax.Array) -> jax.Array:
    return jnp.where(jnp.isfinite(x), x, 0.0)


def make_rollout(env: Any, nets: Networks, config: TrainConfig) -> Callable:
    """Build ``rollout(params, obs_stats, variant, env_state, tracker, key)``.

    Returns ``(env_state, tracker, transitions, step_stats)`` where every leaf of
    ``transitions`` (Transition) and ``step_stats`` (dict) has leading dims
    (num_steps, num_envs). step_stats holds per-step episode bookkeeping ('done',
    'truncation', 'episode_return', 'episode_length' at done steps, 'valid') and the env's
    metrics under 'env/<name>'.

    With ``config.reset_mode == "per_rollout"`` the episodes that end during the rollout restart
    from ``vmap(env.reset)`` of ``jax.random.split(k_reset, num_envs)``, computed once before the
    loop, where ``k_reset, key = jax.random.split(key)`` (the env needs ``step_no_reset`` and
    ``auto_reset``), at each env's ``info[CURRICULUM_INFO_KEY]`` level where the env keeps one;
    with "per_step", ``env.step`` resets by itself.
    """
    per_rollout = config.reset_mode == "per_rollout"
    if per_rollout and not (hasattr(env, "step_no_reset") and hasattr(env, "auto_reset")):
        raise ValueError(
            f"reset_mode='per_rollout' needs an env with step_no_reset and auto_reset; "
            f"{type(env).__name__} has not both (use reset_mode='per_step')"
        )
    norm_on = config.normalize_observations
    clip = config.obs_clip
    per_step_values = config.value_pass == "per_step"

    def rollout(params, obs_stats: ObsStats, variant, env_state, tracker: EpisodeTracker, key):
        if per_rollout:  # one reset per env for the whole rollout (TrainConfig.reset_mode)
            k_reset, key = jax.random.split(key)
            keys = jax.random.split(k_reset, env_state.done.shape[0])
            if CURRICULUM_INFO_KEY in env_state.info:
                fresh = jax.vmap(env.reset)(keys, env_state.info[CURRICULUM_INFO_KEY])
            else:
                fresh = jax.vmap(env.reset)(keys)
            step_no_reset, auto_reset = jax.vmap(env.step_no_reset), jax.vmap(env.auto_reset)
            env_step = lambda s, a: auto_reset(step_no_reset(s, a), fresh)  # noqa: E731
        else:  # env.step resets by itself, at every step
            env_step = jax.vmap(env.step)

        def one_step(carry, step_key):
            env_state, tracker = carry
            obs = env_state.obs
            ok_now = _finite(obs["history"]) & _finite(obs["privileged_state"]) & _finite(obs["estimator_target"])
            raw = {k: _sanitize(obs[k]) for k in ("state", "history", "privileged_state")}
            n = normalize_obs(obs_stats, raw, clip, norm_on)
            mean, log_std, enc = policy_forward(nets, params, n["history"], n["state"], variant)
            action = distributions.sample(step_key, mean, log_std)
            logp = distributions.log_prob(action, mean, log_std)
            nxt = env_step(env_state, action)
            done = nxt.done
            final = nxt.info["final_obs"]
            # Observation reached by this transition, before any auto-reset.
            nxt_state = jnp.where(done[:, None] > 0, final["state"], nxt.obs["state"])
            nxt_priv = jnp.where(done[:, None] > 0, final["privileged_state"], nxt.obs["privileged_state"])
            ok_next = jnp.isfinite(nxt.reward) & _finite(nxt_state) & _finite(nxt_priv)
            valid = (ok_now & ok_next & (nxt.info["nonfinite"] <= 0)).astype(jnp.float32)
            reward = _sanitize(nxt.reward)
            nxt_state_n = normalize_leaf(obs_stats, "state", _sanitize(nxt_state), clip, norm_on)
            nxt_priv_n = normalize_leaf(obs_stats, "privileged_state", _sanitize(nxt_priv), clip, norm_on)
            # The Transition's fields; V(s_t), V(s_{t+1}) here or after the loop (value_pass).
            tr = dict(
                history=n["history"],
                state=n["state"],
                privileged_state=n["privileged_state"],
                next_state=nxt_state_n,
                estimator_target=_sanitize(obs["estimator_target"]),
                action=action,
                log_prob=logp,
                mean=mean,
                log_std=log_std,
                reward=reward,
                done=done,
                truncation=nxt.info["truncation"],
                valid=valid,
                raw_state=raw["state"],
                raw_privileged_state=raw["privileged_state"],
                latent_mean=enc.latent_mean,
                velocity_estimate=enc.velocity,
            )
            if per_step_values:
                tr.update(
                    value=nets.critic.apply(params["critic"], n["privileged_state"]),
                    next_value=nets.critic.apply(params["critic"], nxt_priv_n),
                )
            else:
                tr.update(next_privileged_state=nxt_priv_n)

            ep_ret = tracker.ret + reward
            ep_len = tracker.length + 1
            stats: Dict[str, jax.Array] = {
                "done": done,
                "truncation": nxt.info["truncation"] * done,
                "episode_return": ep_ret * done,
                "episode_length": ep_len * done,
                "valid": valid,
                "reward": reward,
            }
            for k, v in nxt.metrics.items():
                stats["env/" + k] = _sanitize(v)
            tracker = EpisodeTracker(ret=ep_ret * (1.0 - done), length=(ep_len * (1.0 - done)).astype(jnp.int32))
            return (nxt, tracker), (tr, stats)

        keys = jax.random.split(key, config.num_steps)
        (env_state, tracker), (fields, stats) = jax.lax.scan(one_step, (env_state, tracker), keys)
        if not per_step_values:  # one critic pass over all (T, N) rows of s_t and of s_{t+1}
            both = nets.critic.apply(
                params["critic"], jnp.stack([fields["privileged_state"], fields.pop("next_privileged_state")])
            )
            fields.update(value=both[0], next_value=both[1])
        return env_state, tracker, Transition(**fields), stats

    return rollout
