"""Shared test set-up: CPU-safe XLA flags and JAX's persistent compilation cache."""

import os

# Batched MJX with constraints can deadlock in XLA's batched Cholesky on a 2-core CPU without this.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")

import jax  # noqa: E402

from omega.utils import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
jax.config.update("jax_default_matmul_precision", "highest")
