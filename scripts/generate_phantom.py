"""Regenerate assets/arm_phantom/ from the documented parameters (deterministic).

    python scripts/generate_phantom.py [--out DIR]

Prints the SHA-256 of every file so two runs can be compared.
"""

import argparse
from pathlib import Path

from russ_sim.paths import PHANTOM_DIR
from russ_sim.phantom.generate import generate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=PHANTOM_DIR, help="output folder (default: assets/arm_phantom)")
    args = ap.parse_args()
    for name, digest in generate(args.out).items():
        print(f"{digest}  {name}")


if __name__ == "__main__":
    main()
