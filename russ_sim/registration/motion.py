"""Re-registration after a phantom move (Sec. III-C): T_mc from camera clouds before and after.

(ours) Both clouds are registered onto the CT skin template and
T_mc = T_base_ct(after) · T_base_ct(before)⁻¹. Registering the two partial camera views
onto each other directly (the paper's way, `register_clouds(before, after)`) is biased
when a rotation of up to 80° changes which side of the arm the camera sees; through the
complete template each view has a true counterpart for every point.

Global initialisation for the move: the phantom slides on the table, so the after-cloud
and the template both stand upright and `align.upright_hypotheses` proposes their
alignment from the footprint axes (both flips, shifts along the arm: after a large turn
the camera may see only part of it); the best few are refined by a coarse ICP. If the
result fails the checks (overlap, residual, ambiguity along the arm's axis; `align`),
persistent-FPFH RANSAC takes over.
Only the template pose found for the before-cloud enters here, not the before-cloud itself.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import numpy as np

from russ_sim.registration.align import (
    Prepared,
    RegistrationConfig,
    RegistrationResult,
    align_prepared,
    failure,
    prepare,
)
from russ_sim.registration.clouds import CameraCloud, TemplateCloud, skin_template
from russ_sim.registration.ct import CT_CONFIG
from russ_sim.transforms import invert

MOTION_CONFIG = replace(CT_CONFIG, icp_distances=(0.02, 0.008, 0.003), icp_iterations=30, icp_relative=1e-5)


class MotionEstimate(NamedTuple):
    T_mc: np.ndarray  # (4, 4) phantom motion in {b}: after = T_mc · before
    T_base_ct: np.ndarray  # (4, 4) template pose after the move
    result: RegistrationResult  # after-cloud → template
    used_fallback: bool  # True if the planar initialisation failed and RANSAC ran


_TEMPLATES: dict[tuple[int, RegistrationConfig], tuple[TemplateCloud, Prepared]] = {}


def _prepared_template(template: TemplateCloud, config: RegistrationConfig) -> Prepared:
    """The template's normals, voxel grid and features, computed once per template."""
    key = (id(template.points), config)
    hit = _TEMPLATES.get(key)
    if hit is None or hit[0] is not template:
        _TEMPLATES.clear()
        hit = (template, prepare(template.points, config, normals=template.normals))
        _TEMPLATES[key] = hit
    return hit[1]


def reregister(
    after: CameraCloud,
    T_base_ct_before: np.ndarray,
    template: TemplateCloud | None = None,
    config: RegistrationConfig = MOTION_CONFIG,
) -> MotionEstimate:
    """T_mc of the phantom from the camera cloud after the move (in {b}).

    T_base_ct_before: the template pose found for the cloud before the move (by
    `ct.register_ct` or a previous call). A failed estimate has `result.success` False
    and a `reason`.
    """
    template = template if template is not None else skin_template()
    if len(after.points) < 30:
        return MotionEstimate(np.eye(4), np.eye(4), failure(f"the after-move cloud has {len(after.points)} points; need 30"), False)
    target = _prepared_template(template, config)
    # Fast path: upright hypotheses only (no features); RANSAC on persistent features if it fails.
    source = prepare(after.points, config, viewpoint=after.viewpoint, features=False)
    result = align_prepared(source, target, replace(config, ransac_hypotheses=0))
    used_fallback = False
    if not result.success:
        source = prepare(after.points, config, viewpoint=after.viewpoint)
        result = align_prepared(source, target, replace(config, upright_search=False))
        used_fallback = True
    T_base_ct = invert(result.T_target_source)
    return MotionEstimate(T_base_ct @ invert(T_base_ct_before), T_base_ct, result, used_fallback)
