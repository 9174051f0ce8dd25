"""The look-ups of the scorer and variant registries, plug-ins included: third-party packages register
scorers and variants through the entry point group `dinloc_jax.scorers`, loaded once, on the first
look-up (`make_scorer`, `scorer_names`, `get_variant`, `variant_names`), so the CLI's choices and
every Ray worker, which imports the library afresh, see them.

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
from pathlib import Path
from types import ModuleType

from dinloc_jax.localization.variants import VARIANTS, Variant, register_variant
from dinloc_jax.scoring.scorer import SCORERS, Scorer, register_scorer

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


def variant_names() -> list[str]:
    """Registered variants, built-in first, then those of plug-ins."""
    load_plugins()
    return list(VARIANTS)


def get_variant(name: str) -> Variant:
    load_plugins()
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; choose one of {', '.join(VARIANTS)}")
    return VARIANTS[name]


def scorer_names() -> list[str]:
    """Registered scorers, built-in first, then those of plug-ins."""
    load_plugins()
    return list(SCORERS)


def make_scorer(name: str, checkpoint: str | Path | None = None) -> Scorer:
    """The scorer registered as `name` (a variant's `scorer`); `checkpoint` for the learned ones
    (default: the checkpoint shipped with the package)."""
    load_plugins()
    if name not in SCORERS:
        raise ValueError(f"scorer {name!r} is not available (have {', '.join(SCORERS)})")
    scorer = SCORERS[name](checkpoint)
    if not isinstance(scorer, Scorer):
        raise TypeError(f"scorer {name!r}: its factory returned {type(scorer).__name__}, not a Scorer")
    return scorer
