"""russ-sim command line.

    russ-sim run [--seed S] [--out DIR] [--task T] [--case 1|2]   main job: one motion-aware episode
    russ-sim press-slide [--seed S]       twin-core check: press and slide the probe on the phantom
    russ-sim sweep EXPERIMENT --episodes N --workers W --out DIR [--ray ADDRESS]   a paper experiment
        [--set KEY=VALUE ...] [--grid KEY=V1,V2 ...]   settings of every episode; ablation arms, same seeds
        [--arm KEY=VALUE ...]             one-at-a-time arms beside the reference (e.g. an error budget)
    russ-sim bench --out FILE.json        component timings (ms, median) with machine and settings
    russ-sim train-seg --variant arm|forearm [--out FILE]   train the arm UNet-VGG16 on renders
    russ-sim train-bmode [--out FILE]     train the B-mode vessel U-Net on rendered sweeps
    russ-sim eval-seg [--n N] [--seed S]  Table I on held-out renders: Dice, ms/image, both variants
    russ-sim eval-bmode                   vessel centroid error on held-out sweeps
    russ-sim eval-trigger                 motion trigger: static scene + robot sweep, 5 mm / 3 deg moves
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from russ_sim.atomic import usable_dir, write_json
from russ_sim.threads import cpu_count


def cmd_run(args: argparse.Namespace) -> int:
    """Main job: one full motion-aware episode of the task, metrics against ground truth."""
    from russ_sim.config import load_task, parse_setting

    # Settings and the output folder are checked before anything is built or run.
    overrides = {}
    if args.case is not None:
        overrides["move_case"] = args.case
    try:
        for item in args.set or []:
            key, value = parse_setting(item)
            overrides[key] = value
        if args.sensors == "process":  # unless --set chose otherwise
            overrides.setdefault("sensor_latency_frames", 1)
            overrides.setdefault("sensor_process", True)
        config = load_task(args.task, **overrides)
    except ValueError as exc:
        raise SystemExit(f"russ-sim run: {exc}") from None
    out = Path(args.out) if args.out else Path("runs") / f"{config.name}_seed{args.seed}"
    try:
        usable_dir(out)
    except OSError as exc:
        raise SystemExit(f"russ-sim run: --out: {exc}") from None
    from russ_sim.episode import print_summary, run_episode

    # one core each for this process and the sensor process (measured best: 0.89-0.92x vs 0.71x with two)
    threads = args.threads if args.threads is not None else (1 if config.sensor_process else cpu_count())
    where = ("in a second process, each frame observed one frame period after its exposure" if config.sensor_process
             else "in this process" + (", one frame period late" if config.sensor_latency_frames else ""))
    print(f"russ-sim run: task {config.name} (case {config.move_case}, {config.moves} move(s)), seed {args.seed}; "
          f"sensors: camera {config.control_hz / config.camera_every:.1f} fps, ultrasound "
          f"{config.control_hz / config.ultrasound_every:.0f} fps, rendered {where} ...", flush=True)
    res = run_episode(seed=args.seed, config=config, out_dir=out, progress=not args.quiet, record=not args.no_record,
                      threads=threads)
    print_summary(res.summary)
    print(f"  wrote {out}/summary.json, episode.png, volume.nrrd (+ _vessel)" + ("" if args.no_record else ", episode.rrd"))
    return 0 if res.summary["sweep_complete"] else 1


def cmd_press_slide(args: argparse.Namespace) -> int:
    from russ_sim.control.scenarios import press, slide

    rng = np.random.default_rng(args.seed)
    # A random start on the arm's upper part, reproducible from the seed.
    x0 = float(rng.uniform(-0.20, 0.20 - args.distance))
    y0 = float(rng.uniform(-0.005, 0.005))
    t0 = time.perf_counter()
    print(f"russ-sim run: seed {args.seed}; pressing {args.force:g} N at phantom x = {x0 * 1e3:.0f} mm ...", flush=True)
    p = press(force=args.force, station=(x0, y0))
    print(f"russ-sim run: sliding {args.distance * 1e3:.0f} mm at {args.speed * 1e3:.0f} mm/s ...", flush=True)
    s = slide(distance=args.distance, speed=args.speed, force=args.force, start=(x0, y0))
    wall = time.perf_counter() - t0
    rows = [
        ("press: contact force (MuJoCo)", f"{p.force_true:.3f} ± {p.force_true_std:.3f} N", f"desired {p.desired_force:g} N"),
        ("press: force error", f"{abs(p.force_true - p.desired_force):.3f} N", "goal < 0.5 N"),
        ("press: wrench estimate vs contact", f"{100 * p.wrench_error_rel:.2f} %", "goal < 10 %"),
        ("press: tissue indentation", f"{p.indentation * 1e3:.2f} mm", f"{p.tissue_stiffness / 1000:.2f} N/mm"),
        ("slide: lateral error max", f"{s.lateral_error_max * 1e3:.3f} mm", "goal < 2 mm"),
        ("slide: contact force range", f"{s.force_min:.2f} … {s.force_max:.2f} N", "goal 4 … 6 N"),
        ("slide: face vs true skin (in contact)", f"{s.gap_min * 1e3:+.2f} … {s.gap_max * 1e3:+.2f} mm", "goal within ±1 mm"),
        ("slide: time in contact", f"{100 * s.contact_fraction:.1f} %", ""),
    ]
    width = max(len(r[0]) for r in rows)
    print()
    for name, value, note in rows:
        print(f"  {name:<{width}}  {value:>22}   {note}")
    sim = p.sim_time + s.sim_time
    print(f"\n  simulated {sim:.1f} s of physics in {wall:.1f} s wall time ({sim / wall:.1f}x real time, incl. metrics)")
    if args.out:
        out = Path(args.out)
        write_json(out / "press_slide.json", {
            "seed": args.seed, "station_m": [x0, y0],
            "press": {k: float(v) for k, v in p._asdict().items()},
            "slide": {k: float(v) for k, v in s._asdict().items() if np.ndim(v) == 0},
        })
        print(f"  wrote {out / 'press_slide.json'}")
    return 0


def _weights_dir() -> Path:
    from russ_sim.perception.checkpoint import WEIGHTS_DIR

    return WEIGHTS_DIR


def cmd_train_seg(args: argparse.Namespace) -> int:
    from russ_sim.training.train_segmenter import SegTrainConfig, train_segmenter

    try:  # the config names the valid choices of a bad setting
        cfg = SegTrainConfig(variant=args.variant, width=args.width, input_width=args.input_width,
                             input_height=args.input_height, n_images=args.images,
                             data_seed=args.data_seed if args.data_seed is not None else (1 if args.variant == "arm" else 2),
                             epochs=args.epochs, max_iters=args.max_iters, loss=args.loss, threads=args.threads,
                             seed=args.seed, init_from=args.init_from, lr=args.lr,
                             yaw_range_deg=args.yaw_range, val_seed=args.val_seed)
    except ValueError as exc:
        raise SystemExit(f"russ-sim train-seg: {exc}") from None
    out = Path(args.out) if args.out else _weights_dir() / f"unet_vgg16_{args.variant}.pt"
    m = train_segmenter(cfg, out, progress=not args.quiet)
    print(f"train-seg: best validation Dice {m['val_dice_mean']:.4f} ± {m['val_dice_std']:.4f} after "
          f"{m['iterations']} iterations -> {out}")
    return 0


def cmd_train_bmode(args: argparse.Namespace) -> int:
    from russ_sim.training.train_bmode import BModeTrainConfig, train_bmode

    try:
        cfg = BModeTrainConfig(n_sweeps=args.sweeps, epochs=args.epochs, max_iters=args.max_iters, loss=args.loss,
                               threads=args.threads, seed=args.seed)
    except ValueError as exc:
        raise SystemExit(f"russ-sim train-bmode: {exc}") from None
    out = Path(args.out) if args.out else _weights_dir() / "bmode_unet_vessel.pt"
    m = train_bmode(cfg, out, progress=not args.quiet)
    print(f"train-bmode: best validation centroid error {m['centroid_error_median_mm']:.3f} mm (median) after "
          f"{m['iterations']} iterations -> {out}")
    return 0


def _precision_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                        help="network inference precision (auto: bf16 on CPUs with AMX tiles, else fp32)")


def cmd_eval_seg(args: argparse.Namespace) -> int:
    import torch

    from russ_sim.training.evaluate import evaluate_segmentation, time_full_width

    torch.set_num_threads(args.threads)
    backends = tuple(args.backends.split(","))
    results = [evaluate_segmentation(v, args.n, args.seed + k, backends, progress=not args.quiet,
                                     precision=args.precision)
               for k, v in enumerate(args.variants.split(","))]
    if "arm" in args.variants.split(",") and args.n_default > 0:  # the env's own look (no randomisation)
        results.append(evaluate_segmentation("arm", args.n_default, args.seed + 10, backends, progress=not args.quiet,
                                             randomize_look=False, precision=args.precision))
    full = [time_full_width(tuple(results[0]["backends"].get("learned", {}).get("input_size", (256, 192)))),
            time_full_width((512, 512))]
    from russ_sim.perception.precision import inference_dtype

    print(f"\nTable I (held-out renders, Dice at the camera's {results[0]['frame_size'][0]}x"
          f"{results[0]['frame_size'][1]}; ms per image incl. resizing, {args.threads} CPU thread(s), learned net in "
          f"{str(inference_dtype(args.precision)).removeprefix('torch.')})")
    print(f"  {'dataset':<22} {'backend':<10} {'Dice':>17} {'occluded':>9} {'min':>6} {'ms/image':>9}  samples (occluded)")
    for r in results:
        name = f"{r['variant']} ({'randomised' if r['randomized'] else 'default look'})"
        for b, row in r["backends"].items():
            print(f"  {name:<22} {b:<10} {row['dice_mean']:>8.4f} ± {row['dice_std']:.4f} "
                  f"{row['dice_occluded_mean']:>9.4f} {row['dice_min']:>6.3f} {row['ms_median']:>9.1f}  "
                  f"{r['n_images']} ({r['n_occluded']}), seed {r['seed']}")
    for f in full:
        print(f"  full-width UNet-VGG16 (width {f['width']:g}, {f['parameters'] / 1e6:.1f} M params) at "
              f"{f['input_size'][0]}x{f['input_size'][1]}: {f['ms_median']:.0f} ms per image (forward only)")
    print("  paper (GTX 1080, 512x512): phantom 0.94 ± 0.04, 5.3 ± 0.6 ms (633); forearm 0.95 ± 0.03, 5.4 ± 0.6 ms (704)")
    if args.out:
        write_json(Path(args.out), {"segmentation": results, "full_width": full, "threads": args.threads})
        print(f"  wrote {args.out}")
    return 0


def cmd_eval_bmode(args: argparse.Namespace) -> int:
    import torch

    from russ_sim.training.evaluate import evaluate_vessel

    torch.set_num_threads(args.threads)
    r = evaluate_vessel(args.sweeps, 25, args.seed, progress=not args.quiet, precision=args.precision)
    print(f"\nB-mode vessel U-Net on held-out sweeps ({r['n_sweeps']} sweeps, {r['n_frames']} frames, seed {r['seed']}, "
          f"unseen scatterer seeds):")
    print(f"  centroid error: median {r['centroid_error_median_mm']:.3f} mm, p90 {r['centroid_error_p90_mm']:.3f} mm, "
          f"max {r['centroid_error_max_mm']:.3f} mm over {r['n_with_vessel'] - r['missed']} frames with the vessel "
          f"(goal: median < 0.5 mm)")
    print(f"  missed {r['missed']}/{r['n_with_vessel']}; false detections {r['false_detections']}/{r['n_without_vessel']} "
          f"frames without the vessel; Dice {r['dice_mean']:.4f} ± {r['dice_std']:.4f}; {r['ms_median']:.1f} ms per frame")
    if args.out:
        write_json(Path(args.out), r)
        print(f"  wrote {args.out}")
    return 0


def cmd_eval_trigger(args: argparse.Namespace) -> int:
    import torch

    from russ_sim.perception import load_arm_segmenter
    from russ_sim.perception.motion import MotionTriggerConfig
    from russ_sim.training.evaluate import trigger_scenarios

    torch.set_num_threads(args.threads)
    try:
        cfg = MotionTriggerConfig(lag_frames=args.lag, threshold=args.threshold, mode=args.mode)
    except ValueError as exc:
        raise SystemExit(f"russ-sim eval-trigger: {exc}") from None
    # The oracle reads the ground truth of the scenario's own scene, so the runner makes it.
    seg = None if args.backend == "oracle" else load_arm_segmenter("arm", args.backend, precision=args.precision)
    runs = trigger_scenarios(seg, cfg, static_s=args.static_s, seed=args.seed, progress=not args.quiet)
    fps = 30.0
    print(f"\nMotion trigger ({args.backend} masks, mode {cfg.mode}, j = {cfg.lag_frames} frames, T_dice = "
          f"{cfg.threshold}, {cfg.consecutive} frames in a row; camera noise on; probe sweeping along the arm in contact)")
    ok = True
    for r in runs:
        if r.move_frame is None:
            good = r.trigger_frame is None
            print(f"  {r.name:<28} {r.frames} frames ({r.frames / fps:.0f} s): "
                  f"{'no trigger' if good else f'FALSE TRIGGER at frame {r.trigger_frame}'}; lowest score {r.min_score:.4f}")
        else:
            d = r.delay_s(fps)
            good = d is not None and d <= 0.3
            early = r.trigger_frame is not None and r.trigger_frame < r.move_frame
            what = ("FALSE TRIGGER before the move" if early else
                    f"triggered after {d:.3f} s" if d is not None else "NOT triggered")
            print(f"  {r.name:<28} {what} (goal <= 0.3 s); lowest score before the move {r.min_score:.4f}")
        ok &= good
    print(f"  {'all met' if ok else 'NOT all met'}")
    if args.out:
        write_json(Path(args.out), {"config": cfg.__dict__, "backend": args.backend,
                                            "runs": [{**r._asdict(), "delay_s": r.delay_s(fps)} for r in runs]})
        print(f"  wrote {args.out}")
    return 0 if ok else 1


def cmd_bench(args: argparse.Namespace) -> int:
    from russ_sim.bench.timings import write_bench

    rep = write_bench(Path(args.out), repeats=args.repeats, episode_s=args.episode_s)
    t = rep["timings_ms_median"]
    width = max(len(k) for k in t)
    print(f"russ-sim bench: median of {args.repeats} calls, 1 thread (torch, numba), nets in "
          f"{rep['settings']['inference']}, load {rep['machine']['load_average_1min']:.1f}")
    for k, v in t.items():
        unit = "x" if k.endswith(("speedup", "ratio")) else "ms"
        print(f"  {k:<{width}}  {v:9.2f} {unit}")
    if rep["episode"] is not None:
        e = rep["episode"]
        i = rep["episode_inline"]
        print(f"  {'episode_real_time_factor':<{width}}  {e['real_time_factor']:9.2f} x  ({e['task']}, first "
              f"{e['sim_s']:.0f} sim s as the main job: sensors in a second process, 1 thread each; inline "
              f"rendering on {i['threads']} thread(s) in the same run {i['real_time_factor']:.2f} x)")
        a = rep["episode_articulated"]
        print(f"  {'articulated_vs_rigid_rtf_ratio':<{width}}  {a['ratio']:9.2f} x  (first {a['sim_s']:.0f} sim s with "
              f"the move, the part-wise pipeline: elbow flexion {', '.join(f'{v:.2f}' for v in a['articulated'])} x "
              f"against a board move in the rigid scene {', '.join(f'{v:.2f}' for v in a['rigid'])} x, in alternation)")
    b = rep["scan_budget"]
    print(f"  CPU s per simulated s while scanning ({b['task']}: camera {b['rates_hz']['camera']:.0f} Hz, "
          f"B-mode {b['rates_hz']['ultrasound']:.0f} Hz, control {b['rates_hz']['control']:.0f} Hz):")
    for k, v in b["cpu_s_per_sim_s"].items():
        print(f"    {k:<22} {v:6.3f}")
    print(f"    {'total':<22} {b['total_cpu_s_per_sim_s']:6.3f}  -> real-time factor at most "
          f"{b['rtf_bound_one_core']:.2f}x on one core, {b['rtf_bound_all_cores']:.2f}x on {b['cores']} perfectly split")
    print(f"    {'total, realistic':<22} {b['total_cpu_s_per_sim_s_realistic']:6.3f}  "
          f"({b['realistic_vs_ideal_cpu_ratio']:.3f}x the ideal profile: its cameras' and robot's device errors)")
    for k, v in b["after_loop_cpu_s_per_sim_s"].items():
        print(f"    after the loop: {k} {v:.3f} (batched; the volume and Eq. 9 are made after the scan)")
    print(f"  wrote {args.out}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """One of the paper's experiments over many episodes, resumable, with a report."""
    from russ_sim.config import RULES, TaskConfig
    from russ_sim.experiments import EXPERIMENTS, run_sweep
    from russ_sim.experiments.ablation import label_value, make_arms, parse_grid, parse_set, parse_vary
    from russ_sim.experiments.paper import ABLATION_SWITCHES, own_settings

    if args.list:
        print("experiments:")
        for name, e in EXPERIMENTS.items():
            takes = ("any TaskConfig field" + (f" but {', '.join(e.fixed)}" if e.fixed else "") if e.task is not None
                     else ", ".join(e.own) or "none")
            print(f"  {name:<16} {e.summary} (default {e.default_episodes} episodes; --set/--grid: {takes})")
        default = TaskConfig()
        print("ablation switches (TaskConfig fields for --set/--grid on confidence, motion, stitching, articulated):")
        for key, what in ABLATION_SWITCHES.items():
            print(f"  {key:<24} {what}; default {label_value(getattr(default, key))}, {RULES[key].valid(default)}")
        print("own settings of the other experiments:")
        for key, (_, rule, what) in own_settings().items():
            print(f"  {key:<24} {what}; {rule.valid(default)}")
        print("example: russ-sim sweep stitching --grid fine_adjustment=true,false --episodes 10")
        return 0
    if args.experiment is None:
        raise SystemExit(f"russ-sim sweep: name an experiment: {', '.join(EXPERIMENTS)}")
    out = Path(args.out) if args.out else Path("runs") / f"sweep_{args.experiment}"
    settings = grid = vary = None
    if args.experiment in EXPERIMENTS:  # an unknown name is run_sweep's error, with the valid ones
        try:  # parsed before anything is written; run_sweep validates the arms
            settings, grid = parse_set(args.experiment, args.set), parse_grid(args.experiment, args.grid)
            vary = parse_vary(args.experiment, args.arm)
            make_arms(args.experiment, settings, grid, args.tiny, vary)
        except ValueError as exc:
            raise SystemExit(f"russ-sim sweep: {exc}") from None
        try:
            usable_dir(out)
        except OSError as exc:
            raise SystemExit(f"russ-sim sweep: --out: {exc}") from None
    t0 = time.perf_counter()

    def progress(row: dict) -> None:
        state = "ok" if row["status"] == "ok" else "FAILED"
        print(f"  {row['key']:<16} {state}  ({row['wall_s']:.1f} s)", flush=True)

    try:
        r = run_sweep(args.experiment, out, args.episodes, args.workers, args.ray, args.tiny, on_row=progress,
                      settings=settings, grid=grid, vary=vary)
    except ValueError as exc:
        raise SystemExit(f"russ-sim sweep: {exc}") from None
    arms = f" over {r['arms']} arms" if r["arms"] > 1 else ""
    print(f"russ-sim sweep {args.experiment}{arms}: ran {r['ran']}, skipped {r['skipped']} finished, failed {r['failed']} "
          f"in {time.perf_counter() - t0:.0f} s -> {r['report']}")
    return 1 if r["failed"] else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="russ-sim", description="russ_sim: robotic ultrasound digital twin")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser("run", help="main job: one motion-aware scan episode with a random phantom move")
    run.add_argument("--seed", type=int, default=0, help="episode seed (phantom move, sensor noise; default 0)")
    run.add_argument("--out", type=str, default=None, help="output folder (default runs/<task>_seed<S>)")
    run.add_argument("--task", default="motion_aware_scan", help="task file in envs/ (default motion_aware_scan; "
                     "fast_scan lowers the sensor rates)")
    run.add_argument("--case", type=int, choices=(1, 2), default=None, help="1: robot leaves the view; 2: stays in contact")
    run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a TaskConfig field (repeatable)")
    run.add_argument("--no-record", action="store_true", help="skip the Rerun recording")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--threads", type=int, default=None,
                     help=f"cores torch and numba may use in this process (default: 1 with --sensors process, "
                          f"else all, {cpu_count()} here)")
    run.add_argument("--sensors", choices=("process", "inline"), default="process",
                     help="process (default): cameras and ultrasound render in a second process, frames one "
                          "period late (sensor_latency_frames=1, sensor_process=true); inline: in this process, "
                          "at once (the env's default)")
    run.set_defaults(func=cmd_run)
    sw = sub.add_parser("sweep", help="a paper experiment over many episodes (local pool or Ray), resumable, with a report")
    sw.add_argument("experiment", nargs="?", help="segmentation, icp-convergence, icp-crop, confidence, motion, stitching, "
                                                      "articulated")
    sw.add_argument("--episodes", type=int, default=None, help="episodes (per case/variant/arm of the experiment; "
                    "default: the experiment's own)")
    sw.add_argument("--workers", type=int, default=2, help="parallel episodes (default 2: both cores)")
    sw.add_argument("--out", default=None, help="results folder (default runs/sweep_<experiment>); re-run to resume")
    sw.add_argument("--ray", metavar="ADDRESS", default=None, help="run on a Ray cluster at ADDRESS ('local': start one here)")
    sw.add_argument("--tiny", action="store_true", help="test-size settings (shorter sweeps, fewer images)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="a setting of every episode: a TaskConfig field, or the experiment's own (repeatable; see --list)")
    sw.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="ablation arms: one per value (repeatable: the cartesian product), every arm on the same seeds; "
                         "the report compares the arms paired by seed")
    sw.add_argument("--arm", action="append", metavar="KEY=VALUE",
                    help="one-at-a-time ablation: a reference arm (the --set settings) and one arm per --arm that "
                         "differs from it in this setting alone (repeatable; not with --grid), every arm on the same seeds")
    sw.add_argument("--list", action="store_true", help="list the experiments and the ablation switches")
    sw.set_defaults(func=cmd_sweep)
    bn = sub.add_parser("bench", help="component timings (ms, median) with the machine and settings, as JSON")
    bn.add_argument("--out", required=True, help="JSON file to write")
    bn.add_argument("--repeats", type=int, default=10, help="calls timed per component (default 10)")
    bn.add_argument("--episode-s", type=float, default=20.0, help="sim seconds of the main job's episode timed for "
                    "its real-time factor (default 20; 0 skips it)")
    bn.set_defaults(func=cmd_bench)
    ps = sub.add_parser("press-slide", help="twin-core check: press 5 N and slide 100 mm, force/tracking figures")
    ps.add_argument("--seed", type=int, default=0, help="random seed of the start station (default 0)")
    ps.add_argument("--out", type=str, default=None, help="folder for press_slide.json (optional)")
    ps.add_argument("--force", type=float, default=5.0, help="desired contact force, N (default 5)")
    ps.add_argument("--distance", type=float, default=0.10, help="slide length, m (default 0.10)")
    ps.add_argument("--speed", type=float, default=0.01, help="slide speed, m/s (default 0.01)")
    ps.set_defaults(func=cmd_press_slide)

    losses = "mse, bce, dice or bce+dice"
    ts = sub.add_parser("train-seg", help="train the arm/forearm UNet-VGG16 on domain-randomised renders")
    ts.add_argument("--variant", choices=("arm", "forearm"), default="arm")
    ts.add_argument("--out", default=None, help="checkpoint file (default: the shipped one in russ_sim/perception/weights/)")
    ts.add_argument("--width", type=float, default=0.125, help="channel width multiplier (1.0 = paper; default 0.125)")
    ts.add_argument("--input-width", type=int, default=256, help="net input width, multiple of 32 (paper 512)")
    ts.add_argument("--input-height", type=int, default=192, help="net input height, multiple of 32 (paper 512)")
    ts.add_argument("--images", type=int, default=3000, help="rendered frames, split 8:2 (default 3000)")
    ts.add_argument("--data-seed", type=int, default=None, help="render seed (default 1 arm, 2 forearm)")
    ts.add_argument("--epochs", type=int, default=3)
    ts.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (paper 1e-3)")
    ts.add_argument("--max-iters", type=int, default=None)
    ts.add_argument("--loss", default="mse", help=f"{losses}; default pixel-wise MSE as in the paper")
    ts.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ts.add_argument("--init-from", default=None, help="start from this checkpoint (e.g. the arm net for --variant forearm)")
    ts.add_argument("--seed", type=int, default=0)
    ts.add_argument("--yaw-range", type=float, default=60.0, help="phantom yaw of the renders, ± degrees about the default (default 60)")
    ts.add_argument("--val-seed", type=int, default=None, help="validate on renders of this seed (default: an 8:2 split)")
    ts.add_argument("--quiet", action="store_true", help="no progress bars")
    ts.set_defaults(func=cmd_train_seg)

    tb = sub.add_parser("train-bmode", help="train the B-mode vessel U-Net (GroupNorm) on rendered sweeps")
    tb.add_argument("--out", default=None, help="checkpoint file (default: the shipped one)")
    tb.add_argument("--sweeps", type=int, default=48, help="rendered sweeps of 25 frames, split 9:1 by sweep")
    tb.add_argument("--epochs", type=int, default=6)
    tb.add_argument("--max-iters", type=int, default=None)
    tb.add_argument("--loss", default="bce+dice", help=f"{losses} (default bce+dice)")
    tb.add_argument("--threads", type=int, default=1)
    tb.add_argument("--seed", type=int, default=0)
    tb.add_argument("--quiet", action="store_true")
    tb.set_defaults(func=cmd_train_bmode)

    es = sub.add_parser("eval-seg", help="Table I: Dice mean ± std and ms/image on held-out renders")
    es.add_argument("--n", type=int, default=200, help="held-out renders per variant (default 200)")
    es.add_argument("--seed", type=int, default=1001, help="render seed of the first variant (+1 for the next)")
    es.add_argument("--variants", default="arm,forearm")
    es.add_argument("--n-default", type=int, default=50,
                    help="extra arm renders with the default scene's look (0: none; default 50)")
    es.add_argument("--backends", default="learned,threshold", help="comma list of learned, threshold")
    es.add_argument("--threads", type=int, default=1, help="torch CPU threads for the timing (default 1)")
    es.add_argument("--out", default=None, help="JSON file for the results")
    es.add_argument("--quiet", action="store_true")
    _precision_arg(es)
    es.set_defaults(func=cmd_eval_seg)

    eb = sub.add_parser("eval-bmode", help="vessel centroid error of the B-mode U-Net on held-out sweeps")
    eb.add_argument("--sweeps", type=int, default=12)
    eb.add_argument("--seed", type=int, default=12)
    eb.add_argument("--threads", type=int, default=1)
    eb.add_argument("--out", default=None)
    eb.add_argument("--quiet", action="store_true")
    _precision_arg(eb)
    eb.set_defaults(func=cmd_eval_bmode)

    et = sub.add_parser("eval-trigger", help="motion trigger: no stop on a static scene, stop on 5 mm / 3 deg moves")
    et.add_argument("--backend", choices=("learned", "oracle", "threshold"), default="learned")
    et.add_argument("--mode", choices=("segments", "global"), default="segments")
    et.add_argument("--lag", type=int, default=6, help="j of Eq. 6 in frames (default 6 = 0.2 s)")
    et.add_argument("--threshold", type=float, default=0.95)
    et.add_argument("--static-s", type=float, default=20.0, help="length of the static run, s (default 20)")
    et.add_argument("--seed", type=int, default=0)
    et.add_argument("--threads", type=int, default=1)
    et.add_argument("--out", default=None)
    et.add_argument("--quiet", action="store_true")
    _precision_arg(et)
    et.set_defaults(func=cmd_eval_trigger)

    args = ap.parse_args(argv)
    if args.command == "press-slide":
        if not (0 < args.force <= 30):
            ap.error(f"--force must be in (0, 30] N, got {args.force}")
        if not (0 < args.distance <= 0.3):
            ap.error(f"--distance must be in (0, 0.3] m, got {args.distance}")
        if not (0 < args.speed <= 0.05):
            ap.error(f"--speed must be in (0, 0.05] m/s, got {args.speed}")
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
