"""The one place that knows where assets/, envs/ and shipped weights live."""

from __future__ import annotations

import os
from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _root() -> Path:
    """Checkout root holding assets/ and envs/ (the package is installed editable, as the
    set-up scripts do); RUSS_SIM_ROOT overrides it. Missing files fail in `require`."""
    env = os.environ.get("RUSS_SIM_ROOT")
    if env:
        return Path(env)
    return _PKG.parent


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
