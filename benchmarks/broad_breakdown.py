#!/usr/bin/env python3
"""Where the filter loses against VQF on BROAD: per trial, per motion class, per time phase.

Command (from the project root)::

    .venv/bin/python benchmarks/broad_breakdown.py [--data-dir ../shared/data/broad] [--out benchmarks]
        [--config config/ukf.yaml]

For each trial: ours online (generic defaults), ours RTS-smoothed (``run_filter(..., smooth=True)``),
VQF online and offline VQF (``vqf`` on PyPI, defaults), 6-D (inclination) and 9-D (heading), the
BROAD metric (RMSE over ``movement`` samples, no alignment). Then:

* per motion class (mean of the per-trial RMSEs);
* per time phase (exclusive, by priority): rest (VQF's own rest detector, ``restDetected``), onset
  of motion (2 s after a rest), fast rotation (|gyro| > 3 rad/s), the 3 s after fast rotation,
  high specific force (| |a| - g |, 0.25 s moving mean, > 1 m/s^2: translation, taps), other
  motion. Per phase: share of scored samples, pooled RMSE of each estimator, the share of **our**
  squared error, and the exact decomposition of the mean per-trial RMSE gap
  ``mean_i (RMSE_ours,i - RMSE_ref,i)`` into phases: per trial
  ``RMSE_o - RMSE_r = sum_p (SSE_o,p - SSE_r,p) / (N (RMSE_o + RMSE_r))``;
* per gyro-rate bin: RMSE and our mean NEES (is one covariance level right at every rate?);
* 9-D heading per phase: magnetic disturbance (VQF's ``magDistDetected``), 10 s after one, rest,
  fast, other.

Writes ``<out>/breakdown.md`` (``--report``), ``<out>/broad_breakdown.png`` (``--figures``: per class
and per phase), ``<out>/broad_breakdown_traces.png`` (error against time on the trials we lose most)
and ``<out>/broad_classes.png`` (per class: ours online and smoothed, VQF online and offline); with
``--section`` the per-class table also goes to ``results.md``'s ``breakdown`` section.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import _broad_eval as be  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config  # noqa: E402
from ukf_orientation_node.offline.evaluation import inclination_nees  # noqa: E402
from ukf_orientation_node.core.ukf import warm_up  # noqa: E402

EST6 = ("ours online", "VQF", "ours smoothed", "offline VQF")
PAIRS = (("ours online", "VQF"), ("ours smoothed", "offline VQF"))


def run_estimates(names, trials, config):
    """Per trial: the estimates (6-D and 9-D quaternions of the four estimators, our covariances)
    and VQF's rest and magnetic-disturbance flags."""
    runs = []
    for name, log in zip(names, trials):
        on, sm = be.ours(log, config, False), be.ours(log, config, True)
        v_on, v_off = be.vqf_run(log, False), be.vqf_run(log, True)
        on9, sm9 = be.ours(log, config, False, True), be.ours(log, config, True, True)
        v9, v9off = be.vqf_run(log, False, True), be.vqf_run(log, True, True)
        runs.append({"q6": {"ours online": on.q, "ours smoothed": sm.q, "VQF": v_on["quat6D"],
                            "offline VQF": v_off["quat6D"]},
                     "q9": {"ours online": on9.q, "ours smoothed": sm9.q, "VQF": v9["quat9D"],
                            "offline VQF": v9off["quat9D"]},
                     "cov": {"ours online": on.covariance[:, :3, :3].copy(),
                             "ours smoothed": sm.covariance[:, :3, :3].copy()},
                     "rest": np.asarray(v_on["restDetected"], bool), "magdist": np.asarray(v9["magDistDetected"], bool),
                     "bias_ours": on.gyro_bias, "bias_vqf": np.asarray(v_on["bias"])})
        print(f"ran {name}", flush=True)
    return runs


def run_all(names, trials, runs, shift):
    """Per trial: dict of estimator -> per-sample errors (6-D and 9-D) against the truth shifted
    by ``shift`` samples (the estimate at t_k compared with the truth at t_k - shift dt), our NEES."""
    rows = []
    for name, log, run in zip(names, trials, runs):
        log = be.shifted_truth(log, shift)
        r = {"name": name}
        r["e6"] = {k: be.sample_errors(q, log) for k, q in run["q6"].items()}
        r["nees"] = {k: inclination_nees(run["q6"][k], c, log.truth) for k, c in run["cov"].items()}
        r["rest"] = run["rest"]
        r["e9"] = {k: be.sample_errors(q, log) for k, q in run["q9"].items()}
        r["magdist"] = run["magdist"]
        r["phase"] = be.phases(log, r["rest"])
        r["mag_phase"] = be.mag_phases(log, r["rest"], r["magdist"])
        r["rate_bin"] = be.rate_bin(log)
        r["t"] = log.t
        r["wn"] = np.linalg.norm(log.gyro, axis=1)
        r["dyn"] = np.abs(np.linalg.norm(log.accel, axis=1) - 9.81)
        rows.append(r)
        print(f"{name} (truth shift {shift:g}): 6-D " + ", ".join(
            f"{k} {be.rmse_deg(e.inclination, e.ok):.2f}" for k, e in r["e6"].items()) + "; 9-D heading " + ", ".join(
            f"{k} {be.rmse_deg(e.heading, e.ok):.2f}" for k, e in r["e9"].items()), flush=True)
    return rows


def per_trial_rmse(rows, key, attr):
    return {k: np.array([be.rmse_deg(getattr(r[key][k], attr), r[key][k].ok) for r in rows]) for k in EST6}


def phase_table(rows, key, attr, phase_key, phase_names):
    """Rows: phase, % of scored samples, pooled RMSE per estimator, share of our SSE (online,
    smoothed), and gap decomposition (deg) for each pair."""
    n_ph = len(phase_names)
    sse = {k: np.zeros((len(rows), n_ph)) for k in EST6}
    count = np.zeros((len(rows), n_ph))
    for i, r in enumerate(rows):
        ok = r[key]["ours online"].ok
        for k in EST6:
            assert np.array_equal(r[key][k].ok, ok)
            x = getattr(r[key][k], attr)
            for p in range(n_ph):
                sel = ok & (r[phase_key] == p)
                sse[k][i, p] = float(np.sum(np.degrees(x[sel]) ** 2))
                count[i, p] = sel.sum()
    n = count.sum(axis=1)
    rmse = {k: np.sqrt(sse[k].sum(axis=1) / n) for k in EST6}
    gap = {}
    for a, b in PAIRS:
        gap[(a, b)] = (sse[a] - sse[b]) / (n * (rmse[a] + rmse[b]))[:, None]     # (trials, phases), sums to the gap
    out = []
    for p, name in enumerate(phase_names):
        c = count[:, p].sum()
        row = [name, f"{100 * c / count.sum():.1f} %"]
        row += [f"{np.sqrt(sse[k][:, p].sum() / c):.2f}" if c else "-" for k in EST6]
        row += [f"{100 * sse[k][:, p].sum() / sse[k].sum():.1f} %" for k in ("ours online", "ours smoothed")]
        row += [f"{gap[pr][:, p].mean():+.3f}" for pr in PAIRS]
        out.append(row)
    total = ["**all**", "100 %"] + [f"{np.sqrt(sse[k].sum() / count.sum()):.2f}" for k in EST6] + ["", ""]
    total += [f"**{gap[pr].sum(axis=1).mean():+.3f}**" for pr in PAIRS]
    out.append(total)
    head = (["phase", "scored samples"] + [f"{k} RMSE" for k in EST6]
            + ["share of our online SSE", "share of our smoothed SSE"]
            + [f"gap {a} - {b} [deg]" for a, b in PAIRS])
    return _common.md_table(head, out), gap, count


def rate_table(rows):
    out = []
    for b in range(len(be.RATE_BINS) - 1):
        lo, hi = be.RATE_BINS[b], be.RATE_BINS[b + 1]
        row = [f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"> {lo:g}"]
        sel_all = [r["e6"]["ours online"].ok & (r["rate_bin"] == b) for r in rows]
        frac = sum(s.sum() for s in sel_all) / sum(r["e6"]["ours online"].ok.sum() for r in rows)
        row.append(f"{100 * frac:.1f} %")
        for k in EST6:
            x = np.concatenate([np.degrees(r["e6"][k].inclination)[s] for r, s in zip(rows, sel_all)])
            row.append(f"{np.sqrt(np.mean(x ** 2)):.2f}" if x.size else "-")
        for k in ("ours online", "ours smoothed"):
            d = np.concatenate([r["nees"][k][s] for r, s in zip(rows, sel_all)])
            d = d[np.isfinite(d)]
            row.append(f"{d.mean():.2f} / {100 * np.mean(d <= 11.829):.1f} %" if d.size else "-")
        out.append(row)
    head = ["|gyro| [rad/s]", "scored samples"] + [f"{k} RMSE" for k in EST6] + [
        "NEES / inside 3-sigma, online", "NEES / inside 3-sigma, smoothed"]
    return _common.md_table(head, out)


def figure(rows, names, classes, cls_rmse, gap6, out_png, traces_png, per6):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(15, 5))
    ax = axes[0]
    x = np.arange(len(classes))
    for j, k in enumerate(EST6):
        ax.bar(x + (j - 1.5) * 0.2, [cls_rmse[k][c] for c in classes], 0.2, label=k)
    ax.set_xticks(x, classes, rotation=30, ha="right")
    ax.set_ylabel("6-D inclination RMSE [deg] (mean over trials)")
    ax.set_title("per motion class")
    ax.legend()
    ax = axes[1]
    x = np.arange(len(be.PHASES))
    for j, pr in enumerate(PAIRS):
        ax.bar(x + (j - 0.5) * 0.35, gap6[pr].mean(axis=0), 0.35, label=f"{pr[0]} - {pr[1]}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xticks(x, be.PHASES, rotation=30, ha="right")
    ax.set_ylabel("contribution to the mean RMSE gap [deg]")
    ax.set_title("where the 6-D gap comes from (sums to the gap)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    worst = ["08_", "15_", "28_", "10_"]
    idx = [next(i for i, n in enumerate(names) if n.startswith(w)) for w in worst]
    fig, axes = plt.subplots(len(idx), 1, figsize=(15, 3.2 * len(idx)))
    colors = {"ours online": "C0", "VQF": "C1", "ours smoothed": "C2", "offline VQF": "C3"}
    for ax, i in zip(axes, idx):
        r = rows[i]
        t = r["t"]
        for k in EST6:
            e = np.degrees(r["e6"][k].inclination.copy())
            e[~r["e6"][k].ok] = np.nan
            ax.plot(t, e, lw=0.6, color=colors[k], label=f"{k} ({per6[k][i]:.2f})")
        ax2 = ax.twinx()
        ax2.plot(t, r["wn"], color="0.7", lw=0.4)
        ax2.set_ylabel("|gyro| [rad/s]", color="0.5")
        rest = r["rest"].astype(float)
        ax.fill_between(t, 0, 1, where=rest > 0, color="g", alpha=0.1, transform=ax.get_xaxis_transform())
        ax.set_ylim(0, None)
        ax.set_zorder(ax2.get_zorder() + 1)
        ax.patch.set_visible(False)
        ax.set_title(names[i] + " (green: VQF rest)")
        ax.set_ylabel("inclination error [deg]")
        ax.legend(loc="upper left", fontsize=8, ncol=4)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(traces_png, dpi=100)
    plt.close(fig)


def class_figure(classes, cls_rmse, cls_rmse9, out_png) -> None:
    """``broad_classes.png``: per motion class, this filter online and smoothed against VQF online
    and offline (6-D inclination; 9-D heading)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    order = ("ours online", "ours smoothed", "VQF", "offline VQF")
    colors = {"ours online": "C0", "ours smoothed": "C2", "VQF": "C1", "offline VQF": "C3"}
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.6))
    x = np.arange(len(classes))
    for ax, table, what in ((axes[0], cls_rmse, "6-D inclination"), (axes[1], cls_rmse9, "9-D heading")):
        for j, k in enumerate(order):
            label = {"ours online": "this filter, online", "ours smoothed": "this filter, RTS-smoothed",
                     "VQF": "VQF (online)", "offline VQF": "offline VQF"}[k]
            ax.bar(x + (j - 1.5) * 0.2, [table[k][c] for c in classes], 0.2, label=label, color=colors[k])
        ax.set_xticks(x, classes, rotation=30, ha="right")
        ax.set_ylabel(f"{what} RMSE [deg] (mean over the class's trials)")
        ax.set_title(f"BROAD per motion class: {what}")
    axes[0].legend(fontsize=8)
    fig.suptitle("All 15 trials, in-sample for both: ours with its shipped generic defaults (chosen on these trials), "
                 "VQF with its published defaults (tuned by its authors on BROAD). Held-out: benchmarks/results.md",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def report(names, rows, shift, figures: Path | None, prefix: str = "broad_breakdown") -> str:
    """The markdown of one truth shift (0: the benchmark's metric as it is)."""
    classes = list(be.CLASSES)
    cls_of = [be.motion_class(n) for n in names]
    per6 = per_trial_rmse(rows, "e6", "inclination")
    per9 = per_trial_rmse(rows, "e9", "heading")
    nees_trial = {k: [np.nanmean(r["nees"][k][r["e6"]["ours online"].ok]) for r in rows]
                  for k in ("ours online", "ours smoothed")}
    trial_rows = [[n] + [f"{per6[k][i]:.2f}" for k in EST6] + [f"{per9[k][i]:.2f}" for k in EST6]
                  + [f"{nees_trial[k][i]:.2f}" for k in nees_trial] for i, n in enumerate(names)]
    trial_rows.append(["**mean**"] + [f"**{per6[k].mean():.3f}**" for k in EST6]
                      + [f"**{per9[k].mean():.3f}**" for k in EST6] + ["", ""])
    trial_tab = _common.md_table(["trial"] + [f"6-D {k}" for k in EST6] + [f"9-D heading {k}" for k in EST6]
                                 + ["NEES online", "NEES smoothed"], trial_rows)
    cls_rmse = {k: {c: float(np.mean([per6[k][i] for i in range(len(names)) if cls_of[i] == c])) for c in classes}
                for k in EST6}
    cls_rmse9 = {k: {c: float(np.mean([per9[k][i] for i in range(len(names)) if cls_of[i] == c])) for c in classes}
                 for k in EST6}
    cls_tab = _common.md_table(
        ["class", "trials"] + [f"6-D {k}" for k in EST6] + ["gap online", "gap smoothed"]
        + [f"9-D heading {k}" for k in EST6],
        [[c, str(cls_of.count(c))] + [f"{cls_rmse[k][c]:.2f}" for k in EST6]
         + [f"{cls_rmse['ours online'][c] - cls_rmse['VQF'][c]:+.2f}",
            f"{cls_rmse['ours smoothed'][c] - cls_rmse['offline VQF'][c]:+.2f}"]
         + [f"{cls_rmse9[k][c]:.2f}" for k in EST6] for c in classes])
    contrib = _common.md_table(
        ["class", "6-D online vs VQF", "6-D smoothed vs offline VQF", "9-D heading online vs VQF",
         "9-D heading smoothed vs offline VQF"],
        [[c] + [f"{np.sum([(p[a][i] - p[b][i]) for i in range(len(names)) if cls_of[i] == c]) / len(names):+.3f}"
                for p in (per6,) for a, b in PAIRS]
         + [f"{np.sum([(per9[a][i] - per9[b][i]) for i in range(len(names)) if cls_of[i] == c]) / len(names):+.3f}"
            for a, b in PAIRS] for c in classes])
    ph_tab, gap6, _ = phase_table(rows, "e6", "inclination", "phase", be.PHASES)
    ph_per_trial = _common.md_table(
        ["trial"] + [f"{p}: online / smoothed" for p in be.PHASES],
        [[n] + [f"{gap6[PAIRS[0]][i, p]:+.2f} / {gap6[PAIRS[1]][i, p]:+.2f}" for p in range(len(be.PHASES))]
         for i, n in enumerate(names)])
    mag_tab, gap9, _ = phase_table(rows, "e9", "heading", "mag_phase", be.MAG_PHASES)
    rate_tab = rate_table(rows)
    if figures is not None:
        figure(rows, names, classes, cls_rmse, gap6, figures / f"{prefix}.png",
               figures / f"{prefix}_traces.png", per6)
        class_figure(classes, cls_rmse, cls_rmse9, figures / "broad_classes.png")
    what = ("the benchmark's metric as it is" if shift == 0 else
            f"the truth shifted by {shift:g} samples (each estimate at t_k against the truth at t_k - {shift:g} dt: "
            "the timing offset all four estimators share, see the timing section; not the benchmark's metric)")
    return f"""### Truth shift {shift:g} samples: {what}

Per trial [deg]:

{trial_tab}

Per motion class (mean of the per-trial RMSEs) [deg]:

{cls_tab}

Contribution of each class to the mean gap over the 15 trials (sum of its trials' gaps / 15; each column sums
to that mean gap) [deg]:

{contrib}

Per time phase, 6-D inclination. RMSE pooled over all trials' scored samples of the phase; "share of our SSE" =
the phase's part of our summed squared error; "gap" = the phase's exact share of the mean per-trial RMSE gap (per
trial `RMSE_o - RMSE_r = sum_p (SSE_o,p - SSE_r,p) / (N (RMSE_o + RMSE_r))`, then the mean over trials): the rows
sum to the gap of the last row.

{ph_tab}

Per trial, each phase's share of the gap [deg] (online vs VQF / smoothed vs offline VQF):

{ph_per_trial}

By gyro rate, 6-D inclination, and our covariance's honesty (mean 2-dof NEES, 2 expected / share inside the
3-sigma bound):

{rate_tab}

9-D heading per phase (magnetic disturbance = VQF online's `magDistDetected`, the 10 s after one, rest, fast
rotation, other):

{mag_tab}
"""


def timing_table(names, trials, runs, shifts) -> str:
    rows = []
    for key in ("q6",):
        for k in EST6:
            vals = []
            for s in shifts:
                vals.append(np.mean([be.rmse_deg(e.inclination, e.ok) for log, run in zip(trials, runs)
                                     for e in [be.sample_errors(run[key][k], be.shifted_truth(log, s))]]))
            rows.append([k] + [f"{v:.3f}" for v in vals])
    return _common.md_table(["6-D inclination, mean over trials [deg]"] + [f"shift {s:+g}" for s in shifts], rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=be.BROAD_DIR)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--config", type=Path, default=None, help="parameters file (default: config/ukf.yaml)")
    ap.add_argument("--report", default="breakdown.md", help="file name of the markdown in --out")
    ap.add_argument("--figures", default="broad_breakdown",
                    help="file-name stem of the two figures in --out (broad_classes.png is always written)")
    ap.add_argument("--section", action="store_true",
                    help="also write the per-class summary to results.md's breakdown section")
    ap.add_argument("--truth-shift", type=float, default=0.75,
                    help="also report against the truth shifted by this many samples (0: not)")
    args = ap.parse_args(argv)
    names, trials = be.load_trials(args.data_dir)
    config = load_filter_config(args.config) if args.config else load_filter_config()
    warm_up()
    t0 = time.perf_counter()
    runs = run_estimates(names, trials, config)
    print(f"estimates in {time.perf_counter() - t0:.0f} s", flush=True)
    rows0 = run_all(names, trials, runs, 0.0)
    parts = [report(names, rows0, 0.0, args.out, args.figures)]
    timing = timing_table(names, trials, runs, (-1.0, -0.5, 0.0, 0.25, 0.5, 0.75, 1.0, 1.5))
    if args.truth_shift:
        parts.append(report(names, run_all(names, trials, runs, args.truth_shift), args.truth_shift, None))
    body = f"""## Where the filter loses against VQF on BROAD (`benchmarks/broad_breakdown.py`)

Command: `{_common.command_line()}`; code: {_common.code_state()}. 15 BROAD trials, the benchmark's RMSE over the
`movement` samples, no alignment; ours = `FilterConfig()` (generic defaults) online and RTS-smoothed, VQF = `vqf`
2.1.2 defaults (`VQF`, `offlineVQF`). All numbers in-sample on the trials we have (nothing is tuned here).
Phases (exclusive, by priority): rest (VQF's `restDetected`), onset (the {be.ONSET_SECONDS:g} s after a rest),
fast rotation (|gyro| > {be.FAST_RATE:g} rad/s), the {be.AFTER_FAST_SECONDS:g} s after fast rotation, high specific
force (| |a| - g |, {be.ACCEL_WINDOW_SECONDS:g} s moving mean, > {be.HIGH_ACCEL:g} m/s^2), other motion.

### Timing: every estimator lags the optical truth by about 0.75 samples

Mean inclination RMSE when the estimate at t_k is compared with the truth at t_k - shift dt (truth slerped):

{timing}

All four estimators are best at a shift of +0.5 to +0.75 samples (2-2.6 ms), on 13 of the 15 trials at +0.75;
the error at fast rotation is then mostly this timing (|w| tau: 8 rad/s x 2.6 ms = 1.2 deg). It is the data's
(IMU group delay or the synchronisation of the two systems), not an estimator's: it is the same for ours and VQF's.
Both views follow: the metric as it is (what the issue's numbers are), and the timing-corrected one (what is left
of the estimators' own errors, which is where the modelling has to act).

{chr(10).join(parts)}
Figures: `benchmarks/{args.figures}.png` (per class; the gap per phase; metric as it is),
`benchmarks/{args.figures}_traces.png` (inclination error against time on 08, 15, 28, 10 with |gyro| and VQF's
rest flag), `benchmarks/broad_classes.png` (per class: ours online and smoothed, VQF online and offline).
"""
    (args.out / args.report).write_text(body)
    print(body)
    if args.section:
        _common.update_section(args.out / "results.md", "breakdown", section(names, rows0, args.report))
    return 0


def section(names, rows, report_name: str) -> str:
    """results.md's breakdown section: per motion class, the four estimators (metric as it is)."""
    classes = list(be.CLASSES)
    cls_of = [be.motion_class(n) for n in names]
    per6 = per_trial_rmse(rows, "e6", "inclination")
    per9 = per_trial_rmse(rows, "e9", "heading")
    order = ("ours online", "VQF", "ours smoothed", "offline VQF")
    tab = []
    for c in classes:
        idx = [i for i in range(len(names)) if cls_of[i] == c]
        tab.append([c, str(len(idx))] + [f"{np.mean(per6[k][idx]):.2f}" for k in order]
                   + [f"{np.mean(per9[k][idx]):.2f}" for k in order])
    tab.append(["**all 15**", str(len(names))] + [f"**{per6[k].mean():.3f}**" for k in order]
               + [f"**{per9[k].mean():.3f}**" for k in order])
    head = (["motion class", "trials"] + [f"6-D {k}" for k in order] + [f"9-D heading {k}" for k in order])
    return f"""## BROAD per motion class (`benchmarks/broad_breakdown.py --section`)

Command: `{_common.command_line()}`; code: {_common.code_state()}. Mean of the per-trial RMSEs [deg] of each class,
the benchmark's metric over the `movement` samples; ours = the generic defaults (`config/ukf.yaml`) on all 15
trials, i.e. **in-sample** for the choices made on these trials (held-out fold numbers: `benchmarks/estimator_round2.md`
and the broad section above); VQF with its published defaults. The breakdown per phase, per rate and per trial, and
the timing-corrected view: `benchmarks/{report_name}`. Figure: `benchmarks/broad_classes.png`.

{_common.md_table(head, tab)}

{_common.machine_table()}"""


if __name__ == "__main__":
    sys.exit(main())
