"""What the pipeline sees: RGB-D camera (B-mode and confidence maps to come)."""

from russ_sim.sensors.camera import SEG_CLASSES, CameraConfig, RGBDCamera, RGBDFrame, depth_to_points

__all__ = ["SEG_CLASSES", "CameraConfig", "RGBDCamera", "RGBDFrame", "depth_to_points"]
