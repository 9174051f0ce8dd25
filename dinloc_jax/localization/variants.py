"""The variant registry: which switches of Algorithm 1 each named method turns on.

A variant only switches stages or their options; the stages themselves are in `stages`. Add one
with `register_variant(Variant(...))` (its `scorer` names a registered scorer, `register_scorer`),
or from another package by entry point; look-ups (`get_variant`, `variant_names`) are in
`dinloc_jax.plugins`, which loads the entry points first.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    """Switches of Algorithm 1.

    masks_in_matching: query keypoints on dynamic masks dropped, beta criterion + match filtering;
    masks_in_verification: dynamic query pixels left out of the candidate score;
    masks_in_retrieval: dynamic query pixels left out of the global descriptor (not in the paper);
    scorer: the candidate scoring stage (a registered scorer's name, `register_scorer`);
    ranker: a ranker checkpoint selecting among the verified candidates by their cues (`dinloc
    train-ranker`; "shipped": the library's, `scoring.ranker.SHIPPED_RANKER`; None: lowest error,
    near-ties to most inliers). `LocalizeConfig.ranker` overrides it."""
    name: str
    masks_in_matching: bool
    masks_in_verification: bool
    masks_in_retrieval: bool = False
    scorer: str = "dsift"
    ranker: str | None = None

    @property
    def uses_masks(self) -> bool:
        return self.masks_in_matching or self.masks_in_verification or self.masks_in_retrieval


VARIANTS = {
    "inloc": Variant("inloc", masks_in_matching=False, masks_in_verification=False),
    # D-InLoc as this library runs it: the paper's masks in matching and verification, and also in
    # retrieval (dynamic pixels left out of the global descriptor), where the generated data shows
    # the largest loss (people in front of the camera push the right database images out of the top k).
    "d-inloc": Variant("d-inloc", masks_in_matching=True, masks_in_verification=True, masks_in_retrieval=True),
    # Exactly the paper's Algorithm 1 (retrieval without masks), for the ablation.
    "d-inloc-alg1": Variant("d-inloc-alg1", masks_in_matching=True, masks_in_verification=True),
    # The learned layer: the CNN scorer's gate in front of dense RootSIFT (paper section 4; `scoring`,
    # `learned`), and the shipped ranker choosing among the verified candidates by every cue.
    "inloc++": Variant("inloc++", masks_in_matching=False, masks_in_verification=False, scorer="learned+dsift",
                       ranker="shipped"),
    "d-inloc++": Variant("d-inloc++", masks_in_matching=True, masks_in_verification=True, masks_in_retrieval=True,
                         scorer="learned+dsift", ranker="shipped"),
}


def register_variant(variant: Variant, *, replace: bool = False) -> Variant:
    """Adds `variant` under `variant.name` (for `LocalizeConfig(variant=...)` and `--variant`);
    an existing name is refused unless `replace`."""
    if not isinstance(variant, Variant):
        raise TypeError(f"register_variant needs a Variant, got {type(variant).__name__}")
    if variant.name in VARIANTS and not replace and VARIANTS[variant.name] != variant:
        raise ValueError(f"variant {variant.name!r} is already registered (pass replace=True)")
    VARIANTS[variant.name] = variant
    return variant
