"""Compose the MuJoCo scene: robot + probe + table + phantom + camera + marker."""

from russ_sim.scene.compose import SceneConfig, build_model, build_spec, reset_to_home

__all__ = ["SceneConfig", "build_model", "build_spec", "reset_to_home"]
