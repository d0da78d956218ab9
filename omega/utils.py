"""Small process-level helpers shared by experiments and tests."""

from __future__ import annotations

import os
from pathlib import Path

CPU_XLA_FLAGS = "--xla_cpu_enable_concurrency_optimized_scheduler=false --xla_cpu_multi_thread_eigen=false"

# Where JAX's persistent compilation cache lives unless OMEGA_JAX_CACHE says otherwise.
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "omega" / "jax"


def cpu_safe_xla_flags() -> None:
    """Set the XLA flags that avoid two CPU deadlocks seen on small (2-core) machines: MJX's
    batched Cholesky under the concurrency-optimized scheduler, and the multi-threaded Eigen pool
    wedging on vmapped programs (a vmapped sweep hung at 0% CPU in ``block_until_ready``).

    Must run before JAX initialises its backend (import-time of the experiment modules).
    """
    for flag in CPU_XLA_FLAGS.split():
        flags = os.environ.get("XLA_FLAGS", "")
        if flag.split("=")[0] not in flags:
            os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (a recompile of an MJX step drops from ~8 s to
    ~0.4 s). Returns the cache directory."""
    import jax

    cache = Path(path or os.environ.get("OMEGA_JAX_CACHE", DEFAULT_CACHE_DIR))
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache
