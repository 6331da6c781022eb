"""What an episode leaves behind: summary.json, the stitched volume, episode.png, the Rerun
recording, and the short summary the main job prints."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from russ_sim.atomic import atomic_path, write_json


def write_outputs(out: Path, summary: dict, policy, log: dict, record: bool = True) -> None:
    """summary.json, volume.nrrd (+ _vessel), episode.png (path, force, Dice, events) and
    episode.rrd (Rerun) into `out`; every file written atomically."""
    out.mkdir(parents=True, exist_ok=True)
    if policy.frames:
        from russ_sim.compounding import compound, write_nrrd
        from russ_sim.transforms import invert

        method = "fine" if policy.config.fine_adjustment else "registration"
        poses = policy.stitched_poses(method)
        frames = [f._replace(T_base_probe=T) for f, T in zip(policy.frames, poses)]
        T_vol = invert(policy.T_base_ct) if policy.T_base_ct is not None else np.eye(4)
        write_nrrd(compound(frames, T_vol, spacing=0.0005), out / "volume.nrrd")
    _plot(out / "episode.png", summary, policy, log)
    if record:
        _record(out / "episode.rrd", policy, log)
    write_json(out / "summary.json", summary)


def _plot(path: Path, summary, policy, log) -> None:
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend is left alone

    fig = Figure(figsize=(11, 7))
    ax = fig.subplots(2, 2)
    t = log["time"]
    if len(t):
        ax[0, 0].plot(log["probe"][:, 1] * 1e3, log["probe"][:, 0] * 1e3, lw=0.8, label="probe")
        if policy.trajectory is not None:
            p = policy.trajectory.positions
            ax[0, 0].plot(p[:, 1] * 1e3, p[:, 0] * 1e3, "--", lw=0.8, label="plan (last)")
        ax[0, 0].set(xlabel="y_b (mm)", ylabel="x_b (mm)", title="probe path (top view)")
        ax[0, 0].legend(fontsize=8)
        ax[0, 1].plot(t, log["contact_force"], lw=0.6, label="contact (MuJoCo)")
        ax[0, 1].plot(t, log["force_cmd"], lw=0.6, label="desired")
        ax[0, 1].set(xlabel="sim time (s)", ylabel="N", title="contact force")
        ax[0, 1].legend(fontsize=8)
    if policy.dice_log:
        d = np.array(policy.dice_log)
        ax[1, 0].plot(d[:, 0], d[:, 1], ".", ms=2)
        ax[1, 0].axhline(policy.config.dice_threshold, color="r", lw=0.8)
    ax[1, 0].set(xlabel="sim time (s)", ylabel="Dice (Eq. 6)", title="motion monitor", ylim=(0.8, 1.01))
    for k, e in enumerate(policy.events):
        ax[1, 1].plot([e.time], [k], "o", ms=3)
        ax[1, 1].text(e.time, k, " " + e.kind, fontsize=6, va="center")
    ax[1, 1].set(xlabel="sim time (s)", title="events", yticks=[])
    fig.suptitle(f"seed {summary['seed']}: coverage {summary['coverage']:.2f}, moves {summary['moves_applied']}, "
                 f"detected {summary['moves_detected']}, RTF {summary['real_time_factor'] or 0:.2f}")
    fig.tight_layout()
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _record(path: Path, policy, log) -> None:
    import rerun as rr

    with atomic_path(path, ".rrd") as tmp:
        rec = rr.RecordingStream(application_id="russ_sim")
        rec.save(str(tmp))
        if policy.trajectory is not None:
            rec.log("world/plan", rr.LineStrips3D([policy.trajectory.positions]), static=True)
        if len(log["time"]):
            rec.log("world/probe_path", rr.LineStrips3D([log["probe"]]), static=True)
        for f in policy.frames[::5]:
            rec.set_time("sim_time", duration=f.time)
            rec.log("us/bmode", rr.Image(f.image))
            rec.log("world/probe", rr.Points3D([f.T_base_probe[:3, 3]], radii=0.002))
        for k in range(0, len(log["time"]), 10):
            rec.set_time("sim_time", duration=float(log["time"][k]))
            rec.log("plots/contact_force", rr.Scalars(float(log["contact_force"][k])))
        for e in policy.events:
            rec.set_time("sim_time", duration=e.time)
            rec.log("events", rr.TextLog(e.kind))
        rec.flush()
        del rec


def print_summary(s: dict) -> None:
    """The short human summary the main job prints."""
    def mm(v):
        return "—" if v is None else f"{v:.1f} mm"

    g = s["stitch_gap_mm"]
    rows = [
        ("phantom moves applied / detected", f"{s['moves_applied']} / {s['moves_detected']}"
         + (f"  (false stops {s['false_stops']})" if s["false_stops"] else "")),
        ("detection delay", ", ".join(f"{d:.2f} s" for d in s["detection_delay_s"]) or "—"),
        ("e_mc from the marker / with true marker poses",
         f"{', '.join(mm(e) for e in s['e_mc_mm']) or '—'} / {', '.join(mm(e) for e in s['e_mc_true_mm']) or '—'}"),
        ("resumed at the break point", ", ".join(str(r) for r in s["resumed"]) or "—"),
        ("sweep complete", str(s["sweep_complete"]) + (f" ({s['failure']})" if s.get("failure") else "")),
        ("coverage of the planned artery", f"{100 * s['coverage']:.1f} %"),
        ("vessel fully in view (fraction of scan time)", f"{s['vessel_in_view_fraction']:.3f}"),
        ("vessel centerline error", mm(s["centerline_error_mm"])),
        ("stitch gap none / registration / fine", f"{mm(g['none'])} / {mm(g['registration'])} / {mm(g['fine'])}"),
        ("confidence corrections", str(s["confidence_corrections"])),
        ("contact force while scanning", f"{s['force_mean_N']:.2f} ± {s['force_std_N']:.2f} N (max {s['force_max_N']:.2f} N)"),
        ("hand–eye residual / true error", f"{s['hand_eye_residual_mm']:.2f} / {s['hand_eye_error_mm']:.2f} mm"),
        ("sim time / wall time", f"{s['sim_time_s']:.1f} s / {s['wall_time_s']:.1f} s"),
        ("real-time factor (episode loop)", f"{s['real_time_factor']:.2f}x on {s['compute_threads']} thread(s)"),
        ("vessel masks of the tracked frames (after the loop)", f"{s['vessel_masks_wall_s']:.1f} s"),
    ]
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
