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


@pytest.fixture(scope="session")
def tiny_map(tiny_dataset, tmp_path_factory) -> Path:
    from dinloc_jax.localization.mapping import build_map

    out = tmp_path_factory.mktemp("map") / "tiny_map"
    build_map(tiny_dataset, out, progress=False)
    return out


@pytest.fixture
def seed(request) -> int:
    """A fresh random seed per test, printed so that a failure can be replayed:
    DINLOC_TEST_SEED=<seed> pytest ... reruns with it."""
    import os
    import secrets

    value = int(os.environ.get("DINLOC_TEST_SEED", secrets.randbits(32)))
    print(f"[seed] {request.node.nodeid}: DINLOC_TEST_SEED={value}")
    return value
