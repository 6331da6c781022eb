"""The one place that knows where assets/, envs/ and shipped weights live."""

from __future__ import annotations

import os
from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _root() -> Path:
    """Repository (or installed data) root holding assets/ and envs/."""
    env = os.environ.get("RUSS_SIM_ROOT")
    if env:
        return Path(env)
    # Editable install / checkout: the package sits next to assets/.
    if (_PKG.parent / "assets").is_dir():
        return _PKG.parent
    # Wheel install: assets/ and envs/ are shipped inside the package as data.
    return _PKG / "_data"


ROOT = _root()
ASSETS = ROOT / "assets"
IIWA14_DIR = ASSETS / "iiwa14"
PHANTOM_DIR = ASSETS / "arm_phantom"
ENVS_DIR = ROOT / "envs"


def require(path: Path) -> Path:
    """Return `path` if it exists, else fail naming what is missing and how to make it."""
    if not path.exists():
        raise FileNotFoundError(
            f"{path} is missing. Phantom files are made by `python scripts/generate_phantom.py`; "
            f"set RUSS_SIM_ROOT to a checkout holding assets/ and envs/ if russ_sim runs elsewhere."
        )
    return path
