"""JAX process settings shared by the CLI, tests and benchmarks."""

from __future__ import annotations

import os
from pathlib import Path


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turns on JAX's persistent compilation cache (default ~/.cache/dinloc_jax/jax, or
    $DINLOC_JAX_CACHE), so repeated runs skip XLA compilation of the kernels."""
    import jax

    cache = Path(path or os.environ.get("DINLOC_JAX_CACHE", Path.home() / ".cache" / "dinloc_jax" / "jax"))
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return cache
