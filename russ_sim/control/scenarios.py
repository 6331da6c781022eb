"""Probe–phantom contact scenarios: press with a desired force, slide along the bumpy skin.

Used by `russ-sim press-slide`, the tests and the control benchmark, so that the
figures they print come from one implementation. Ground truth (MuJoCo contact forces,
the analytic skin) is read here for the metrics only; the controller sees the
joint-torque wrench estimate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np
from scipy.interpolate import RegularGridInterpolator

from russ_sim.control import ControlLoop, ImpedanceGains, Target, probe_contact_wrench
from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.pose import phantom_pose, skin_point
from russ_sim.planning.orientation import probe_down_quat
from russ_sim.scene import SceneConfig, build_model, reset_to_home


@dataclass
class SkinSurface:
    """True (analytic) skin height over a patch of the phantom, sampled at 0.25 mm."""

    phantom: ArmPhantom
    x_range: tuple[float, float]
    y_range: tuple[float, float] = (-0.03, 0.03)
    step: float = 0.00025

    def __post_init__(self) -> None:
        xs = np.arange(self.x_range[0], self.x_range[1] + 1e-12, self.step)
        ys = np.arange(self.y_range[0], self.y_range[1] + 1e-12, self.step)
        self._interp = RegularGridInterpolator((xs, ys), self.phantom.top_height(xs, ys))

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Skin height (m) at phantom-frame points (N, 2)."""
        return self._interp(np.atleast_2d(xy))


def face_skin_gap(
    model: mujoco.MjModel, data: mujoco.MjData, skin: SkinSurface, indentation: float, n: int = 31
) -> float:
    """Smallest signed height (m) of the probe's face line above the true, indented skin.

    ≈ 0 while the face rests on the skin; > 0 when it hovers (e.g. bridging a valley, as a
    convex-hull collision would); < 0 when it sinks below the tissue surface.
    """
    R_ph, p_ph = phantom_pose(model, data)
    sid = model.site("probe").id
    centre = R_ph.T @ (data.site_xpos[sid] - p_ph)
    y_dir = R_ph.T @ data.site_xmat[sid].reshape(3, 3)[:, 1]
    half_aperture = model.geom_size[model.geom("probe_face").id][1]  # capsule half-length
    s = np.linspace(-half_aperture, half_aperture, n)
    pts = centre[None, :] + s[:, None] * y_dir[None, :]
    return float(np.min(pts[:, 2] - (skin.height(pts[:, :2]) + indentation)))


class PressResult(NamedTuple):
    desired_force: float  # N
    force_true: float  # N, MuJoCo contact force along −z_p, mean over the last second
    force_true_std: float  # N
    force_estimated: float  # N, from joint torques, mean over the last second
    wrench_error_rel: float  # |estimate − true| / true (force vector, last second mean)
    indentation: float  # m, tissue surface displacement
    probe_depth: float  # m, face below the undeformed skin
    tissue_stiffness: float  # N/m seen: force / indentation
    sim_time: float  # s of physics simulated


class SlideResult(NamedTuple):
    distance: float  # m
    speed: float  # m/s
    lateral_error_max: float  # m, off the path across the arm
    force_min: float  # N (true contact force, every control step)
    force_max: float  # N
    force_est_min: float
    force_est_max: float
    gap_min: float  # m, face line vs true indented skin, while in contact
    gap_max: float
    contact_fraction: float
    sim_time: float  # s of physics simulated (approach included)
    t: np.ndarray
    force: np.ndarray
    lateral: np.ndarray
    gap: np.ndarray


def _setup(control_hz: float, gains: ImpedanceGains, scene: SceneConfig):
    model = build_model(scene)
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    return model, data, ControlLoop(model, data, gains=gains, control_hz=control_hz)


def approach(loop: ControlLoop, point: np.ndarray, quat: np.ndarray, force: float, hover: float = 0.02) -> None:
    """Move above `point`, then press: target on the skin, desired force on."""
    loop.step(Target(point + [0.0, 0.0, hover], quat, 0.0), n_control=int(1.5 / loop.control_dt))
    loop.step(Target(point, quat, force), n_control=int(1.5 / loop.control_dt))


def press(
    force: float = 5.0,
    station: tuple[float, float] = (0.0, 0.0),
    hold: float = 2.0,
    control_hz: float = 100.0,
    gains: ImpedanceGains = ImpedanceGains(),
    scene: SceneConfig = SceneConfig(),
) -> PressResult:
    """Press the probe on the skin at phantom (x, y) = `station` with `force` newtons."""
    model, data, loop = _setup(control_hz, gains, scene)
    phantom = ArmPhantom()
    R_ph, p_ph = phantom_pose(model, data)
    quat = probe_down_quat(R_ph)
    point = skin_point(phantom, R_ph, p_ph, *station)
    approach(loop, point, quat, force)
    n = int(hold / loop.control_dt)
    last = int(1.0 / loop.control_dt)
    f_true = np.zeros((n, 3))
    f_est = np.zeros((n, 3))
    for k in range(n):
        s = loop.step(Target(point, quat, force))
        R_p = data.site_xmat[loop.index.site].reshape(3, 3)
        f_true[k] = R_p.T @ probe_contact_wrench(model, data)
        f_est[k] = s.wrench.wrench_probe[:3]
    ft, fe = f_true[-last:], f_est[-last:]
    indent = -float(data.qpos[model.jnt_qposadr[model.joint("tissue_indentation").id]])
    skin_z = point[2]
    depth = skin_z - float(data.site_xpos[loop.index.site][2])
    true_mean = -ft[:, 2].mean()
    return PressResult(
        desired_force=force,
        force_true=float(true_mean),
        force_true_std=float(ft[:, 2].std()),
        force_estimated=float(-fe[:, 2].mean()),
        wrench_error_rel=float(np.linalg.norm(fe.mean(0) - ft.mean(0)) / max(np.linalg.norm(ft.mean(0)), 1e-9)),
        indentation=indent,
        probe_depth=depth,
        tissue_stiffness=float(true_mean / indent) if indent > 1e-6 else float("nan"),
        sim_time=float(data.time),
    )


def slide(
    distance: float = 0.10,
    speed: float = 0.01,
    force: float = 5.0,
    start: tuple[float, float] = (-0.05, 0.0),
    control_hz: float = 100.0,
    gains: ImpedanceGains = ImpedanceGains(),
    scene: SceneConfig = SceneConfig(),
) -> SlideResult:
    """Slide `distance` metres along the arm (phantom +x) at `speed` with `force` newtons."""
    if not (0 < speed <= 0.1 and 0 < distance <= 0.4):
        raise ValueError(f"speed must be in (0, 0.1] m/s and distance in (0, 0.4] m, got {speed}, {distance}")
    model, data, loop = _setup(control_hz, gains, scene)
    phantom = ArmPhantom()
    R_ph, p_ph = phantom_pose(model, data)
    quat = probe_down_quat(R_ph)
    x0, y0 = start
    skin = SkinSurface(phantom, (x0 - 0.02, x0 + distance + 0.02), (y0 - 0.03, y0 + 0.03))
    approach(loop, skin_point(phantom, R_ph, p_ph, x0, y0), quat, force)
    j_ind = model.jnt_qposadr[model.joint("tissue_indentation").id]
    n = int(round(distance / speed / loop.control_dt))
    v_world = np.r_[R_ph @ np.array([speed, 0.0, 0.0]), 0.0, 0.0, 0.0]
    t = np.arange(n + 1) * loop.control_dt
    F = np.zeros(n + 1)
    F_est = np.zeros(n + 1)
    lat = np.zeros(n + 1)
    gap = np.zeros(n + 1)
    for k in range(n + 1):
        x = x0 + speed * t[k]
        s = loop.step(Target(skin_point(phantom, R_ph, p_ph, x, y0), quat, force, v_world))
        R_p = data.site_xmat[loop.index.site].reshape(3, 3)
        F[k] = -(R_p.T @ probe_contact_wrench(model, data))[2]
        F_est[k] = s.wrench.contact_force
        lat[k] = (R_ph.T @ (data.site_xpos[loop.index.site] - p_ph))[1] - y0
        gap[k] = face_skin_gap(model, data, skin, float(data.qpos[j_ind]))
    contact = F > gains.contact_threshold
    return SlideResult(
        distance=distance, speed=speed,
        lateral_error_max=float(np.abs(lat).max()),
        force_min=float(F.min()), force_max=float(F.max()),
        force_est_min=float(F_est.min()), force_est_max=float(F_est.max()),
        gap_min=float(gap[contact].min()) if contact.any() else float("nan"),
        gap_max=float(gap[contact].max()) if contact.any() else float("nan"),
        contact_fraction=float(contact.mean()),
        sim_time=float(data.time),
        t=t, force=F, lateral=lat, gap=gap,
    )
