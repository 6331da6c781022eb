"""Every model file and scene compiles, steps under random torques, and never warns."""

import mujoco
import numpy as np
import pytest

from russ_sim import paths
from russ_sim.scene import build_model, reset_to_home
from tests.conftest import ALL_SCENES


def _assert_no_warning(data: mujoco.MjData) -> None:
    counts = {mujoco.mjtWarning(i).name: int(data.warning[i].number) for i in range(len(data.warning))}
    assert not any(counts.values()), f"MuJoCo warnings: {counts}"


@pytest.mark.parametrize("name", list(ALL_SCENES))
def test_scene_steps_random_torques_without_warning(name, rng):
    model = build_model(ALL_SCENES[name])
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    lo, hi = model.actuator_ctrlrange.T
    for k in range(1000):  # 1 s at 1 ms
        if k % 10 == 0:  # new random torques every 10 ms, anywhere in the torque limits
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    _assert_no_warning(data)


@pytest.mark.parametrize("xml", [paths.IIWA14_DIR / "iiwa14.xml", paths.PHANTOM_DIR / "arm_phantom.xml"])
def test_standalone_files_compile_and_step(xml, rng):
    model = mujoco.MjModel.from_xml_path(str(xml))
    data = mujoco.MjData(model)
    for _ in range(500):
        if model.nu:
            data.ctrl[:] = rng.uniform(*model.actuator_ctrlrange.T)
        mujoco.mj_step(model, data)
    _assert_no_warning(data)


def test_contract_names(scene_model):
    m = scene_model
    for j in range(1, 8):
        assert m.joint(f"joint{j}").type == mujoco.mjtJoint.mjJNT_HINGE
    for site in ("flange", "probe"):
        m.site(site)
    assert m.body("phantom").mocapid[0] >= 0, "phantom must be movable kinematically (mocap)"
    m.body("aruco")
    m.camera("kinect")
    skins = [m.geom(i).name for i in range(m.ngeom) if m.geom(i).name.startswith("skin")]
    assert "skin" in skins
    # The marker moves with the phantom: it is a descendant of the phantom body.
    b = m.body("aruco").id
    while m.body_parentid[b] != 0:
        b = m.body_parentid[b]
    assert b == m.body("phantom").id


def test_torque_limits_are_the_spec_sheet(scene_model):
    limits = np.array([320, 320, 176, 176, 110, 40, 40], dtype=float)
    ids = [scene_model.actuator(f"joint{j}").id for j in range(1, 8)]
    np.testing.assert_array_equal(scene_model.actuator_forcerange[ids, 1], limits)
    np.testing.assert_array_equal(scene_model.actuator_ctrlrange[ids, 1], limits)
    assert all(scene_model.actuator_forcelimited[ids])


def test_fast_render_settings(scene_model):
    assert scene_model.vis.quality.shadowsize == 0
    assert scene_model.vis.quality.offsamples == 0
    assert not any(scene_model.light_castshadow)
