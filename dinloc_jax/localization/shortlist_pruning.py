"""Which PnP candidates get rendered: the shortlist of line 31 ordered by a ranker over the cues
known before rendering (`dinloc localize --prune CKPT`), instead of by PnP inliers alone.

With a long retrieval list (k 25-50) most PnP candidates are never verified: only the top l are
rendered and scored. A ranker trained without the render-based cues (`dinloc train-ranker
--before-render`) sees each candidate's inliers, inlier ratio, coverage, reprojection residuals,
retrieval rank and similarity, the query's dynamic share and the agreement among all candidates,
and picks the l to render.

- `load_pruner(path)`: a checkpoint fit for pruning (PruneError naming the file when it uses a
  render-based cue).
- `pruned_shortlist(pruner, corr, poses, similarity, K, size, threshold_px, dynamic, l)`: (<= l,)
  indices into `poses`, best first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dinloc_jax.localization import stages
from dinloc_jax.localization.verification_cues import candidate_cues
from dinloc_jax.scoring.ranker import RENDER_CUES, TrainedRanker


class PruneError(ValueError):
    """A ranker checkpoint that cannot order candidates before rendering (names the file)."""


def load_pruner(path: str | Path) -> TrainedRanker:
    """The ranker checkpoint at `path` for pruning; PruneError when it was trained with a cue that
    is only known after rendering."""
    pruner = TrainedRanker.load(path)
    missing = [c for c in RENDER_CUES if c not in pruner.drop]
    if missing:
        raise PruneError(f"ranker checkpoint {path} uses {', '.join(missing)}, known only after rendering: train "
                         f"one for pruning with `dinloc train-ranker ... --before-render`")
    return pruner


def pruned_shortlist(pruner: TrainedRanker, corr, poses, similarity: np.ndarray | None, K: np.ndarray,
                     size: tuple[int, int], threshold_px: float, dynamic: np.ndarray | None, l: int) -> np.ndarray:
    """Indices (<= l,) of the successful poses (`stages.PoseCandidates`, one per `corr` row), the
    ranker's best first; when no more than l succeeded, all of them by inliers (`stages.shortlist`:
    every one is rendered anyway)."""
    every = stages.shortlist(poses, len(poses.success))
    if len(every) <= l:
        return every
    cues = candidate_cues(corr, poses, every, np.full(len(every), np.nan), similarity, K, size, threshold_px,
                          dynamic, None, [])
    return every[pruner.rank(cues)[:l]]
