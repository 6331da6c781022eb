"""Error profiles of the sensors and the robot: what real devices add beyond the random noise.

`error_profile: ideal | realistic` in the task config picks every source's value from
`PROFILES`; a source's own setting (e.g. `depth_bias_mm`) overrides the profile, so
`--set depth_bias_mm=0` switches that source off alone. The pipeline never reads these:
the sensors and the robot (ScanEnv, the hand–eye scene) apply them, and the pipeline copes
with what it is given.

| source | setting | realistic | unit | source of the value |
|---|---|---|---|---|
| Kinect systematic depth error | `depth_bias_mm` | 3.0 | mm RMS at 1 m | Microsoft's Azure Kinect spec: systematic error < 11 mm + 0.1 % of the distance (15–95 % reflectivity), confirmed up to 3.5 m by Tölgyessy et al., Sensors 21(2):413, 2021; its spatial pattern, a "cone" growing away from the optical axis and with distance: Kurillo et al., Sensors 22(7):2469, 2022 |
| probe calibration | `probe_calibration_mm` | 1.0 | mm | freehand cross-wire calibration reproducibility 1.50 ± 1.08 mm (J. Healthcare Eng. 2018:9314626, Table 1); automatic N-wire calibration < 0.6 mm (Sensors 25(16):5104, 2025) |
| robot joint zero offsets | `joint_offset_deg` | 0.5 | deg RMS per joint | uncalibrated cobot kinematics (Franka, KUKA): mean absolute error of the order of 10 mm (MUKCa, arXiv:2503.12584); 0.5° per joint gives 11.6 mm |
| depth noise by incidence angle | `depth_incidence` | true | — | ToF range error ∝ 1 / returned amplitude (Lange & Seitz, IEEE JQE 37(3):390, 2001); a matte surface returns ∝ cos θ |
| flying pixels | `depth_flying_pixels` | 0.1 | share of edge pixels | the depth engine invalidates mixed edge pixels (Azure Kinect DK depth-camera docs); the share it misses is unpublished: our choice |
| multipath | `depth_multipath_mm` | 3.0 | mm | excluded from the < 11 mm systematic bound, partly invalidated (Azure Kinect DK docs); ToF overestimates in concave corners (Corti et al., RAS 2016, Kinect v2); magnitude unpublished: our choice |
| colour-to-depth extrinsic | `rgb_extrinsic_deg` | 0.2 | deg RMS per axis | Azure Kinect depth-to-colour alignment error < 7.8 px mean (Orbbec's Femto Bolt comparison; colour resolution not stated); no Microsoft tolerance: our choice (~5.5 px at 1080p) |
| colour exposure (motion blur) | `rgb_exposure_ms` | 33.33 | ms | the Azure Kinect SDK's exposure table caps the colour exposure at the frame period, 33.33 ms at 30 fps (also its default manual value); auto exposure indoors runs near the cap (our reading) |
| robot link geometry | `link_length_mm` | 0.5 | mm RMS per component | link-length deviations of 0.5–3 mm in calibration studies (J. Sensors 2022:2815164, Table 2, simulated); the low end, as the joint offsets already make MUKCa's ~10 mm |
| joint torque sensor offset / noise | `torque_offset_nm` / `torque_noise_nm` | 0.3 / 0.1 | N·m | no published accuracy found; users report the iiwa's force estimate several newtons off (IFL-CAMP/iiwa_stack #293): our choice, a 1.8 N mean force bias at home |

The probe calibration's error is a fixed offset of the probe frame the robot reports poses
in (and is commanded in) from the true one, in a direction drawn per device; its size lies
between the two calibrations' figures. The depth field's realistic amplitude is a choice inside the spec's bound (12 mm at 1 m), at a quarter of
it: the published evaluations give the bound and the pattern, not a typical device's
field, and a device within spec may sit anywhere below it.
"""

from __future__ import annotations

import numpy as np

from russ_sim.config import DEPTH_BIAS_LIMIT_MM, ERROR_PROFILES

FLYING_PIXELS = 0.1  # share of depth-edge pixels the depth engine misses as flying pixels (our choice: see the table)
JOINT_OFFSET_DEG = 0.5  # RMS zero-offset error per joint of an uncalibrated arm (see the table)
MULTIPATH_MM = 3.0  # depth read too far at a concave junction (our choice: see the table)

RGB_EXTRINSIC_DEG = 0.2  # RMS per axis of the colour-to-depth extrinsic's rotation error (see the table)
RGB_EXPOSURE_MS = 33.33  # colour exposure: the Azure Kinect SDK's longest at 30 fps (see the table)
LINK_LENGTH_MM = 0.5  # RMS error per component of each link frame offset in the robot's model (see the table)
TORQUE_OFFSET_NM = 0.3  # RMS offset of a joint torque sensor (see the table)
TORQUE_NOISE_NM = 0.1  # std of a joint torque sensor's noise per read (see the table)

PROFILES: dict[str, dict[str, float]] = {
    "ideal": {"depth_bias_mm": 0.0, "probe_calibration_mm": 0.0, "depth_incidence": False,
              "depth_flying_pixels": 0.0, "depth_multipath_mm": 0.0, "rgb_extrinsic_deg": 0.0, "rgb_exposure_ms": 0.0,
              "joint_offset_deg": 0.0,
              "link_length_mm": 0.0, "torque_offset_nm": 0.0, "torque_noise_nm": 0.0},
    "realistic": {"depth_bias_mm": 3.0, "probe_calibration_mm": 1.0, "depth_incidence": True,
                  "depth_flying_pixels": FLYING_PIXELS, "depth_multipath_mm": MULTIPATH_MM,
                  "rgb_extrinsic_deg": RGB_EXTRINSIC_DEG, "rgb_exposure_ms": RGB_EXPOSURE_MS, "joint_offset_deg": JOINT_OFFSET_DEG, "link_length_mm": LINK_LENGTH_MM,
                  "torque_offset_nm": TORQUE_OFFSET_NM, "torque_noise_nm": TORQUE_NOISE_NM},
}
CAMERA_SOURCES = ("depth_bias_mm", "depth_incidence", "depth_flying_pixels", "depth_multipath_mm", "rgb_extrinsic_deg",
                  "rgb_exposure_ms")
SOURCES = tuple(PROFILES["ideal"])

# The field is a sum of a radial term (the cone) and a few smooth random modes, drawn per
# device and evaluated at each pixel's viewing direction: every camera of one device (the
# 512×384 stream, the full-resolution still, the hand–eye views) sees the same field.
_MODES = 6
_REFERENCE_GRID = (96, 72)  # directions over the depth field of view on which the field has unit RMS


def _field(tx: np.ndarray, ty: np.ndarray, device_seed: int, tilt_deg: float) -> np.ndarray:
    """The device's unnormalised field at viewing directions (tan of the angles in the colour
    camera's axes; the depth camera looks `tilt_deg` further down)."""
    rng = np.random.default_rng([int(device_seed), 0x5B1A5])
    ty = np.tan(np.arctan(ty) - np.radians(tilt_deg))  # in the depth camera's axes
    r2 = tx**2 + ty**2
    f = 0.8 * rng.choice((-1.0, 1.0)) * r2 / 0.6  # grows away from the axis (0.6: r² at the field's corners)
    for _ in range(_MODES):
        k = rng.uniform(0.6, 2.0) * np.pi  # one to three half-waves across the ~1.5-wide field
        ang = rng.uniform(0, np.pi)
        f = f + rng.normal(0, 0.5) * np.cos(k * (np.cos(ang) * tx + np.sin(ang) * ty) + rng.uniform(0, 2 * np.pi))
    return f


def _directions_in_fov(fov_deg: tuple[float, float], tilt_deg: float, n: tuple[int, int]):
    ax = np.radians(np.linspace(-fov_deg[0] / 2, fov_deg[0] / 2, n[0]))
    ay = np.radians(np.linspace(-fov_deg[1] / 2, fov_deg[1] / 2, n[1]) + tilt_deg)
    return np.meshgrid(np.tan(ax), np.tan(ay))


def depth_bias_field(K: np.ndarray, width: int, height: int, rms_mm: float, device_seed: int,
                     tilt_deg: float = 6.0, fov_deg: tuple[float, float] = (75.0, 65.0)) -> np.ndarray:
    """(height, width) float32: each pixel's relative systematic depth error (the measured
    depth is z·(1 + b)), with RMS `rms_mm` at 1 m over the depth camera's field of view."""
    if not (0 <= rms_mm <= DEPTH_BIAS_LIMIT_MM):
        raise ValueError(f"rms_mm must be in [0, {DEPTH_BIAS_LIMIT_MM}] mm (the Kinect spec's bound), got {rms_mm}")
    gx, gy = _directions_in_fov(fov_deg, tilt_deg, _REFERENCE_GRID)
    scale = 1e-3 * rms_mm / float(np.sqrt(np.mean(_field(gx, gy, device_seed, tilt_deg) ** 2)))
    u = np.arange(width)
    v = np.arange(height)
    tx, ty = np.meshgrid((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
    return (scale * _field(tx, ty, device_seed, tilt_deg)).astype(np.float32)


def resolved(config, name: str):
    """A source's value for `config`: its own setting if given, else its profile's."""
    own = getattr(config, name)
    value = PROFILES[config.error_profile][name] if own is None else own
    return bool(value) if isinstance(PROFILES["ideal"][name], bool) else float(value)


def camera_errors(config) -> dict:
    """CameraConfig keyword arguments of `config`'s device errors (every camera of the device)."""
    return {**{name: resolved(config, name) for name in CAMERA_SOURCES}, "device_seed": int(config.device_seed)}


def extrinsic_rotation(rms_deg: float, device_seed: int) -> np.ndarray:
    """(3, 3) the device's colour-to-depth extrinsic rotation error: a rotation vector with
    `rms_deg` RMS per axis, fixed per device."""
    from scipy.spatial.transform import Rotation

    w = np.radians(rms_deg) * np.random.default_rng([int(device_seed), 0xE7E7]).normal(size=3)
    return Rotation.from_rotvec(w).as_matrix()


def probe_calibration_offset(config) -> np.ndarray:
    """(3,) m: where the robot's probe frame (its tool calibration) sits in the true probe
    frame; a fixed direction per device, the profile's size (zeros: exact)."""
    mm = resolved(config, "probe_calibration_mm")
    if mm == 0:
        return np.zeros(3)
    d = np.random.default_rng([int(config.device_seed), 0xCA11B]).normal(size=3)
    return 1e-3 * mm * d / np.linalg.norm(d)


def joint_offsets(config) -> np.ndarray:
    """(7,) rad: the zero-offset errors of the robot's joint encoders (measured angle − true
    angle), drawn per device with the profile's RMS (zeros: exact kinematics)."""
    deg = resolved(config, "joint_offset_deg")
    if deg == 0:
        return np.zeros(7)
    return np.radians(deg) * np.random.default_rng([int(config.device_seed), 0x10147]).normal(size=7)


ROBOT_LINKS = ("link1", "link2", "link3", "link4", "link5", "link6", "link7", "probe_holder")  # frames whose offsets the model carries


def link_errors(config) -> np.ndarray:
    """(8, 3) m: the errors of the robot model's link frame offsets (each link's origin in
    its parent's frame, `ROBOT_LINKS`; the last is the flange), drawn per device with the
    profile's RMS per component (zeros: the nominal geometry is the true one)."""
    mm = resolved(config, "link_length_mm")
    if mm == 0:
        return np.zeros((len(ROBOT_LINKS), 3))
    return 1e-3 * mm * np.random.default_rng([int(config.device_seed), 0x11A4]).normal(size=(len(ROBOT_LINKS), 3))


class RobotKinematics:
    """The robot's own kinematics: forward kinematics of the angles its encoders read (true +
    `joint_offsets`) on the link geometry its model holds (nominal + `link_errors`), where
    the twin's physics runs on the true ones. With neither error it is the true FK."""

    def __init__(self, model, joint_offsets: np.ndarray | None = None, link_errors: np.ndarray | None = None) -> None:
        import copy

        import mujoco

        self._mj = mujoco
        self.joint_offsets = None if joint_offsets is None or not np.any(joint_offsets) else np.asarray(joint_offsets, float)
        has_links = link_errors is not None and np.any(link_errors)
        self.exact = self.joint_offsets is None and not has_links
        self.model = copy.deepcopy(model) if has_links else model
        if has_links:
            for name, e in zip(ROBOT_LINKS, np.asarray(link_errors, float)):
                self.model.body_pos[self.model.body(name).id] += e
        self.data = mujoco.MjData(self.model)
        self._qadr = np.array([model.joint(f"joint{i}").qposadr[0] for i in range(1, 8)])

    def read_angles(self, qpos: np.ndarray) -> np.ndarray:
        """(7,) what the encoders read at the true configuration `qpos`."""
        q = np.asarray(qpos)[self._qadr].copy()
        return q if self.joint_offsets is None else q + self.joint_offsets

    def site_pose(self, data, site: int) -> tuple[np.ndarray, np.ndarray]:
        """(position, rotation) of `site` in {b} as the robot computes it at `data`'s true state."""
        if self.exact:
            return data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()
        b = self.data
        b.qpos[:] = data.qpos
        b.qpos[self._qadr] = self.read_angles(data.qpos)
        self._mj.mj_kinematics(self.model, b)
        return b.site_xpos[site].copy(), b.site_xmat[site].reshape(3, 3).copy()

    def site_jacobian(self, data, site: int) -> tuple[np.ndarray, np.ndarray]:
        """((6, nv) Jacobian [linear; angular] of `site` in {b}, its rotation) as the robot
        computes them at `data`'s true state: what its wrench estimate maps joint torques with."""
        if self.exact:
            jac = np.zeros((6, self.model.nv))
            self._mj.mj_jacSite(self.model, data, jac[:3], jac[3:], site)
            return jac, data.site_xmat[site].reshape(3, 3).copy()
        b = self.data
        b.qpos[:] = data.qpos
        b.qpos[self._qadr] = self.read_angles(data.qpos)
        self._mj.mj_kinematics(self.model, b)
        self._mj.mj_comPos(self.model, b)
        jac = np.zeros((6, self.model.nv))
        self._mj.mj_jacSite(self.model, b, jac[:3], jac[3:], site)
        return jac, b.site_xmat[site].reshape(3, 3).copy()


class TorqueSensorError:
    """What the joint torque sensors add to the true torque: a fixed offset per joint (drawn per
    device) and white noise on every read (drawn from the episode's generator)."""

    def __init__(self, offset_nm: np.ndarray, noise_nm: float, rng: np.random.Generator) -> None:
        self.offset = np.asarray(offset_nm, float)
        self.noise = float(noise_nm)
        self.rng = rng

    def __call__(self, tau: np.ndarray) -> None:
        """Adds the error to the (7,) readings `tau` in place."""
        tau += self.offset
        if self.noise:
            tau += self.noise * self.rng.standard_normal(7)


def torque_sensor_error(config, rng: np.random.Generator) -> TorqueSensorError | None:
    """The device's torque-sensor error for `config` (None: exact sensors); `rng`: the episode's
    generator for the noise."""
    offset, noise = resolved(config, "torque_offset_nm"), resolved(config, "torque_noise_nm")
    if offset == 0 and noise == 0:
        return None
    off = offset * np.random.default_rng([int(config.device_seed), 0x7042]).normal(size=7)
    return TorqueSensorError(off, noise, rng)


def _mean_position_error_mm(joint_offset_deg: float, link_length_mm: float = 0.0, samples: int = 400,
                            seed: int = 0) -> float:
    """Mean probe position error (mm) of random joint offsets and link frame errors of these
    RMS over configurations around the robot's home (joints ±0.5 rad), by the robot's own
    kinematics (RobotKinematics) against the twin's true FK; a new device per sample."""
    import mujoco

    from russ_sim.scene import build_model
    from russ_sim.scene.compose import reset_to_home

    model = build_model()
    true = mujoco.MjData(model)
    reset_to_home(model, true)
    home = true.qpos.copy()
    adr = np.array([model.joint(f"joint{i}").qposadr[0] for i in range(1, 8)])
    site = model.site("probe").id
    rng = np.random.default_rng(seed)
    err = []
    for _ in range(samples):
        true.qpos[:] = home
        true.qpos[adr] += rng.uniform(-0.5, 0.5, 7)
        mujoco.mj_kinematics(model, true)
        dq = np.radians(joint_offset_deg) * rng.normal(size=7)
        links = 1e-3 * link_length_mm * rng.normal(size=(len(ROBOT_LINKS), 3)) if link_length_mm else None
        kin = RobotKinematics(model, dq, links)
        p, _ = kin.site_pose(true, site)
        err.append(np.linalg.norm(p - true.site_xpos[site]))
    return 1e3 * float(np.mean(err))


if __name__ == "__main__":
    for deg in (0.1, 0.25, 0.5, 1.0):
        print(f"joint offsets {deg:.2f} deg RMS -> mean probe position error {_mean_position_error_mm(deg):.1f} mm")
    for mm in (0.5, 1.0):
        print(f"link frame errors {mm:.1f} mm RMS -> {_mean_position_error_mm(0.0, mm, samples=100):.1f} mm; with joint "
              f"offsets {JOINT_OFFSET_DEG} deg -> {_mean_position_error_mm(JOINT_OFFSET_DEG, mm, samples=100):.1f} mm")
