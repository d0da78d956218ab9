"""Frozen configuration dataclasses for the agent (networks, losses, PPO, training loop).

All configs are immutable and hashable, so they can be closed over by jitted functions and
used as static arguments. Paper values (learning_to_hop_paper.tex) are marked "paper";
everything else follows the rsl_rl / legged_gym PPO defaults unless stated.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Tuple


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Sizes, activations and initialisation of the four networks.

    Attributes:
      encoder_hidden: hidden sizes of the encoder φ's shared trunk over the flattened
        (H * obs_size) history.
      latent_dim: size of the β-VAE latent μ_t (and of its log-variance head).
      decoder_hidden: hidden sizes of the decoder (latent -> o_{t+1}).
      actor_hidden: hidden sizes of the policy MLP π(a | μ_t, v̂_t, o_t).
      critic_hidden: hidden sizes of the value MLP on the privileged state.
      activation: name of a jax.nn activation ('elu', 'tanh', 'relu', 'silu', ...).
      init_log_std: initial value of the actor's state-independent log standard deviation
        (in the units of the raw action; the env applies offset/scale/clipping).
      hidden_init_scale: orthogonal init gain of hidden layers.
      actor_out_init_scale: orthogonal init gain of the actor mean layer (small, so the
        initial policy mean is ~0 = the env's nominal pose).
      critic_out_init_scale: orthogonal init gain of the value layer.
      head_init_scale: orthogonal init gain of the encoder heads and decoder output.
      matmul_precision: precision of the networks' matmuls (flax ``Dense(precision=...)``):
        None = JAX's default for float32 (exact float32 on the CPU, TF32 tensor cores on
        Ampere/Hopper GPUs), or a ``jax.lax.Precision`` name / dot-algorithm preset such as
        'highest' (true float32), 'tensorfloat32', 'bfloat16' or 'BF16_BF16_F32'. Parameters and
        activations stay float32 either way; the physics is not affected.
    """

    encoder_hidden: Tuple[int, ...] = (256, 128)
    latent_dim: int = 16
    decoder_hidden: Tuple[int, ...] = (128, 256)
    actor_hidden: Tuple[int, ...] = (512, 256, 128)
    critic_hidden: Tuple[int, ...] = (512, 256, 128)
    activation: str = "elu"
    init_log_std: float = 0.0
    hidden_init_scale: float = 2.0**0.5
    actor_out_init_scale: float = 0.01
    critic_out_init_scale: float = 1.0
    head_init_scale: float = 1.0
    matmul_precision: str | None = None


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (rsl_rl defaults).

    Attributes:
      gamma: discount per policy step (50 Hz in the paper).
      gae_lambda: GAE λ.
      clip_eps: PPO ratio clip ε.
      value_clip_eps: clip range of the value prediction around the rollout value.
      value_coef: weight of the (clipped) value loss.
      entropy_coef: weight of the entropy bonus (subtracted from the loss).
      learning_rate: initial learning rate of the actor and critic (Adam).
      lr_schedule: 'fixed' or 'adaptive' (rsl_rl KL-adaptive: lr /= lr_factor if
        kl > 2 * desired_kl, lr *= lr_factor if kl < desired_kl / 2, clamped to
        [min_lr, max_lr]; applied before every minibatch step).
      desired_kl: target KL(old || new) per minibatch for the adaptive schedule.
      lr_factor: multiplicative step of the adaptive schedule (1.5 in rsl_rl).
      min_lr, max_lr: clamp of the adaptive learning rate.
      lr_warmup_steps: optimiser steps (the actor-critic Adam's own count) during which the
        adaptive schedule may lower the learning rate but not raise it; 0 = off (default).
        Why: the schedule sees KL = 0 at the first minibatch of every iteration and raises lr;
        with a fresh Adam (moments of one gradient: every weight moves by the full lr) the
        first iteration of a continuation of a trained, low-noise policy then runs away
        (docs/agents.md).
        experiments.ablation sets one iteration's steps (num_epochs * num_minibatches) for
        --init-from. A run resumed from a checkpoint restores Adam's count, so it is unaffected.
      max_grad_norm: global gradient-norm clip (optax.clip_by_global_norm), applied to the
        actor+critic gradient and, separately, to the encoder+decoder gradient.
      num_epochs: passes over each rollout batch.
      num_minibatches: minibatches per epoch (num_envs * num_steps must be divisible).
      normalize_advantages: normalise advantages to zero mean / unit std over the batch.
      adam_eps: Adam ε.
      symmetry_coef: weight of the fore-aft symmetry loss (chosen; 0 = off, the paper has none):
        the mean squared difference between the actor's mean on the mirrored inputs and the
        mirrored mean, Yu et al. 2018 ("Learning symmetric and low-energy locomotion") and
        Mittal et al. 2024 (symmetry loss for legged robots). Needs an env with a ``mirror``
        (omega.physics.mirror); see omega.agents.losses.symmetry_loss.
    """

    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip_eps: float = 0.2
    value_coef: float = 1.0
    entropy_coef: float = 0.01
    learning_rate: float = 1e-3
    lr_schedule: str = "adaptive"
    desired_kl: float = 0.01
    lr_factor: float = 1.5
    min_lr: float = 1e-5
    max_lr: float = 1e-2
    lr_warmup_steps: int = 0
    max_grad_norm: float = 1.0
    num_epochs: int = 5
    num_minibatches: int = 4
    normalize_advantages: bool = True
    adam_eps: float = 1e-8
    symmetry_coef: float = 0.0


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """β-VAE encoder/decoder and explicit-estimation losses.

    Every loss term is a per-sample mean over the valid samples of a minibatch (invalid =
    non-finite transitions); vector MSEs are additionally averaged over their components,
    the KL is the KL of one sample's diagonal Gaussian posterior to N(0, I) (summed over the
    latent dimensions) averaged over samples.

    Attributes:
      beta: weight of the KL term (paper: β = 0.005).
      velocity_coef: weight of the base-velocity MSE (m/s)^2.
      contact_coef: weight of the foot-contact binary cross-entropy.
      reconstruction_coef: weight of the MSE of the reconstructed (normalised) o_{t+1}.
      learning_rate: fixed Adam learning rate of the encoder and decoder.
      actor_grad_to_encoder: if False (default) the actor sees stop_gradient(μ_t, v̂_t) and
        the encoder is trained only by the estimator loss; if True the PPO surrogate's
        gradient also reaches the encoder (through the enabled heads only).
    """

    beta: float = 0.005
    velocity_coef: float = 1.0
    contact_coef: float = 1.0
    reconstruction_coef: float = 1.0
    learning_rate: float = 1e-3
    actor_grad_to_encoder: bool = False


RESET_MODES = ("per_step", "per_rollout")  # TrainConfig.reset_mode

# The env-state info entry that holds an env's difficulty level in [0, 1] where the env has one
# (HopperEnv: the domain randomization's scale); such an env restarts episodes at that level
# (``reset(key, level)``).
CURRICULUM_INFO_KEY = "curriculum_level"


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """A performance-gated curriculum on the env's difficulty level (``CURRICULUM_INFO_KEY``).

    Each run starts at level ``start``; after every iteration in which the run's training survival
    rate (timeouts among the episodes that ended) is at least ``survival``, its level rises by
    ``step``, up to 1. Episodes started since then are drawn at the new level. ``step`` = 0 turns
    it off (the env's own level, 1 for HopperEnv). The level is part of the env state, so a
    resumed run goes on at its level; the metric ``curriculum_level`` is the level of each
    iteration's rollout.
    """

    start: float = 1.0
    survival: float = 0.3
    step: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.step > 0.0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training loop.

    Attributes:
      num_envs: environments stepped in parallel (vmapped).
      num_steps: rollout length per iteration (policy steps per env).
      iterations_per_chunk: PPO iterations run as one lax.scan by train_chunk (the unit of
        checkpointing).
      num_chunks: chunks run by train() (total iterations = num_chunks * iterations_per_chunk).
      normalize_observations: keep running mean/std (brax running_statistics, Welford) of
        o_t and of the privileged state; the history uses o_t's statistics.
      obs_clip: clip of normalised observations (None = no clip).
      value_pass: where the rollout evaluates the critic (V(s_t) and V(s_{t+1})):
        "after_rollout" (chosen) once over all (num_steps, num_envs) observations after the
        env loop, "per_step" inside the loop at every step (the first form). Same numbers to
        float rounding; the first takes two MLP passes off the sequential loop, which on the
        GPU did not make the rollout faster (H200: 706 k vs 729 k steps/s, docs/benchmarks.md).
      reset_mode: how ended episodes restart inside the rollout. "per_step" (default): the
        env's ``step``, which computes a fresh reset for every env at every step and keeps it
        where the episode ended (4 % of a CPU training iteration's op time at 128
        envs, docs/benchmarks.md). "per_rollout": one vmapped ``reset`` per env at the start of each
        rollout, kept for the envs whose episode ends during it (``step_no_reset`` +
        ``auto_reset``; the env must have both): each new episode still starts from an
        independent draw of the same distribution, except that an env whose episode ends twice
        in one rollout (num_steps policy steps) restarts both times from the same draw.
      curriculum: the difficulty curriculum (:class:`CurriculumConfig`; off by default).
      network, ppo, estimator: sub-configs.
    """

    num_envs: int = 4096
    num_steps: int = 24
    iterations_per_chunk: int = 50
    num_chunks: int = 30
    normalize_observations: bool = True
    obs_clip: float | None = 10.0
    value_pass: str = "after_rollout"
    reset_mode: str = "per_step"
    curriculum: CurriculumConfig = CurriculumConfig()
    network: NetworkConfig = NetworkConfig()
    ppo: PPOConfig = PPOConfig()
    estimator: EstimatorConfig = EstimatorConfig()

    @property
    def batch_size(self) -> int:
        """Transitions per iteration (num_envs * num_steps)."""
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        """Transitions per minibatch."""
        return self.batch_size // self.ppo.num_minibatches

    def validate(self) -> None:
        """Raise ValueError for inconsistent settings."""
        ints = {
            **{n: getattr(self, n) for n in ("num_envs", "num_steps", "iterations_per_chunk", "num_chunks")},
            "ppo.num_epochs": self.ppo.num_epochs,
            "ppo.num_minibatches": self.ppo.num_minibatches,
            "network.latent_dim": self.network.latent_dim,
        }
        for name, v in ints.items():
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        for name in ("encoder_hidden", "decoder_hidden", "actor_hidden", "critic_hidden"):
            sizes = getattr(self.network, name)
            if not isinstance(sizes, tuple) or any(
                isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1 for v in sizes
            ):
                raise ValueError(f"network.{name} must be a tuple of integers >= 1, got {sizes!r}")
        if self.batch_size % self.ppo.num_minibatches:
            raise ValueError(
                f"num_envs * num_steps = {self.batch_size} is not divisible by "
                f"num_minibatches = {self.ppo.num_minibatches}"
            )
        if self.value_pass not in ("after_rollout", "per_step"):
            raise ValueError(f"value_pass must be 'after_rollout' or 'per_step', got {self.value_pass!r}")
        if self.reset_mode not in RESET_MODES:
            raise ValueError(f"reset_mode must be one of {RESET_MODES}, got {self.reset_mode!r}")
        c = self.curriculum
        for name in ("start", "survival", "step"):
            v = getattr(c, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0.0 <= v <= 1.0:
                raise ValueError(f"curriculum.{name} must be a number in [0, 1], got {v!r}")
        if self.ppo.lr_schedule not in ("fixed", "adaptive"):
            raise ValueError(f"lr_schedule must be 'fixed' or 'adaptive', got {self.ppo.lr_schedule!r}")
        if not self.ppo.symmetry_coef >= 0.0:
            raise ValueError(f"ppo.symmetry_coef must be >= 0, got {self.ppo.symmetry_coef!r}")
        w = self.ppo.lr_warmup_steps
        if isinstance(w, bool) or not isinstance(w, int) or w < 0:
            raise ValueError(f"ppo.lr_warmup_steps must be an int >= 0, got {w!r}")
