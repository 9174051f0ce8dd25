"""Third-party stages by entry point: packages register scorers and variants through the entry
point group `dinloc_jax.scorers`, loaded once, on the first look-up of a scorer or variant (so the
CLI's choices and every Ray worker, which imports the library afresh, see them).

An entry point may name a `Scorer` (registered under the entry point's name), a `Variant`
(registered under its own name), a module (importing it registers what it brings), or a callable
taking no arguments: one that registers what it brings with `register_scorer` / `register_variant`,
or a scorer factory (its `Scorer` result registers the factory under the entry point's name, so a
checkpoint reaches it), or one returning a `Variant`. In a package's pyproject.toml:

    [project.entry-points."dinloc_jax.scorers"]
    ncc = "my_package.scorers:register"
"""

from __future__ import annotations

from importlib.metadata import entry_points
from types import ModuleType

ENTRY_POINT_GROUP = "dinloc_jax.scorers"
_loaded: list[str] = []
_started = [False]


class PluginError(ValueError):
    """An entry point of `dinloc_jax.scorers` cannot be loaded; the message names it and its package."""


def load_plugins() -> list[str]:
    """Loads the group's entry points once; returns the names of those loaded."""
    if _started[0]:
        return list(_loaded)
    _started[0] = True
    # The registries call this function, so they are imported here rather than at the top (no cycle).
    from dinloc_jax.localization.variants import Variant, register_variant
    from dinloc_jax.scoring.scorer import Scorer, register_scorer

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        where = f"entry point {ep.name!r} = {ep.value!r} (group {ENTRY_POINT_GROUP}" + (
            f", package {ep.dist.name})" if ep.dist is not None else ")")
        try:
            obj = ep.load()
            if isinstance(obj, Scorer):
                register_scorer(ep.name, obj, replace=True)
            elif isinstance(obj, Variant):
                register_variant(obj, replace=True)
            elif isinstance(obj, ModuleType):
                pass                       # importing it was the registration
            elif callable(obj):
                made = obj()
                if isinstance(made, Scorer):
                    register_scorer(ep.name, obj, replace=True)
                elif isinstance(made, Variant):
                    register_variant(made, replace=True)
            else:
                raise TypeError(f"expected a Scorer, a Variant, a module or a callable, got {type(obj).__name__}")
        except Exception as e:
            raise PluginError(f"{where}: {type(e).__name__}: {e}") from None
        _loaded.append(ep.name)
    return list(_loaded)
