"""Rendering the map: the mesh renderer of the candidate views (Mitsuba 3), projective texturing of
database images onto renders, and the differentiable renderer used for photometric refinement.

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use).

Every public name of the submodules is available here (imported on first use)."""

from importlib import import_module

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


def __getattr__(name: str):
    # Submodules are imported on first use: importing the package stays light and no package
    # import can close a cycle between the layers.
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
