#!/usr/bin/env python3
"""A foreign IMU: this filter against VQF, Madgwick, Mahony and Fusion on BROAD trials (6-D).

Command (from the project root)::

    .venv/bin/python benchmarks/broad.py --data-dir ../shared/data/broad [--no-ahrs] [--cv] [--out benchmarks]

The data are trials of the BROAD benchmark (D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A
Benchmark for Robust Inertial Orientation Estimation", Data 6(7):72, 2021,
doi:10.3390/data6070072, CC BY 4.0): a myon aktos-t IMU at 285.7 Hz in SI units with optical
truth. The metric is the benchmark's own (``evaluation.benchmark_errors``): inclination RMSE over the
``movement`` samples, no alignment (a 6-D filter's heading is arbitrary, so only inclination is
scored). Every estimator gets the trial from its first sample, with no per-trial setting:

* ours: ``run_filter`` with the generic defaults (``config/ukf.yaml`` = ``FilterConfig()``), online
  and RTS-smoothed;
* ``vqf`` (Laidig & Seel's VQF, PyPI): ``VQF`` (defaults), ``offlineVQF``, ``BasicVQF``;
* ``ahrs`` Madgwick and Mahony (defaults, ``frequency`` = the trial's rate; pure Python, slow:
  ``--no-ahrs`` skips them), ``imufusion`` Ahrs (x-io's example settings: NWU convention converted,
  gain 0.5, acceleration rejection 10 deg, recovery 5 s).

``--cv`` also reports how the defaults' two noise densities were chosen: 3 folds of the trials
(round robin in trial order, so each fold holds slow/fast rotation, translation and disturbed
trials), a 4 x 4 grid chosen on two folds, scored on the third (held-out numbers).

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
import itertools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.logs import SiLog, load_broad_log  # noqa: E402
from imu_replay_node import quaternion as quat  # noqa: E402
from ukf_orientation_node.config import load_filter_config  # noqa: E402
from ukf_orientation_node.evaluation import benchmark_errors  # noqa: E402
from ukf_orientation_node.ukf import FilterConfig, run_filter, warm_up  # noqa: E402

Estimator = Callable[[SiLog], np.ndarray]     # a trial -> (T, 4) body-to-world quaternions (w, x, y, z)


def ours(config: FilterConfig, smooth: bool) -> Estimator:
    return lambda log: run_filter(log.t, log.gyro, log.accel, config, smooth=smooth).q


def vqf_estimator(kind: str) -> Estimator:
    import vqf

    def run(log: SiLog) -> np.ndarray:
        ts = float(log.t[1] - log.t[0])
        gyr, acc = np.ascontiguousarray(log.gyro), np.ascontiguousarray(log.accel)
        if kind == "offline":
            return np.asarray(vqf.offlineVQF(gyr, acc, None, ts)["quat6D"])
        cls = vqf.VQF if kind == "online" else vqf.BasicVQF
        return np.asarray(cls(ts).updateBatch(gyr, acc)["quat6D"])
    return run


def ahrs_estimator(kind: str) -> Estimator:
    from ahrs.filters import Madgwick, Mahony

    def run(log: SiLog) -> np.ndarray:
        rate = 1.0 / float(log.t[1] - log.t[0])
        cls = Madgwick if kind == "madgwick" else Mahony
        return np.asarray(cls(gyr=log.gyro, acc=log.accel, frequency=rate).Q)
    return run


def fusion_estimator() -> Estimator:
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
        out = np.empty((len(log), 4))
        for k in range(len(log)):
            ahrs.update_no_magnetometer(gdeg[k], ag[k])
            out[k] = ahrs.get_quaternion()
        return out
    return run


def score(estimator: Estimator, trials: list[SiLog]) -> tuple[list[float], float]:
    """Per-trial inclination RMSE (deg) and samples/s over all trials."""
    errors, samples, seconds = [], 0, 0.0
    for log in trials:
        t0 = time.perf_counter()
        q = estimator(log)
        seconds += time.perf_counter() - t0
        samples += len(log)
        errors.append(benchmark_errors(quat.normalize(q), log.truth, log.movement).inclination_rmse)
    return errors, samples / seconds


def cross_validation(trials: list[SiLog], base: FilterConfig) -> dict:
    """3-fold choice of the accelerometer and gyroscope noise densities (module docstring)."""
    grid = list(itertools.product((0.05, 0.1, 0.2, 0.4), (2e-5, 5e-5, 1e-4, 2e-4)))
    scores = np.array([score(ours(base.replace(measurement_noise=(a,) * 3 + (g,) * 3), False), trials)[0]
                       for a, g in grid])
    folds = np.arange(len(trials)) % 3
    chosen, held = [], np.empty(len(trials))
    for f in range(3):
        train = folds != f
        best = int(np.argmin(scores[:, train].mean(axis=1)))
        chosen.append(grid[best])
        held[~train] = scores[best, ~train]
    return {"grid": grid, "chosen_per_fold": chosen, "held_out_mean": float(held.mean()),
            "held_out_per_trial": held.tolist()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=Path("../shared/data/broad"))
    ap.add_argument("--no-ahrs", action="store_true", help="skip the pure-Python ahrs filters (minutes)")
    ap.add_argument("--cv", action="store_true", help="also the held-out choice of the noise densities")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = ap.parse_args(argv)
    files = sorted(args.data_dir.glob("*.mat"))
    if not files:
        print(f"broad.py: error: no BROAD trials (*.mat) in {args.data_dir}", file=sys.stderr)
        return 2
    trials = [load_broad_log(f) for f in files]
    names = [f.stem for f in files]
    generic = load_filter_config()
    warm_up()
    estimators: dict[str, Estimator] = {"ours, online (generic defaults)": ours(generic, False),
                                        "ours, RTS-smoothed (offline)": ours(generic, True),
                                        "VQF (defaults)": vqf_estimator("online"),
                                        "offline VQF": vqf_estimator("offline"),
                                        "BasicVQF": vqf_estimator("basic"),
                                        "Fusion (imufusion, x-io example settings)": fusion_estimator()}
    if not args.no_ahrs:
        estimators["Madgwick (ahrs, defaults)"] = ahrs_estimator("madgwick")
        estimators["Mahony (ahrs, defaults)"] = ahrs_estimator("mahony")
    results = {}
    for name, est in estimators.items():
        errors, rate = score(est, trials)
        results[name] = {"per_trial": errors, "mean": float(np.mean(errors)), "samples_per_s": rate}
        print(f"{name:45s} mean inclination RMSE {np.mean(errors):5.2f} deg   {rate:12,.0f} samples/s", flush=True)
    cv = cross_validation(trials, generic) if args.cv else None
    if cv:
        print(f"held-out (3 folds) mean of the density choice: {cv['held_out_mean']:.2f} deg; "
              f"chosen per fold {cv['chosen_per_fold']}")

    summary = [[n, f"{r['mean']:.2f}", f"{r['samples_per_s']:,.0f}"] for n, r in results.items()]
    short = {n: n.split(" (")[0].split(",")[0] if not n.startswith("ours") else n.split(", ")[1].split(" ")[0]
             for n in results}
    per_trial = [[name] + [f"{results[n]['per_trial'][i]:.2f}" for n in results] for i, name in enumerate(names)]
    cv_text = ""
    if cv:
        cv_text = (f"\nNoise densities of the generic defaults, chosen on held-out folds: grid accelerometer "
                   f"{sorted({a for a, _ in cv['grid']})} (m/s^2)^2 s x gyroscope {sorted({g for _, g in cv['grid']})} "
                   f"(rad/s)^2 s; each fold's choice (on the other two folds): {cv['chosen_per_fold']}; "
                   f"held-out mean inclination RMSE **{cv['held_out_mean']:.2f} deg** (online).\n")
    body = f"""Command: `{_common.command_line()}`; code: {_common.code_state()}. {len(trials)} BROAD trials
(Laidig et al. 2021, CC BY 4.0), 6-D (no magnetometer), the benchmark's inclination RMSE over the movement
samples, no alignment, mean over trials. Samples/s: whole-trial calls, one core.

{_common.md_table(['estimator', 'mean inclination RMSE [deg]', 'samples/s'], summary)}
{cv_text}
Per trial [deg]:

{_common.md_table(['trial'] + [short[n] for n in results], per_trial)}

{_common.machine_table()}
"""
    _common.update_section(args.out / "results.md", "broad", body)
    (args.out / "broad.json").write_text(json.dumps({"trials": names, "results": results, "cv": cv}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
