"""Planning: artery centerline, scan path on the skin, probe poses, trajectory update by T_mc."""

from russ_sim.planning.reach import elbow_angle, reachable
from russ_sim.planning.trajectory import (
    K_ST,
    Trajectory,
    centerline,
    bend_trajectory,
    map_trajectory,
    plan_trajectory,
    probe_rotations,
    project_to_skin,
    skin_normals,
)

__all__ = ["K_ST", "Trajectory", "bend_trajectory", "centerline", "elbow_angle", "map_trajectory", "plan_trajectory", "probe_rotations",
           "project_to_skin", "reachable", "skin_normals"]
