"""russ_sim: a MuJoCo digital twin of motion-aware robotic ultrasound (Jiang et al., TIM 2022)."""

import os as _os

# Headless by default: MuJoCo picks its GL backend when `mujoco` is first imported, so
# choose EGL (works on Mesa without a display) before that unless the user chose one.
if "MUJOCO_GL" not in _os.environ and not _os.environ.get("DISPLAY"):
    _os.environ["MUJOCO_GL"] = "egl"
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"

# numba's parallel loops (B-mode, camera noise) run on one thread unless a caller asks for
# more (russ_sim.threads.set_compute_threads; the main job uses every core): processes
# side by side (sweeps, pytest-xdist, async vector envs) that each start a thread per
# core collapse (measured, two processes × two threads: B-mode 12 → 24 ms median, p90 70).
import numba as _numba  # noqa: E402

_numba.set_num_threads(1)

from russ_sim import envs as _envs  # noqa: E402,F401  registers the gymnasium ids (lazy env class)
