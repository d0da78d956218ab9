"""Agents: β-VAE estimator, asymmetric actor-critic and PPO as pure JAX functions.

See docs/agents.md. Main entry points:

* ``make_trainer(config, env) -> Trainer(init, train_chunk, train, networks, config)``
* ``make_train(config, env) -> train(key, variant)``
* ``run_training(train_chunk_fn, init_state, num_chunks, out_dir)`` (host-side driver)
* ``load_checkpoint(path, target=None)``
* ``VARIANTS`` (ablation masks), configs in ``omega.agents.config``.
"""

from omega.agents.checkpoint import load_checkpoint
from omega.agents.config import CurriculumConfig, EstimatorConfig, NetworkConfig, PPOConfig, TrainConfig
from omega.agents.gae import compute_gae
from omega.agents.runner import TrainingDiverged, run_training
from omega.agents.train import Trainer, TrainState, make_train, make_trainer
from omega.agents.variants import VARIANTS, variant_array

__all__ = [
    "CurriculumConfig",
    "EstimatorConfig",
    "NetworkConfig",
    "PPOConfig",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "TrainingDiverged",
    "VARIANTS",
    "compute_gae",
    "load_checkpoint",
    "make_train",
    "make_trainer",
    "run_training",
    "variant_array",
]
