"""The articulated arm in the scene: the forearm as a body of its own, the skin bent over
the elbow, each part's collision heightfield cut at the elbow's crease.

The phantom file holds the arm at rest on one body (`phantom`: the board, the upper arm,
the skin and artery meshes). `add_forearm` gives the scene a second mocap body,
`forearm`, with its own compliant surface (`forearm_tissue_indentation`) and heightfield
(`forearm_skin_collision`); the rest heightfield is split at the elbow between the two.
The forearm's pose relative to the phantom is the articulation (`articulation_from_data`),
so every reader of a MuJoCo state — the sensor process among them — knows it from the
mocap poses alone.

The skin and artery meshes stay on `phantom` and are bent in the model (`BentMeshes`):
a skinned mesh, its vertices over the elbow blended between the parts, as the tissue
bends. Heightfields cannot bend, so `CutHeightfields` re-computes the cells over the
blend of each part's field from the bent skin whenever the articulation changes: the
probe rests on the true skin of either part.
"""

from __future__ import annotations

import weakref

import mujoco
import numpy as np

from russ_sim import paths
from russ_sim.phantom.articulation import Articulation, Elbow
from russ_sim.phantom._articulation_kernel import articulated_normals, articulated_points, bent_heights, pack
from russ_sim.phantom.geometry import ArmPhantom

FOREARM_BODY = "forearm"
FOREARM_SURFACE = "forearm_tissue_surface"
FOREARM_INDENTATION = "forearm_tissue_indentation"
FOREARM_COLLISION = "forearm_skin_collision"
FOREARM_HFIELD = "forearm_skin_surface"
BENT_MESHES = ("skin", "artery")
HEIGHT_ITERATIONS = 12  # at most, fixed-point steps of a cell's height on the bent skin (3–6 reach a nanometre)


PART_MARKER_X = 0.15  # m: the part markers sit at stations ∓0.15 (the elbow is at 0), one on each part


def part_marker_rest(x: float) -> list[float]:
    """A part marker's rest position ({ph}): on the skin above the artery at station x."""
    ph = ArmPhantom()
    y = float(ph.artery_centerline(np.array([x]))[0, 1])
    return [x, y, float(ph.top_height(x, y)[0, 0])]


def is_articulated(model: mujoco.MjModel) -> bool:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, FOREARM_BODY) >= 0


def _column_x(nrow: int, ncol: int, size) -> np.ndarray:
    """x of each heightfield column in the field's frame (MuJoCo: columns span ±size[0])."""
    return np.linspace(-size[0], size[0], ncol)


def split_field(rest: np.ndarray, size, elbow_x: float) -> tuple[np.ndarray, np.ndarray]:
    """The upper arm's and the forearm's shares of a rest heightfield (rows y, columns x),
    cut at the elbow station: each keeps its side and the crease's column."""
    x = _column_x(*rest.shape, size)
    upper, forearm = rest.copy(), rest.copy()
    upper[:, x > elbow_x + 1e-9] = 0.0
    forearm[:, x < elbow_x - 1e-9] = 0.0
    return upper, forearm


def split_compiled(model: mujoco.MjModel, elbow_x: float) -> None:
    """Cut the compiled model's two copies of the rest field into the parts' shares (after
    compiling: MuJoCo's compiler scales each field to a maximum of 1, which would raise
    the forearm's lower share)."""
    hid = model.hfield("skin_surface").id
    nrow, ncol = model.hfield_nrow[hid], model.hfield_ncol[hid]
    adr = model.hfield_adr[hid]
    rest = model.hfield_data[adr:adr + nrow * ncol].reshape(nrow, ncol).copy()
    for name, share in zip(("skin_surface", FOREARM_HFIELD), split_field(rest, model.hfield_size[hid], elbow_x)):
        a = model.hfield_adr[model.hfield(name).id]
        model.hfield_data[a:a + nrow * ncol] = share.ravel()


def add_forearm(scene: mujoco.MjSpec) -> None:
    """Give the forearm a mocap body of its own with a copy of the skin heightfield
    (`split_compiled` cuts the two at the elbow) and the same compliance and contact
    parameters as the upper arm's surface."""
    field = scene.hfield("skin_surface")
    scene.add_hfield(name=FOREARM_HFIELD, size=list(field.size), nrow=field.nrow, ncol=field.ncol,
                     userdata=list(field.userdata))
    mount = scene.site("phantom_mount")
    body = scene.worldbody.add_body(name=FOREARM_BODY, mocap=True, pos=mount.pos, quat=mount.quat)
    src_body, src_joint, src_geom = scene.body("tissue_surface"), scene.joint("tissue_indentation"), scene.geom("skin_collision")
    surface = body.add_body(name=FOREARM_SURFACE, gravcomp=src_body.gravcomp, mass=src_body.mass,
                            inertia=src_body.inertia, explicitinertial=True)
    surface.add_joint(name=FOREARM_INDENTATION, type=src_joint.type, axis=src_joint.axis, range=src_joint.range,
                      stiffness=src_joint.stiffness, damping=src_joint.damping)
    surface.add_geom(name=FOREARM_COLLISION, type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname=FOREARM_HFIELD,
                     rgba=src_geom.rgba, group=src_geom.group, contype=src_geom.contype,
                     conaffinity=src_geom.conaffinity, priority=src_geom.priority, solref=src_geom.solref,
                     solimp=src_geom.solimp, condim=src_geom.condim)
    # Ground-truth markers of the parts, on the skin over the artery (the twin's only: no
    # camera sees them, group 5)
    for parent, name, x in ((scene.body("phantom"), "upper_arm_marker", -PART_MARKER_X),
                            (body, "forearm_marker", PART_MARKER_X)):
        parent.add_site(name=name, pos=part_marker_rest(x), size=[0.002] * 3, group=5)


_MOCAP_IDS: "weakref.WeakKeyDictionary[mujoco.MjModel, tuple[int, int]]" = weakref.WeakKeyDictionary()


def _mocap_ids(model: mujoco.MjModel) -> tuple[int, int]:
    """(phantom, forearm) mocap indices, looked up once per model (a name lookup costs ~20 µs)."""
    ids = _MOCAP_IDS.get(model)
    if ids is None:
        ids = _MOCAP_IDS[model] = (int(model.body("phantom").mocapid[0]), int(model.body(FOREARM_BODY).mocapid[0]))
    return ids


def _relative(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """The forearm's rotation and position in the phantom's frame, from the mocap poses."""
    ph, fa = _mocap_ids(model)
    R_ph, R_fa = np.empty(9), np.empty(9)
    mujoco.mju_quat2Mat(R_ph, data.mocap_quat[ph] / np.linalg.norm(data.mocap_quat[ph]))
    mujoco.mju_quat2Mat(R_fa, data.mocap_quat[fa] / np.linalg.norm(data.mocap_quat[fa]))
    R_ph, R_fa = R_ph.reshape(3, 3), R_fa.reshape(3, 3)
    return R_ph.T @ R_fa, R_ph.T @ (data.mocap_pos[fa] - data.mocap_pos[ph])


def angles_of(R: np.ndarray) -> tuple[float, float]:
    """(θ, ψ) in radians of R = R_y(−θ)·R_x(ψ): the first column is (cos θ, 0, sin θ)."""
    th = float(np.arctan2(R[2, 0], R[0, 0]))
    c, s = np.cos(th), np.sin(th)
    M = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ R  # R_y(θ)·R = R_x(ψ)
    return th, float(np.arctan2(M[2, 1], M[1, 1]))


def articulation_from_data(model: mujoco.MjModel, data: mujoco.MjData) -> Articulation:
    """The articulation the mocap poses hold (rest for a model without a forearm)."""
    if not is_articulated(model):
        return Articulation()
    th, ps = angles_of(_relative(model, data)[0])
    return Articulation(float(np.degrees(th)), float(np.degrees(ps)))


def forearm_mocap_pose(phantom_pos, phantom_quat, T_forearm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World pose (pos, quat) of the forearm body for the phantom's world pose and the
    forearm's 4×4 transform in {ph} (Elbow.forearm_transform)."""
    R_ph = np.empty(9)
    mujoco.mju_quat2Mat(R_ph, np.asarray(phantom_quat, float))
    R_ph = R_ph.reshape(3, 3)
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (R_ph @ T_forearm[:3, :3]).ravel())
    return np.asarray(phantom_pos, float) + R_ph @ T_forearm[:3, 3], q


class ArmJoint:
    """The elbow of the scene's phantom, and its articulation vector for the kernels."""

    def __init__(self) -> None:
        self.elbow = Elbow(ArmPhantom())
        self.centre = self.elbow.centre
        self._last: tuple[Articulation, np.ndarray] | None = None

    def forearm_transform(self, art: Articulation) -> np.ndarray:
        """Elbow.forearm_transform with the centre computed once, and the last result kept
        (the env asks at every physics step, and the bend is still most of the time)."""
        if self._last is None or self._last[0] != art:
            R = self.elbow.rotation(art)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, self.centre - R @ self.centre
            self._last = (art, T)
        return self._last[1].copy()

    def packed(self, art: Articulation) -> np.ndarray:
        return pack(self.centre, self.elbow.station, self.elbow.half_width,
                    np.radians(art.flexion_deg), np.radians(art.rotation_deg))

    def packed_from(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """The packed articulation of the state: from the mocap poses' exact rotation (no
        round trip through degrees)."""
        th, ps = angles_of(_relative(model, data)[0])
        return pack(self.centre, self.elbow.station, self.elbow.half_width, th, ps)


_BENT: "weakref.WeakKeyDictionary[mujoco.MjModel, BentMeshes]" = weakref.WeakKeyDictionary()


def bent_meshes(model: mujoco.MjModel) -> "BentMeshes":
    """The model's one BentMeshes, for the model's life: every renderer of a model bends
    the same vertices, so they share the record of which articulation the model holds
    (and the rest vertices, read before the first bend)."""
    bent = _BENT.get(model)
    if bent is None:
        bent = _BENT[model] = BentMeshes(model)
    return bent




class BentMeshes:
    """Bends the skin and artery meshes of an articulated model to the state's articulation
    (writes model.mesh_vert / mesh_normal; `version` counts the changes, for renderers to
    upload and to key their caches on). Get it with `bent_meshes`: one per model."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self._model = weakref.ref(model)  # the registry's key: no reference back to it
        self.joint = ArmJoint()
        self.version = 0
        self._art = np.zeros(2)  # (θ, ψ) the meshes hold: rest
        self.meshes = []
        for name in BENT_MESHES:
            mid = model.mesh(name).id
            gid = int(np.flatnonzero(model.geom_dataid == mid)[0])
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, model.geom_quat[gid])
            R, t = R.reshape(3, 3), model.geom_pos[gid].copy()
            va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
            na, nn = model.mesh_normaladr[mid], model.mesh_normalnum[mid]
            if nn != vn:
                raise ValueError(f"mesh {name!r}: bending needs a normal per vertex, got {nn} normals for {vn} vertices")
            p = model.mesh_vert[va:va + vn].astype(np.float64) @ R.T + t  # the geom's frame → {ph}
            n = model.mesh_normal[na:na + nn].astype(np.float64) @ R.T
            self.meshes.append((mid, va, vn, na, R, t, p, n, np.empty_like(p), np.empty_like(n)))

    @property
    def model(self) -> mujoco.MjModel:
        return self._model()

    def update(self, data: mujoco.MjData) -> bool:
        """Bend the meshes to data's articulation; True if they changed."""
        art = self.joint.packed_from(self.model, data)
        if np.array_equal(art[5:7], self._art):
            return False
        for mid, va, vn, na, R, t, p, n, q, m in self.meshes:
            articulated_points(p, art, q)
            articulated_normals(p, n, art, m)
            self.model.mesh_vert[va:va + vn] = (q - t) @ R  # {ph} → the geom's frame
            self.model.mesh_normal[na:na + vn] = m @ R
        self._art = art[5:7].copy()
        self.version += 1
        return True

    def upload(self, context: mujoco.MjrContext) -> None:
        for mid, *_ in self.meshes:
            mujoco.mjr_uploadMesh(self.model, context, mid)


class CutHeightfields:
    """Keeps each part's collision heightfield on the bent skin: the cells over the blend
    (and one cell past it) are re-computed from the articulation; elsewhere each part's
    field is its rest share, rigid with its body."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.joint = ArmJoint()
        e = self.joint.elbow
        self._art = np.zeros(2)
        self.fields = []
        for name in ("skin_surface", FOREARM_HFIELD):
            hid = model.hfield(name).id
            nrow, ncol, size = model.hfield_nrow[hid], model.hfield_ncol[hid], model.hfield_size[hid].copy()
            adr = model.hfield_adr[hid]
            x = _column_x(nrow, ncol, size)
            y = np.linspace(-size[1], size[1], nrow)
            dx = x[1] - x[0]
            cols = np.flatnonzero(np.abs(x - e.station) <= e.half_width + 1.5 * dx)
            X, Y = np.meshgrid(x[cols], y)  # (nrow, len(cols)), row-major like the field
            self.fields.append((hid, adr, nrow, ncol, size, cols, np.column_stack([X.ravel(), Y.ravel()])))
        _, _, nrow, ncol, size, _, _ = self.fields[0]
        # The rest skin's top height: the phantom file's uncut field, as the compiler stores
        # it (rows from −y, scaled to a maximum of 1), whatever the model's fields hold now.
        field = mujoco.MjSpec.from_file(str(paths.require(paths.PHANTOM_DIR / "arm_phantom.xml"))).hfield("skin_surface")
        if (field.nrow, field.ncol) != (nrow, ncol):
            raise ValueError(f"the model's skin heightfield is {nrow}×{ncol}, the phantom file's {field.nrow}×{field.ncol}")
        rest = np.asarray(field.userdata, dtype=np.float64).reshape(nrow, ncol)
        self._rest = rest / rest.max()
        self._x0, self._y0 = -size[0], -size[1]
        self._dx, self._dy = 2 * size[0] / (ncol - 1), 2 * size[1] / (nrow - 1)
        self._scale = size[2]
        self._rest_m = np.ascontiguousarray(self._rest * self._scale)  # m
        self._shares = [share.ravel().astype(np.float32) for share in split_field(self._rest, size, e.station)]

    def update(self, data: mujoco.MjData) -> bool:
        """Re-cut both fields for data's articulation; True if they changed."""
        art = self.joint.packed_from(self.model, data)
        if np.array_equal(art[5:7], self._art):
            return False
        if not np.any(art[5:7]):  # rest: the fields' own shares, exactly
            for (hid, adr, nrow, ncol, *_), share in zip(self.fields, self._shares):
                self.model.hfield_data[adr:adr + nrow * ncol] = share
            self._art = art[5:7].copy()
            return True
        R, t = _relative(self.model, data)
        for part, (hid, adr, nrow, ncol, size, cols, xy) in enumerate(self.fields):
            # A cell's vertical line in its part's frame, in {ph}: the upper arm's frame is
            # {ph}; the forearm's is moved by (R, t).
            Rp, tp = (np.eye(3), np.zeros(3)) if part == 0 else (R, t)
            h = np.empty(len(xy))
            bent_heights(xy, Rp, tp, art, self._rest_m, self._x0, self._y0, self._dx, self._dy,
                         HEIGHT_ITERATIONS, h)
            h /= self._scale
            grid = self.model.hfield_data[adr:adr + nrow * ncol].reshape(nrow, ncol)
            grid[:, cols] = np.clip(h, 0.0, 1.0).reshape(nrow, len(cols))
        self._art = art[5:7].copy()
        return True
