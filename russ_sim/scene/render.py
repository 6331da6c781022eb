"""Offscreen rendering with one clear error when no OpenGL backend loads."""

from __future__ import annotations

import os

import mujoco
import numpy as np

from russ_sim.scene.articulated import bent_meshes, is_articulated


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


STATIC_GROUPS = (0, 1)  # geom groups of the world, the table and the phantom (envs/scene.xml, assets/)
MOVING_GROUPS = (2,)  # the robot's visual geoms


def layering_blocker(model: mujoco.MjModel) -> str | None:
    """Why the static/robot layering would not equal a single pass in this model (None:
    it does): shadows, multisampling, reflections or transparency tie pixels of one layer
    to geoms of the other, and sites, tendons, rangefinder rays, skins and flexes are drawn
    outside the geom groups that split the layers."""
    visible = np.isin(model.geom_group, STATIC_GROUPS + MOVING_GROUPS)
    shown = STATIC_GROUPS + MOVING_GROUPS  # MjvOption's default groups, for sites and tendons too
    if model.vis.quality.shadowsize > 0 and np.any(model.light_castshadow):
        return "a light casts shadows"
    if model.vis.quality.offsamples > 0:
        return "multisampling blends edge pixels of both layers"
    mat = model.geom_matid[visible]
    mat = mat[mat >= 0]
    if mat.size and np.any(model.mat_reflectance[mat] > 0):
        return "a material is reflective"
    if np.any(model.geom_rgba[visible, 3] < 1) or (mat.size and np.any(model.mat_rgba[mat, 3] < 1)):
        return "a visible geom is transparent"
    if np.any(np.isin(model.site_group, shown) & (model.site_rgba[:, 3] > 0)):
        return "a site is drawn (it belongs to neither layer)"
    if model.ntendon and np.any(np.isin(model.tendon_group, shown)):
        return "tendons are drawn (they belong to neither layer)"
    if np.any(model.sensor_type == mujoco.mjtSensor.mjSENS_RANGEFINDER):
        return "rangefinder rays are drawn (they belong to neither layer)"
    if model.nskin or model.nflex:
        return "the model has skins or flexes (drawn outside the geom groups)"
    return None


def _group_option(groups: tuple[int, ...]) -> mujoco.MjvOption:
    option = mujoco.MjvOption()
    option.geomgroup[:] = [1 if g in groups else 0 for g in range(len(option.geomgroup))]
    return option


class RGBDRenderer:
    """Colour and metric depth of a fixed camera, both from each render pass.

    `mujoco.Renderer` renders the scene again for depth; reading both buffers after a
    single `mjr_render` halves the cost of an RGB-D frame on a CPU (Mesa llvmpipe).
    Depth is converted from MuJoCo's reversed-Z buffer with the same projection as
    `mujoco.Renderer` uses.

    `render_gl_layered` gives the same buffers from a cached render of the geom groups
    that rarely move (STATIC_GROUPS, drawn again once one of their geoms, the lights or the
    camera moved and then stood still for a frame; while they move, a single pass) and a
    render of the robot alone (MOVING_GROUPS) without the sky,
    read back in its bounding box and laid over by depth. The scene has no shadows, no
    reflections and no transparent visible geom, so every pixel is the nearest opaque
    fragment of one of the two renders: the result equals a single pass (a test checks it
    bit for bit; where a robot surface lies exactly at a static one's depth the static
    pixel wins, which a single pass leaves to the draw order). A model where that does
    not hold (`layering_blocker`) gets the single pass. Measured at 512×384: the sky costs ~2.5 ms of a 12 ms pass.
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
        self._static_opt = _group_option(STATIC_GROUPS)
        self._moving_opt = _group_option(MOVING_GROUPS)
        self._static_geoms = np.flatnonzero(np.isin(model.geom_group, STATIC_GROUPS))
        self._moving_geoms = np.flatnonzero(np.isin(model.geom_group, MOVING_GROUPS))
        self._static_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # camera id: (key, rgb, depth)
        self._static_seen: dict[int, np.ndarray] = {}  # camera id: the key of the last call that missed the cache
        self.layering_blocker = layering_blocker(model)
        # A bent arm's skin and artery meshes (russ_sim.scene.articulated): bent to each
        # state before it is drawn, and uploaded to this context when they changed.
        self._bent = None
        if is_articulated(model):
            self._bent = bent_meshes(model)
            self._uploaded = self._bent.version

    def _sync_meshes(self, data: mujoco.MjData) -> None:
        if self._bent is None:
            return
        self._bent.update(data)
        if self._uploaded != self._bent.version:
            self._gl.make_current()
            self._bent.upload(self._con)
            self._uploaded = self._bent.version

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
        self._sync_meshes(data)
        self._cam.fixedcamid = self.model.camera(camera).id
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, option or self._opt, None, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._con)
        return self._rgb, self._depth

    def render_gl_layered(self, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """As render_gl with the default visibility, from the static layer and the robot
        (see the class docstring). Same arrays, same layout."""
        if self.layering_blocker is not None:
            return self.render_gl(data, camera)
        cid = self.model.camera(camera).id
        self._sync_meshes(data)
        key = self._static_key(data, cid)
        cached = self._static_cache.get(cid)
        if cached is None or not np.array_equal(cached[0], key):
            self.layering_blocker = layering_blocker(self.model)  # the model may have been edited
            if self.layering_blocker is not None:
                return self.render_gl(data, camera)
            seen, self._static_seen[cid] = self._static_seen.get(cid), key
            if seen is None or not np.array_equal(seen, key):  # still moving: a layer would not be reused
                return self.render_gl(data, camera)
            rgb, depth = self.render_gl(data, camera, self._static_opt)
            cached = self._static_cache[cid] = (key, rgb.copy(), depth.copy())
        _, static_rgb, static_depth = cached
        np.copyto(self._rgb, static_rgb)
        np.copyto(self._depth, static_depth)
        box = self._moving_box(data, cid)
        if box is None:
            return self._rgb, self._depth
        left, bottom, w, h = box
        self._cam.fixedcamid = cid
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._moving_opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        sky = mujoco.mjtRndFlag.mjRND_SKYBOX
        old_sky = self._scene.flags[sky]
        self._scene.flags[sky] = 0  # the static layer has it
        try:
            mujoco.mjr_render(self._rect, self._scene, self._con)
        finally:
            self._scene.flags[sky] = old_sky
        rgb = np.empty((h, w, 3), dtype=np.uint8)
        depth = np.empty((h, w), dtype=np.float32)
        mujoco.mjr_readPixels(rgb, depth, mujoco.MjrRect(left, bottom, w, h), self._con)
        # reversed Z: a larger buffer value is nearer (metric depth = depth_d / (buffer + depth_c), depth_d > 0)
        out_rgb = self._rgb[bottom:bottom + h, left:left + w]
        out_depth = self._depth[bottom:bottom + h, left:left + w]
        nearer = depth > out_depth
        out_rgb[nearer] = rgb[nearer]
        out_depth[nearer] = depth[nearer]
        return self._rgb, self._depth

    def _static_key(self, data: mujoco.MjData, cid: int) -> np.ndarray:
        """Everything the static layer's pixels depend on that can change between frames:
        the poses of its geoms, the lights and the camera, the model's visual fields a
        caller may edit (colours, materials, sizes, lights, field of view) and the bent
        meshes' version."""
        m, g = self.model, self._static_geoms
        mat = m.geom_matid[g]
        parts = [data.geom_xpos[g], data.geom_xmat[g], m.geom_rgba[g], mat, m.geom_size[g], m.geom_type[g],
                 m.geom_dataid[g], m.mat_rgba, m.mat_emission, m.mat_specular, m.mat_shininess, m.light_active,
                 m.light_diffuse, m.light_ambient, m.light_specular, data.light_xpos, data.light_xdir,
                 data.cam_xpos[cid], data.cam_xmat[cid], m.cam_fovy[cid:cid + 1], m.vis.headlight.ambient,
                 m.vis.headlight.diffuse, m.vis.headlight.specular, [0 if self._bent is None else self._bent.version]]
        return np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in parts])

    def _moving_box(self, data: mujoco.MjData, cid: int) -> tuple[int, int, int, int] | None:
        """GL rectangle (left, bottom, width, height) that holds every moving geom's bounding
        sphere in the image, the whole image if one reaches behind the near plane, None if
        none is in view."""
        g = self._moving_geoms
        if g.size == 0:
            return None
        W, H = self.width, self.height
        r = self.model.geom_rbound[g]
        if np.any(r <= 0):  # a plane: unbounded
            return 0, 0, W, H
        if self.model.cam_projection[cid] != 0 or np.any(self.model.cam_sensorsize[cid] > 0):
            return 0, 0, W, H  # orthographic, or given intrinsics: the box below assumes the fovy pinhole
        R = data.cam_xmat[cid].reshape(3, 3)
        p = (data.geom_xpos[g] - data.cam_xpos[cid]) @ R  # camera axes: x right, y up, looking along −z
        z = -p[:, 2]
        near = self.model.vis.map.znear * self.model.stat.extent
        if np.any(z - r <= near):
            return 0, 0, W, H
        f = 0.5 * H / np.tan(0.5 * np.radians(self.model.cam_fovy[cid]))
        # x/z over the box [x ± r] × [z ± r] that holds the sphere: extremes at its corners
        zs = np.stack([z - r, z + r])
        xs = np.stack([p[:, 0] - r, p[:, 0] + r])
        ys = np.stack([p[:, 1] - r, p[:, 1] + r])
        u = np.concatenate([xs[i] / zs[j] for i in (0, 1) for j in (0, 1)]) * f + 0.5 * W
        v = np.concatenate([ys[i] / zs[j] for i in (0, 1) for j in (0, 1)]) * f + 0.5 * H  # GL rows, bottom up
        pad = 2  # pixel-centre conventions
        left, right = max(0, int(np.floor(u.min())) - pad), min(W, int(np.ceil(u.max())) + pad)
        bottom, top = max(0, int(np.floor(v.min())) - pad), min(H, int(np.ceil(v.max())) + pad)
        if right <= left or top <= bottom:
            return None
        return left, bottom, right - left, top - bottom

    def render_segmentation(
        self, data: mujoco.MjData, camera: str, option: mujoco.MjvOption | None = None
    ) -> np.ndarray:
        """Geom id seen by every pixel (H×W int32), −1 where no geom (MuJoCo's ID-colour pass)."""
        self._sync_meshes(data)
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
