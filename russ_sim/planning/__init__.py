"""Planning: artery centerline, scan path on the skin, probe poses, trajectory update by T_mc."""

from russ_sim.planning.trajectory import (
    K_ST,
    Trajectory,
    centerline,
    map_trajectory,
    plan_trajectory,
    probe_rotations,
    project_to_skin,
    skin_normals,
)

__all__ = ["K_ST", "Trajectory", "centerline", "map_trajectory", "plan_trajectory", "probe_rotations",
           "project_to_skin", "skin_normals"]
