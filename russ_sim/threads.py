"""How many cores the compute libraries may use: torch's intra-op pool and numba's
parallel loops (B-mode synthesis, camera noise). MuJoCo's software renderer (llvmpipe)
picks its own thread count from LP_NUM_THREADS at context creation.

One episode alone on the machine should use every core (the main job); parallel
episodes (sweeps, pytest-xdist) one each, since pools that spin-wait collapse when
their threads outnumber the cores (measured: 16 → 800 ms per B-mode frame). Importing
russ_sim sets numba to one thread; numba's setting is per calling thread.

llvmpipe's second render thread buys little: 10.6 vs 12.0 ms wall per 512×384 frame, for
17.7 vs 12.3 ms of CPU (measured). Alone on the machine the spare core is free; beside
other episodes it is taken from them, so those run the renderer on one thread too."""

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


def side_by_side() -> None:
    """One thread in torch, numba and the software renderer, for a process that runs
    beside others on the cores (sweep and pytest workers). Call it before the first
    render context is made; an LP_NUM_THREADS already set is kept."""
    os.environ.setdefault("LP_NUM_THREADS", "1")  # read by Mesa when a GL context is created
    set_compute_threads(1)
