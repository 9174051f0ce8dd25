"""Shared fixtures: one `tiny` dataset per test session (generated in ~25 s), the printed random
seed, the matmul precision of every test (set here once: float32 products at full precision, so
that comparisons against float64 references do not depend on the CPU's fast paths), and the
`shared_data` marker: tests on the real frames of ../shared/data skip with a message when it is
absent. `slow` marks the tests on the generated `tiny` dataset (here, automatically) and those
that take more than ~6 s (in their files); `make test-fast` runs the others."""

from __future__ import annotations

from pathlib import Path

import jax
import pytest

from dinloc_jax.jax_setup import enable_compilation_cache

enable_compilation_cache()
jax.config.update("jax_default_matmul_precision", "highest")
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SHARED_DATA = SHARED / "data"


def pytest_configure(config):
    config.addinivalue_line("markers", "shared_data: reads the real frames of ../shared/data")


def pytest_collection_modifyitems(config, items):
    """Tests on the generated `tiny` dataset are `slow` (making it and its map takes a minute or two);
    tests on ../shared/data skip when it is absent."""
    skip = pytest.mark.skip(reason=f"{SHARED_DATA} is absent: this test needs the shared real TUM RGB-D / "
                                   "7-Scenes frames (see ../shared/data/README.md)")
    for item in items:
        if "tiny_dataset" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
        if item.get_closest_marker("shared_data") and not SHARED_DATA.is_dir():
            item.add_marker(skip)


def _built_once(tmp_path_factory, name: str, build, copy: bool) -> Path:
    """`build(out)` run once per test run. Under pytest-xdist (`make test` runs two workers) the
    first worker that needs it builds it in the run's shared temp folder while the others wait on a
    lock; with `copy` each worker then uses its own copy (localize writes feature caches into a map
    folder, and some tests read what they wrote there)."""
    import fcntl
    import os
    import shutil

    if "PYTEST_XDIST_WORKER" not in os.environ:
        out = tmp_path_factory.mktemp(name) / name
        build(out)
        return out
    shared = tmp_path_factory.getbasetemp().parent / name
    # not `<name>.lock`: that is the run lock build_map and generate take on their output
    with open(shared.parent / f".{name}.fixture.flock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)                  # released when the file closes
        if not (shared.parent / f"{name}.done").exists():
            shutil.rmtree(shared, ignore_errors=True)
            build(shared)
            (shared.parent / f"{name}.done").touch()
    if not copy:
        return shared
    own = tmp_path_factory.mktemp(name) / name
    shutil.copytree(shared, own)
    return own


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """Read-only for the tests; its path is the same in every worker (maps record it)."""
    from render.generate import generate

    return _built_once(tmp_path_factory, "tiny", lambda out: generate("tiny", 0, out, progress=False), copy=False)


@pytest.fixture(scope="session")
def tiny_map(tiny_dataset, tmp_path_factory) -> Path:
    from dinloc_jax.localization.mapping import build_map

    return _built_once(tmp_path_factory, "tiny_map", lambda out: build_map(tiny_dataset, out, progress=False),
                       copy=True)


@pytest.fixture
def seed(request) -> int:
    """A fresh random seed per test, printed so that a failure can be replayed:
    DINLOC_TEST_SEED=<seed> pytest ... reruns with it."""
    import os
    import secrets

    value = int(os.environ.get("DINLOC_TEST_SEED", secrets.randbits(32)))
    print(f"[seed] {request.node.nodeid}: DINLOC_TEST_SEED={value}")
    return value
