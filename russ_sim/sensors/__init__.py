"""What the pipeline sees: RGB-D camera, synthetic B-mode, confidence maps."""

from russ_sim.sensors.camera import SEG_CLASSES, CameraConfig, RGBDCamera, RGBDFrame, depth_to_points
from russ_sim.sensors.confidence import CorrectionAngle, confidence_map, correction_angle
from russ_sim.sensors.ultrasound import BModeFrame, UltrasoundConfig, UltrasoundProbe

__all__ = [
    "SEG_CLASSES", "CameraConfig", "RGBDCamera", "RGBDFrame", "depth_to_points",
    "CorrectionAngle", "confidence_map", "correction_angle",
    "BModeFrame", "UltrasoundConfig", "UltrasoundProbe",
]
