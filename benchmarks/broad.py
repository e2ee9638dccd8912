#!/usr/bin/env python3
"""A foreign IMU: this filter against VQF, Madgwick, Mahony and Fusion on BROAD trials, 6-D and 9-D.

Command (from the project root)::

    .venv/bin/python benchmarks/broad.py --data-dir ../shared/data/broad [--no-ahrs] [--cv] [--out benchmarks]

The data are trials of the BROAD benchmark (D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A
Benchmark for Robust Inertial Orientation Estimation", Data 6(7):72, 2021,
doi:10.3390/data6070072, CC BY 4.0): a myon aktos-t IMU at 285.7 Hz in SI units with optical
truth. The metric is the benchmark's own (``evaluation.benchmark_errors``): inclination, heading and
total RMSE over the ``movement`` samples, no alignment (a 6-D filter's heading is arbitrary, so
only inclination is scored in 6-D). Every estimator gets the trial from its first sample, with no
per-trial setting, in 6-D (gyro + accelerometer) and 9-D (+ magnetometer):

* ours: ``run_filter`` with the generic defaults (``config/ukf.yaml`` = ``FilterConfig()``), online
  and RTS-smoothed, and the seed's plain Appendix UKF (``FilterConfig.appendix()``) for reference;
* ``vqf`` (Laidig & Seel's VQF, PyPI): ``VQF`` (defaults), ``offlineVQF``, ``BasicVQF``;
* ``ahrs`` Madgwick and Mahony (defaults, ``frequency`` = the trial's rate; pure Python, slow:
  ``--no-ahrs`` skips them), ``imufusion`` Ahrs (x-io's example settings: NWU convention converted,
  gain 0.5, acceleration and magnetic rejection 10 deg, recovery 5 s).

Also our covariance's honesty: the fraction of samples inside the inclination's 3-sigma bound and
the mean NEES (``evaluation.inclination_consistency``). ``--cv`` adds held-out choices: 3 folds by
motion type (``evaluation.broad_folds``), a grid point chosen on two folds and scored on the third,
for the 6-D low-pass (time constant x noise density), the raw accelerometer's density (what the
smoother uses: it runs without the low-pass) and, for 9-D, the heading noise x the rate process
noise (which hardly matters for inclination but does for heading).
(``tools/tune.py --broad`` is the full tuning, with the same folds.)

Samples/s: whole-trial calls, wall clock, one core. Writes section ``broad`` of ``<out>/results.md``
and ``<out>/broad.json``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import math  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.sensor.logs import SiLog, load_broad_log  # noqa: E402
from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config  # noqa: E402
from ukf_orientation_node.offline.evaluation import (BenchmarkErrors, benchmark_errors, broad_folds,  # noqa: E402
                                             inclination_consistency)
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402

Estimator = Callable[[SiLog], np.ndarray]     # a trial -> (T, 4) body-to-world quaternions (w, x, y, z)


def ours(config: FilterConfig, smooth: bool, mag: bool = False) -> Estimator:
    return lambda log: run_filter(log.t, log.gyro, log.accel, config, smooth=smooth,
                                  mag=log.mag if mag else None).q


def vqf_estimator(kind: str, mag: bool = False) -> Estimator:
    import vqf

    def run(log: SiLog) -> np.ndarray:
        ts = float(log.t[1] - log.t[0])
        gyr, acc = np.ascontiguousarray(log.gyro), np.ascontiguousarray(log.accel)
        m = np.ascontiguousarray(log.mag * 1e6) if mag else None      # VQF takes any unit; uT as BROAD
        key = "quat9D" if mag else "quat6D"
        if kind == "offline":
            return np.asarray(vqf.offlineVQF(gyr, acc, m, ts)[key])
        cls = vqf.VQF if kind == "online" else vqf.BasicVQF
        return np.asarray(cls(ts).updateBatch(gyr, acc, m)[key])
    return run


def ahrs_estimator(kind: str, mag: bool = False) -> Estimator:
    from ahrs.filters import Madgwick, Mahony

    def run(log: SiLog) -> np.ndarray:
        rate = 1.0 / float(log.t[1] - log.t[0])
        cls = Madgwick if kind == "madgwick" else Mahony
        extra = {"mag": log.mag * 1e6} if mag else {}        # ahrs: nT or uT alike (normalised)
        q = np.asarray(cls(gyr=log.gyro, acc=log.accel, frequency=rate, **extra).Q)
        # ahrs' Madgwick references the field to x = magnetic north (north-west-up): turned by
        # +90 deg about z into ENU (measured: heading 89.7 deg off without); its Mahony does not
        if mag and kind == "madgwick":
            return quat.multiply(np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]), q)
        return q
    return run


def fusion_estimator(mag: bool = False) -> Estimator:
    import imufusion

    def run(log: SiLog) -> np.ndarray:
        dt = float(log.t[1] - log.t[0])
        settings = imufusion.AhrsSettings(sample_rate=1.0 / dt, gain=0.5, gyroscope_range=2000.0,
                                          acceleration_rejection=10.0, magnetic_rejection=10.0,
                                          rejection_timeout=5.0)
        settings.convention = imufusion.CONVENTION_ENU    # 1.3.3 ignores the constructor keyword
        ahrs = imufusion.Ahrs()
        ahrs.set_settings(settings)
        ahrs.set_sample_period(dt)
        gdeg, ag = np.ascontiguousarray(np.degrees(log.gyro)), np.ascontiguousarray(log.accel / 9.81)
        mu = np.ascontiguousarray(log.mag * 1e6) if mag else None
        out = np.empty((len(log), 4))
        for k in range(len(log)):
            if mu is None:
                ahrs.update_no_magnetometer(gdeg[k], ag[k])
            else:
                ahrs.update(gdeg[k], ag[k], mu[k])
            out[k] = ahrs.get_quaternion()
        return out
    return run


def score(estimator: Estimator, trials: list[SiLog]) -> tuple[list[BenchmarkErrors], float]:
    """Per-trial benchmark errors (deg) and samples/s over all trials."""
    errors, samples, seconds = [], 0, 0.0
    for log in trials:
        t0 = time.perf_counter()
        q = estimator(log)
        seconds += time.perf_counter() - t0
        samples += len(log)
        errors.append(benchmark_errors(quat.normalize(q), log.truth, log.movement))
    return errors, samples / seconds


def consistency_of(config: FilterConfig, trials: list[SiLog], smooth: bool) -> tuple[float, float]:
    """Fraction of scored samples inside the inclination's 3-sigma bound and mean 2-dof NEES
    (expected 2), pooled over the trials."""
    inside, nees, weights = [], [], []
    for log in trials:
        out = run_filter(log.t, log.gyro, log.accel, config, smooth=smooth)
        i, d = inclination_consistency(out.q, out.covariance, log.truth, log.movement)
        inside.append(i)
        nees.append(d)
        weights.append(int(np.sum(log.movement)))
    w = np.asarray(weights, float)
    return float(np.average(inside, weights=w)), float(np.average(nees, weights=w))


def held_out(trials: list[SiLog], names: list[str], base: FilterConfig, grid: list[dict],
             metric: str, mag: bool, choose_smoothed: bool = False) -> dict:
    """3 folds by motion type (``evaluation.broad_folds``): each fold's grid point is chosen on the
    other two folds (mean ``metric``, online or with ``choose_smoothed`` smoothed), then scored on
    it, online and RTS-smoothed."""
    def scores(smooth: bool) -> np.ndarray:
        return np.array([[getattr(e, metric) for e in score(ours(base.replace(**g), smooth, mag), trials)[0]]
                         for g in grid])
    online, smoothed = scores(False), scores(True)
    folds = broad_folds(names, 3)
    chosen, held, held_smoothed = [], np.empty(len(trials)), np.empty(len(trials))
    for f in range(3):
        train = folds != f
        best = int(np.argmin((smoothed if choose_smoothed else online)[:, train].mean(axis=1)))
        chosen.append(grid[best])
        held[~train] = online[best, ~train]
        held_smoothed[~train] = smoothed[best, ~train]
    return {"grid": grid, "chosen_per_fold": chosen, "held_out_mean": float(held.mean()),
            "held_out_smoothed_mean": float(held_smoothed.mean()), "held_out_per_trial": held.tolist(),
            "metric": metric}


HEADLINE_METRICS = (("incl6_online", "6-D inclination, online"), ("incl6_smoothed", "6-D inclination, RTS-smoothed"),
                    ("head9_online", "9-D heading, online"), ("head9_smoothed", "9-D heading, RTS-smoothed"),
                    ("incl9_smoothed", "9-D inclination, RTS-smoothed"))


def _last_step(data: dict, key: str) -> str | None:
    """The last grid of ``estimator_cv.py --json`` output whose configurations differ in ``key`` (and
    that tunes it, where the grid says which metrics it tunes): the tuning step that chose it (a later
    step that leaves it alone holds no held-out choice of it)."""
    for name in reversed(list(data["grids"])):
        grid = data["grids"][name]
        means = {round(c["mean"][key], 12) for c in grid["configurations"].values() if key in c["mean"]}
        if key in grid["held_out"] and len(means) > 1 and key in grid.get("tunes", (key,)):
            return name
    return None


def held_out_headline(path: Path) -> str:
    """The section's headline: held-out (fold) numbers from ``estimator_cv.py --json``: per metric
    the last grid that changes it (its tuning step, each fold's choice made on the other two folds)."""
    data = json.loads(path.read_text())
    rows, used = [], {}
    for key, what in HEADLINE_METRICS:
        name = _last_step(data, key)
        if name is None:
            continue
        grid = data["grids"][name]
        h = grid["held_out"][key]
        used[key] = h
        conf = grid["configurations"][grid["shipped"] or grid["labels"][0]]
        folds = conf["per_fold"][key]
        rows.append([what, f"**{h['mean']:.3f}**", " / ".join(f"{x:.3f}" for x in h["per_fold"]),
                     f"{max(h['per_fold']):.3f}", " / ".join(f"{x:.3f}" for x in folds), f"{conf['mean'][key]:.3f}",
                     f"`{name}`"])
    on, sm = used["incl6_online"], used["incl6_smoothed"]
    table = _common.md_table(["BROAD, 15 trials", "held out: mean [deg]", "held out: fold 1 / 2 / 3",
                              "worst fold", "shipped defaults: fold 1 / 2 / 3", "shipped, all 15 (in-sample)",
                              "tuning step (grid)"], rows)
    return f"""**Headline: held out.** `{data['command']}` (code {data['code']}); per row the last tuning step that changes it
(its grid: each fold's value chosen on the other two folds, by motion type (`offline.evaluation.broad_folds`), and
scored on it; every earlier step was chosen the same way, benchmarks/estimator_round2.md). The shipped defaults'
per-fold means are next to it (chosen on all 15 trials, so in-sample). The covariance of those held-out choices:
online {100 * on['inside']:.1f} % inside the inclination's 3-sigma bound (mean NEES {on['nees']:.2f}, 2 expected),
smoothed {100 * sm['inside']:.1f} % ({sm['nees']:.2f}); the level itself chosen held out: `tools/levels_broad.md`.

{table}

The rest of this section: every estimator on all 15 trials with our shipped defaults (in-sample for ours).

"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=Path("../shared/data/broad"))
    ap.add_argument("--no-ahrs", action="store_true", help="skip the pure-Python ahrs filters (minutes)")
    ap.add_argument("--cv", action="store_true", help="also the held-out choice of the main tuning values")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--held-out", type=Path, default=None,
                    help="benchmarks/estimator_cv.py --json output: its last grid's held-out numbers head the section")
    args = ap.parse_args(argv)
    files = sorted(args.data_dir.glob("*.mat"))
    if not files:
        print(f"broad.py: error: no BROAD trials (*.mat) in {args.data_dir}", file=sys.stderr)
        return 2
    trials = [load_broad_log(f) for f in files]
    names = [f.stem for f in files]
    generic = load_filter_config()
    appendix = FilterConfig.appendix()
    warm_up()
    estimators: dict[str, tuple[Estimator, bool]] = {
        "ours, online (generic defaults)": (ours(generic, False), False),
        "ours, RTS-smoothed (offline)": (ours(generic, True), False),
        "ours, Appendix UKF (no extensions), online": (ours(appendix, False), False),
        "VQF (defaults)": (vqf_estimator("online"), False),
        "offline VQF": (vqf_estimator("offline"), False),
        "BasicVQF": (vqf_estimator("basic"), False),
        "Fusion (imufusion, x-io example settings)": (fusion_estimator(), False),
        "ours 9-D, online (generic defaults)": (ours(generic, False, mag=True), True),
        "ours 9-D, RTS-smoothed (offline)": (ours(generic, True, mag=True), True),
        "VQF 9-D (defaults)": (vqf_estimator("online", mag=True), True),
        "offline VQF 9-D": (vqf_estimator("offline", mag=True), True),
        "BasicVQF 9-D": (vqf_estimator("basic", mag=True), True),
        "Fusion 9-D (imufusion, x-io example settings)": (fusion_estimator(mag=True), True),
    }
    if not args.no_ahrs:
        estimators["Madgwick (ahrs, defaults)"] = (ahrs_estimator("madgwick"), False)
        estimators["Mahony (ahrs, defaults)"] = (ahrs_estimator("mahony"), False)
        estimators["Madgwick 9-D (ahrs, defaults)"] = (ahrs_estimator("madgwick", mag=True), True)
        estimators["Mahony 9-D (ahrs, defaults)"] = (ahrs_estimator("mahony", mag=True), True)
    results = {}
    for name, (est, nine) in estimators.items():
        errors, rate = score(est, trials)
        r = {"nine_d": nine, "samples_per_s": rate}
        for metric in ("inclination_rmse", "heading_rmse", "total_rmse"):
            r[metric] = [getattr(e, metric) for e in errors]
            r[metric + "_mean"] = float(np.mean(r[metric]))
        results[name] = r
        extra = f", heading {r['heading_rmse_mean']:5.2f}, total {r['total_rmse_mean']:5.2f}" if nine else ""
        print(f"{name:48s} inclination {r['inclination_rmse_mean']:5.2f}{extra} deg  {rate:12,.0f} samples/s",
              flush=True)
    honesty = {mode: consistency_of(generic, trials, smooth) for mode, smooth in (("online", False), ("smoothed", True))}
    for mode, (inside, nees) in honesty.items():
        print(f"ours {mode}: {100 * inside:.1f} % of samples inside the inclination's 3-sigma bound, mean NEES "
              f"{nees:.2f} (2 dof: 2 expected)")
    cv = {}
    if args.cv:
        # grids relative to the shipped values (whose common level is the covariance's, tools/tune.py step 3)
        lpf, raw, heading, rate = (generic.accel_lowpass_noise, generic.measurement_noise[0], generic.mag_heading_noise,
                                   generic.process_noise[3])
        six = [{"accel_lowpass_seconds": tau, "accel_lowpass_noise": f * lpf} for tau in (1.0, 2.0, 3.0)
               for f in (0.25, 0.5, 1.0)]
        cv["6-D"] = held_out(trials, names, generic, six, "inclination_rmse", False)
        cv["6-D smoother"] = held_out(trials, names, generic,
                                      [{"measurement_noise": (f * raw,) * 3 + generic.measurement_noise[3:]}
                                       for f in (0.2, 0.4, 1.0, 2.0)], "inclination_rmse", False, choose_smoothed=True)
        cv["9-D"] = held_out(trials, names, generic,
                             [{"mag_heading_noise": fn * heading, "process_noise": generic.process_noise[:3] + (fr * rate,) * 3}
                              for fr in (1.0, 16.0) for fn in (1 / 3, 1.0, 3.0)],
                             "heading_rmse", True)
        for k, c in cv.items():
            print(f"held-out (3 folds by motion type), {k}: mean {c['metric']} {c['held_out_mean']:.3f} deg online, "
                  f"{c['held_out_smoothed_mean']:.3f} smoothed; chosen per fold {c['chosen_per_fold']}")

    def table(nine: bool) -> str:
        rows = [[n, f"{r['inclination_rmse_mean']:.2f}"]
                + ([f"{r['heading_rmse_mean']:.2f}", f"{r['total_rmse_mean']:.2f}"] if nine else [])
                + [f"{r['samples_per_s']:,.0f}"] for n, r in results.items() if r["nine_d"] == nine]
        head = ["estimator", "inclination RMSE [deg]"] + (["heading [deg]", "total [deg]"] if nine else []) + ["samples/s"]
        return _common.md_table(head, rows)

    def per_trial(metric: str, nine: bool) -> str:
        cols = [n for n, r in results.items() if r["nine_d"] == nine]
        rows = [[name] + [f"{results[n][metric][i]:.2f}" for n in cols] for i, name in enumerate(names)]
        return _common.md_table(["trial"] + cols, rows)

    cv_text = "".join(
        f"\n{k} held out (3 folds by motion type; grid {c['grid']}; each fold's choice made on the other two: "
        f"{c['chosen_per_fold']}): mean {c['metric'].replace('_', ' ')} **{c['held_out_mean']:.3f} deg** online, "
        f"**{c['held_out_smoothed_mean']:.3f} deg** RTS-smoothed.\n"
        for k, c in cv.items())
    hon = "; ".join(f"{mode}: {100 * i:.1f} % inside the inclination's 3-sigma bound, mean NEES {d:.2f} (2 dof, 2 "
                    f"expected)" for mode, (i, d) in honesty.items())
    headline = held_out_headline(args.held_out) if args.held_out else ""
    body = f"""{headline}Command: `{_common.command_line()}`; code: {_common.code_state()}. {len(trials)} BROAD trials
(Laidig et al. 2021, CC BY 4.0), the benchmark's RMSEs over the movement samples, no alignment, mean over
trials. Samples/s: whole-trial calls, one core.

6-D (no magnetometer; a 6-D heading is arbitrary, so only inclination is scored):

{table(False)}

Honest uncertainty, ours (generic defaults, pooled over the trials): {hon}.
{cv_text}
9-D (with the magnetometer; heading relative to magnetic north, BROAD's world is aligned with it; each field
sample fused in the step of its own IMU sample, as VQF gets it; the node and `ukf_batch --mag` fuse it one
IMU sample later, whatever the order of arrival: `benchmarks/mag_pairing.md` scores both):

{table(True)}

Per trial, 6-D inclination [deg]:

{per_trial("inclination_rmse", False)}

Per trial, 9-D heading [deg]:

{per_trial("heading_rmse", True)}

Per trial, 9-D inclination [deg]:

{per_trial("inclination_rmse", True)}

{_common.machine_table()}
"""
    _common.update_section(args.out / "results.md", "broad", body)
    (args.out / "broad.json").write_text(json.dumps({"trials": names, "results": results, "cv": cv,
                                                      "consistency": honesty}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
