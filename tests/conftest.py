"""Shared fixtures: one `tiny` dataset per test session (generated in ~25 s)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dinloc_jax.jax_setup import enable_compilation_cache

enable_compilation_cache()
SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    from render.generate import generate

    out = tmp_path_factory.mktemp("data") / "tiny"
    generate("tiny", 0, out, progress=False)
    return out
