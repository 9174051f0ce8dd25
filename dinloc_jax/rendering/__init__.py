"""Rendering the map: the mesh renderer of the candidate views (Mitsuba 3), projective texturing of
database images onto renders, and the differentiable renderer used for photometric refinement.

Every public name of the submodules is available here (imported on first use)."""

from dinloc_jax._lazy import attach

_SUBMODULES = (
    "mesh",
    "texturing",
    "diffrender",
)
_EXPORTS = {
    "init_mitsuba": "dinloc_jax.rendering.mesh",
    "camera_rays": "dinloc_jax.rendering.mesh",
    "ColoredMeshRenderer": "dinloc_jax.rendering.mesh",
    "project_colours": "dinloc_jax.rendering.texturing",
    "PhotometricConfig": "dinloc_jax.rendering.diffrender",
    "PhotometricRefined": "dinloc_jax.rendering.diffrender",
    "DifferentiableMeshRenderer": "dinloc_jax.rendering.diffrender",
    "refine_photometric": "dinloc_jax.rendering.diffrender",
}
__all__ = [
    "ColoredMeshRenderer",
    "DifferentiableMeshRenderer",
    "PhotometricConfig",
    "PhotometricRefined",
    "camera_rays",
    "init_mitsuba",
    "project_colours",
    "refine_photometric",
]

__getattr__, __dir__ = attach(__name__, _EXPORTS, _SUBMODULES)
