"""Lazy re-exports for the package `__init__`s (PEP 562): a package lists its public names and the
module each comes from; a name's module is imported on first use. Importing a package stays light,
and no package import can close a cycle between the layers."""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module


def attach(package: str, exports: dict[str, str | tuple[str, str]], submodules: tuple[str, ...] = ()
           ) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """(`__getattr__`, `__dir__`) for `package`: `exports` {name: module, or (module, its attribute)
    for a name exported under another one}; `submodules` are returned as modules (a submodule wins
    over a function of the same name, e.g. `geometry.p3p`)."""
    namespace = import_module(package).__dict__

    def __getattr__(name: str):
        if name in exports:
            module, attr = exports[name] if isinstance(exports[name], tuple) else (exports[name], name)
            value = getattr(import_module(module), attr)
            namespace[name] = value
            return value
        if name in submodules:
            return import_module(f"{package}.{name}")
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports) | set(submodules))

    return __getattr__, __dir__
