#!/usr/bin/env python3
"""Held-out (fold) scoring of estimator candidates on BROAD: choose on two folds, score on the third.

Command (from the project root)::

    .venv/bin/python benchmarks/estimator_cv.py --grid NAME [--grid NAME ...] [--threads 2]

Each grid is a list of configurations (the first is the baseline it is compared with). For every
configuration and trial: 6-D inclination RMSE online and smoothed, 9-D heading (and inclination)
online and smoothed, the inclination's NEES and share inside 3 sigma (online, smoothed), and the
6-D RMSE against the timing-corrected truth (0.75 samples, a diagnostic; see ``breakdown.md``).
Per metric, the grid point is chosen on the other two folds (``evaluation.broad_folds``, by
motion type) and scored on the held-out one; reported: held-out mean, each fold's held-out mean
next to the baseline's on that fold, and what each fold chose. Results are cached per
configuration in ``/tmp/estimator_cv`` (keyed on the configuration and the kernels' source), so
grids can share points.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402

import _broad_eval as be  # noqa: E402
from ukf_orientation_node.offline.evaluation import CHI2_2DOF_3SIGMA, broad_folds, inclination_nees  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402

CACHE = Path("/tmp/estimator_cv")
METRICS = ("incl6_online", "incl6_smoothed", "head9_online", "head9_smoothed", "incl9_online", "incl9_smoothed",
           "nees_online", "inside_online", "nees_smoothed", "inside_smoothed", "incl6s_online", "incl6s_smoothed",
           "online_seconds")


def _key(cfg: FilterConfig) -> str:
    src = (Path(__file__).resolve().parents[1] / "ukf_orientation_node" / "core" / "kernels.py").read_bytes()
    text = json.dumps(cfg.as_parameters(), sort_keys=True, default=str)
    return hashlib.sha1(src + text.encode() + b"v1").hexdigest()[:16]


def score_trial(cfg: FilterConfig, log) -> dict:
    out = {}
    shifted = be.shifted_truth(log, 0.75)
    t0 = time.perf_counter()
    on = run_filter(log.t, log.gyro, log.accel, cfg)
    out["online_seconds"] = time.perf_counter() - t0
    sm = run_filter(log.t, log.gyro, log.accel, cfg, smooth=True)
    for mode, o in (("online", on), ("smoothed", sm)):
        e = be.sample_errors(o.q, log)
        out[f"incl6_{mode}"] = be.rmse_deg(e.inclination, e.ok)
        es = be.sample_errors(o.q, shifted)
        out[f"incl6s_{mode}"] = be.rmse_deg(es.inclination, es.ok)
        d = inclination_nees(o.q, o.covariance, log.truth)[e.ok]
        d = d[np.isfinite(d)]
        out[f"nees_{mode}"] = float(d.mean())
        out[f"inside_{mode}"] = float(np.mean(d <= CHI2_2DOF_3SIGMA))
        out[f"n_{mode}"] = int(d.size)
    for mode, smooth in (("online", False), ("smoothed", True)):
        o = run_filter(log.t, log.gyro, log.accel, cfg, smooth=smooth, mag=log.mag)
        e = be.sample_errors(o.q, log)
        out[f"head9_{mode}"] = be.rmse_deg(e.heading, e.ok)
        out[f"incl9_{mode}"] = be.rmse_deg(e.inclination, e.ok)
    return out


def scores(cfg: FilterConfig, trials, threads: int) -> list[dict]:
    CACHE.mkdir(exist_ok=True)
    path = CACHE / f"{_key(cfg)}.json"
    if path.exists():
        return json.loads(path.read_text())
    with ThreadPoolExecutor(max(threads, 1)) as pool:
        res = list(pool.map(lambda log: score_trial(cfg, log), trials))
    path.write_text(json.dumps(res))
    return res


def cv(grid: list[tuple[str, FilterConfig]], names, trials, threads: int, choose: dict[str, str],
       summary: dict | None = None) -> str:
    """Markdown: per metric the held-out choice. ``choose``: metric -> the metric it is chosen on.
    ``summary`` (a dict) receives the numbers: per configuration its per-fold means and pooled
    honesty, per metric the held-out mean, per fold and choice."""
    folds = broad_folds(names, 3)
    table = {}
    for label, cfg in grid:
        t0 = time.perf_counter()
        table[label] = scores(cfg, trials, threads)
        r = table[label]
        print(f"  {label}: " + ", ".join(f"{m} {np.mean([x[m] for x in r]):.3f}" for m in METRICS[:6])
              + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    labels = [g[0] for g in grid]
    arr = {m: np.array([[x[m] for x in table[lab]] for lab in labels]) for m in METRICS}
    weights = np.array([table[labels[0]][i]["n_online"] for i in range(len(names))], float)
    lines = ["| configuration | " + " | ".join(METRICS[:6]) + " | NEES / inside, online | NEES / inside, smoothed "
             "| timing-corrected online / smoothed | online samples/s |", "|---|" + "---|" * 10]
    n_samples = sum(len(log) for log in trials)
    for j, lab in enumerate(labels):
        cells = [f"{arr[m][j].mean():.3f}" for m in METRICS[:6]]
        cells.append(f"{np.average(arr['nees_online'][j], weights=weights):.2f} / "
                     f"{100 * np.average(arr['inside_online'][j], weights=weights):.1f} %")
        cells.append(f"{np.average(arr['nees_smoothed'][j], weights=weights):.2f} / "
                     f"{100 * np.average(arr['inside_smoothed'][j], weights=weights):.1f} %")
        cells.append(f"{arr['incl6s_online'][j].mean():.3f} / {arr['incl6s_smoothed'][j].mean():.3f}")
        cells.append(f"{n_samples / arr['online_seconds'][j].sum():,.0f}")
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    if summary is not None:
        summary["configurations"] = {
            lab: {"per_fold": {m: [float(arr[m][j, folds == f].mean()) for f in range(3)] for m in METRICS[:6]},
                  "mean": {m: float(arr[m][j].mean()) for m in METRICS[:6]},
                  "inside_online": float(np.average(arr["inside_online"][j], weights=weights)),
                  "nees_online": float(np.average(arr["nees_online"][j], weights=weights)),
                  "inside_smoothed": float(np.average(arr["inside_smoothed"][j], weights=weights)),
                  "nees_smoothed": float(np.average(arr["nees_smoothed"][j], weights=weights)),
                  "online_samples_per_s": float(n_samples / arr["online_seconds"][j].sum())}
            for j, lab in enumerate(labels)}
        summary["held_out"] = {}
    lines.append("")
    lines.append("Held out (chosen on two folds, scored on the third): | metric | chosen on | held-out mean "
                 "(baseline) | per fold: held-out (baseline) | chosen per fold | NEES / inside held out |")
    lines.append("")
    lines.append("| metric | chosen on | held-out mean | baseline | fold 1 | fold 2 | fold 3 | worst fold change "
                 "| chosen | held-out NEES / inside (its mode) |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|")
    for metric, on in choose.items():
        held = np.empty(len(names))
        chosen = []
        per_fold = []
        mode = "smoothed" if "smoothed" in metric else "online"
        nees, inside = np.empty(len(names)), np.empty(len(names))
        for f in range(3):
            train, test = folds != f, folds == f
            best = int(np.argmin(arr[on][:, train].mean(axis=1)))
            chosen.append(labels[best])
            held[test] = arr[metric][best, test]
            nees[test] = arr[f"nees_{mode}"][best, test]
            inside[test] = arr[f"inside_{mode}"][best, test]
            per_fold.append((held[test].mean(), arr[metric][0, test].mean()))
        worst = max(h - b for h, b in per_fold)
        if summary is not None:
            summary["held_out"][metric] = {"mean": float(held.mean()), "per_fold": [h for h, _ in per_fold],
                                           "baseline_per_fold": [b for _, b in per_fold], "chosen": chosen,
                                           "nees": float(np.average(nees, weights=weights)),
                                           "inside": float(np.average(inside, weights=weights))}
        lines.append(f"| {metric} | {on} | **{held.mean():.3f}** | {arr[metric][0].mean():.3f} | "
                     + " | ".join(f"{h:.3f} ({b:.3f})" for h, b in per_fold)
                     + f" | {worst:+.3f} | {'; '.join(chosen)} | {np.average(nees, weights=weights):.2f} / "
                     f"{100 * np.average(inside, weights=weights):.1f} % |")
    return "\n".join(lines)


def grids(base: FilterConfig) -> dict[str, list[tuple[str, FilterConfig]]]:
    g: dict[str, list[tuple[str, FilterConfig]]] = {}
    g["baseline"] = [("shipped", base)]
    g["rate_noise"] = [("shipped", base)] + [(f"rate_orientation_noise {k:g}", base.replace(rate_orientation_noise=k))
                                             for k in (3e-6, 1e-5, 3e-5, 1e-4)]
    g["smoother_lowpass"] = [("shipped", base)] + [
        (f"smoother lp {tau:g} s, noise {f:g}x", base.replace(smoother_accel_lowpass_seconds=tau,
                                                              smoother_accel_lowpass_noise=f * base.accel_lowpass_noise))
        for tau in (0.5, 1.0) for f in (2.0, 4.0, 8.0)]
    g["mag"] = [("shipped", base), ("smoother_decouple_heading", base.replace(smoother_decouple_heading=True))]
    pn, mn = base.process_noise, base.measurement_noise
    g["gyro_trust"] = [("shipped", base)] + [
        (f"gyro noise x{gn:g}, orientation noise x{on:g}",
         base.replace(measurement_noise=mn[:3] + tuple(gn * x for x in mn[3:]),
                      process_noise=tuple(on * x for x in pn[:3]) + pn[3:]))
        for gn in (0.1, 0.01) for on in (1.0, 2.0, 4.0)]
    lp = base.replace(smoother_accel_lowpass_seconds=0.5, smoother_accel_lowpass_noise=8 * base.accel_lowpass_noise)
    g["mag2"] = [("smoother lp 0.5 s x8 (B1)", lp), ("B1 + decouple", lp.replace(smoother_decouple_heading=True))] + [
        (f"B1 + decouple + heading noise {h:g}", lp.replace(smoother_decouple_heading=True, heading_process_noise=h))
        for h in (1e-5, 3e-5, 1e-4, 3e-4)]
    dec = lp.replace(smoother_decouple_heading=True)
    g["final"] = [("shipped", base), ("S1: smoother low-pass 0.5 s, 8x noise", lp), ("S2: S1 + smoother_decouple_heading", dec),
                  ("S3: S2 + heading_process_noise 1e-4", dec.replace(heading_process_noise=1e-4)),
                  ("S4: S2 + heading_process_noise 3e-4", dec.replace(heading_process_noise=3e-4))]
    g["rate_combo"] = [("shipped", base)] + [
        (f"low-pass {tau:g} s, noise x{f:g}, rate_orientation_noise {k:g}",
         base.replace(accel_lowpass_seconds=tau, accel_lowpass_noise=f * base.accel_lowpass_noise, rate_orientation_noise=k))
        for tau, f in ((2.0, 2.0), (3.0, 2.0), (3.0, 4.0)) for k in (1e-5, 3e-5, 1e-4)]
    g["online2"] = [("shipped", base)] + [
        (f"low-pass noise x{f:g}, rate_orientation_noise {k:g}",
         base.replace(accel_lowpass_noise=f * base.accel_lowpass_noise, rate_orientation_noise=k))
        for f in (1.5, 2.0, 3.0) for k in (5e-6, 1e-5, 2e-5)]
    g["online3"] = [("shipped", base)] + [
        (f"low-pass noise x2, rate_orientation_noise {k:g}",
         base.replace(accel_lowpass_noise=2.0 * base.accel_lowpass_noise, rate_orientation_noise=k)) for k in (5e-6, 1e-5)]
    g["gyro_trust2"] = [("shipped", base)] + [
        (f"gyro noise x{gn:g}, orientation noise x{on:g}",
         base.replace(measurement_noise=mn[:3] + tuple(gn * x for x in mn[3:]),
                      process_noise=tuple(on * x for x in pn[:3]) + pn[3:]))
        for gn in (0.1, 0.01) for on in (2.0, 4.0)]
    g["gyro_trust3"] = [("shipped", base)] + [
        (f"gyro noise x{gn:g}, orientation noise x{on:g}",
         base.replace(measurement_noise=mn[:3] + tuple(gn * x for x in mn[3:]),
                      process_noise=tuple(on * x for x in pn[:3]) + pn[3:]))
        for gn, on in ((0.01, 2.0), (0.01, 1.5), (0.01, 3.0), (0.001, 2.0))]
    # the ported defaults with and without the heading process noise (the one round-two choice that did
    # not help every fold): off is the baseline the per-fold changes are measured against
    g["heading"] = [("heading_process_noise 0", base.replace(heading_process_noise=0.0))] + [
        (f"heading_process_noise {h:g}", base.replace(heading_process_noise=h)) for h in (4.481e-5, 2e-5, 1e-5)]
    # the last accuracy step again on the shipped defaults: gyro density and orientation process noise
    # relative to the values before it (x1 / x1: before; x0.1 / x2: shipped), as gyro_trust2 was run
    before = base.replace(measurement_noise=mn[:3] + tuple(10.0 * x for x in mn[3:]),
                          process_noise=tuple(0.5 * x for x in pn[:3]) + pn[3:])
    bm, bp = before.measurement_noise, before.process_noise
    g["final_step"] = [("before the step (gyro noise x1, orientation noise x1)", before)] + [
        (f"gyro noise x{gn:g}, orientation noise x{on:g}" + (" (shipped)" if (gn, on) == (0.1, 2.0) else ""),
         base if (gn, on) == (0.1, 2.0) else
         before.replace(measurement_noise=bm[:3] + tuple(gn * x for x in bm[3:]),
                        process_noise=tuple(on * x for x in bp[:3]) + bp[3:]))
        for gn in (0.1, 0.01) for on in (2.0, 4.0)]
    # the 6-D smoother's zero-phase accelerometer against the causal low-pass it replaces (before),
    # time constant and noise density (relative to the causal one's, smoother_accel_lowpass_noise)
    causal = base.replace(smoother_zero_phase_seconds=0.0)
    g["zero_phase"] = [("causal smoother low-pass (before)", causal)] + [
        (f"zero-phase {tau:g} s, noise x{f:g}" + (" (shipped)" if (tau, f) == (1.0, 0.5) else ""),
         base if (tau, f) == (1.0, 0.5) else
         base.replace(smoother_zero_phase_seconds=tau, smoother_zero_phase_noise=f * base.smoother_accel_lowpass_noise))
        for tau in (0.5, 1.0, 2.0) for f in (0.35, 0.5, 0.7)]
    # 6-D: the online low-pass in the world frame of the filter's own estimate (shipped: 2 s, noise x1)
    # against VQF's gyro-integrated frame (before); time constant x noise density (accel_lowpass_noise)
    gyro_frame = base.replace(accel_lowpass_estimate_frame=False)
    g["estimate_frame"] = [("gyro-integrated frame (before)", gyro_frame)] + [
        (f"estimate frame, {tau:g} s, noise x{f:g}" + (" (shipped)" if (tau, f) == (2.0, 1.0) else ""),
         base if (tau, f) == (2.0, 1.0) else
         base.replace(accel_lowpass_seconds=tau, accel_lowpass_noise=f * base.accel_lowpass_noise))
        for tau in (1.0, 2.0, 3.0) for f in (1.0, 2.0, 3.0)]
    # the accelerometer corrects inclination only in 6-D too (accel_decouple_heading; in 9-D it always does, and
    # since this step only its own gain columns are projected, not the gyro's): off = its full gain in 6-D
    g["accel_decouple"] = [("accel_decouple_heading (shipped)", base),
                           ("the accelerometer's full gain in 6-D", base.replace(accel_decouple_heading=False))]
    return g


#: The metrics a grid's step chose, where not all it changes (``benchmarks/broad.py --held-out`` takes each
#: headline metric from the last grid that tunes it): ``estimate_frame`` chose the 6-D online filter; its other
#: time constants move the 9-D filter, whose shipped configuration that step left as it was. ``accel_decouple``
#: was chosen on what BROAD's 6-D metric does not score (the 6-D yaw, ``heading_drift.py``; the rig's rotation
#: angle), so it tunes no headline metric: the earlier steps' grids, re-run with it, hold their held-out numbers.
TUNES = {"estimate_frame": ("incl6_online",), "accel_decouple": ()}


def per_trial_table(grid, names, trials, threads, metrics=("incl6_online", "incl6_smoothed", "head9_online",
                                                            "head9_smoothed")) -> str:
    folds = broad_folds(names, 3)
    labels = [lab.split(":")[0] for lab, _ in grid]
    res = [scores(cfg, trials, threads) for _, cfg in grid]
    head = ["trial", "fold"] + [f"{m} {lab}" for m in metrics for lab in labels]
    rows = [[n, str(folds[i] + 1)] + [f"{r[i][m]:.2f}" for m in metrics for r in res] for i, n in enumerate(names)]
    return _common.md_table(head, rows)


def levels(cfg: FilterConfig, names, trials, threads: int) -> str:
    """The smoother's covariance level chosen on two folds (its pooled smoothed NEES brought to 2, the
    NEES scaling as 1 / smoother_noise_scale), scored on the third (re-run at that level)."""
    folds = broad_folds(names, 3)
    base_scores = scores(cfg, trials, threads)
    w = np.array([r["n_smoothed"] for r in base_scores], float)
    nees = np.array([r["nees_smoothed"] for r in base_scores])
    lines = ["| fold | smoother_noise_scale chosen on the other folds | held-out smoothed NEES | inside 3-sigma | "
             "held-out online NEES | inside |", "|---|---|---|---|---|---|"]
    pooled = {"n": 0.0, "nees": 0.0, "inside": 0.0, "on_nees": 0.0, "on_inside": 0.0}
    for f in range(3):
        train, test = folds != f, folds == f
        scale = float(f"{cfg.smoother_noise_scale * np.average(nees[train], weights=w[train]) / 2.0:.2g}")
        held = scores(cfg.replace(smoother_noise_scale=scale), [t for t, k in zip(trials, test) if k], threads)
        ww = np.array([r["n_smoothed"] for r in held], float)
        hn = np.average([r["nees_smoothed"] for r in held], weights=ww)
        hi = np.average([r["inside_smoothed"] for r in held], weights=ww)
        on = np.average([r["nees_online"] for r in held], weights=ww)
        oi = np.average([r["inside_online"] for r in held], weights=ww)
        for k, v in (("nees", hn), ("inside", hi), ("on_nees", on), ("on_inside", oi)):
            pooled[k] += v * ww.sum()
        pooled["n"] += ww.sum()
        lines.append(f"| {f + 1} | {scale:g} | {hn:.2f} | {100 * hi:.1f} % | {on:.2f} | {100 * oi:.1f} % |")
    n = pooled["n"]
    lines.append(f"| **pooled** | | **{pooled['nees'] / n:.2f}** | **{100 * pooled['inside'] / n:.1f} %** | "
                 f"{pooled['on_nees'] / n:.2f} | {100 * pooled['on_inside'] / n:.1f} % |")
    all_scale = float(f"{cfg.smoother_noise_scale * np.average(nees, weights=w) / 2.0:.2g}")
    lines.append("")
    lines.append(f"All trials: smoother_noise_scale {all_scale:g} (from {cfg.smoother_noise_scale:g}).")
    return "\n".join(lines)


CHOOSE = {"incl6_online": "incl6_online", "incl6_smoothed": "incl6_smoothed", "head9_online": "head9_online",
          "head9_smoothed": "head9_smoothed", "incl9_smoothed": "incl9_smoothed"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", action="append", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    ap.add_argument("--per-trial", action="store_true", help="also the per-trial table of each grid")
    ap.add_argument("--levels", type=int, default=None, help="the smoother level of grid point N of the last grid")
    ap.add_argument("--json", type=Path, default=None,
                    help="write each grid's numbers here (benchmarks/broad.py --held-out reads them)")
    args = ap.parse_args(argv)
    names, trials = be.load_trials()
    warm_up()
    base = FilterConfig()
    all_grids = grids(base)
    text = []
    summaries: dict = {"trials": names, "folds": [int(f) + 1 for f in broad_folds(names, 3)], "grids": {}}
    for name in args.grid:
        print(f"grid {name}:", flush=True)
        summaries["grids"][name] = {"labels": [lab for lab, _ in all_grids[name]],
                                    "shipped": next((lab for lab, c in all_grids[name] if c == base), None)}
        if name in TUNES:
            summaries["grids"][name]["tunes"] = list(TUNES[name])
        md = cv(all_grids[name], names, trials, args.threads, CHOOSE, summaries["grids"][name])
        text.append(f"#### grid `{name}`\n\n{md}\n")
        print(md, flush=True)
        if args.per_trial:
            pt = per_trial_table(all_grids[name], names, trials, args.threads)
            text.append(f"Per trial (`{name}`):\n\n{pt}\n")
            print(pt, flush=True)
        if args.levels is not None:
            lab, cfg = all_grids[name][args.levels]
            lv = levels(cfg, names, trials, args.threads)
            text.append(f"Covariance level of the smoother, {lab}:\n\n{lv}\n")
            print(lv, flush=True)
    _common.append_markdown("\n".join(text), args.out)
    if args.json:
        summaries["command"], summaries["code"] = _common.command_line(), _common.code_state()
        args.json.write_text(json.dumps(summaries, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
