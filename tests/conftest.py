"""Shared test set-up: CPU-safe XLA flags and JAX's persistent compilation cache."""

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache  # noqa: E402

# Batched MJX can deadlock on a 2-core CPU without these flags (see omega.utils).
cpu_safe_xla_flags()

import jax  # noqa: E402

enable_compilation_cache()
jax.config.update("jax_default_matmul_precision", "highest")
