"""Candidate scoring: the stage that ranks the rendered candidate views of a query.

`plugins.make_scorer(name)` returns a registered `Scorer` (`register_scorer` adds one; other packages
add theirs by entry point, `dinloc_jax.plugins`): `fn(query, query_keep, synths, synth_valid) -> errors
(C,)`, lower = better, +inf for a candidate with nothing to compare. A grey scorer receives
query (h, w) and synths (C, h, w) in [0, 1]; a colour scorer (h, w, 3) and (C, h, w, 3) in
[0, 1]. `size` (w, h), when set, is the resolution the candidates are rendered at for this
scorer (the learned scorer's input size); otherwise the pipeline's verification scale decides.

Registered:
- `dsift`: dense RootSIFT median distance (InLoc's DensePV; D-InLoc passes query_keep = not dynamic);
- `learned`: the learned scorer's predicted pose error (`dinloc_jax.scoring.learned`, InLoc++ / D-InLoc++);
- `learned+dsift`: the authors' gate: candidates whose predicted error exceeds the checkpoint's
  calibrated threshold are dropped and the rest ranked by dense RootSIFT (on the usual renders at
  the verification scale; the learned scorer on its own renders); when every candidate is gated
  out, dense RootSIFT ranks them all (their code fell back to index 0). With an infinite
  threshold it is exactly `dsift`, and the learned scorer is not run (`Scorer.active_gate`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp

from dinloc_jax.scoring import dsift
from dinloc_jax.scoring.learned import load_default_or, score_many


@dataclass(frozen=True)
class Scorer:
    """fn scores renders at `size` (or the verification scale); with `gate` (another Scorer), the
    candidates the gate predicts above `threshold` are dropped first (`gated_errors`), the gate
    scoring its own renders (at its own size). `resolution`: error differences below it are
    ties of this scorer (the selection breaks them by PnP inliers, `stages.selection_ranking`)."""
    name: str
    fn: Callable
    colour: bool = False
    size: tuple[int, int] | None = None
    gate: Scorer | None = None
    threshold: float = float("inf")
    resolution: float = 0.0

    @property
    def active_gate(self) -> Scorer | None:
        """The gate when it can change the ranking; None without a gate or with an infinite threshold
        (every candidate passes, so the gate's renders and encoder are skipped: `gated_errors`
        would return the errors unchanged)."""
        return self.gate if self.gate is not None and self.threshold != float("inf") else None


@jax.jit
def dsift_scorer(query, query_keep, synths, synth_valid):
    """Dense RootSIFT median distance (InLoc's DensePV; D-InLoc passes query_keep = not dynamic)."""
    return dsift.batched_verification_error(query, query_keep, synths, synth_valid, scale=1.0)


@jax.jit
def gated_errors(predicted, dsift_errors, threshold):
    """The authors' gate: dense RootSIFT errors of the candidates predicted within `threshold`,
    +inf for the others; when none passes, the dense RootSIFT errors of all (C,)."""
    passed = predicted <= threshold
    return jnp.where(passed.any(), jnp.where(passed, dsift_errors, jnp.inf), dsift_errors)


def _learned(name: str, checkpoint: str | Path | None) -> Scorer:

    cfg, params, prov = load_default_or(checkpoint)

    @jax.jit
    def kernel(p, query, keep, synths, valid):
        pred = score_many(cfg, p, query * 255.0, synths * 255.0, keep)
        return jnp.where(valid.any((1, 2)), pred, jnp.inf)        # padded (empty) views never pass the gate

    def learned(query, query_keep, synths, synth_valid):
        return kernel(params, query, query_keep, synths, synth_valid)

    scorer = Scorer("learned", learned, colour=True, size=(cfg.width, cfg.height))
    if name == "learned":
        return scorer
    return Scorer(name, dsift_scorer, gate=scorer, threshold=float(prov.get("gate_threshold", 0.18)),
                  resolution=DSIFT_RESOLUTION)


# Dense RootSIFT on the 1/3-scale mesh renders cannot rank poses a few cm apart: its error moves
# by 0.000-0.005 between a 9 cm and a 1 cm pose (README, "Featuremetric refinement").
DSIFT_RESOLUTION = 0.005

SCORERS: dict[str, Callable[[str | Path | None], Scorer]] = {
    "dsift": lambda checkpoint=None: Scorer("dsift", dsift_scorer, resolution=DSIFT_RESOLUTION),
    "learned": lambda checkpoint=None: _learned("learned", checkpoint),
    "learned+dsift": lambda checkpoint=None: _learned("learned+dsift", checkpoint),
}


def register_scorer(name: str, scorer: Scorer | Callable[..., Scorer], *, replace: bool = False) -> None:
    """Adds a scorer under `name`: a `Scorer` object, or a factory `(checkpoint) -> Scorer` (called
    once per `Localizer`, with `LocalizeConfig.scorer_checkpoint`). An existing name is refused
    unless `replace`."""
    if name in SCORERS and not replace:
        raise ValueError(f"scorer {name!r} is already registered (pass replace=True)")
    if isinstance(scorer, Scorer):
        SCORERS[name] = lambda checkpoint=None, _s=scorer: _s
    elif callable(scorer):
        SCORERS[name] = scorer
    else:
        raise TypeError(f"register_scorer({name!r}, ...) needs a Scorer or a factory, got {type(scorer).__name__}")
