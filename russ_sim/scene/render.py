"""Offscreen rendering with one clear error when no OpenGL backend loads."""

from __future__ import annotations

import os

import mujoco


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A `mujoco.Renderer`; raises RuntimeError naming the backends to try if GL fails."""
    if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
        raise ValueError(
            f"render size {width}x{height} exceeds the scene's offscreen buffer "
            f"{model.vis.global_.offwidth}x{model.vis.global_.offheight} (envs/scene.xml <global offwidth/offheight>)"
        )
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # GL context creation fails in backend-specific ways
        backend = os.environ.get("MUJOCO_GL", "(default)")
        from mujoco.rendering.classic import gl_context

        chosen = getattr(gl_context, "_MUJOCO_GL", None)  # what mujoco read when it was imported
        if chosen is not None and chosen != os.environ.get("MUJOCO_GL", "").lower():
            raise RuntimeError(
                f"mujoco was imported before russ_sim picked MUJOCO_GL={backend} and uses "
                f"'{chosen or 'glfw'}' ({exc}). Import russ_sim before mujoco, or set MUJOCO_GL=egl in the environment."
            ) from exc
        raise RuntimeError(
            f"No OpenGL backend could be loaded for offscreen rendering (MUJOCO_GL={backend}: {exc}). "
            "Set MUJOCO_GL=egl (Mesa/NVIDIA EGL, no display needed), MUJOCO_GL=osmesa (software), "
            "or MUJOCO_GL=glfw with a display; on Debian install libegl1 and libgl1."
        ) from exc
