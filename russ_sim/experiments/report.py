"""DIR/report.md for a sweep: the twin's figures beside the paper's, plus the ground-truth
errors the paper could not measure, and matplotlib plots mirroring the paper's figures.
Rebuilt from results.jsonl each time (so a resumed sweep's report covers every episode)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from russ_sim.atomic import atomic_path, write_text


def _ms(v, fmt: str = ".2f") -> str:
    """mean ± sample SD of the values present, or a dash."""
    v = np.asarray([x for x in v if x is not None], float)
    v = v[np.isfinite(v)]
    return "—" if v.size == 0 else f"{v.mean():{fmt}} ± {v.std(ddof=1) if v.size > 1 else 0.0:{fmt}}"


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path.name


def _figure(nrows: int = 1, ncols: int = 1, figsize=(6, 3.5)):
    """A figure without pyplot: the caller's backend (a notebook's inline one) is left alone."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols)


# --- per experiment: (markdown lines, plots) --------------------------------------------------
def _segmentation(rows: list[dict], out: Path) -> list[str]:
    pooled: dict[tuple[str, str], dict] = {}
    for r in rows:
        res = r["result"]
        for b, row in res["backends"].items():
            d = pooled.setdefault((res["variant"], b), {"dice": [], "ms": [], "occ": []})
            d["dice"] += row["dice"]
            d["occ"] += row["occluded"]
            d["ms"].append(row["ms_median"])
    lines = ["| dataset | backend | images | Dice mean ± std | Dice, probe occluding | min | ms/image (median of episodes) | paper |",
             "|---|---|---|---|---|---|---|---|"]
    paper = {"arm": "0.94 ± 0.04, 5.3 ms (GPU)", "forearm": "0.95 ± 0.03, 5.4 ms (GPU)"}
    for (v, b), d in sorted(pooled.items()):
        s, occ = np.asarray(d["dice"]), np.asarray(d["occ"], bool)
        lines.append(f"| {v} | {b} | {len(s)} | {s.mean():.3f} ± {s.std():.3f} | "
                     f"{f'{s[occ].mean():.3f}' if occ.any() else '—'} | {s.min():.3f} | {np.median(d['ms']):.1f} | "
                     f"{paper[v] if b == 'learned' else '—'} |")
    fig, ax = _figure(figsize=(7, 3.5))
    keys = sorted(pooled)
    ax.boxplot([pooled[k]["dice"] for k in keys], tick_labels=[f"{v}\n{b}" for v, b in keys])
    ax.axhline(0.96, color="g", lw=0.8, ls="--", label="goal 0.96")
    ax.set(ylabel="Dice per image", title="arm segmentation on held-out renders (Table I)")
    ax.legend(fontsize=8)
    lines += ["", f"![Dice distribution]({_save(fig, out / 'segmentation_dice.png')})"]
    return lines


def _icp_convergence(rows: list[dict], out: Path) -> list[str]:
    res = [r["result"] for r in rows]
    ok = [x for x in res if x["success"]]
    it_02 = [next((k + 1 for k, v in enumerate(x["rmse_history_mm"]) if v <= 0.2), None) for x in res]
    lines = ["| figure | twin (mean ± SD over poses) | paper |", "|---|---|---|",
             f"| poses / registrations reported successful | {len(res)} / {len(ok)} | — |",
             f"| points P_ct / P_c | {res[0]['points_ct']} / {_ms([x['points_camera'] for x in res], '.0f')} | 1379 / 925 |",
             f"| ICP iterations | {_ms([x['icp_iterations'] for x in res], '.1f')} | converged after 25 |",
             f"| iterations until the residual ≤ 0.2 mm | {_ms(it_02, '.1f')} (never in {sum(v is None for v in it_02)}) | 25 |",
             f"| final ICP residual (mm) | {_ms([x['rmse_mm'] for x in res])} | 0.16 (MSE) |",
             f"| true error: rotation (deg) | {_ms([x['rot_err_deg'] for x in res])} | not measurable |",
             f"| true error: translation (mm) | {_ms([x['trans_err_mm'] for x in res])} | not measurable |",
             f"| true error at the artery, mean / max (mm) | {_ms([x['artery_err_mean_mm'] for x in res])} / "
             f"{_ms([x['artery_err_max_mm'] for x in res])} | not measurable |",
             f"| time per registration (ms, median) | {np.median([x['time_ms'] for x in res]):.0f} | — |"]
    fig, ax = _figure(figsize=(6, 3.5))
    for x in res:
        ax.plot(np.arange(1, len(x["rmse_history_mm"]) + 1), x["rmse_history_mm"], lw=0.7, alpha=0.7)
    ax.axhline(0.2, color="k", lw=0.6, ls="--", label="paper: 0.2 mm after 25 it.")
    ax.set(xlabel="ICP iteration", ylabel="residual (mm)", title="CT → camera ICP convergence", yscale="log")
    ax.legend(fontsize=8)
    lines += ["", "Residual = Open3D's inlier RMSE (the paper's 'MSE' is in mm, the same quantity up to the name).",
              "", f"![ICP convergence]({_save(fig, out / 'icp_convergence.png')})"]
    return lines


PAPER_CROP_RESULTS = {"10%": (64, 0.3), "20%": (68, 1.6), "40%": (83, 4.4), "10%+90%": (168, 2.7)}


# a registration reported successful but this far from the truth is a silent failure
SILENT_MM, SILENT_DEG = 5.0, 2.0


def _silent(x: dict) -> bool:
    return bool(x["success"]) and (x["trans_err_mm"] > SILENT_MM or x["rot_err_deg"] > SILENT_DEG)


def _icp_crop(rows: list[dict], out: Path) -> list[str]:
    names = list(rows[0]["result"])
    lines = ["| crop | points | reported success | silent failures | reported failures | ICP iterations | "
             "final residual (mm) | true rot. (deg) | true transl. (mm) | artery max (mm) | ms | "
             "paper: iterations, final MSE (mm) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    kinds: dict[str, int] = {}
    for n in names:
        c = [r["result"][n] for r in rows]
        ok = [x for x in c if x["success"]]
        for x in c:
            if not x["success"]:
                k = x.get("failure") or "unknown"
                kinds[k] = kinds.get(k, 0) + 1
        p = PAPER_CROP_RESULTS.get(n)
        lines.append(f"| {n} | {_ms([x['points'] for x in c], '.0f')} | {len(ok)}/{len(c)} | "
                     f"{sum(_silent(x) for x in c)} | {len(c) - len(ok)} | "
                     f"{_ms([x['icp_iterations'] for x in c], '.1f')} | {_ms([x['rmse_mm'] for x in ok])} | "
                     f"{_ms([x['rot_err_deg'] for x in ok])} | {_ms([x['trans_err_mm'] for x in ok])} | "
                     f"{_ms([x['artery_err_max_mm'] for x in ok])} | {np.median([x['time_ms'] for x in c]):.0f} | "
                     f"{'—' if p is None else f'{p[0]}, {p[1]}'} |")
    every = [r["result"][n] for r in rows for n in names]
    silent = [(r["key"], n, r["result"][n]) for r in rows for n in names if _silent(r["result"][n])]
    lines += ["", f"Residual and true errors over the registrations reported successful. Silent failure: reported "
              f"success but a true error > {SILENT_MM:g} mm or > {SILENT_DEG:g}°: {len(silent)} of {len(every)} "
              f"registrations; reported failures {sum(not x['success'] for x in every)}"
              + (f" ({', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))})" if kinds else "") + "."]
    lines += [f"- silent: {key} crop {n}: {x['trans_err_mm']:.1f} mm / {x['rot_err_deg']:.2f}° at RMSE "
              f"{x['rmse_mm']:.2f} mm" for key, n, x in silent]
    fig, ax = _figure(1, 2, figsize=(9, 3.5))
    ax[0].boxplot([[r["result"][n]["rmse_mm"] for r in rows] for n in names], tick_labels=names)
    ax[0].set(ylabel="final ICP residual (mm)", title="residual (what the paper reports)")
    ax[1].boxplot([[r["result"][n]["artery_err_max_mm"] for r in rows] for n in names], tick_labels=names)
    ax[1].set(ylabel="true artery error, max (mm)", title="true error (twin only)")
    lines += ["", f"![ICP under occlusion]({_save(fig, out / 'icp_crop.png')})"]
    return lines


def _confidence(rows: list[dict], out: Path) -> list[str]:
    by = {False: {}, True: {}}
    for r in rows:
        by[r["params"]["correction"]][r["seed"]] = r["result"]
    seeds = sorted(set(by[False]) & set(by[True]))
    lines = ["| correction | episodes | vessel fully in view (fraction of scan time) | corrections applied | "
             "contact force (N) | paper |", "|---|---|---|---|---|---|"]
    for on in (False, True):
        v = list(by[on].values())
        lines.append(f"| {'with' if on else 'without'} | {len(v)} | {_ms([x['vessel_in_view_fraction'] for x in v])} | "
                     f"{_ms([x['confidence_corrections'] for x in v])} | {_ms([x['force_mean_N'] for x in v])} | "
                     f"{'complete' if on else 'artery partly out of view'} |")
    if seeds:
        diff = [by[True][s]["vessel_in_view_fraction"] - by[False][s]["vessel_in_view_fraction"] for s in seeds]
        better = sum(d > 0 for d in diff)
        lines += ["", f"Paired by seed: with − without = {_ms(diff)} (higher with the correction in {better} of "
                      f"{len(seeds)} seeds)."]
        fig, ax = _figure(figsize=(6, 3.5))
        x = np.arange(len(seeds))
        ax.bar(x - 0.2, [by[False][s]["vessel_in_view_fraction"] for s in seeds], 0.4, label="without")
        ax.bar(x + 0.2, [by[True][s]["vessel_in_view_fraction"] for s in seeds], 0.4, label="with")
        ax.set(xticks=x, xticklabels=[str(s) for s in seeds], xlabel="seed", ylabel="vessel fully in view",
               title="confidence correction", ylim=(0, 1.05))
        ax.legend(fontsize=8)
        lines += ["", f"![confidence correction]({_save(fig, out / 'confidence.png')})"]
    return lines


def _normality(x: np.ndarray) -> str:
    if len(x) < 4:
        return "n < 4"
    from statsmodels.stats.diagnostic import lilliefors

    _, p = lilliefors(x, dist="norm")
    return f"p = {p:.2f} ({'normal' if p > 0.05 else 'not normal'} at 5 %)"


def _motion(rows: list[dict], out: Path) -> list[str]:
    from scipy import stats

    cases = {1: [], 2: []}
    for r in rows:
        cases[r["params"]["case"]].append(r["result"])
    lines = ["| case | moves | detected | e_mc, marker (mm) | e_mc, true marker poses (mm) | Lilliefors (marker e_mc) | "
             "detection delay (s) | resumed | paper e_mc (mm) |", "|---|---|---|---|---|---|---|---|---|"]
    emc, true = {}, {}
    paper = {1: "6.1 ± 1.6", 2: "6.9 ± 1.6"}
    for c, res in cases.items():
        emc[c] = np.array([e for x in res for e in x["e_mc_mm"] if e is not None])
        true[c] = np.array([e for x in res for e in x["e_mc_true_mm"] if e is not None])
        delays = [d for x in res for d in x["detection_delay_s"]]
        resumed = sum(any(x["resumed"]) for x in res)
        lines.append(f"| {c} ({'robot away' if c == 1 else 'robot in contact'}) | {len(res)} | "
                     f"{sum(x['moves_detected'] for x in res)} | {_ms(emc[c])} | {_ms(true[c])} | {_normality(emc[c])} | "
                     f"{_ms(delays)} | {resumed}/{len(res)} | {paper[c]} |")
    if len(emc[1]) > 1 and len(emc[2]) > 1:
        t = stats.ttest_ind(emc[1], emc[2])
        tt = stats.ttest_ind(true[1], true[2]) if len(true[1]) > 1 and len(true[2]) > 1 else None
        lines += ["", f"Two-sample t-test, case 1 vs case 2: marker e_mc t = {t.statistic:.2f}, p = {t.pvalue:.3f}"
                      + (f"; true e_mc t = {tt.statistic:.2f}, p = {tt.pvalue:.3f}" if tt is not None else "")
                      + " (paper: p = 0.14)."]
    fig, ax = _figure(figsize=(6, 3.5))
    data = [emc[1], emc[2], true[1], true[2]]
    ax.boxplot([d if len(d) else [np.nan] for d in data],
               tick_labels=["case 1\nmarker", "case 2\nmarker", "case 1\ntrue", "case 2\ntrue"])
    ax.axhline(10, color="r", lw=0.8, ls="--", label="resume threshold 10 mm")
    ax.set(ylabel="e_mc (mm)", title="motion compensation error (Eq. 7)")
    ax.legend(fontsize=8)
    lines += ["", "Marker e_mc: Eq. 7 with the ArUco positions the pipeline detects (what the paper reports); true: "
                  "the same with the marker's true positions in the twin.",
              "", f"![e_mc per case]({_save(fig, out / 'motion_e_mc.png')})"]
    return lines


def _stitching(rows: list[dict], out: Path) -> list[str]:
    res = [r["result"] for r in rows]
    methods = ("none", "registration", "fine")
    lines = ["| stitching | junction gap (mm) | episodes with a junction |", "|---|---|---|"]
    gaps = {m: [x["stitch_gap_mm"][m] for x in res if x["stitch_gap_mm"][m] is not None] for m in methods}
    for m in methods:
        lines.append(f"| {m} | {_ms(gaps[m])} | {len(gaps[m])}/{len(res)} |")
    lines += ["", f"Centerline error of the stitched vessel vs the true artery: {_ms([x['centerline_error_mm'] for x in res])} mm; "
                  f"sweeps complete {sum(x['sweep_complete'] for x in res)}/{len(res)}. Paper: the gap and dislocation at the "
                  "junction are removed only by the fine adjustment."]
    fig, ax = _figure(figsize=(6, 3.5))
    ax.boxplot([gaps[m] if gaps[m] else [np.nan] for m in methods], tick_labels=list(methods))
    ax.set(ylabel="junction gap (mm)", yscale="log", title="stitching the sweeps before / after the move")
    lines += ["", f"![stitching]({_save(fig, out / 'stitching.png')})"]
    return lines


def _articulated(rows: list[dict], out: Path) -> list[str]:
    from russ_sim.experiments.paper import ARTICULATED_KINDS, MOTION_MODELS_COMPARED

    cells = {(k, m): [] for k in ARTICULATED_KINDS for m in MOTION_MODELS_COMPARED}
    for r in rows:
        cells.setdefault((r["params"]["kind"], r["params"]["model"]), []).append(r["result"])
    lines = ["| move | pipeline | episodes | detected | resumed | complete | artery TRE, remaining path (mm) | "
             "upper arm | forearm | TRE max | floor of any rigid fit, max | coverage | junction gap, registration / fine (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    forearm = {}
    for (kind, model), res in cells.items():
        if not res:
            continue
        tre = [x["path_tre_mm"][0] for x in res if x["path_tre_mm"] and x["path_tre_mm"][0] is not None]
        # the belief the scan went on with: an accepted estimate, or the old one past a move unseen
        used = [t for t in tre if t["accepted"] or not t["detected"]]
        pick = lambda key, ts=used: [t[key] for t in ts if t.get(key) is not None]  # noqa: E731
        forearm[(kind, model)] = pick("forearm")
        gap = lambda m: [x["stitch_gap_mm"][m] for x in res if x["stitch_gap_mm"][m] is not None]  # noqa: E731
        lines.append(f"| {kind} | {model} | {len(res)} | {sum(x['moves_detected'] for x in res)} | "
                     f"{sum(any(x['resumed']) for x in res)} | {sum(x['sweep_complete'] for x in res)} "
                     f"({100 * np.mean([x['sweep_complete'] for x in res]):.0f} %) | {_ms(pick('mean'))} ({len(used)}) | "
                     f"{_ms(pick('upper_arm'))} | {_ms(pick('forearm'))} | {_ms(pick('max'))} | "
                     f"{_ms(pick('rigid_floor_max', tre))} | {_ms([x['coverage'] for x in res])} | "
                     f"{_ms(gap('registration'))} / {_ms(gap('fine'))} |")
    lines += ["", "TRE: the artery's error along the path left after the move — from the break to the sweep's end, "
                  "stations 1 mm apart, per part by the elbow — of the belief the scan went on with (an accepted "
                  "re-registration, or the old one past a move the trigger missed; in brackets: how many episodes), "
                  "against the true bent arm. The floor: the least-squares rigid fit of the seen skin's true motion "
                  "applied to the same stations, what no rigid registration can beat (every episode of the row). "
                  "Complete: the sweep reached its end."]
    fig, ax = _figure(figsize=(7, 3.5))
    keys = [k for k in forearm if forearm[k]]
    ax.boxplot([forearm[k] for k in keys] or [[np.nan]], tick_labels=[f"{k}\n{m}" for k, m in keys] or ["-"])
    ax.axhline(2.0, color="r", lw=0.8, ls="--", label="2 mm")
    ax.set(ylabel="forearm TRE (mm)", yscale="log", title="artery TRE on the forearm after the move")
    ax.legend(fontsize=8)
    lines += ["", f"![forearm TRE]({_save(fig, out / 'articulated_tre.png')})"]
    return lines


SECTIONS = {"segmentation": _segmentation, "icp-convergence": _icp_convergence, "icp-crop": _icp_crop,
            "confidence": _confidence, "motion": _motion, "stitching": _stitching, "articulated": _articulated}


# --- ablations: each experiment's main figures per episode, compared arm against arm ---------
def _first(v):
    return v[0] if v else None


def _seg_metrics(r: dict) -> dict:
    return {f"Dice, {b}": x["dice_mean"] for b, x in r["backends"].items()}


def _icp_metrics(r: dict) -> dict:
    return {"final ICP residual (mm)": r["rmse_mm"], "true translation error (mm)": r["trans_err_mm"],
            "true rotation error (deg)": r["rot_err_deg"], "true artery error, max (mm)": r["artery_err_max_mm"]}


def _crop_metrics(r: dict) -> dict:
    return {f"crop {n}: true artery error, max (mm)": x["artery_err_max_mm"] for n, x in r.items()}


def _conf_metrics(r: dict) -> dict:
    return {"vessel fully in view (fraction)": r["vessel_in_view_fraction"],
            "confidence corrections": r["confidence_corrections"]}


def _motion_metrics(r: dict) -> dict:
    return {"e_mc, marker (mm)": _first(r["e_mc_mm"]), "e_mc, true marker poses (mm)": _first(r["e_mc_true_mm"]),
            "detection delay (s)": _first(r["detection_delay_s"]), "moves detected": r["moves_detected"],
            "false stops": r["false_stops"], "vessel fully in view (fraction)": r["vessel_in_view_fraction"]}


def _stitch_metrics(r: dict) -> dict:
    return {**{f"junction gap, {m} (mm)": r["stitch_gap_mm"][m] for m in ("none", "registration", "fine")},
            "centerline error (mm)": r["centerline_error_mm"], "moves detected": r["moves_detected"],
            "false stops": r["false_stops"], "sweep complete": float(r["sweep_complete"])}


def _art_metrics(r: dict) -> dict:
    tre = _first(r["path_tre_mm"]) or {}
    return {"artery TRE, remaining path (mm)": tre.get("mean"), "forearm TRE (mm)": tre.get("forearm"),
            "coverage": r["coverage"], "sweep complete": float(r["sweep_complete"]),
            "junction gap, fine (mm)": r["stitch_gap_mm"]["fine"]}


METRICS = {"segmentation": _seg_metrics, "icp-convergence": _icp_metrics, "icp-crop": _crop_metrics,
           "confidence": _conf_metrics, "motion": _motion_metrics, "stitching": _stitch_metrics,
           "articulated": _art_metrics}


def _finite(v) -> bool:
    return v is not None and np.isfinite(float(v))


def paired(ref: dict[str, dict], other: dict[str, dict]) -> dict[str, dict]:
    """Per metric: the episodes (same seed and params) both arms measured it in, the values
    of each arm and the differences other − reference, and the Wilcoxon signed-rank test."""
    from scipy import stats

    out = {}
    for name in dict.fromkeys(k for m in ref.values() for k in m):
        keys = [k for k in ref if k in other and _finite(ref[k].get(name)) and _finite(other[k].get(name))]
        a = np.array([ref[k][name] for k in keys], float)
        b = np.array([other[k][name] for k in keys], float)
        d = b - a
        p = None
        if len(d) and np.any(d != 0):
            p = float(stats.wilcoxon(b, a, alternative="two-sided").pvalue)
        out[name] = {"episodes": keys, "ref": a, "arm": b, "diff": d, "p": p}
    return out


def _arm_name(a: dict) -> str:
    """An arm's label; the reference of a one-at-a-time sweep (--arm) has none."""
    return a["label"] or "reference (--set only)"


def _ablation(experiment: str, arms: list[dict], done: dict[str, dict], out: Path) -> list[str]:
    metrics = METRICS[experiment]
    per_arm = []
    for a in arms:
        vals = {}
        for key in a["keys"]:
            if key in done:  # ARM/KEY: the episode's own key pairs it across the arms
                vals[key[len(a["label"]) + 1:] if a["label"] else key] = metrics(done[key]["result"])
        per_arm.append(vals)
    ref = arms[0]
    lines = ["## Paired comparison", "",
             f"Every arm ran the same episodes (seeds); each arm is compared with the reference arm "
             f"`{_arm_name(ref)}` on the episodes both finished: per-episode difference arm − reference, its "
             "mean ± SD, in how many episodes the arm's value is higher / lower, and the two-sided Wilcoxon signed-rank "
             "test (scipy.stats.wilcoxon; exact for small samples without ties). A rank test, not the paired "
             "t-test: gaps, e_mc and in-view fractions are skewed or bounded and the arms have few episodes. "
             "With n pairs its smallest possible p is 2/2^n (0.5 at n = 2, < 0.05 from n = 6); "
             "p is — when every difference is 0.", "",
             "| metric | arm | pairs | reference | arm | difference (arm − reference) | arm higher / lower | Wilcoxon p |",
             "|---|---|---|---|---|---|---|---|"]
    for a, vals in zip(arms[1:], per_arm[1:]):
        for name, x in paired(per_arm[0], vals).items():
            n = len(x["diff"])
            p = "—" if x["p"] is None else f"{x['p']:.3f}"
            lines.append(f"| {name} | `{_arm_name(a)}` | {n} | {_ms(x['ref'], '.3f')} | {_ms(x['arm'], '.3f')} | "
                         f"{_ms(x['diff'], '.3f')} | {int(np.sum(x['diff'] > 0))} / {int(np.sum(x['diff'] < 0))} | {p} |")
    names = list(dict.fromkeys(k for vals in per_arm for m in vals.values() for k in m))
    if names:
        ncols = min(3, len(names))
        nrows = -(-len(names) // ncols)
        fig, axes = _figure(nrows, ncols, figsize=(4.2 * ncols, 3.3 * nrows))
        axes = np.atleast_1d(axes).ravel()
        x = np.arange(len(arms))
        episodes = sorted(set().union(*[set(v) for v in per_arm]))
        for ax, name in zip(axes, names):
            for ep in episodes:
                y = [vals.get(ep, {}).get(name) for vals in per_arm]
                y = [float(v) if _finite(v) else np.nan for v in y]
                ax.plot(x, y, "o-", lw=0.8, ms=3, alpha=0.7, label=ep)
            ax.set(xticks=x, title=name)
            ax.set_xticklabels([_arm_name(a) for a in arms], rotation=20, ha="right", fontsize=7)
            ax.title.set_fontsize(8)
        if len(episodes) <= 12:
            axes[0].legend(fontsize=6, title="episode", title_fontsize=6)
        for ax in axes[len(names):]:
            ax.set_visible(False)
        fig.suptitle("per episode (same seed) across the arms", fontsize=9)
        lines += ["", "One line per episode (same seed and parameters) across the arms.", "",
                  f"![paired comparison]({_save(fig, out / 'ablation.png')})"]
    return lines


def _header(experiment: str, rows: list[dict], keys: list[str], failed: set, title: str) -> list[str]:
    exp_summary = _exp(experiment).summary
    return [f"# {title}: {exp_summary}", "",
            f"{len(rows)} of {len(keys)} episodes finished" + (f", {len(failed)} failed ({', '.join(sorted(failed))})"
                                                              if failed else "")
            + f"; report written {time.strftime('%Y-%m-%d %H:%M')}; russ_sim {rows[0]['version'] if rows else '?'}"
            + (" — **tiny settings** (test size, not the paper's)" if rows and rows[0].get("tiny") else "") + ".",
            "", f"Paper: {_exp(experiment).paper}.", ""]


def _exp(experiment: str):
    from russ_sim.experiments.paper import EXPERIMENTS

    return EXPERIMENTS[experiment]


def _settings_line(settings: dict, what: str = "Settings of every episode (`--set`)") -> list[str]:
    from russ_sim.experiments.ablation import arm_label

    return [f"{what}: `{arm_label(settings)}`.", ""] if settings else []


def _section_report(out: Path, experiment: str, rows: list[dict], keys: list[str], failed: set, title: str,
                    settings: dict, what: str = "Settings of every episode (`--set`)") -> Path:
    lines = _header(experiment, rows, keys, failed, title) + _settings_line(settings, what)
    if rows:
        lines += SECTIONS[experiment](rows, out)
        wall = [r["wall_s"] for r in rows]
        lines += ["", f"Wall time per episode: median {np.median(wall):.1f} s, total {sum(wall) / 60:.1f} worker-minutes. "
                      "Per-episode results with the resolved settings: `results.jsonl`."]
    path = out / "report.md"
    write_text(path, "\n".join(lines) + "\n")
    return path


def write_report(out: Path, experiment: str, keys: list[str] | None = None, arms: list[dict] | None = None,
                 settings: dict | None = None) -> Path:
    """Write out/report.md (atomically) from out/results.jsonl; returns its path.
    arms (an ablation, russ_sim.experiments.ablation.make_arms with each arm's "keys"): the
    report compares the arms, each arm's own report going to out/arms/arm-K/report.md."""
    from russ_sim.experiments.sweep import finished, read_results

    out = Path(out)
    all_rows = read_results(out)
    done = finished(all_rows)
    keys = keys if keys is not None else sorted(done)
    rows = [done[k] for k in keys if k in done]
    failed = {r["key"] for r in all_rows if r.get("status") == "error"} - set(done)
    if not arms:
        return _section_report(out, experiment, rows, keys, failed, f"Sweep `{experiment}`", settings or {})
    lines = _header(experiment, rows, keys, failed, f"Ablation `{experiment}`, {len(arms)} arms") + _settings_line(settings or {})
    lines += ["| arm | arm settings | episodes finished | its report |", "|---|---|---|---|"]
    for k, a in enumerate(arms):
        sub = out / "arms" / f"arm-{k}"
        sub.mkdir(parents=True, exist_ok=True)
        arm_rows = [done[key] for key in a["keys"] if key in done]
        _section_report(sub, experiment, arm_rows, a["keys"], failed & set(a["keys"]),
                        f"Arm `{_arm_name(a)}` of the ablation `{experiment}`", {**(settings or {}), **a["arm"]},
                        "Settings of this arm's episodes (`--set` and its `--grid` or `--arm` values)")
        lines.append(f"| {k}{' (reference)' if k == 0 else ''} | `{_arm_name(a)}` | {len(arm_rows)}/{len(a['keys'])} | "
                     f"[arms/arm-{k}/report.md](arms/arm-{k}/report.md) |")
    lines += [""] + _ablation(experiment, arms, done, out)
    if rows:
        wall = [r["wall_s"] for r in rows]
        lines += ["", f"Wall time per episode: median {np.median(wall):.1f} s, total {sum(wall) / 60:.1f} worker-minutes. "
                      "Per-episode results with the arm (`arm`) and all settings (`settings`, `config`): `results.jsonl`."]
    path = out / "report.md"
    write_text(path, "\n".join(lines) + "\n")
    return path
