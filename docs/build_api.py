"""Build the API reference of ``texterity_jax`` from its docstrings with pdoc (HTML in ``docs/api``).

    python docs/build_api.py [--out DIR]

The same as ``pdoc --docformat google -o docs/api texterity_jax <every submodule>``: pdoc follows a
package's ``__all__`` when it looks for submodules, and the ``__all__`` of ``discrete``, ``sensing``,
``friction`` and ``sim`` list their functions and classes, not their modules, so every module (the
subpackages' own included, ``texterity_jax.estimation.estimator`` -> ``texterity_jax/estimation/
estimator.html``) is named explicitly here. Modules whose optional dependencies are not installed (``sim``
needs the ``[sim]`` extra) are left out with a warning.
"""

from __future__ import annotations

import argparse
import pkgutil
import warnings
from pathlib import Path

DEFAULT_OUT = Path(__file__).resolve().parent / "api"


def module_names(package: str = "texterity_jax") -> list[str]:
    """``package`` and every public module under it (sub-subpackages included)."""
    import importlib

    root = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(root.__path__, f"{package}.", onerror=lambda name: None):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


# pdoc's notes on what it cannot resolve and that does not hurt the pages: forward references in the
# generated ``__init__`` of NamedTuples and dataclasses, and ``sim``'s lazily re-exported names (they are
# documented in their own modules).
QUIET = (r"Error parsing type annotation", r"Found '.*' in .*__all__, but it does not resolve")


def build(out: Path = DEFAULT_OUT) -> Path:
    """Write the HTML reference into ``out``; return the path of its top page."""
    import pdoc
    import pdoc.extract
    import pdoc.render

    pdoc.render.configure(docformat="google")
    try:
        with warnings.catch_warnings():
            for message in QUIET:
                warnings.filterwarnings("ignore", message=message)
            reached = set(pdoc.extract.walk_specs(["texterity_jax"]))  # what pdoc finds by itself
            specs = ["texterity_jax", *(m for m in module_names() if m not in reached)]
            pdoc.pdoc(*specs, output_directory=Path(out))
    finally:
        pdoc.render.configure()
    return Path(out) / "texterity_jax.html"


def main() -> None:
    """Command line: ``--out DIR`` (default ``docs/api``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default docs/api)")
    args = parser.parse_args()
    print(f"API reference: {build(args.out)}")


if __name__ == "__main__":
    main()
