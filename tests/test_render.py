"""Headless rendering of the scene camera (EGL by default without a display)."""

import os

import numpy as np
import pytest

from russ_sim.scene.render import make_renderer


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
