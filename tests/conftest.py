import os

import russ_sim  # noqa: F401  (first: picks the headless GL backend before mujoco loads)
from russ_sim.threads import side_by_side

if os.environ.get("PYTEST_XDIST_WORKER"):  # the workers share the cores: one thread each
    side_by_side()

import mujoco
import numpy as np
import pytest

from russ_sim.scene import SceneConfig, build_model, reset_to_home


@pytest.fixture(scope="session")
def scene_model() -> mujoco.MjModel:
    return build_model()


@pytest.fixture()
def scene(scene_model):
    data = mujoco.MjData(scene_model)
    reset_to_home(scene_model, data)
    return scene_model, data


@pytest.fixture()
def rng():
    return np.random.default_rng(12345)


ALL_SCENES = {
    "robot": SceneConfig(with_probe=False, with_phantom=False),
    "robot+probe": SceneConfig(with_phantom=False),
    "full": SceneConfig(),
}

# Shared test-image helpers live in scripts/ (the benchmark uses them too).
import sys as _sys
from pathlib import Path as _Path

_sys.path.insert(0, str(_Path(__file__).resolve().parents[1] / "scripts"))
