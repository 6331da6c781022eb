"""B-mode frames along random sweeps over the artery, with the ground-truth lumen mask.

The probe is placed kinematically: the B-mode renderer reads only the probe site pose,
the phantom pose and the tissue indentation from the MuJoCo state, so each frame writes
those (after `mj_forward`) instead of driving the robot there. A sweep starts at a
random station, runs 30–100 mm along the arm (either direction), follows the artery's
centreline with a random lateral offset and drift (sometimes 12–22 mm off, so the vessel
leaves the image), with an in-plane tilt up to ±12° (one side of the face lifts off:
uncoupled scanlines), small out-of-plane and yaw angles and a 0.5–4 mm indentation.
Sweeps use a few scatterer seeds and dynamic ranges, so the speckle is not memorised.
"""

from __future__ import annotations

from typing import Iterator

import mujoco
import numpy as np

from russ_sim.phantom import ArmPhantom
from russ_sim.phantom.files import load_ct
from russ_sim.scene import SceneConfig, build_model, reset_to_home
from russ_sim.sensors.ultrasound import BModeFrame, UltrasoundConfig, UltrasoundProbe
from russ_sim.transforms import axis_rotation

PROBE_VARIANTS = ((0, 60.0), (1, 55.0), (2, 65.0), (3, 60.0))  # (scatterer seed, dynamic range dB)


class BModeSweepRenderer:
    def __init__(self, probe_variants: tuple[tuple[int, float], ...] = PROBE_VARIANTS) -> None:
        self.model = build_model(SceneConfig())
        self.data = mujoco.MjData(self.model)
        reset_to_home(self.model, self.data)
        ct = load_ct()
        self.probes = [UltrasoundProbe(self.model, UltrasoundConfig(seed=s, dynamic_range=dr), ct=ct)
                       for s, dr in probe_variants]
        self.width = self.probes[0].config.width
        self.height = self.probes[0].config.height
        self.phantom = ArmPhantom()
        self._site = self.model.site("probe").id
        self._ph = self.model.body("phantom").id
        self._indent = self.model.jnt_qposadr[self.model.joint("tissue_indentation").id]

    def place(self, p_face_ph: np.ndarray, R_probe_ph: np.ndarray, indentation: float) -> None:
        """Write the probe pose (phantom frame) and the tissue indentation into the state."""
        d = self.data
        mujoco.mj_forward(self.model, d)
        R_ph = d.xmat[self._ph].reshape(3, 3)
        d.site_xpos[self._site] = R_ph @ p_face_ph + d.xpos[self._ph]
        d.site_xmat[self._site] = (R_ph @ R_probe_ph).ravel()
        d.qpos[self._indent] = -indentation

    def sweep(self, rng: np.random.Generator, n_frames: int) -> Iterator[BModeFrame]:
        probe = self.probes[int(rng.integers(len(self.probes)))]
        half = self.phantom.params.artery_length / 2 - 0.01
        length = rng.uniform(0.03, 0.10)
        direction = rng.choice([-1.0, 1.0])
        x0 = rng.uniform(-half, half)
        t = np.linspace(0.0, 1.0, n_frames)
        xs = np.clip(x0 + direction * length * t, -half, half)
        offset0 = rng.uniform(-0.006, 0.006)
        if rng.random() < 0.15:
            offset0 = rng.choice([-1.0, 1.0]) * rng.uniform(0.012, 0.022)
        offset = offset0 + rng.uniform(-0.004, 0.004) * t
        roll = np.radians(rng.uniform(-12, 12) + rng.uniform(-4, 4) * t)  # in-plane, about x_p
        pitch = np.radians(rng.uniform(-6, 6))
        yaw = np.radians(rng.uniform(-8, 8))
        indent = rng.uniform(0.0005, 0.004)
        centre = self.phantom.artery_centerline(xs)
        for k in range(n_frames):
            x, y = xs[k], centre[k, 1] + offset[k]
            x_p = np.array([1.0, 0.0, 0.0])
            z_p = np.array([0.0, 0.0, -1.0])
            R = np.column_stack([x_p, np.cross(z_p, x_p), z_p])
            R = axis_rotation(np.array([0.0, 0.0, 1.0]), yaw) @ R
            R = axis_rotation(R[:, 1], pitch) @ R
            R = axis_rotation(R[:, 0], roll[k]) @ R
            skin = float(self.phantom.top_height(x, y)[0, 0])
            depth = indent + rng.normal(0.0, 0.0002)
            self.place(np.array([x, y, skin - depth]), R, max(depth, 0.0))
            yield probe.render(self.data)
