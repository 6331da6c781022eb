"""Headless rendering of the scene camera (EGL by default without a display)."""

import copy
import os

import mujoco
import numpy as np
import pytest

from russ_sim.scene import park_robot, reset_to_home
from russ_sim.scene.render import RGBDRenderer, layering_blocker, make_renderer


def test_kinect_renders_robot_and_phantom(scene):
    m, d = scene
    assert os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY")
    r = make_renderer(m, 384, 512)
    r.update_scene(d, camera="kinect")
    rgb = r.render()
    assert rgb.shape == (384, 512, 3) and rgb.std() > 10
    r.enable_depth_rendering()
    r.update_scene(d, camera="kinect")
    depth = r.render()
    r.disable_depth_rendering()
    # The phantom's skin is between the camera and the table, 0.5–1.5 m away (Kinect range).
    seg_r = make_renderer(m, 384, 512)
    seg_r.enable_segmentation_rendering()
    seg_r.update_scene(d, camera="kinect")
    seg = seg_r.render()
    skin = seg[..., 0] == m.geom("skin").id
    assert skin.sum() > 500
    z = depth[skin]
    assert 0.5 < np.median(z) < 1.5
    r.close()
    seg_r.close()


def test_oversize_render_is_refused(scene_model):
    with pytest.raises(ValueError, match="offscreen buffer"):
        make_renderer(scene_model, 4000, 4000)


def test_layered_render_is_the_single_pass_bit_for_bit(scene_model):
    """The cached static layer + the robot alone give exactly the single-pass image and
    depth buffer: robot in random poses (occluding the arm or not), parked, and the
    phantom moved (the static layer is drawn again then, and only then), then a visual
    edit of the model."""
    m = copy.deepcopy(scene_model)  # its visuals are edited below
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    r = RGBDRenderer(m, 384, 512)
    static_renders = []
    render_gl = r.render_gl

    def counting(data, camera, option=None):
        static_renders.append(option is r._static_opt)
        return render_gl(data, camera, option)

    r.render_gl = counting
    rng = np.random.default_rng(7)
    q0 = d.qpos[:7].copy()
    robot_pixels = []
    for trial in range(8):
        d.qpos[:7] = q0 + rng.normal(0.0, 0.4, 7)
        moved = trial in (3, 6)
        if moved:
            d.mocap_pos[0, :2] += rng.uniform(-0.04, 0.04, 2)
        if trial == 5:
            park_robot(m, d)
        mujoco.mj_forward(m, d)
        n_before = sum(static_renders)
        ref_rgb, ref_depth = (a.copy() for a in render_gl(d, "kinect"))
        for _ in range(2):  # a changed static layer is drawn at its second frame (the first is a single pass)
            rgb, depth = r.render_gl_layered(d, "kinect")
            np.testing.assert_array_equal(rgb, ref_rgb)
            np.testing.assert_array_equal(depth, ref_depth)
        assert sum(static_renders) - n_before == (1 if trial == 0 or moved else 0)
        robot_pixels.append(int((ref_depth != r._static_cache[m.camera("kinect").id][2]).sum()))
    # a visual edit of the model (the table's colour, the field of view) is seen too
    m.mat_rgba[m.geom_matid[m.geom("table").id]] = (0.2, 0.3, 0.4, 1.0)
    m.cam_fovy[m.camera("kinect").id] += 5.0
    ref_rgb, ref_depth = (a.copy() for a in render_gl(d, "kinect"))
    for _ in range(2):
        rgb, depth = r.render_gl_layered(d, "kinect")
        np.testing.assert_array_equal(rgb, ref_rgb)
        np.testing.assert_array_equal(depth, ref_depth)
    r.close()
    assert min(robot_pixels) > 1000  # the robot was in view every time: the overlay was exercised


def test_layering_is_refused_where_it_would_change_pixels(scene_model):
    """Transparency or reflections tie a pixel to geoms of both layers: such a model gets
    the single pass."""
    assert layering_blocker(scene_model) is None
    glass = mujoco.MjModel.from_xml_string("""
    <mujoco><visual><quality offsamples="0"/></visual>
    <worldbody><geom type="box" size="1 1 1" rgba="1 1 1 0.5" group="1"/></worldbody></mujoco>""")
    assert "transparent" in layering_blocker(glass)
    mirror = mujoco.MjModel.from_xml_string("""
    <mujoco><visual><quality offsamples="0"/></visual><asset><material name="m" reflectance="0.3"/></asset>
    <worldbody><geom type="plane" size="1 1 1" material="m"/></worldbody></mujoco>""")
    assert "reflective" in layering_blocker(mirror)
    msaa = copy.deepcopy(scene_model)
    msaa.vis.quality.offsamples = 4  # edge pixels blend the robot with what is behind it
    assert "multisampling" in layering_blocker(msaa)
    site = mujoco.MjModel.from_xml_string("""
    <mujoco><visual><quality offsamples="0"/></visual><worldbody><site name="s" size="0.1" group="0"/></worldbody></mujoco>""")
    assert "site" in layering_blocker(site)
