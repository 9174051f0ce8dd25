"""A third-party plug-in for the tests: a normalised cross-correlation scorer and two variants
that use it, registered through the entry point group `dinloc_jax.scorers` (see
tests/plugin/pyproject.toml; the tests install it by writing its dist-info)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dinloc_jax import Scorer, Variant, register_scorer, register_variant


@jax.jit
def ncc_errors(query, query_keep, synths, synth_valid):
    """1 - normalised cross-correlation (C,) of grey synths (C, h, w) against the query (h, w) over
    the pixels kept and rendered; +inf for a view with fewer than 16 such pixels."""
    w = (query_keep[None] & synth_valid).astype(jnp.float32)
    n = w.sum((1, 2))
    safe = jnp.maximum(n, 1.0)
    mq = (w * query[None]).sum((1, 2)) / safe
    ms = (w * synths).sum((1, 2)) / safe
    dq, ds = (query[None] - mq[:, None, None]) * w, (synths - ms[:, None, None]) * w
    ncc = (dq * ds).sum((1, 2)) / jnp.sqrt((dq ** 2).sum((1, 2)) * (ds ** 2).sum((1, 2)) + 1e-12)
    return jnp.where(n >= 16, 1.0 - ncc, jnp.inf)


NCC = Scorer("ncc", ncc_errors, resolution=0.0)
VARIANT = Variant("inloc-ncc-direct", masks_in_matching=False, masks_in_verification=False, scorer="ncc")


def make_ncc(checkpoint=None) -> Scorer:
    """A scorer factory (the form the learned scorers use: `checkpoint` ignored here)."""
    return NCC


def register() -> None:
    """Entry point: the scorer `ncc` and the variants `inloc-ncc`, `d-inloc-ncc`."""
    register_scorer("ncc", NCC, replace=True)
    register_variant(Variant("inloc-ncc", masks_in_matching=False, masks_in_verification=False, scorer="ncc"),
                     replace=True)
    register_variant(Variant("d-inloc-ncc", masks_in_matching=True, masks_in_verification=True,
                             masks_in_retrieval=True, scorer="ncc"), replace=True)
