"""Sensor timings at the default settings: ms per frame, median of repeated frames.

    python scripts/bench_sensors.py [--frames 30] [--out FILE.json] [--phase-minutes M]

--phase-minutes M: afterwards, call the four twin frames' fast maps in turn for M minutes,
each round with the contention probe, and print the map's time in quiet, contended and
heavily contended rounds (this VM's speed comes in phases; one run samples few of them).

Runs on this machine with its default thread settings; figures come with the settings
and machine they were taken on.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import russ_sim  # noqa: F401  (first: headless GL backend before mujoco loads)

import mujoco
import numpy as np

from russ_sim.atomic import write_json
from russ_sim.scene import build_model, reset_to_home
from russ_sim.sensors import CameraConfig, RGBDCamera

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _median_ms(fn, frames: int) -> tuple[float, float, float]:
    """(median, p90 − p10, best) ms of `frames` calls after a warm one."""
    fn()  # warm
    t = []
    for _ in range(frames):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return _summary(np.array(t) * 1e3)


def _interleaved_ms(fns, rounds: int) -> list[np.ndarray]:
    """ms per call of each fn, called in turn for `rounds` rounds: this VM's speed drifts in
    phases of seconds (up to 1.6x), so calls spread over the run sample its phases alike."""
    for fn in fns:
        fn()  # warm
    t = [[] for _ in fns]
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            t[i].append(time.perf_counter() - t0)
    return [np.array(v) * 1e3 for v in t]


def _contention_probe():
    """A machine-speed reference timed with the maps: a sum over 16 KB (L1-resident), 2000
    times, ~0.43 ms on a quiet core of this VM. Its time doubles in the VM's phases when a
    neighbour shares the physical core (L1/L2 throughput halves; measured), which slow the
    confidence map ~1.5x: the bench prints the map's time in quiet and contended rounds."""
    from numba import njit

    @njit(cache=True, fastmath=True)
    def l1_sum(a, reps):
        s = 0.0
        for _ in range(reps):
            for i in range(a.size):
                s += a[i]
        return s

    a = np.ones(4096, np.float32)
    return lambda: l1_sum(a, 2000)


def _phases(probe, images, confidence_map, minutes: float) -> dict:
    """The fast map of each image in turn, each round after the probe, for `minutes`;
    the calls grouped by their round's probe time against the quietest: quiet (< 1.25x),
    contended (1.25–2.25x), heavy (≥ 2.25x). Prints and returns the groups' figures."""
    probe()
    for img in images:
        confidence_map(img)
    p, t = [], []
    end = time.perf_counter() + 60.0 * minutes
    while time.perf_counter() < end or not p:  # at least one round
        t0 = time.perf_counter()
        probe()
        p.append(time.perf_counter() - t0)
        for img in images:
            t0 = time.perf_counter()
            confidence_map(img)
            t.append(time.perf_counter() - t0)
    ratio = np.repeat(np.array(p) / min(p), len(images))
    t = np.array(t) * 1e3
    out = {"calls": int(t.size), "over_50ms_share": float(np.mean(t > 50.0)), "median": float(np.median(t))}
    print(f"  confidence map, {minutes:g} min of twin frames in turn ({t.size} calls): median {out['median']:.1f} ms, "
          f"{100 * out['over_50ms_share']:.1f} % of the calls over 50 ms; by the round's contention probe:")
    groups = (("quiet", "< 1.25x", ratio < 1.25), ("contended", "1.25-2.25x", (ratio >= 1.25) & (ratio < 2.25)),
              ("heavy", ">= 2.25x", ratio >= 2.25))
    for key, band, sel in groups:
        if sel.any():
            v = t[sel]
            out[key] = {"calls": int(sel.sum()), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                        "max": float(v.max())}
            print(f"    {key:9s} ({band} the quietest probe): {sel.sum()} calls, median {np.median(v):.1f} ms, p90 "
                  f"{np.percentile(v, 90):.1f}, max {v.max():.1f}")
    return out


def _summary(t: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(t)), float(np.percentile(t, 90) - np.percentile(t, 10)), float(t.min())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="frames timed per figure (default 30)")
    ap.add_argument("--out", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument("--phase-minutes", type=float, default=0.0,
                    help="then time the twin frames' fast maps in turn for this long, split by the contention probe")
    args = ap.parse_args()
    if args.frames < 1:
        ap.error("--frames must be >= 1")
    if not (np.isfinite(args.phase_minutes) and args.phase_minutes >= 0):
        ap.error("--phase-minutes must be a finite number >= 0")
    model = build_model()
    data = mujoco.MjData(model)
    reset_to_home(model, data)
    rng = np.random.default_rng(0)
    cfg = CameraConfig()
    cam = RGBDCamera(model, cfg)
    res = {}
    res["rgbd_capture_ms"] = _median_ms(lambda: cam.capture(data, rng), args.frames)
    res["rgbd_render_only_ms"] = _median_ms(lambda: cam._rgbd.render(data, cfg.camera), args.frames)
    single = RGBDCamera(model, CameraConfig(layered=False))  # baseline: one pass of the whole scene
    res["rgbd_capture_single_pass_ms"] = _median_ms(lambda: single.capture(data, rng), args.frames)
    single.close()
    res["segmentation_ms"] = _median_ms(lambda: cam.render_segmentation(data), args.frames)
    cam.close()

    # B-mode of the probe pressed on the arm above the artery.
    from russ_sim.control.scenarios import approach
    from russ_sim.phantom.pose import phantom_pose, skin_point
    from russ_sim.planning.orientation import probe_down_quat
    from russ_sim.control import ControlLoop
    from russ_sim.phantom import ArmPhantom
    from russ_sim.sensors import UltrasoundProbe

    R, p = phantom_pose(model, data)
    ph = ArmPhantom()
    centre = ph.artery_centerline(np.array([-0.12]))[0]
    approach(ControlLoop(model, data), skin_point(ph, R, p, -0.12, centre[1]), probe_down_quat(R), 5.0)
    probe = UltrasoundProbe(model)
    res["bmode_ms"] = _median_ms(lambda: probe.render(data), args.frames)

    # Confidence maps on a 550×375 B-mode-like frame (speckle, lumen, lateral shadow), and
    # on the next frame warm-started from the previous map, as in the loop.
    from speckle_frames import speckle_image  # scripts/ helper, shared with the tests

    from russ_sim.sensors.confidence import confidence_map

    from russ_sim.sensors.confidence import TOL, _solve_fast, edge_weights

    twin = probe.render(data).image  # the pressed frame above: speckle, lumen, bone-free
    # three more twin frames: the probe pressed at other points along and across the arm
    loop = ControlLoop(model, data)
    more_twins = []
    for x_arm, dy in ((-0.08, 0.004), (-0.16, -0.006), (-0.10, 0.012)):
        c = ph.artery_centerline(np.array([x_arm]))[0]
        approach(loop, skin_point(ph, R, p, x_arm, c[1] + dy), probe_down_quat(R), 5.0)
        more_twins.append((f"twin at x={x_arm:+.2f} m, dy={dy * 1e3:+.0f} mm", probe.render(data).image))
    img0 = speckle_image(seed=0, shadow_cols=60, lumen=((250, 190), 40))
    img1 = speckle_image(seed=1, shadow_cols=60, lumen=((252, 190), 40))
    reps = max(5, args.frames // 3)  # the fast map: as many calls as camera frames / 3 (10 by default)
    reps_exact = 3  # the SuperLU reference takes ~1.2 s a call
    conf = {}
    frames = [("twin", twin, None)] + [(f"twin{i + 2}", img, None) for i, (_, img) in enumerate(more_twins)]
    frames.append(("shadow", img1, img0))
    probe_t, *fast_t = _interleaved_ms(
        [_contention_probe()] + [lambda img=img: confidence_map(img, method="fast") for _, img, _ in frames], reps)
    for (name, img, prev), t in zip(frames, fast_t):
        exact = confidence_map(img, method="exact")
        entry = {"exact_ms": _median_ms(lambda img=img: confidence_map(img, method="exact"), reps_exact),
                 "fast_ms": _summary(t),
                 "iterations": _solve_fast(edge_weights(img), *img.shape, TOL, None)[1]}
        err = np.abs(confidence_map(img, method="fast") - exact)
        entry["fast_error_mean_max"] = (float(err.mean()), float(err.max()))
        if prev is not None:  # the next frame of a sweep, warm-started from the previous map
            start = confidence_map(prev, method="exact")
            entry["warm_ms"] = _median_ms(
                lambda img=img, start=start: confidence_map(img, method="fast", initial=start), reps)
            err = np.abs(confidence_map(img, method="fast", initial=start) - exact)
            entry["warm_error_mean_max"] = (float(err.mean()), float(err.max()))
        conf[name] = entry
    res["confidence"] = conf
    twin_t = np.concatenate(fast_t[:-1])
    res["confidence_fast_twin_all_ms"] = {"median": float(np.median(twin_t)), "p10": float(np.percentile(twin_t, 10)),
                                          "p90": float(np.percentile(twin_t, 90)), "calls": int(twin_t.size)}
    # rounds whose probe ran ≥ 1.25x its quietest time: a neighbour on the core (as _phases)
    contended = probe_t >= 1.25 * probe_t.min()
    by_round = np.stack(fast_t[:-1], axis=1)  # rounds × twin frames
    res["contention_probe_ms"] = {"median": float(np.median(probe_t)), "best": float(probe_t.min()),
                                  "contended_rounds": int(contended.sum()), "rounds": int(contended.size)}
    for key, sel in (("quiet", ~contended), ("contended", contended)):
        if sel.any():
            res[f"confidence_fast_twin_{key}_ms"] = float(np.median(by_round[sel]))
    print(f"Sensors at default settings (median of {args.frames} frames, and the best frame)")
    print(f"  RGB-D {cfg.width}x{cfg.height} capture (layered render + depth model + noise): "
          f"{res['rgbd_capture_ms'][0]:.1f} ms (best {res['rgbd_capture_ms'][2]:.1f})   goal ≤ 25 ms")
    print(f"    the same with a single pass of the whole scene: {res['rgbd_capture_single_pass_ms'][0]:.1f} ms "
          f"({res['rgbd_capture_ms'][0] / res['rgbd_capture_single_pass_ms'][0]:.2f}x); "
          f"the single-pass render alone: {res['rgbd_render_only_ms'][0]:.1f} ms")
    print(f"  ground-truth segmentation (on request): {res['segmentation_ms'][0]:.1f} ms")
    print(f"  B-mode 375x550 (probe pressed on the arm): {res['bmode_ms'][0]:.1f} ms (best {res['bmode_ms'][2]:.1f})   goal ≤ 10 ms")
    labels = [("twin", "twin B-mode frame")] + [(f"twin{i + 2}", lab) for i, (lab, _) in enumerate(more_twins)]
    print(f"  confidence map 550x375 (fast: median of {reps} calls per frame, the frames called in turn; "
          f"exact: of {reps_exact}):")
    for name, label in labels + [("shadow", "synthetic speckle + lumen + 60-column shadow")]:
        e = conf[name]
        goal = "goal ≤ 50 ms" if name != "shadow" else "(a stress frame: the goal is for twin frames)"
        print(f"    {label}: exact (SuperLU) {e['exact_ms'][0]:.0f} ms; "
              f"fast (tol {TOL:g}) {e['fast_ms'][0]:.0f} ms (best {e['fast_ms'][2]:.0f}, {e['iterations']} CG iterations, "
              f"{e['exact_ms'][0] / e['fast_ms'][0]:.1f}x faster), error vs exact mean "
              f"{e['fast_error_mean_max'][0]:.4f} / max {e['fast_error_mean_max'][1]:.4f}   {goal}")
        if "warm_ms" in e:
            print(f"      warm-started from the previous frame's map: {e['warm_ms'][0]:.0f} ms, error mean "
                  f"{e['warm_error_mean_max'][0]:.4f} / max {e['warm_error_mean_max'][1]:.4f}")
    a = res["confidence_fast_twin_all_ms"]
    print(f"    all {a['calls']} fast calls on the twin frames: median {a['median']:.0f} ms "
          f"(p10 {a['p10']:.0f}, p90 {a['p90']:.0f})   goal ≤ 50 ms")
    c = res["contention_probe_ms"]
    split = "; ".join(f"{key} rounds {res[f'confidence_fast_twin_{key}_ms']:.0f} ms" for key in ("quiet", "contended")
                      if f"confidence_fast_twin_{key}_ms" in res)
    print(f"    VM contention probe (L1-resident sum, timed in each round): median {c['median']:.2f} ms, best "
          f"{c['best']:.2f}; {c['contended_rounds']} of {c['rounds']} rounds contended (≥ 1.25x best); twin map: {split}")
    if args.phase_minutes > 0:
        res["confidence_phases"] = _phases(_contention_probe(), [img for _, img, _ in frames[:-1]], confidence_map,
                                           args.phase_minutes)
    if args.out:
        out = {"figures_ms": res, "settings": {"camera": cfg.__dict__},
               "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "mujoco": mujoco.__version__}}
        write_json(args.out, json.loads(json.dumps(out, default=str)))  # dataclass fields as text
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
