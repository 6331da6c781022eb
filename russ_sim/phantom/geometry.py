"""Parametric arm phantom: skin with bumps, tissue layers, bones, artery.

Phantom frame {ph}: origin at the centre of the base board's top face, x along the arm
(proximal −x → distal +x), y lateral, z up. Metres throughout.

The arm's cross-section at station x is an ellipse (lateral semi-axis a, vertical b)
centred at height z_c, cut flat by the board (z = 0). The skin adds smooth Gaussian
bumps δ(x, φ) on top of the ellipse; tissue layers are offsets inward from the skin.
Everything is a pure function of `PhantomParams`, so the generator, the CT and the
tests agree on one truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field, asdict
from typing import NamedTuple

import numpy as np

# Label values of the "CT" volume.
LABELS: dict[str, int] = {
    "air": 0,
    "skin": 1,
    "fat": 2,
    "muscle": 3,
    "bone": 4,
    "artery_wall": 5,
    "blood": 6,
    "board": 7,
}


@dataclass(frozen=True)
class PhantomParams:
    """Documented generator parameters (see assets/arm_phantom/README.md)."""

    seed: int = 20220101
    length: float = 0.50  # arm length along x
    radius_proximal: float = 0.045  # mean radius at x = -length/2
    radius_distal: float = 0.030  # mean radius at x = +length/2
    lateral_scale: float = 1.08  # ellipse a = R * lateral_scale
    vertical_scale: float = 0.92  # ellipse b = R * vertical_scale
    center_height: float = 0.80  # z_c = center_height * b (bottom flattened on the board)
    n_bumps: int = 48
    bump_amplitude: tuple[float, float] = (0.001, 0.004)  # |A| range, sign random
    bump_sigma_axial: tuple[float, float] = (0.008, 0.018)
    bump_sigma_tangential: tuple[float, float] = (0.006, 0.014)
    skin_thickness: float = 0.0018
    fat_thickness: tuple[float, float] = (0.003, 0.006)  # proximal → distal varies smoothly
    artery_length: float = 0.44
    artery_radius: tuple[float, float] = (0.004, 0.0025)  # proximal → distal
    artery_wall: float = 0.0006
    artery_depth: tuple[float, float] = (0.0145, 0.0115)  # centre depth under the smooth skin top
    artery_lateral_amplitude: float = 0.007
    elbow_x: float = 0.0  # humerus ends / radius and ulna start
    board_size: tuple[float, float, float] = (0.58, 0.24, 0.012)  # full x, y, thickness

    def to_dict(self) -> dict:
        return asdict(self)


class Bumps(NamedTuple):
    x: np.ndarray  # centre station (m)
    phi: np.ndarray  # centre angle (rad), 0 = +y, pi/2 = top
    amp: np.ndarray  # signed amplitude (m)
    sx: np.ndarray  # axial sigma (m)
    st: np.ndarray  # tangential sigma (m of arc)


@dataclass(frozen=True)
class ArmPhantom:
    """The phantom's analytic geometry, evaluated by vectorised functions."""

    params: PhantomParams = field(default_factory=PhantomParams)

    # --- cross-section -------------------------------------------------------------
    def mean_radius(self, x: np.ndarray) -> np.ndarray:
        p = self.params
        s = np.clip((np.asarray(x) + p.length / 2) / p.length, 0.0, 1.0)
        # Smooth taper with a slight muscle bulge proximally (human-like, not a cone).
        taper = p.radius_proximal + (p.radius_distal - p.radius_proximal) * s
        bulge = 0.003 * np.exp(-(((s - 0.22) / 0.12) ** 2)) - 0.002 * np.exp(-(((s - 0.5) / 0.06) ** 2))
        return taper + bulge

    def ellipse(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Semi-axes a (lateral), b (vertical) and centre height z_c at station x."""
        p = self.params
        r = self.mean_radius(x)
        a = r * p.lateral_scale
        b = r * p.vertical_scale
        return a, b, p.center_height * b

    def bumps(self) -> Bumps:
        p = self.params
        rng = np.random.default_rng(p.seed)
        n = p.n_bumps
        return Bumps(
            x=rng.uniform(-p.length / 2, p.length / 2, n),
            phi=rng.uniform(np.deg2rad(15.0), np.deg2rad(165.0), n),
            amp=rng.uniform(*p.bump_amplitude, n) * rng.choice([-1.0, 1.0], n),
            sx=rng.uniform(*p.bump_sigma_axial, n),
            st=rng.uniform(*p.bump_sigma_tangential, n),
        )

    def bump_height(self, x: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Radial skin offset δ(x, φ) in metres (broadcasting x and φ)."""
        x = np.asarray(x, dtype=float)
        phi = np.asarray(phi, dtype=float)
        bp = self.bumps()
        r = self.mean_radius(x)
        out = np.zeros(np.broadcast(x, phi).shape)
        x_lo, x_hi = float(np.min(x)), float(np.max(x))
        for k in range(len(bp.x)):
            if bp.x[k] + 5 * bp.sx[k] < x_lo or bp.x[k] - 5 * bp.sx[k] > x_hi:
                continue  # exp(-12.5) < 4e-6: negligible (< 0.02 µm)
            dphi = np.angle(np.exp(1j * (phi - bp.phi[k])))
            out += bp.amp[k] * np.exp(-0.5 * (((x - bp.x[k]) / bp.sx[k]) ** 2 + ((dphi * r) / bp.st[k]) ** 2))
        # Fade the bumps out towards the board so the flat bottom stays flat.
        fade = np.clip(np.sin(phi) / np.sin(np.deg2rad(20.0)), 0.0, 1.0)
        return out * fade

    def skin_radius(self, x: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Skin point (y, z) at station x and polar angle φ about the ellipse centre."""
        a, b, zc = self.ellipse(x)
        c, s = np.cos(phi), np.sin(phi)
        r_ell = a * b / np.sqrt((b * c) ** 2 + (a * s) ** 2)
        r = r_ell + self.bump_height(x, phi)
        y = r * c
        z = np.maximum(zc + r * s, 0.0)
        return y, z

    def top_height(self, x: np.ndarray, y: np.ndarray, n_phi: int = 721) -> np.ndarray:
        """Skin height z(x, y) seen from above (0 = board top outside the arm)."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        y = np.atleast_1d(np.asarray(y, dtype=float))
        phi = np.linspace(np.pi, 0.0, n_phi)  # y increases monotonically along this
        out = np.zeros((x.size, y.size))
        for i, xi in enumerate(x):
            ys, zs = self.skin_radius(np.full_like(phi, xi), phi)
            inside = (y >= ys[0]) & (y <= ys[-1])
            out[i, inside] = np.interp(y[inside], ys, zs)
        return out

    def fat_thickness(self, x: np.ndarray) -> np.ndarray:
        p = self.params
        s = np.clip((np.asarray(x) + p.length / 2) / p.length, 0.0, 1.0)
        lo, hi = p.fat_thickness
        return lo + (hi - lo) * (0.5 - 0.5 * np.cos(2.5 * np.pi * s))

    # --- bones ---------------------------------------------------------------------
    def bones(self, x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Bone cross-sections at x: list of (mask_valid, y_c, z_c, radius)."""
        p = self.params
        x = np.asarray(x, dtype=float)
        r = self.mean_radius(x)
        _, b, zc = self.ellipse(x)
        humerus = x < p.elbow_x + 0.01
        forearm = x > p.elbow_x - 0.01
        zb = zc - 0.15 * b
        return [
            (humerus, np.zeros_like(x), zb, 0.25 * r),
            (forearm, 0.33 * r, zb + 0.05 * b, 0.15 * r),
            (forearm, -0.30 * r, zb - 0.02 * b, 0.14 * r),
        ]

    # --- artery --------------------------------------------------------------------
    def artery_stations(self, n: int = 221) -> np.ndarray:
        half = self.params.artery_length / 2
        return np.linspace(-half, half, n)

    def artery_radius(self, x: np.ndarray) -> np.ndarray:
        p = self.params
        s = (np.asarray(x) + p.artery_length / 2) / p.artery_length
        return p.artery_radius[0] + (p.artery_radius[1] - p.artery_radius[0]) * np.clip(s, 0, 1)

    def artery_centerline(self, x: np.ndarray) -> np.ndarray:
        """Centre of the artery lumen, N×3 in {ph}; gently curving laterally and in depth."""
        p = self.params
        x = np.asarray(x, dtype=float)
        s = (x + p.artery_length / 2) / p.artery_length
        y = p.artery_lateral_amplitude * np.sin(1.6 * np.pi * s + 0.3) - 0.002
        a, b, zc = self.ellipse(x)
        # Smooth-skin top over (x, y) (no bumps): the depth is measured from there.
        z_top = zc + b * np.sqrt(np.clip(1.0 - (y / a) ** 2, 0.0, 1.0))
        d0, d1 = p.artery_depth
        depth = d0 + (d1 - d0) * s + 0.0015 * np.sin(3.0 * np.pi * s)
        # Follow half of the skin bump above (soft tissue drapes over the vessel), which
        # keeps the depth under the real, bumpy skin inside 8–20 mm.
        phi_top = np.arctan2(np.sqrt(np.clip(1.0 - (y / a) ** 2, 0.0, 1.0)) * b, y)
        z = z_top - depth + 0.5 * self.bump_height(x, phi_top)
        return np.stack([x, y, z], axis=-1)

    # --- labels --------------------------------------------------------------------
    def label_slice(self, x: float, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Tissue labels on a y–z grid at station x (y: (Ny,), z: (Nz,)) → (Ny, Nz) uint8."""
        p = self.params
        Y, Z = np.meshgrid(y, z, indexing="ij")
        lab = np.zeros(Y.shape, dtype=np.uint8)
        lab[Z < 0.0] = LABELS["board"]
        if abs(x) > p.length / 2:
            return lab
        xa = np.array(x)
        a, b, zc = self.ellipse(xa)
        phi = np.arctan2(Z - zc, Y)
        rho = np.hypot(Y, Z - zc)
        r_ell = a * b / np.sqrt((b * np.cos(phi)) ** 2 + (a * np.sin(phi)) ** 2)
        r_skin = r_ell + self.bump_height(xa, phi)
        depth = r_skin - rho  # radial depth under the skin (approx. normal depth)
        inside = (depth >= 0) & (Z >= 0)
        lab[inside] = LABELS["muscle"]
        lab[inside & (depth < p.skin_thickness + self.fat_thickness(xa))] = LABELS["fat"]
        lab[inside & (depth < p.skin_thickness)] = LABELS["skin"]
        for valid, yb, zb, rb in self.bones(xa):
            if valid:
                lab[inside & ((Y - yb) ** 2 + (Z - zb) ** 2 <= rb**2)] = LABELS["bone"]
        half = p.artery_length / 2
        if abs(x) <= half:
            c = self.artery_centerline(xa)
            ra = self.artery_radius(xa)
            d2 = (Y - c[1]) ** 2 + (Z - c[2]) ** 2
            lab[d2 <= (ra + p.artery_wall) ** 2] = LABELS["artery_wall"]
            lab[d2 <= ra**2] = LABELS["blood"]
        return lab
