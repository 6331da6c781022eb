"""How many cores the compute libraries may use: torch's intra-op pool and numba's
parallel loops (B-mode synthesis, camera noise). MuJoCo's software renderer (llvmpipe)
picks its own thread count from LP_NUM_THREADS at context creation.

One episode alone on the machine should use every core (the main job); parallel
episodes (sweeps, pytest-xdist) one each, since pools that spin-wait collapse when
their threads outnumber the cores (measured: 16 → 800 ms per B-mode frame). Importing
russ_sim sets numba to one thread; numba's setting is per calling thread."""

from __future__ import annotations

import os


def cpu_count() -> int:
    return os.cpu_count() or 1


def set_compute_threads(n: int) -> int:
    """Use n threads in torch and numba (1 ≤ n ≤ cpu_count()); returns n."""
    if not (isinstance(n, int) and 1 <= n <= cpu_count()):
        raise ValueError(f"threads must be an integer in [1, {cpu_count()}] (the CPU count), got {n!r}")
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    return n
