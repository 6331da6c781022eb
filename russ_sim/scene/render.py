"""Offscreen rendering with one clear error when no OpenGL backend loads."""

from __future__ import annotations

import os

import mujoco
import numpy as np


def _check_size(model: mujoco.MjModel, height: int, width: int) -> None:
    if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
        raise ValueError(
            f"render size {width}x{height} exceeds the scene's offscreen buffer "
            f"{model.vis.global_.offwidth}x{model.vis.global_.offheight} (envs/scene.xml <global offwidth/offheight>)"
        )


def _gl_error(exc: Exception) -> RuntimeError:
    """One clear message for a GL context that failed to load, naming what to try."""
    backend = os.environ.get("MUJOCO_GL", "(default)")
    from mujoco.rendering.classic import gl_context

    chosen = getattr(gl_context, "_MUJOCO_GL", None)  # what mujoco read when it was imported
    if chosen is not None and chosen != os.environ.get("MUJOCO_GL", "").lower():
        return RuntimeError(
            f"mujoco was imported before russ_sim picked MUJOCO_GL={backend} and uses "
            f"'{chosen or 'glfw'}' ({exc}). Import russ_sim before mujoco, or set MUJOCO_GL=egl in the environment."
        )
    return RuntimeError(
        f"No OpenGL backend could be loaded for offscreen rendering (MUJOCO_GL={backend}: {exc}). "
        "Set MUJOCO_GL=egl (Mesa/NVIDIA EGL, no display needed), MUJOCO_GL=osmesa (software), "
        "or MUJOCO_GL=glfw with a display; on Debian install libegl1 and libgl1."
    )


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A `mujoco.Renderer`; raises RuntimeError naming the backends to try if GL fails."""
    _check_size(model, height, width)
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # GL context creation fails in backend-specific ways
        raise _gl_error(exc) from exc


class RGBDRenderer:
    """Colour and metric depth of a fixed camera from ONE render pass.

    `mujoco.Renderer` renders the scene again for depth; reading both buffers after a
    single `mjr_render` halves the cost of an RGB-D frame on a CPU (Mesa llvmpipe).
    Depth is converted from MuJoCo's reversed-Z buffer with the same projection as
    `mujoco.Renderer` uses.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_geom: int = 2000) -> None:
        _check_size(model, height, width)
        self.model = model
        self.height, self.width = height, width
        self._gl = None
        try:
            self._gl = mujoco.GLContext(width, height)
            self._gl.make_current()
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as exc:  # GL context creation fails in backend-specific ways
            raise _gl_error(exc) from exc
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # as mujoco.Renderer reads it
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self.depth_c = np.float32(np.float32(-0.5) * c - np.float32(0.5))  # reversed-Z coefficients
        self.depth_d = np.float32(np.float32(-0.5) * d)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._depth = np.empty((height, width), dtype=np.float32)

    def render(
        self, data: mujoco.MjData, camera: str, option: mujoco.MjvOption | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 H×W×3, depth float32 H×W metres along the optical axis).

        option: visibility flags (e.g. geom groups); default MuJoCo's (groups 0–2 shown).
        """
        gl_rgb, gl_depth = self.render_gl(data, camera, option)
        rgb = np.flipud(gl_rgb).copy()  # OpenGL rows run bottom-up
        depth = self.depth_d / (np.flipud(gl_depth) + self.depth_c)
        return rgb, depth

    def render_gl(
        self, data: mujoco.MjData, camera: str, option: mujoco.MjvOption | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The GL read-back itself: rgb uint8 and the reversed-Z depth buffer, rows bottom-up
        (metric depth = depth_d / (buffer + depth_c)). The renderer's own arrays, overwritten
        by the next render: for callers that convert them in one pass (the camera model)."""
        self._cam.fixedcamid = self.model.camera(camera).id
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, option or self._opt, None, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._con)
        return self._rgb, self._depth

    def render_segmentation(
        self, data: mujoco.MjData, camera: str, option: mujoco.MjvOption | None = None
    ) -> np.ndarray:
        """Geom id seen by every pixel (H×W int32), −1 where no geom (MuJoCo's ID-colour pass)."""
        self._cam.fixedcamid = self.model.camera(camera).id
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, option or self._opt, None, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        flags = self._scene.flags
        seg_flag, id_flag = mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR
        old = (flags[seg_flag], flags[id_flag])
        flags[seg_flag] = flags[id_flag] = 1
        try:
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        finally:
            flags[seg_flag], flags[id_flag] = old
        img = np.flipud(self._rgb).astype(np.int32)
        segid = img[..., 0] + (img[..., 1] << 8) + (img[..., 2] << 16)  # 0 = background
        lut = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        for g in self._scene.geoms[: self._scene.ngeom]:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.minimum(segid, self._scene.ngeom)]

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._con.free()
            self._gl.free()
            self._gl = None
