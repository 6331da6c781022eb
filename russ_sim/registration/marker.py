"""ArUco marker on the phantom's board and the motion-compensation error e_mc (Eq. 7).

The marker (DICT_6X6_250, id 7, 40 mm; `assets/arm_phantom/phantom.json`) is detected
with `cv2.aruco` in the colour image and its pose solved with `cv2.solvePnP`
(SOLVEPNP_IPPE_SQUARE, the square's corner order). At ~1 m a 40 mm square pins its
distance down only to several mm, so the position is refined with depth: the ray through
the marker centre (the crossing of its diagonals, invariant under perspective) meets the
plane fitted to the depth pixels inside the marker. P_ar is then moved into {b} with the
hand–eye estimate. The marker needs ≥ ~30 px across: the Kinect's 2048×1536 colour mode
sees it at ~45 px at the default phantom pose, 512×384 at ~11 px (too few).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from russ_sim.phantom.files import phantom_meta
from russ_sim.registration.clouds import rays_on_depth_plane
from russ_sim.transforms import apply

RESUME_THRESHOLD = 0.01  # m: resume the sweep when e_mc < 1 cm (Sec. III-C)


class MarkerDetection(NamedTuple):
    position_base: np.ndarray  # (3,) m, marker centre P_ar in {b}
    position_camera: np.ndarray  # (3,) m, in {c}
    position_pnp_camera: np.ndarray  # (3,) m, solvePnP alone (before the depth refinement)
    rotation_camera: np.ndarray  # (3, 3) marker axes in {c} from solvePnP
    corners_px: np.ndarray  # (4, 2) TL, TR, BR, BL


def _marker_spec() -> tuple[int, int, float]:
    meta = phantom_meta()["marker"]
    name = meta["dictionary"]
    if not hasattr(cv2.aruco, name):
        raise ValueError(f"phantom.json names ArUco dictionary {name!r}, which cv2.aruco does not know")
    return getattr(cv2.aruco, name), int(meta["id"]), float(meta["size_m"])


def detect_marker(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_base_camera: np.ndarray) -> MarkerDetection:
    """Find the phantom's marker and its centre in {c} and {b}.

    Raises ValueError if the marker is not visible (not detected, or no valid depth on it).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth.shape} must match the colour image {rgb.shape[:2]} (registered)")
    dictionary, marker_id, size = _marker_spec()
    params = cv2.aruco.DetectorParameters()
    # Corners refined on the marker's contour: the marker centre in {b} was 0.67 mm from the
    # true one on average without refinement, 0.42 mm with CORNER_REFINE_SUBPIX and 0.22 mm
    # with this (seven poses of the 1536×1152 still, measured on the twin).
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(dictionary), params)
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    ids = np.asarray(ids).ravel() if ids is not None else np.zeros(0, int)
    if marker_id not in ids:
        raise ValueError(f"ArUco marker id {marker_id} not visible (found ids {ids.tolist()}); "
                         "it needs ~30 px across: use the 2048x1536 colour mode and keep it in view")
    quad = np.asarray(corners[int(np.flatnonzero(ids == marker_id)[0])], dtype=np.float64).reshape(4, 2)
    h = size / 2
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    ok, rvec, tvec = cv2.solvePnP(obj, quad, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("solvePnP found no pose for the detected marker")
    R = cv2.Rodrigues(rvec)[0]
    # Centre pixel: crossing of the diagonals TL–BR and TR–BL.
    a, b, c, d = quad
    A = np.column_stack([c - a, -(d - b)])
    s = np.linalg.solve(A, b - a)[0]
    centre_px = a + s * (c - a)
    position_cam = _depth_refined(centre_px, quad, depth, K)
    return MarkerDetection(apply(T_base_camera, position_cam[None])[0], position_cam, tvec.ravel(), R, quad)


def _depth_refined(centre_px: np.ndarray, quad: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Ray through `centre_px` meets the plane fitted (RANSAC) to the depth inside the quad,
    shrunk by 20 % towards its centre to stay off the marker's edge pixels."""
    inner = centre_px + 0.8 * (quad - centre_px)
    return rays_on_depth_plane(centre_px, np.rint(inner).astype(np.int32), depth, K, "marker", 20, 0.003, 200)[0]


def e_mc(p_before: np.ndarray, p_after: np.ndarray, T_mc: np.ndarray) -> float:
    """Eq. 7: e_mc = ‖P'_ar − (R_mc P_ar + V_mc)‖ in metres (all in {b})."""
    p_before = np.asarray(p_before, float).reshape(3)
    p_after = np.asarray(p_after, float).reshape(3)
    return float(np.linalg.norm(p_after - (T_mc[:3, :3] @ p_before + T_mc[:3, 3])))


def should_resume(error: float) -> bool:
    """Resume the sweep after the move only when e_mc < 1 cm; otherwise end it."""
    return bool(error < RESUME_THRESHOLD)
