"""Builds the API reference from the docstrings with pdoc, every module of dinloc_jax (the packages
document their re-exported names, the submodules their own), warnings as errors.

    python tools/build_docs.py [OUT]      (default docs/api; `make docs`)
"""

from __future__ import annotations

import pkgutil
import sys
import warnings
from pathlib import Path

import pdoc
import pdoc.render

import dinloc_jax


def main(argv: list[str]) -> int:
    out = Path(argv[0] if argv else "docs/api")
    modules = ["dinloc_jax"] + sorted(m.name for m in pkgutil.walk_packages(dinloc_jax.__path__, "dinloc_jax."))
    pdoc.render.configure(docformat="markdown", show_source=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)      # pdoc reports unresolvable names and annotations so
        pdoc.pdoc(*modules, output_directory=out)
    print(f"API reference of {len(modules)} modules in {out}/index.html")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
