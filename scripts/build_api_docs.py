"""Build the API reference of russ_sim from its docstrings (pdoc, HTML).

    python scripts/build_api_docs.py [--out runs/api]   # then open runs/api/index.html

Exit status 1 if pdoc (or importing a module) warns: the test suite runs this into a
temporary folder, so a docstring or annotation pdoc cannot render fails the tests.
The reference is not committed (runs/ is ignored by git): build it to read it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # some modules import MuJoCo's renderer


def _namedtuples_to_their_module(package: str) -> None:
    """NamedTuple constructors are generated in a module named "namedtuple_<Class>", so pdoc
    resolves their string annotations (from `from __future__ import annotations`) in an empty
    namespace and warns (pdoc issue #765). Pointing the constructor at its class's module lets
    pdoc resolve them as it does for every other signature."""
    root = importlib.import_module(package)
    names = [package] + [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
    for name in names:
        module = importlib.import_module(name)
        for obj in vars(module).values():
            if (isinstance(obj, type) and issubclass(obj, tuple) and hasattr(obj, "_fields")
                    and obj.__module__ == name and obj.__new__.__module__ != name):
                obj.__new__.__module__ = name


def build(out: Path, package: str = "russ_sim") -> list[str]:
    """Write the HTML reference of `package` into `out`; the warnings raised on the way."""
    import pdoc

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _namedtuples_to_their_module(package)
        pdoc.pdoc(package, output_directory=out)
    return [f"{w.category.__name__}: {w.message} ({w.filename}:{w.lineno})" for w in caught]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/api"), help="output folder (default runs/api)")
    args = ap.parse_args(argv)
    found = build(args.out)
    for w in found:
        print("warning:", w, file=sys.stderr)
    n = sum(1 for _ in args.out.rglob("*.html"))
    print(f"build_api_docs: {n} pages in {args.out}, {len(found)} warning(s)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
