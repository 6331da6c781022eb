"""Perception (inference only): arm segmentation (UNet-VGG16), Dice motion trigger (Eq. 6),
B-mode vessel segmentation (U-Net with GroupNorm). Training lives in russ_sim.training."""

from russ_sim.perception.checkpoint import CheckpointError
from russ_sim.perception.dice import dice
from russ_sim.perception.motion import MotionCheck, MotionTrigger, MotionTriggerConfig
from russ_sim.perception.segmenter import BACKENDS, VARIANTS, SegmentationMasks, load_arm_segmenter
from russ_sim.perception.vessel import load_vessel_segmenter, vessel_centroid

__all__ = [
    "BACKENDS", "VARIANTS", "CheckpointError", "MotionCheck", "MotionTrigger", "MotionTriggerConfig",
    "SegmentationMasks", "dice", "load_arm_segmenter", "load_vessel_segmenter", "vessel_centroid",
]
