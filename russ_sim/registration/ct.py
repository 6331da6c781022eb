"""CT → camera registration (Sec. III-A step 2): the skin template onto the live cloud.

(ours) The partial camera cloud is registered onto the complete template and the result
inverted: every camera point then has a true counterpart, while template points on the
hidden side would have none. The transform is the paper's T^c_ct composed with the
hand–eye estimate, i.e. T_base_ct (the camera cloud is already in {b}).
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import numpy as np

from russ_sim.registration.align import (
    RegistrationConfig,
    RegistrationResult,
    align_prepared,
    failure,
    prepare,
)
from russ_sim.registration.clouds import CameraCloud, TemplateCloud, skin_template
from russ_sim.transforms import invert

# The phantom lies on the table: a hypothesis tilting its vertical by more than this is a
# symmetric false optimum (upside down, rolled about its axis).
# clean_rmse: correct registrations of the default (5-frame, noisy) camera cloud end at
# 0.37–0.52 mm, whole or cropped; wrong ones (slid along the arm, flipped) at 1.15–1.38 mm.
# min_axis_margin: correct ones kept a score margin >= 0.28 over any pose elsewhere along
# the arm's axis, a 40 % crop slid 216 mm 0.017 (`russ-sim sweep icp-crop --episodes 40`).
CT_CONFIG = RegistrationConfig(max_tilt_deg=20.0, min_fitness=0.6, max_rmse=0.002, icp_distances=(0.010, 0.005, 0.003),
                               clean_rmse=0.45e-3, max_rmse_ratio=2.5, min_axis_margin=0.1)


class CTRegistration(NamedTuple):
    T_base_ct: np.ndarray  # (4, 4) CT (phantom) frame → base
    result: RegistrationResult  # camera cloud → template; rmse_history per ICP iteration


def register_ct(cloud: CameraCloud, template: TemplateCloud | None = None,
                config: RegistrationConfig = CT_CONFIG) -> CTRegistration:
    """Align the CT skin template with a camera cloud (in {b}); ICP residual per iteration kept."""
    template = template if template is not None else skin_template()
    if len(cloud.points) < 30:
        return CTRegistration(np.eye(4), failure(f"camera cloud has {len(cloud.points)} points; need 30"))
    source = prepare(cloud.points, config, viewpoint=cloud.viewpoint)
    target = prepare(template.points, config, normals=template.normals)
    result = align_prepared(source, target, config, record=True)
    return CTRegistration(invert(result.T_target_source), result)


def crop_config(config: RegistrationConfig = CT_CONFIG) -> RegistrationConfig:
    """More hypotheses for occluded (cropped) clouds: fewer features, weaker cues along the arm."""
    return replace(config, ransac_hypotheses=6, upright_candidates=8)
