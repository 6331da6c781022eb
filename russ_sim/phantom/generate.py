"""Write the arm phantom's files: meshes, "CT" label volume, collision heightfield, MJCF.

Deterministic: the same `PhantomParams` give byte-identical files (no timestamps, fixed
seeds, fixed float formatting). Run through `scripts/generate_phantom.py`.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from pathlib import Path

import numpy as np

from russ_sim.atomic import write_bytes
from russ_sim.phantom.geometry import LABELS, ArmPhantom, PhantomParams

CT_SPACING = 0.0005  # m, isotropic voxel of the label volume
HFIELD_SPACING = 0.004  # m, grid of the collision heightfield
SKIN_RING_STEP = 0.0025  # m between mesh rings along the arm
SKIN_RING_POINTS = 96
SKIN_MESH_LIFT = 0.0004  # m: the mesh's flat bottom floats above the board (no z-fighting)
MARKER_ID = 7
MARKER_DICT = "DICT_6X6_250"
MARKER_SIZE = 0.04  # m, black square side (outer border of the code)
MARKER_POS = (0.19, 0.082)  # (x, y) on the board, phantom frame
# Soft-tissue surface compliance: a slide joint behind a stiff contact (solref alone gives only mass-normalised stiffness; assets/arm_phantom/README.md).
TISSUE_STIFFNESS = 1500.0  # N/m = 1.5 N/mm → ~3.3 mm indentation at 5 N
TISSUE_DAMPING = 20.0  # N·s/m
SURFACE_MASS = 0.05  # kg, moving mass of the compliant surface (gravity-compensated)


def skin_mesh(ph: ArmPhantom) -> tuple[np.ndarray, np.ndarray]:
    """Closed skin surface: rings along x, flat bottom on the board, capped ends."""
    L = ph.params.length
    xs = np.linspace(-L / 2, L / 2, int(round(L / SKIN_RING_STEP)) + 1)
    phi = np.linspace(0.0, 2 * np.pi, SKIN_RING_POINTS, endpoint=False)
    X, PHI = np.meshgrid(xs, phi, indexing="ij")
    Y, Z = ph.skin_radius(X, PHI)
    Z = np.maximum(Z, SKIN_MESH_LIFT)
    verts = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    n_r, n_p = X.shape
    faces = []
    idx = np.arange(n_r * n_p).reshape(n_r, n_p)
    a = idx[:-1, :]
    b = idx[1:, :]
    c = np.roll(idx[1:, :], -1, axis=1)
    d = np.roll(idx[:-1, :], -1, axis=1)
    # Wound outward (counter-clockwise seen from outside): renderers cull back faces, and
    # an inward skin shows the camera the inside of the far wall instead of the arm.
    faces.append(np.stack([a, c, b], -1).reshape(-1, 3))
    faces.append(np.stack([a, d, c], -1).reshape(-1, 3))
    # End caps: fan around the ring centroid.
    centers = []
    for k, ring in ((0, idx[0]), (1, idx[-1])):
        centers.append(verts[ring].mean(axis=0))
        ci = n_r * n_p + k
        nxt = np.roll(ring, -1)
        fan = np.stack([np.full_like(ring, ci), nxt, ring], -1) if k == 0 else np.stack([np.full_like(ring, ci), ring, nxt], -1)
        faces.append(fan)
    verts = np.vstack([verts, np.array(centers)])
    return verts, np.vstack(faces).astype(np.int64)


def artery_mesh(ph: ArmPhantom, n_ring: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Lumen surface of the artery: a tube along the centreline, capped."""
    xs = ph.artery_stations()
    c = ph.artery_centerline(xs)
    r = ph.artery_radius(xs)
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    n1 = np.cross(up, t)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(t, n1)
    ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False)
    ring = np.cos(ang)[None, :, None] * n1[:, None, :] + np.sin(ang)[None, :, None] * n2[:, None, :]
    verts = (c[:, None, :] + r[:, None, None] * ring).reshape(-1, 3)
    n_s = len(xs)
    idx = np.arange(n_s * n_ring).reshape(n_s, n_ring)
    a, b = idx[:-1], idx[1:]
    cc, d = np.roll(idx[1:], -1, axis=1), np.roll(idx[:-1], -1, axis=1)
    faces = [np.stack([a, cc, b], -1).reshape(-1, 3), np.stack([a, d, cc], -1).reshape(-1, 3)]
    verts = np.vstack([verts, c[0], c[-1]])
    for k, rr in ((0, idx[0]), (1, idx[-1])):
        ci = n_s * n_ring + k
        nxt = np.roll(rr, -1)
        faces.append(np.stack([np.full_like(rr, ci), rr, nxt], -1) if k == 0 else np.stack([np.full_like(rr, ci), nxt, rr], -1))
    return verts, np.vstack(faces).astype(np.int64)


def ct_grid(ph: ArmPhantom) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxel-centre coordinates (x, y, z) of the label volume."""
    p = ph.params
    half_y = p.radius_proximal * p.lateral_scale + max(p.bump_amplitude) + 0.004
    top = p.radius_proximal * p.vertical_scale * (1 + p.center_height) + max(p.bump_amplitude) + 0.006
    xs = np.arange(-p.length / 2 - 0.002, p.length / 2 + 0.002 + 1e-9, CT_SPACING)
    ys = np.arange(-half_y, half_y + 1e-9, CT_SPACING)
    zs = np.arange(-0.004 + CT_SPACING / 2, top, CT_SPACING)
    return xs, ys, zs


def ct_volume(ph: ArmPhantom) -> tuple[np.ndarray, np.ndarray]:
    """Label volume (Nx, Ny, Nz) uint8 and the origin (centre of voxel 0,0,0) in {ph}."""
    xs, ys, zs = ct_grid(ph)
    vol = np.empty((len(xs), len(ys), len(zs)), dtype=np.uint8)
    for i, x in enumerate(xs):
        vol[i] = ph.label_slice(float(x), ys, zs)
    return vol, np.array([xs[0], ys[0], zs[0]])


def heightfield(ph: ArmPhantom) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skin height seen from above on a regular grid: (xs, ys, H[nrow=len(ys), ncol=len(xs)])."""
    p = ph.params
    half_y = p.radius_proximal * p.lateral_scale + max(p.bump_amplitude) + 0.004
    half_x = p.length / 2 + 0.002
    nx = int(round(2 * half_x / HFIELD_SPACING)) + 1
    ny = int(round(2 * half_y / HFIELD_SPACING)) + 1
    xs = np.linspace(-half_x, half_x, nx)
    ys = np.linspace(-half_y, half_y, ny)
    H = ph.top_height(xs, ys).T  # rows along y, columns along x (MuJoCo's layout)
    H[:, np.abs(xs) > p.length / 2] = 0.0
    return xs, ys, H


def _write_stl(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """Binary STL with a fixed header (trimesh's exporter writes its own version string)."""
    tri = verts[faces].astype(np.float32)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    rec = np.zeros(len(faces), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"] = n
    rec["v"] = tri
    header = b"russ_sim arm phantom".ljust(80, b" ")
    write_bytes(path, header + np.uint32(len(faces)).tobytes() + rec.tobytes())


def _write_nrrd(path: Path, vol: np.ndarray, origin: np.ndarray, spacing: float) -> None:
    import nrrd  # pynrrd

    header = {
        "type": "uint8",
        "dimension": 3,
        "space": "left-posterior-superior",  # nominal; axes are the phantom frame x, y, z
        "space directions": np.eye(3) * spacing * 1000.0,  # mm, as CT readers expect
        "space origin": origin * 1000.0,
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
        "space units": ["mm", "mm", "mm"],
    }
    buf = io.BytesIO()
    nrrd.write(buf, vol, header, compression_level=9)
    # pynrrd stamps the write time into a header comment; pin it so files are reproducible.
    data = re.sub(rb"# on [^\n]*\(GMT\)\.\n", b"# written by russ_sim.phantom.generate (deterministic)\n",
                  buf.getvalue(), count=1)
    write_bytes(path, data)


def _marker_png(path: Path) -> None:
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, MARKER_DICT))
    code_px = 240  # 6×6 bits + 1-bit black border = 8 cells of 30 px
    img = cv2.aruco.generateImageMarker(dictionary, MARKER_ID, code_px, borderBits=1)
    pad = 30  # white quiet zone, one cell wide
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("OpenCV failed to encode the ArUco marker PNG")
    write_bytes(path, buf.tobytes())


def phantom_mjcf(ph: ArmPhantom, xs: np.ndarray, ys: np.ndarray, H: np.ndarray) -> str:
    """The phantom as one movable (mocap) body with a compliant collision surface."""
    p = ph.params
    bx, by, bt = p.board_size
    hmax = float(H.max())
    # MJCF lists elevation rows from +y down (image order); MuJoCo stores row 0 at -y.
    elev = " ".join(f"{v:.5f}" for v in (H[::-1] / hmax).ravel())
    half_x = (xs[-1] - xs[0]) / 2
    half_y = (ys[-1] - ys[0]) / 2
    marker_full = MARKER_SIZE * 10 / 8  # texture includes the one-cell white quiet zone
    mx, my = MARKER_POS
    return f"""<!--
  Arm phantom for russ_sim, generated by scripts/generate_phantom.py (do not edit by hand).
  Frame {{ph}}: origin at the board's top centre, x along the arm, z up. Metres.
  Parameters and derivations: README.md in this folder.
-->
<mujoco model="arm_phantom">
  <compiler angle="radian"/>
  <asset>
    <mesh name="skin" file="arm_skin.stl"/>
    <mesh name="artery" file="arm_artery.stl"/>
    <hfield name="skin_surface" nrow="{H.shape[0]}" ncol="{H.shape[1]}"
            size="{half_x:.6f} {half_y:.6f} {hmax:.6f} 0.002" elevation="{elev}"/>
    <texture name="aruco" type="2d" file="aruco_marker.png"/>
    <material name="aruco" texture="aruco" texrepeat="1 1" texuniform="false"/>
    <material name="skin" rgba="0.87 0.72 0.62 1" specular="0.15" shininess="0.2"/>
    <material name="board" rgba="0.42 0.30 0.20 1" specular="0.1"/>
    <material name="artery" rgba="0.75 0.1 0.1 1"/>
  </asset>
  <worldbody>
    <body name="phantom" mocap="true">
      <geom name="board" type="box" size="{bx / 2:.4f} {by / 2:.4f} {bt / 2:.4f}" pos="0 0 {-bt / 2:.4f}"
            material="board" contype="1" conaffinity="1" group="1"/>
      <geom name="skin" type="mesh" mesh="skin" material="skin" contype="0" conaffinity="0" group="1"/>
      <geom name="artery" type="mesh" mesh="artery" material="artery" contype="0" conaffinity="0" group="4"/>
      <body name="tissue_surface" gravcomp="1">
        <!-- Tissue compliance: {TISSUE_STIFFNESS / 1000:.1f} N/mm along the phantom's z. -->
        <joint name="tissue_indentation" type="slide" axis="0 0 1" range="-0.03 0.0005"
               stiffness="{TISSUE_STIFFNESS:.1f}" damping="{TISSUE_DAMPING:.1f}"/>
        <inertial pos="0 0 0" mass="{SURFACE_MASS}" diaginertia="1e-4 1e-4 1e-4"/>
        <!-- Gel-coupled skin: the contact is frictionless (condim 1; gel lubricates it). -->
        <geom name="skin_collision" type="hfield" hfield="skin_surface" rgba="0.9 0.7 0.6 0.4" group="3"
              contype="2" conaffinity="0" priority="1" solref="0.008 1" solimp="0.95 0.99 0.0005"
              condim="1"/>
      </body>
      <body name="aruco" pos="{mx:.4f} {my:.4f} 0.0005">
        <geom name="aruco_marker" type="box" size="{marker_full / 2:.4f} {marker_full / 2:.4f} 0.0005"
              material="aruco" contype="0" conaffinity="0" group="1"/>
        <site name="aruco_center" size="0.002" rgba="0 1 0 1" group="4"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def generate(out_dir: Path, params: PhantomParams | None = None) -> dict[str, str]:
    """Write every phantom file into `out_dir`; return {file name: sha256}."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ph = ArmPhantom(params or PhantomParams())
    v, f = skin_mesh(ph)
    _write_stl(out_dir / "arm_skin.stl", v, f)
    v, f = artery_mesh(ph)
    _write_stl(out_dir / "arm_artery.stl", v, f)
    vol, origin = ct_volume(ph)
    _write_nrrd(out_dir / "arm_ct.nrrd", vol, origin, CT_SPACING)
    xs, ys, H = heightfield(ph)
    _marker_png(out_dir / "aruco_marker.png")
    write_bytes(out_dir / "arm_phantom.xml", phantom_mjcf(ph, xs, ys, H).encode())
    meta = {
        "params": ph.params.to_dict(),
        "labels": LABELS,
        "ct_spacing_m": CT_SPACING,
        "ct_shape": list(vol.shape),
        "ct_origin_m": [round(float(o), 9) for o in origin],
        "hfield_spacing_m": HFIELD_SPACING,
        "tissue_stiffness_N_per_m": TISSUE_STIFFNESS,
        "tissue_damping_Ns_per_m": TISSUE_DAMPING,
        "marker": {"dictionary": MARKER_DICT, "id": MARKER_ID, "size_m": MARKER_SIZE,
                   "center_xy_m": list(MARKER_POS)},
    }
    write_bytes(out_dir / "phantom.json", (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())
    names = ["arm_skin.stl", "arm_artery.stl", "arm_ct.nrrd", "aruco_marker.png", "arm_phantom.xml", "phantom.json"]
    return {n: hashlib.sha256((out_dir / n).read_bytes()).hexdigest() for n in names}
