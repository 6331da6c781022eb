"""Synthetic B-mode of the linear probe, from the phantom's "CT" in its own frame.

Image plane (paper Eq. 1–2): 375 × 550 px, 0.1 mm/px, pixel (u, v) ↦ {p} point
x_p = 0, y_p = −(L_p/W)·u + L_p/2, z_p = (D/H)·v + ε0. Points go to the phantom frame
with the true poses (this is the sensor's physics), so the image moves with the phantom.

Per scanline (image column):
  * coupling — the column is coupled only where the element face touches the skin
    (height of the face above the indented skin ≤ `coupling_gap`); an uncoupled column
    shows the face–air reverberation (bright bands just under the face) and nothing
    below, since air reflects everything;
  * compression — where the face sinks δ into the skin, the anatomy is shifted up by δ
    (deep), the skin staying under the face: lookup depth s − δ·exp(−s/λ);
  * tissue — labels from the CT (nearest voxel), the artery from its analytic centreline
    (exact lumen radius; the ground-truth vessel mask of the frame);
  * echoes — per-tissue echogenicity × a scatterer field fixed to the tissue (hashed
    from the phantom-frame position: same anatomy ⇒ same speckle), plus specular echoes
    where the acoustic impedance jumps along the beam (R = ((Z₂−Z₁)/(Z₂+Z₁))²), with
    transmission (1 − R) and two-way attenuation 2·α·f·depth accumulated down the
    scanline (bone: strong reflection and 15 dB/cm/MHz ⇒ shadow below);
  * clutter — diffuse reverberation clutter as an echo floor `clutter_db` below muscle's,
    added in power to every tissue's echogenicity (it fills the lumen as on a scanner);
  * imaging — baseband (I/Q) point-spread function on the complex scatterers, separable
    per depth and calibrated against a physics simulator (russ_sim.sensors.psf: SIMUS,
    L11-5v-class array, focus 15 mm, f/1.5 receive): axial width growing with depth as
    attenuation lowers the centre frequency, lateral main lobe narrowest at the focus,
    side lobes as a wide pedestal, the aperture's edge fall-off; envelope detection
    (Rayleigh speckle), a time-gain compensation preset for the arm's layers (skin, fat,
    muscle: `tgc_db`), log compression over `dynamic_range`.
Tissue numbers (speed, impedance, attenuation): Sensors 23:5942, 2023, Table A2, and Diagnostics
13:855, 2023, Table 4; echogenicities are ours.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from typing import NamedTuple

import mujoco
import numpy as np
from scipy.interpolate import RegularGridInterpolator

from russ_sim.phantom import ArmPhantom
from russ_sim.phantom._articulation_kernel import articulated_points, rest_points
from russ_sim.phantom.files import LabelVolume, load_ct
from russ_sim.scene.articulated import FOREARM_INDENTATION, ArmJoint, is_articulated
from russ_sim.sensors._bmode_kernel import (
    aperture_power,
    artery_box,
    check_psf_layout,
    gaussian_table,
    log2_mantissa_table,
    padded,
    padded_rows,
    psf_image,
    row_taps,
    scanline_sources,
)
from russ_sim.sensors.psf import (
    AXIAL_FWHM_RANGE_M,
    LATERAL_FWHM_RANGE_M,
    LATERAL_HALF,
    axial_taps_for_speckle,
    gaussian_taps,
    kernel_energy,
    row_kernels,
    tap_spans,
)

# Per label: impedance Z (MRayl), attenuation α (dB/cm/MHz), echogenicity (relative).
#                         air   skin  fat   muscle bone  wall  blood  board
TISSUE_Z = np.array([0.0004, 1.99, 1.39, 1.68, 6.50, 1.75, 1.61, 3.0])
TISSUE_ALPHA = np.array([0.0, 0.35, 0.63, 1.20, 15.0, 1.20, 0.15, 5.0])
TISSUE_ECHO = np.array([0.0, 1.6, 0.45, 1.0, 0.3, 1.8, 0.015, 0.0])
_SKIN, _FAT, _MUSCLE = 1, 2, 3
# Amplitude gain on unit-energy PSF kernels: sets the tissue's grey level (muscle's mean
# ≈ grey 150 of 255 at 60 dB under the TGC preset).
ECHO_GAIN = 0.47
SCATTER_CELL_M = 5e-5  # scatterer cells smaller than a pixel's 0.1 mm / √3 diagonal: every pixel its own draw


@dataclass(frozen=True)
class UltrasoundConfig:
    """Linear probe and B-mode settings (paper: 37.5 mm × 55 mm, 7.6 MHz, 50 fps)."""

    width: int = 375
    height: int = 550
    aperture: float = 0.0375  # L_p, m
    depth: float = 0.055  # D, m
    eps0: float = 0.0  # ε0: image top below the element face, m
    frequency: float = 7.6e6  # Hz
    fps: float = 50.0
    # None: the SIMUS-calibrated, depth-dependent PSF (russ_sim.sensors.psf). A length (m):
    # a depth-independent Gaussian PSF whose speckle has that FWHM instead (no side lobes when
    # lateral) — for studies of what resolution does to the pipeline.
    axial_resolution: float | None = None
    lateral_resolution: float | None = None
    clutter_db: float = -30.0  # diffuse clutter floor re muscle's echo; in vivo −30 to 0 dB (Lediju et al. 2008)
    coupling_gap: float = 0.0003  # m: face farther than this above the skin ⇒ uncoupled
    conformity: float = 1.5  # tissue fills gaps up to this × the indentation (ours)
    compression_depth: float = 0.005  # λ, m
    dynamic_range: float = 60.0  # dB
    seed: int = 0  # scatterer field

    def __post_init__(self) -> None:
        if not (isinstance(self.width, int) and isinstance(self.height, int)) or self.width <= 1 or self.height <= 1:
            raise ValueError(f"B-mode resolution must be integers > 1, got {self.width}x{self.height}")
        for name in ("aperture", "depth", "frequency", "fps", "compression_depth", "dynamic_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name, (lo, hi) in (("axial_resolution", AXIAL_FWHM_RANGE_M), ("lateral_resolution", LATERAL_FWHM_RANGE_M)):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise ValueError(f"{name} must be None (the calibrated PSF) or a speckle FWHM in "
                                 f"[{lo:.2e}, {hi:.2e}] m on the 0.1 mm pixels, got {v!r}")
        if not (np.isfinite(self.clutter_db) and self.clutter_db <= 0):
            raise ValueError(f"clutter_db must be a level <= 0 dB re muscle's echo, got {self.clutter_db!r}")
        if self.coupling_gap < 0 or not np.isfinite(self.eps0):
            raise ValueError("coupling_gap must be >= 0 and eps0 finite")


class BModeFrame(NamedTuple):
    time: float  # s
    image: np.ndarray  # (H, W) uint8
    vessel_mask: np.ndarray  # (H, W) bool, ground truth lumen
    coupled: np.ndarray  # (W,) bool per scanline
    tissue: np.ndarray | None = None  # (H, W) uint8 tissue label of each pixel (0: air or not imaged)


@lru_cache(maxsize=1)
def _skin_height_grid(step: float = 0.0005) -> RegularGridInterpolator:
    """Analytic skin height seen from above on a fine grid (built once, ~1 s)."""
    ph = ArmPhantom()
    half = ph.params.length / 2
    xs = np.arange(-half, half + 1e-12, step)
    ys = np.arange(-0.06, 0.06 + 1e-12, step)
    return RegularGridInterpolator((xs, ys), ph.top_height(xs, ys), bounds_error=False, fill_value=0.0)


def _bilinear(grid: RegularGridInterpolator, xy: np.ndarray) -> np.ndarray:
    """grid(xy) for a linear 2-D RegularGridInterpolator with fill value 0, without its
    per-call overhead (~0.2 ms: ScanEnv's state-only mode calls this every control step)."""
    xs, ys = grid.grid
    fx = (xy[:, 0] - xs[0]) / (xs[1] - xs[0])
    fy = (xy[:, 1] - ys[0]) / (ys[1] - ys[0])
    inside = (fx >= 0) & (fx <= xs.size - 1) & (fy >= 0) & (fy <= ys.size - 1)
    i = np.clip(np.floor(fx).astype(int), 0, xs.size - 2)
    j = np.clip(np.floor(fy).astype(int), 0, ys.size - 2)
    tx, ty = fx - i, fy - j
    v = grid.values
    out = ((1 - tx) * (1 - ty) * v[i, j] + tx * (1 - ty) * v[i + 1, j]
           + (1 - tx) * ty * v[i, j + 1] + tx * ty * v[i + 1, j + 1])
    return np.where(inside, out, 0.0)


class UltrasoundProbe:
    """Renders B-mode frames of the phantom from the probe pose in a MuJoCo state."""

    def __init__(self, model: mujoco.MjModel, config: UltrasoundConfig = UltrasoundConfig(),
                 ct: LabelVolume | None = None) -> None:
        self.model = model
        self.config = config
        self.ct = ct or load_ct()
        self.phantom = ArmPhantom()
        self._skin = _skin_height_grid()
        c = config
        u = np.arange(c.width)
        v = np.arange(c.height)
        self.y_p = -(c.aperture / c.width) * u + c.aperture / 2  # Eq. 2
        self.s = (c.depth / c.height) * v + c.eps0  # depth below the face along z_p
        self.dz = c.depth / c.height
        self._site = model.site("probe").id
        self._phantom = model.body("phantom").id
        self._indent = model.jnt_qposadr[model.joint("tissue_indentation").id]
        # A bent arm (russ_sim.scene.articulated): pixels go back to the rest arm to be looked up.
        self._joint = None
        if is_articulated(model):
            self._joint = ArmJoint()
            self._forearm_indent = model.jnt_qposadr[model.joint(FOREARM_INDENTATION).id]
            self._bent_centreline: tuple[bytes, np.ndarray] | None = None
        stations = self.phantom.artery_stations(881)
        centre = self.phantom.artery_centerline(stations)
        self._art_x, self._art_y, self._art_z = stations, centre[:, 1], centre[:, 2]
        self._art_r = self.phantom.artery_radius(stations)
        self._art_box = artery_box(self._art_y, self._art_z, self._art_r, self.phantom.params.artery_wall)
        self._art_xyz = np.column_stack([stations, centre[:, 1], centre[:, 2]])
        self._psf_rows = self._psf()
        self._axial_span, self._lateral_span = tap_spans(self._psf_rows.axial), tap_spans(self._psf_rows.lateral)
        # The clutter floor, added in power to every tissue's echogenicity (not air's or the board's).
        clutter = TISSUE_ECHO[_MUSCLE] * 10 ** (config.clutter_db / 20)
        self._echo = TISSUE_ECHO.copy()
        self._echo[1:7] = np.sqrt(TISSUE_ECHO[1:7] ** 2 + clutter**2)
        self._compression = np.exp(-self.s / config.compression_depth)
        # Two-way attenuation over one pixel of depth, per tissue: 2·α·f·dz (dB).
        self._step_gain = 10 ** (-2 * TISSUE_ALPHA * (config.frequency / 1e6) * (self.dz * 100) / 20)
        self._gauss = gaussian_table()
        self._log2_table = log2_mantissa_table()
        self.tgc_db = self.tgc_preset_db(self.s)
        # The PSF pass works scanline-major on rows padded to whole blocks (psf_image);
        # the sources carry a zero halo of the axial taps' reach above and below.
        k, Hp = self._psf_rows, padded_rows(config.height)
        self._psf_axial = row_taps(k.axial, self._axial_span, Hp)
        self._psf_lateral = row_taps(k.lateral, self._lateral_span, Hp)
        self._psf_ped_amp, self._psf_ped_decay = padded(k.pedestal_amp, Hp), padded(k.pedestal_decay, Hp)
        self._row_gain2 = padded(((ECHO_GAIN * 10 ** (self.tgc_db / 20)) ** 2).astype(np.float32), Hp)
        self._halo = int(self._axial_span.max())
        self._sources = tuple(np.zeros((config.width, Hp + 2 * self._halo), dtype=np.float32) for _ in range(2))
        self._aperture = np.empty((config.height, config.width), dtype=np.float32)
        self._aperture_t = np.zeros((config.width, Hp), dtype=np.float32)  # _aperture scanline-major
        check_psf_layout(*self._sources, self._psf_axial, self._psf_lateral, self._psf_ped_amp, self._psf_ped_decay,
                         self._row_gain2, self._aperture_t, np.empty((config.height, config.width), np.uint8))
        self._aperture_coupling: np.ndarray | None = None  # the coupling _aperture was computed for
        # Face–air reverberation of an uncoupled scanline: decaying bright bands under the face.
        self._reverb = np.zeros(config.height)
        n_rev = int(round(0.0025 / self.dz))
        self._n_reverb = n_rev
        period = max(2, int(round(0.0006 / self.dz)))
        self._reverb[:n_rev:period] = 1.2 * np.exp(-np.arange(0, n_rev, period) * self.dz / 0.001)
        self._last: BModeFrame | None = None

    def _psf(self):
        """Per-row baseband (I/Q) PSF kernels of unit energy (russ_sim.sensors.psf): the
        SIMUS-calibrated table, or depth-independent Gaussians where the config sets a
        resolution. The 7.6 MHz carrier is demodulated away (at 0.1 mm/px it would alias:
        its round-trip period is 0.1 mm); the complex scatterers carry the phase instead."""
        c = self.config
        dx = c.aperture / c.width
        k = row_kernels(tuple(self.s.tolist()), self.dz, tuple(self.y_p.tolist()))
        axial, lateral, ped_amp, ped_decay = k.axial, k.lateral, k.pedestal_amp, k.pedestal_decay
        H = c.height
        if c.axial_resolution is not None:
            axial = np.tile(axial_taps_for_speckle(c.axial_resolution / self.dz), (H, 1))
        if c.lateral_resolution is not None:
            # a Gaussian amplitude PSF's speckle FWHM is its own FWHM (speckle.py)
            lateral = np.tile(gaussian_taps(c.lateral_resolution / dx / 2.355, LATERAL_HALF), (H, 1))
            ped_amp = np.zeros(H)
        if c.axial_resolution is not None or c.lateral_resolution is not None:
            scale = np.array([kernel_energy(a, b, e, q) for a, b, e, q in zip(axial, lateral, ped_amp, ped_decay)]) ** -0.5
            lateral = lateral * scale[:, None]
            ped_amp = ped_amp * scale
        return replace(k, axial=np.ascontiguousarray(axial, np.float32), lateral=np.ascontiguousarray(lateral, np.float32),
                       pedestal_amp=np.ascontiguousarray(ped_amp, np.float32),
                       pedestal_decay=np.ascontiguousarray(ped_decay, np.float32))

    def tgc_preset_db(self, depth: np.ndarray) -> np.ndarray:
        """Time-gain compensation (dB) at depths below the face: the two-way attenuation of
        the arm's nominal layers (skin, the mean fat thickness, muscle below), as a
        sonographer sets the sliders for this arm."""
        p = self.phantom.params
        f_mhz = self.config.frequency / 1e6
        skin, fat = p.skin_thickness, float(np.mean(p.fat_thickness))
        s = np.asarray(depth, dtype=float)
        in_skin = np.clip(s, 0, skin)
        in_fat = np.clip(s - skin, 0, fat)
        in_muscle = np.clip(s - skin - fat, 0, None)
        one_way_db = 100 * (TISSUE_ALPHA[_SKIN] * in_skin + TISSUE_ALPHA[_FAT] * in_fat + TISSUE_ALPHA[_MUSCLE] * in_muscle)
        return 2 * f_mhz * one_way_db

    def _probe_in_phantom(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """The probe's position and axes in the phantom frame."""
        pos = data.site_xpos[self._site]
        R_bp = data.site_xmat[self._site].reshape(3, 3)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(R_bp))):
            raise ValueError("probe pose is not finite (NaN or inf in the MuJoCo state)")
        R_bph = data.xmat[self._phantom].reshape(3, 3)
        return R_bph.T @ (pos - data.xpos[self._phantom]), R_bph.T @ R_bp

    def plane_points(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Phantom-frame origin of each scanline's face point, the beam and lateral axes."""
        p_ph, R = self._probe_in_phantom(data)
        face = p_ph[None, :] + self.y_p[:, None] * R[:, 1][None, :]
        return face, R[:, 2], R[:, 1]

    def _bend(self, data: mujoco.MjData) -> np.ndarray | None:
        """The packed articulation of a bent arm; None for a rigid or unbent one."""
        if self._joint is None:
            return None
        art = self._joint.packed_from(self.model, data)
        return art if np.any(art[5:7]) else None

    def _rest_scanlines(self, data: mujoco.MjData, face: np.ndarray, beam: np.ndarray, bend: np.ndarray):
        """The face points and beam in the rest arm's frame, and the indentation of the part
        under the face's centre (a bent arm)."""
        face_rest = np.empty_like(face)
        rest_points(np.ascontiguousarray(face), bend, face_rest)
        centre = face[len(face) // 2]
        ends = np.empty((2, 3))
        rest_points(np.stack([centre, centre + 1e-3 * beam]), bend, ends)
        beam_rest = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
        adr = self._indent if ends[0, 0] < self._joint.elbow.station else self._forearm_indent
        return face_rest, beam_rest, -float(data.qpos[adr])

    def _coupling(self, data: mujoco.MjData, face: np.ndarray, beam: np.ndarray,
                  skin: np.ndarray | None = None, indent: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(gap, coupled) of the given scanlines' face points (in the rest arm's frame):
        height above the undeformed skin (< 0: pressed in) and whether the scanline images
        tissue. indent: the tissue's indentation under the face (None: the upper arm's)."""
        c = self.config
        if indent is None:
            indent = -float(data.qpos[self._indent])  # ≥ 0 when pressed (tissue surface down)
        skin = self._skin(face[:, :2]) if skin is None else skin
        gap = face[:, 2] - skin
        # Soft tissue bulges around a pressed face and fills gaps up to `conformity`× the
        # indentation (ours); a face lifted off the skin couples nowhere.
        reach = c.coupling_gap + c.conformity * indent
        return gap, (skin > 0) & (gap <= reach) & (beam[2] < -0.2)

    def vessel_in_view(self, data: mujoco.MjData) -> bool:
        """Whether the artery's lumen is wholly in the image (clear of its sides and bottom)
        with every scanline across it coupled: ScanEnv's test on a rendered frame, computed
        here from the geometry alone (the image plane's cut through the lumen tube), for
        state-only episodes that render no image."""
        c = self.config
        p0, R = self._probe_in_phantom(data)  # p0: the face's centre (y_p = 0)
        normal, lat, beam = R[:, 0], R[:, 1], R[:, 2]
        bend = self._bend(data)
        art_xyz = self._art_xyz if bend is None else self._bent_artery(bend)
        rel = art_xyz - p0
        f = rel @ normal
        cross = np.flatnonzero(np.signbit(f[:-1]) != np.signbit(f[1:]))
        if cross.size == 0:
            return False
        i = int(cross[np.argmin(np.abs(rel[cross] @ lat))])  # the crossing nearest the face's centre
        w = f[i] / (f[i] - f[i + 1])
        centre = rel[i] + w * (rel[i + 1] - rel[i])
        r = self._art_r[i] + w * (self._art_r[i + 1] - self._art_r[i])
        tangent = art_xyz[i + 1] - art_xyz[i]
        tangent /= np.linalg.norm(tangent)
        # the oblique cut of a tube of radius r is an ellipse: its half-extent along an
        # in-plane direction e is r / sqrt(1 − (e·t)²)
        half_l = r / np.sqrt(max(1.0 - float(lat @ tangent) ** 2, 1e-6))
        half_d = r / np.sqrt(max(1.0 - float(beam @ tangent) ** 2, 1e-6))
        l, d = float(centre @ lat), float(centre @ beam)
        px = c.aperture / c.width
        u_lo, u_hi = (c.aperture / 2 - (l + half_l)) / px, (c.aperture / 2 - (l - half_l)) / px  # Eq. 2 inverted
        if not (u_lo > 2 and u_hi < c.width - 3):
            return False
        # the scanlines across the lumen and one either side (a lumen cut off by an
        # uncoupled scanline is not wholly in view)
        cols = np.arange(int(np.ceil(u_lo)) - 1, int(np.floor(u_hi)) + 2)
        face = p0[None, :] + self.y_p[cols, None] * lat[None, :]
        if bend is None:
            gap, coupled = self._coupling(data, face, beam, _bilinear(self._skin, face[:, :2]))
        else:
            face, beam_rest, indent = self._rest_scanlines(data, face, beam, bend)
            gap, coupled = self._coupling(data, face, beam_rest, _bilinear(self._skin, face[:, :2]), indent)
        if not coupled.all():
            return False
        # the image shows depth d at the s with s + gap·exp(−s/λ) = d (render's lookup depth)
        g = float(np.clip(gap[gap.size // 2], -0.05, 0.05))
        bottom = d + half_d
        s_bot = bottom
        for _ in range(4):  # a contraction: |d/ds gap·exp(−s/λ)| = |gap|/λ·exp(−s/λ) < 1 at the lumen's depth
            s_bot = bottom - g * np.exp(-s_bot / c.compression_depth)
        v_bot = (s_bot - c.eps0) / self.dz
        return bool(0 < v_bot < c.height - 3)

    def _bent_artery(self, bend: np.ndarray) -> np.ndarray:
        """The artery's centreline stations, bent (kept for the last articulation)."""
        key = bend.tobytes()
        if self._bent_centreline is None or self._bent_centreline[0] != key:
            out = np.empty_like(self._art_xyz)
            articulated_points(self._art_xyz, bend, out)
            self._bent_centreline = (key, out)
        return self._bent_centreline[1]

    def render(self, data: mujoco.MjData) -> BModeFrame:
        """One B-mode frame of the current state."""
        c = self.config
        face, beam, _ = self.plane_points(data)
        bend = self._bend(data)
        if bend is None:
            gap, coupled = self._coupling(data, face, beam)
        else:
            face_rest, beam_rest, indent = self._rest_scanlines(data, face, beam, bend)
            gap, coupled = self._coupling(data, face_rest, beam_rest, indent=indent)

        # Lookup points: s below the face along the beam; near the face the tissue is
        # squeezed (pressed in) or pulled up (bulge): the skin stays at the face, deep
        # anatomy keeps its true position (lookup depth s + gap·exp(−s/λ)).
        H, W = c.height, c.width
        src_re, src_im = self._sources  # reused every frame (float32: twice the SIMD width)
        mask = np.empty((H, W), dtype=np.bool_)
        tissue = np.empty((H, W), dtype=np.uint8)
        scanline_sources(
            face, beam, np.clip(gap, -0.05, 0.05), coupled, self.s, self._compression,
            self.ct.labels, self.ct.origin, self.ct.spacing,
            float(self._art_x[0]), float(self._art_x[1] - self._art_x[0]), self._art_y, self._art_z, self._art_r,
            self.phantom.params.artery_wall, self._art_box, TISSUE_Z, self._step_gain, self._echo,
            c.seed, 0.2, 3.0, self._reverb, self._gauss, 1.0 / SCATTER_CELL_M, src_re, src_im, self._halo,
            mask, tissue, bend,
        )
        k = self._psf_rows
        if self._aperture_coupling is None or not np.array_equal(coupled, self._aperture_coupling):
            aperture_power(coupled, k.rx_half_px, k.tx_half_px, k.array_ext_px, self._n_reverb, self._aperture)
            self._aperture_t[:, :H] = self._aperture.T
            self._aperture_coupling = coupled.copy()
        image = np.empty((H, W), dtype=np.uint8)
        psf_image(src_re, src_im, self._psf_axial, self._psf_lateral, self._psf_ped_amp, self._psf_ped_decay,
                  self._row_gain2, self._aperture_t, self._log2_table, c.dynamic_range, image)
        self._last = BModeFrame(float(data.time), image, mask, coupled, tissue)
        return self._last

    def read(self, data: mujoco.MjData) -> tuple[BModeFrame, bool]:
        """(frame, is_new): a new frame when one is due at `fps`, else the last one."""
        if self._last is None or data.time - self._last.time >= 1.0 / self.config.fps - 1e-9:
            return self.render(data), True
        return self._last, False
