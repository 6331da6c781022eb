"""Figures of the articulated arm (docs/twin.md, docs/policy.md).

    python scripts/articulated_figures.py [--out docs/figures] [--seed 3200]

articulated_arm.png: the arm from the side at rest, at 15° and 30° of elbow flexion, and
at 30° of flexion with the forearm turned 30° (the bent skin the camera sees, the artery
inside it). articulated_volume.png: one part-wise episode with a flexion move (the
`articulated` sweep's first flexion seed): the compounded vessel volume (maximum
projection from the side) of the sweep before the move as it was scanned, and of both
sweeps stitched onto the bent arm, with the true artery's centreline. Prints the
episode's flexion (true and registered) and its artery TRE.
"""

import argparse
from pathlib import Path

from russ_sim import paths  # first: picks the headless GL backend before mujoco loads

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from russ_sim.phantom.articulation import Articulation  # noqa: E402
from russ_sim.scene import SceneConfig, build_model, park_robot, reset_to_home  # noqa: E402
from russ_sim.scene.articulated import ArmJoint, bent_meshes, forearm_mocap_pose  # noqa: E402
from russ_sim.scene.render import make_renderer  # noqa: E402

BENDS = [Articulation(0.0, 0.0), Articulation(15.0, 0.0), Articulation(30.0, 0.0), Articulation(30.0, 30.0)]


def arm_views(out: Path) -> None:
    m = build_model(SceneConfig(articulated=True))
    d = mujoco.MjData(m)
    reset_to_home(m, d)
    park_robot(m, d)
    r = make_renderer(m, 360, 640)
    bent = bent_meshes(m)
    opt = mujoco.MjvOption()
    opt.geomgroup[2] = 0  # no robot
    opt.geomgroup[4] = 1  # the artery inside the arm
    m.geom_rgba[m.geom("skin").id, 3] = 0.55
    cam = mujoco.MjvCamera()
    cam.lookat[:] = [0.58, 0.0, 0.08]
    cam.distance, cam.azimuth, cam.elevation = 0.62, 20.0, -14.0
    joint = ArmJoint()
    fig, axes = plt.subplots(2, 2, figsize=(10, 5.8))
    for ax, art in zip(axes.ravel(), BENDS):
        d.mocap_pos[1], d.mocap_quat[1] = forearm_mocap_pose(d.mocap_pos[0], d.mocap_quat[0],
                                                             joint.elbow.forearm_transform(art))
        mujoco.mj_forward(m, d)
        if bent.update(d):
            r._gl_context.make_current()
            bent.upload(r._mjr_context)
        r.update_scene(d, camera=cam, scene_option=opt)
        ax.imshow(r.render())
        ax.set_title(f"flexion {art.flexion_deg:.0f}°, forearm rotation {art.rotation_deg:.0f}°", fontsize=10)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "articulated_arm.png", dpi=110)
    plt.close(fig)
    r.close()
    print(f"wrote {out / 'articulated_arm.png'}")


def volume_views(out: Path, seed: int) -> None:
    from russ_sim.compounding import compound
    from russ_sim.config import load_task
    from russ_sim.episode import run_episode
    from russ_sim.episode.metrics import _true_centerline
    from russ_sim.experiments.paper import ARTICULATED_SETTINGS
    from russ_sim.transforms import invert

    cfg = load_task("fast_scan", **ARTICULATED_SETTINGS, move_kind="flexion", motion_model="parts")
    res = run_episode(seed=seed, config=cfg, progress=False, record=False)
    s, policy, log = res.summary, res.policy, res.log
    reg = next(e for e in s["events"] if e["kind"] == "reregistered")
    print(f"seed {seed}: true flexion {log['articulation'][-1][0]:.1f}°, registered {reg['flexion_deg']:.1f}°; "
          f"artery TRE along the remaining path {s['path_tre_mm'][0]['mean']:.2f} mm (forearm "
          f"{s['path_tre_mm'][0]['forearm']:.2f} mm); sweep complete {s['sweep_complete']}")
    frames = policy.frames
    before = [f for f in frames if f.sweep == 0]
    stitched = [f._replace(T_base_probe=T) for f, T in zip(frames, policy.stitched_poses("fine"))]
    panels = [("before the move: the first sweep, as scanned", before, policy.beliefs[0].T_upper, 0),
              ("after: both sweeps stitched onto the bent arm", stitched, policy.beliefs[-1].T_upper, -1)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharex=True, sharey=True)
    for ax, (title, fr, T_upper, when) in zip(axes, panels):
        T_vol = invert(T_upper)
        vol = compound(fr, T_vol, spacing=0.0005)
        mip = vol.vessel.max(axis=1).T  # x along the arm, z up (a side view)
        lo = vol.origin
        extent = [lo[0], lo[0] + vol.spacing * mip.shape[1], lo[2], lo[2] + vol.spacing * mip.shape[0]]
        ax.imshow(mip, origin="lower", extent=[1e3 * e for e in extent], cmap="magma", aspect="auto")
        line = _true_centerline(log["phantom"][when], log["articulation"][when])
        line = line @ T_vol[:3, :3].T + T_vol[:3, 3]
        inside = (line[:, 0] > -0.09) & (line[:, 0] < 0.06)
        ax.set_facecolor("black")
        ax.plot(1e3 * line[inside, 0], 1e3 * line[inside, 2], "c--", lw=1, label="true centreline")
        ax.axvline(1e3 * policy.elbow_station, color="w", lw=0.8, ls=":", label="elbow (from the CT)")
        ax.set(title=title, xlabel="x along the arm, CT frame (mm)", ylabel="z (mm)", xlim=(-90, 60), ylim=(25, 85))
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "articulated_volume.png", dpi=110)
    plt.close(fig)
    print(f"wrote {out / 'articulated_volume.png'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=paths.ROOT / "docs" / "figures")
    ap.add_argument("--seed", type=int, default=3200, help="episode seed (3200: the articulated sweep's first flexion)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    arm_views(args.out)
    volume_views(args.out, args.seed)


if __name__ == "__main__":
    main()
