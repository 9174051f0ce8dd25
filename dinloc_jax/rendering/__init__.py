"""Rendering the map: the mesh renderer of the candidate views (Mitsuba 3), projective texturing of
database images onto renders, and the differentiable renderer used for photometric refinement."""

from dinloc_jax.rendering.diffrender import (  # noqa: F401
    DifferentiableMeshRenderer,
    PhotometricConfig,
    PhotometricRefined,
    refine_photometric,
)
from dinloc_jax.rendering.mesh import (  # noqa: F401
    ColoredMeshRenderer,
    camera_rays,
    init_mitsuba,
)
from dinloc_jax.rendering.texturing import (  # noqa: F401
    project_colours,
)
