"""Tracked frames → 3-D volume; stitching the sweeps before and after a move (Eq. 8–9)."""

from russ_sim.compounding.frames import TrackedFrame, frame_points, pixel_to_probe, vessel_centroid_px
from russ_sim.compounding.stitch import (
    STITCH_METHODS,
    fine_adjustment,
    junction_gap,
    offsets_from_centerline,
    registration_poses,
    vessel_points,
)
from russ_sim.compounding.volume import Volume, compound, write_nrrd

__all__ = [
    "TrackedFrame", "frame_points", "pixel_to_probe", "vessel_centroid_px",
    "STITCH_METHODS", "fine_adjustment", "junction_gap", "offsets_from_centerline", "registration_poses",
    "vessel_points", "Volume", "compound", "write_nrrd",
]
