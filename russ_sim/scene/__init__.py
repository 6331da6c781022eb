"""Compose the MuJoCo scene: robot + probe + table + phantom + camera + marker."""

from russ_sim.scene.compose import PARK_JOINT1, SceneConfig, build_model, build_spec, park_robot, reset_to_home

__all__ = ["PARK_JOINT1", "SceneConfig", "build_model", "build_spec", "park_robot", "reset_to_home"]
