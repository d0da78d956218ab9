"""Shared test set-up: CPU-safe XLA flags, fast compiles and JAX's persistent compilation cache."""

import os

from omega.utils import FAST_COMPILE_XLA_FLAGS, add_xla_flags, cpu_safe_xla_flags, enable_compilation_cache

# Batched MJX can deadlock on a 2-core CPU without these flags (see omega.utils).
cpu_safe_xla_flags()
# The tests' programs are tiny: compile them fast (omega.utils.FAST_COMPILE_XLA_FLAGS says what it buys).
# OMEGA_TEST_FULL_OPT=1 runs the suite with XLA's default optimisation instead.
if os.environ.get("OMEGA_TEST_FULL_OPT") != "1":
    add_xla_flags(FAST_COMPILE_XLA_FLAGS)

import jax  # noqa: E402

enable_compilation_cache()
jax.config.update("jax_default_matmul_precision", "highest")
