"""Process settings shared by the CLI, tests and benchmarks: the CPU kernels pinned to one
instruction set (`pin_cpu_kernels`, run when `dinloc_jax` is imported) and JAX's persistent
compilation cache."""

from __future__ import annotations

import os
import platform
from pathlib import Path

PINNED_ISA = "AVX2"      # the common instruction set of the x86-64 machines this runs on (AMD and Intel)


def pin_cpu_kernels() -> bool:
    """Pins XLA's code generation, PyTorch's ATen and oneDNN kernels and OpenBLAS to AVX2 kernels,
    so that a machine with AVX-512 runs the same float arithmetic (vector widths, summation orders)
    as one without; the results of a run then do not depend on which x86-64 CPU it ran on. Only
    what is not set already: an explicit XLA_FLAGS `--xla_cpu_max_isa`, ATEN_CPU_CAPABILITY,
    ONEDNN_MAX_CPU_ISA or OPENBLAS_CORETYPE wins, and DINLOC_NATIVE_CPU=1 turns pinning off (faster
    on AVX-512 machines, results exact only on the same kind of CPU). Takes effect for libraries
    not yet loaded in this process (`import dinloc_jax` before numpy, torch and jax: the CLI does).
    Returns whether it pinned (x86-64 only)."""
    if os.environ.get("DINLOC_NATIVE_CPU") == "1" or platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_max_isa" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_max_isa={PINNED_ISA}".strip()
    os.environ.setdefault("ATEN_CPU_CAPABILITY", PINNED_ISA.lower())
    os.environ.setdefault("ONEDNN_MAX_CPU_ISA", PINNED_ISA)
    os.environ.setdefault("OPENBLAS_CORETYPE", "Haswell")      # OpenBLAS's AVX2 kernels
    return True


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turns on JAX's persistent compilation cache (default ~/.cache/dinloc_jax/jax, or
    $DINLOC_JAX_CACHE), so repeated runs skip XLA compilation of the kernels."""
    import jax

    cache = Path(path or os.environ.get("DINLOC_JAX_CACHE", Path.home() / ".cache" / "dinloc_jax" / "jax"))
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return cache
