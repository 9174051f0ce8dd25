"""The settings of one localization run (`LocalizeConfig`) and the error of a query dataset that
does not fit its map (`LocalizeError`). The CLI's `dinloc localize` options and their defaults
come from these fields."""

from __future__ import annotations

from dataclasses import dataclass

from dinloc_jax.plugins import get_variant, scorer_names

RETRIEVALS = ("auto", "global", "learned", "oracle")

# Named groups of settings (`dinloc localize --preset NAME`, `LocalizeConfig.from_preset`).
# "real": photographs of real RGB-D recordings judged at (5 cm, 2 deg); chosen on the real-data
# tuning splits and reported on test splits (experiments/real_protocol.py, docs/results/real-data.md),
# with the global descriptor (the setting it was chosen with; the shared recordings' maps are too
# small to learn a retrieval head from).
# The refit is off: it lost on the real tuning splits (docs/results/real-data.md, session 21); since
# session 23 it keeps a refined pose, and with it on the preset's rows are the same exactly.
PRESETS = {
    "real": {"refine": True, "refine_features": "dsift", "selection_tolerance": 0.01, "retrieval": "global",
             "refit": False},
}


VIRTUAL_MIN_INLIER_SHARE = 0.5     # `selection_min_inliers` by default on a map with virtual views


@dataclass(frozen=True)
class LocalizeConfig:
    variant: str = "inloc"           # a registered variant (`register_variant`): which masks go where
    scorer: str | None = None        # a registered scorer overriding the variant's (None: the variant's)
    retrieval_k: int = 10            # database images per query (k)
    retrieval: str = "auto"          # "auto": through the map's learned head (`dinloc train-retrieval`) when it
    #                                  has one, else by the global descriptor (a warning); "global": by the global
    #                                  descriptor; "learned": through the head (an error when there is none);
    #                                  "oracle": the k that see most of the true view (a measurement: needs the
    #                                  dataset's query depth and poses)
    retrieval_rerank: int = 0        # > k: the top this-many by similarity re-ranked by their mutual-nearest-neighbour
    #                                  matches on a 3D point (retrieval_rerank), the k with most kept (0: off)
    retrieval_rerank_keypoints: int = 0  # ... counted on this many strongest keypoints of each image (0: all; fewer
    #                                  measured worse than no re-ranking: docs/results/candidates.md, session 13)
    retrieval_vlad_weight: float = 1.0  # learned retrieval ranks by head similarity + this x the VLAD similarity
    #                                  of the local features (`features.local_vlad`; 0: the head alone)
    retrieval_colour_weight: float = 2.0  # ... + this x the similarity of the colour layouts
    #                                  (`features.colour_layout`; 0: none; chosen on medium seed 0,
    #                                  docs/results/candidates.md, session 14)
    candidates: int = 10             # poses verified by rendering (l)
    prune: str | None = None         # a ranker checkpoint without render cues (`dinloc train-ranker --before-render`)
    #                                  choosing the l rendered among all PnP candidates (None: the most inliers)
    pool: bool = False               # one more PnP candidate from all k images' matches pooled (pooled_candidates)
    covisible: int = 0               # one more PnP candidate per cluster of retrieved images that share at least this
    #                                  many map tracks, their matches pooled (covisible_candidates; 0: none)
    correct: int = 0                 # candidates (most inliers first) corrected by guided matching (pose_correction);
    #                                  each adds its corrected pose as one more candidate (0: none)
    correct_rounds: int = 2          # guided matching + PnP rounds a corrected candidate
    correct_views: int = 3           # database images nearest the candidate whose points are projected
    correct_radius_px: float = 16.0  # search radius around each projected point
    correct_min_similarity: float = 0.7  # descriptor dot product a guided match needs
    gamma: int = 400                 # px, query masks smaller than this become static (paper: 'gamma')
    delta: float = 3e-5              # beta threshold for unknown masks (ratio form, see masks.py)
    min_track_length: int = 3
    pnp_threshold_px: float = 8.0
    pnp_hypotheses: int = 256        # RANSAC samples per problem (the maximum on the adaptive path)
    pnp_adaptive: bool = False       # adaptive rounds (pnp.ransac_pnp); the k problems of a query differ a lot
    pnp_confidence: float = 0.999
    max_correspondences: int = 2048  # padded size of each PnP problem
    verification_scale: float = 1 / 3
    selection_tolerance: float | None = None  # errors this close to the lowest tie -> most inliers (None: scorer's)
    selection_min_inliers: float | None = None  # candidates with fewer PnP inliers than this share of the most rank
    #   last (None: 0.5 on a map with virtual views, `dinloc densify`, else 0 = off)
    segmenter: str = "oracle"
    scorer_checkpoint: str | None = None   # the learned scorers' checkpoint (None: the one shipped)
    ranker: str | None = None        # a ranker checkpoint (`dinloc train-ranker`) ordering the verified candidates
    #                                  by their cues instead of the error-and-inliers rule (None: that rule)
    fuse: bool = False               # average the candidates that agree with the selected one (pose_fusion)
    fuse_radius_m: float = 0.05      # ... within this distance of its camera centre
    fuse_radius_deg: float = 2.0     # ... and this rotation of it
    refit: bool = True               # the selected pose re-fitted on its inliers among all k images' matches
    #                                  (geometry.inlier_refit; after refine and fuse; default since session 21,
    #                                  docs/results/candidates.md; False: the selected candidate's own PnP pose)
    refit_rounds: int = 3            # ... rounds of inliers-then-Gauss-Newton, each kept when no fewer inliers agree
    refit_steps: int = 5             # ... Gauss-Newton steps a round
    refit_refined: bool = False      # ... also a pose the featuremetric refinement accepted (`refine`; before
    #                                  session 23 it was: an 8 px fit replaced the refined pose, real-data.md)
    refine: bool = False             # featuremetric refinement of the best candidates (dinloc_jax.localization.refine)
    refine_top: int = 1              # candidates refined, in selection order (1: the selected one)
    refine_keep_inliers: float = 0.95  # a refined pose must keep this share of its PnP pose's inliers
    refine_score_tolerance: float = 0.01  # a refined pose may score this much worse (the scorer's noise at cm scale)
    refine_anchors: bool = True      # the PnP inliers' reprojection cost joins the refinement's (refine.refine_pose)
    refine_features: str = "intensity"  # the refinement's dense features: "intensity" or "dsift" (refine.RefineConfig)
    verification_texture: int = 0    # database images projected onto the verification renders (0: mesh colours)
    refine_texture: int = 3          # database images projected onto the refinement's renders (0: mesh colours)
    roll_search: float = 0.0         # deg: also try the photo turned by +-this (.. +-roll_steps x this) about its
    #                                  optical axis, keep the attempt with the most PnP inliers (roll_search; 0: off)
    roll_steps: int = 1
    seed: int = 0

    def __post_init__(self):
        get_variant(self.variant)
        if self.selection_min_inliers is not None and not 0.0 <= self.selection_min_inliers <= 1.0:
            raise ValueError(f"selection_min_inliers {self.selection_min_inliers}: a share of the most inliers, "
                             "in [0, 1]")
        if self.retrieval not in RETRIEVALS:
            raise ValueError(f"retrieval {self.retrieval!r}: choose one of {', '.join(RETRIEVALS)}")
        if self.retrieval_rerank < 0 or self.retrieval_rerank_keypoints < 0:
            raise ValueError(f"retrieval_rerank {self.retrieval_rerank}, retrieval_rerank_keypoints "
                             f"{self.retrieval_rerank_keypoints}: must be >= 0 (0: off / all keypoints)")
        if not self.retrieval_vlad_weight >= 0:
            raise ValueError(f"retrieval_vlad_weight {self.retrieval_vlad_weight}: must be >= 0")
        if not self.retrieval_colour_weight >= 0:
            raise ValueError(f"retrieval_colour_weight {self.retrieval_colour_weight}: must be >= 0")
        if self.covisible < 0:
            raise ValueError(f"covisible {self.covisible}: must be >= 0 (shared tracks joining two images; 0: off)")
        if self.correct < 0 or self.correct_rounds < 1 or self.correct_views < 1 or not self.correct_radius_px > 0:
            raise ValueError(f"correct {self.correct}, correct_rounds {self.correct_rounds}, correct_views "
                             f"{self.correct_views}, correct_radius_px {self.correct_radius_px}: need correct >= 0, "
                             f"rounds >= 1, views >= 1, radius > 0")
        if self.refit_rounds < 1 or self.refit_steps < 1:
            raise ValueError(f"refit_rounds {self.refit_rounds}, refit_steps {self.refit_steps}: must be >= 1")
        from dinloc_jax.localization.roll_search import roll_angles

        roll_angles(self.roll_search, self.roll_steps)         # raises on a bad turn or step count
        if self.scorer is not None:

            if self.scorer not in scorer_names():
                raise ValueError(f"unknown scorer {self.scorer!r}; choose one of {', '.join(scorer_names())}")

    @classmethod
    def from_preset(cls, name: str, **fields) -> LocalizeConfig:
        """The settings of PRESETS[name], with `fields` on top (`apply_preset`)."""
        return cls(**apply_preset(fields, name))

    @property
    def scorer_name(self) -> str:
        """The scorer in force: `scorer`, or the variant's."""
        return self.scorer or get_variant(self.variant).scorer

    def tolerance_for(self, scorer) -> float:
        """The selection tolerance in force with `scorer` (a `scoring.Scorer`): `selection_tolerance`,
        or the scorer's resolution when it is None."""
        return scorer.resolution if self.selection_tolerance is None else float(self.selection_tolerance)

    def min_inliers_for(self, map_info: dict) -> float:
        """The minimum inlier share in force on a map (its map.json `info`): `selection_min_inliers`,
        or when that is None 0.5 on a map with virtual views (chosen on `medium` seed 0, tested on
        seed 1: docs/results/candidates.md) and 0 (off) on any other."""
        if self.selection_min_inliers is not None:
            return float(self.selection_min_inliers)
        return VIRTUAL_MIN_INLIER_SHARE if map_info.get("num_virtual", 0) > 0 else 0.0


def apply_preset(fields: dict, name: str) -> dict:
    """PRESETS[name]'s settings with `fields` (LocalizeConfig field -> value: the ones given, e.g.
    the command-line flags set) on top: a field given wins, even when it equals LocalizeConfig's
    default (`--preset real --refit` re-fits)."""
    return {**_preset(name), **fields}


def _preset(name: str) -> dict:
    if name not in PRESETS:
        raise ValueError(f"preset {name!r}: choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


class LocalizeError(ValueError):
    """The query dataset does not fit the map (message names the file)."""
