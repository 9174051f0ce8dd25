"""Candidate scoring: the stage that ranks the rendered candidate views of a query.

`make_scorer(name)` returns a pure function (query (h, w), query_keep (h, w) bool,
synths (C, h, w), synth_valid (C, h, w) bool) -> errors (C,), lower = better, +inf for a
candidate with nothing to compare. Images arrive already at the verification resolution.
The learned scorer of InLoc++ / D-InLoc++ registers here under its own name.
"""

from __future__ import annotations

from dinloc_jax import dsift


def dsift_scorer(query, query_keep, synths, synth_valid):
    """Dense RootSIFT median distance (InLoc's DensePV; D-InLoc passes query_keep = not dynamic)."""
    return dsift.batched_verification_error(query, query_keep, synths, synth_valid, scale=1.0)


SCORERS = {"dsift": dsift_scorer}


def make_scorer(name: str):
    """The scoring function registered as `name` (a variant's `scorer`)."""
    if name not in SCORERS:
        raise ValueError(f"scorer {name!r} is not available (have {', '.join(SCORERS)})")
    return SCORERS[name]
