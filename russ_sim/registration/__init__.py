"""Registration: point clouds from masks, CT→camera and before→after alignment, ArUco e_mc, hand–eye.

`register_clouds(source, target, *, global_init=True)` is the contract function
(docs/registration.md): persistent multiscale FPFH + RANSAC, then ICP.
"""

from russ_sim.registration.align import (
    RegistrationConfig,
    RegistrationResult,
    register_clouds,
)
from russ_sim.registration.clouds import (
    CameraCloud,
    CameraCloudConfig,
    TemplateCloud,
    artery_template,
    REGISTRATION_FRAMES,
    average_depth,
    camera_cloud,
    skin_template,
)
from russ_sim.registration.crops import PAPER_CROPS, crop_principal
from russ_sim.registration.ct import CTRegistration, register_ct
from russ_sim.registration.handeye import HandEyeResult, calibrate, calibrate_in_twin
from russ_sim.registration.marker import (
    MarkerDetection,
    detect_marker,
    e_mc,
    should_resume,
)
from russ_sim.registration.motion import MotionEstimate, reregister
from russ_sim.registration.scenes import (
    Chessboard,
    chessboard_spec,
)

__all__ = [
    "PAPER_CROPS",
    "CTRegistration",
    "CameraCloud",
    "CameraCloudConfig",
    "Chessboard",
    "HandEyeResult",
    "MarkerDetection",
    "MotionEstimate",
    "RegistrationConfig",
    "RegistrationResult",
    "TemplateCloud",
    "artery_template",
    "calibrate",
    "calibrate_in_twin",
    "REGISTRATION_FRAMES",
    "average_depth",
    "camera_cloud",
    "chessboard_spec",
    "crop_principal",
    "detect_marker",
    "e_mc",
    "register_clouds",
    "register_ct",
    "reregister",
    "should_resume",
    "skin_template",
]
