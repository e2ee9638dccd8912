#!/usr/bin/env python3
"""Leave-one-out scoring of rig-profile candidates on datasets 1-3 plus simulated logs.

Command (from the project root)::

    .venv/bin/python benchmarks/rig_cv.py --grid NAME [--candidate PARAMS.yaml] [--sim-logs 8]

For each held-out dataset L of 1-3: the calibration is fitted on the other two datasets
(``calibrate_imu``'s method, ``fit_calibration``), the grid point (the rig profile plus the
candidate's setting; the first point is the shipped profile) is chosen on the other two datasets
**and** the simulated logs (mean rotation-angle RMSE, initial yaw aligned; the smoother for
``estimate_rot``, the filter for the node), then L is scored: rotation RMSE, share inside the
3-sigma bound and mean NEES (3 dof). The simulated logs (``imu_replay_node.sensor.simulator``, seeds
300+, 60 s) have per-log gyro sensitivities off by N(0, 2 %) per axis against the calibration the
filter is given (the rig's logs differ by a few per cent), half of them one 1 s frozen-gyro gap;
they are scored against their truth at the IMU samples.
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

from imu_replay_node.sensor import simulator  # noqa: E402
from imu_replay_node.sensor.calibration import calibrated_samples  # noqa: E402
from imu_replay_node.sensor.logs import load_dataset  # noqa: E402
from ukf_orientation_node.offline.calibrate import align_log, fit_calibration  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file  # noqa: E402
from ukf_orientation_node.offline.evaluation import accuracy, consistency, simulated_scores  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402

DATA = _common.RIG_DATA


def grids(base: FilterConfig) -> dict[str, list[tuple[str, FilterConfig]]]:
    g = {"baseline": [("rig profile", base)]}
    g["pseudo"] = [("rig profile", base)] + [(f"frozen_gyro_pseudo_std {s:g}", base.replace(frozen_gyro_pseudo_std=s))
                                             for s in (0.25, 0.7, 1.0)]
    g["pseudo_wide"] = [("rig profile", base)] + [(f"frozen_gyro_pseudo_std {s:g}", base.replace(frozen_gyro_pseudo_std=s))
                                                  for s in (2.0, float("inf"))]
    # the frozen-gyro detector's still rule (a freeze while the board rests)
    g["still_rule"] = [("rig profile", base)] + [(f"frozen_gyro_still_samples {k}", base.replace(frozen_gyro_still_samples=k))
                                                 for k in (0, 10, 20)]
    g["rate_noise"] = [("rig profile", base)] + [(f"rate_orientation_noise {k:g}", base.replace(rate_orientation_noise=k))
                                                 for k in (1e-6, 1e-5, 1e-4)]
    g["heading_noise"] = [("rig profile", base)] + [(f"heading_process_noise {h:g}", base.replace(heading_process_noise=h))
                                                    for h in (1e-5, 1e-4)]
    g["smoother_lowpass"] = [("rig profile", base)] + [
        (f"smoother lp {tau:g} s x{f:g}", base.replace(smoother_accel_lowpass_seconds=tau,
                                                     smoother_accel_lowpass_noise=f * base.measurement_noise[0]))
        for tau in (0.5,) for f in (0.25, 1.0)]
    g["zero_phase"] = [("rig profile", base)] + [
        (f"smoother zero-phase {tau:g} s x{f:g}", base.replace(smoother_zero_phase_seconds=tau,
                                                             smoother_zero_phase_noise=f * base.measurement_noise[0]))
        for tau in (0.5, 1.0) for f in (0.25, 0.5, 1.0)]
    # the online accelerometer low-pass (off on the rig) in the estimate's frame (accel_lowpass_estimate_frame)
    g["estimate_frame"] = [("rig profile", base)] + [
        (f"online low-pass {tau:g} s x{f:g}, estimate frame", base.replace(
            accel_lowpass_seconds=tau, accel_lowpass_estimate_frame=True, accel_lowpass_noise=f * base.measurement_noise[0]))
        for tau in (1.0, 2.0) for f in (0.1, 0.2, 0.4)]
    return g


def candidate_grid(base: FilterConfig, path: Path) -> list[tuple[str, FilterConfig]]:
    """The rig profile against the parameters file ``path`` (for instance one ``tools/tune.py --write`` wrote)."""
    return [("rig profile", base), (f"{path.name}", load_filter_config(path))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", action="append", default=[])
    ap.add_argument("--candidate", type=Path, help="also score the rig profile against this parameters file")
    ap.add_argument("--sim-logs", type=int, default=8)
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    args = ap.parse_args(argv)
    if not args.grid and not args.candidate:
        ap.error("give --grid NAME (repeatable) and/or --candidate PARAMS.yaml")
    warm_up()
    base = load_filter_config(rig_params_file())
    real = {n: load_dataset(DATA, n) for n in (1, 2, 3)}
    aligned = {n: align_log(*real[n], name=f"dataset {n}") for n in real}
    cals = {held: fit_calibration([aligned[n] for n in real if n != held]).calibration for held in real}
    sims = simulator.varied_runs(args.sim_logs)
    texts = []
    runs = [(name, grids(base)[name]) for name in args.grid]
    if args.candidate:
        runs.append((f"candidate {args.candidate.name}", candidate_grid(base, args.candidate)))
    for name, grid in runs:
        t0 = time.perf_counter()
        # per grid point: real log scores with each held-out calibration, sim scores
        res = {}
        for label, cfg in grid:
            row = {}
            for smooth in (False, True):
                mode = "smoother" if smooth else "filter"
                row[mode, "sim"] = simulated_scores(cfg, sims, smooth)
                for held in real:
                    imu, vicon = real[held]
                    s = calibrated_samples(imu.t, imu.counts, cals[held])
                    # the held-out log with the calibration fitted without it; the training logs with the
                    # same calibration (fitted on them: their in-sample scores, as tools/tune.py tunes)
                    for n in real:
                        imu_n, vicon_n = real[n]
                        s_n = calibrated_samples(imu_n.t, imu_n.counts, cals[held])
                        out = run_filter(s_n.t, s_n.gyro, s_n.accel, cfg, smooth=smooth)
                        acc = accuracy(out.q, imu_n.t, vicon_n).rotation_rmse
                        inside, nees = consistency(out.q, out.covariance, imu_n.t, vicon_n)
                        row[mode, held, n] = (acc, inside, nees)
                    del s
            res[label] = row
            print(f"  {label}: filter held-out {np.mean([row['filter', h, h][0] for h in real]):.2f} "
                  f"smoother {np.mean([row['smoother', h, h][0] for h in real]):.2f}; sim filter "
                  f"{row['filter', 'sim'][0]:.2f} smoother {row['smoother', 'sim'][0]:.2f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        labels = [g[0] for g in grid]
        lines = [f"#### rig grid `{name}`", "",
                 "| configuration | mode | held-out 1 / 2 / 3 [deg] | held-out mean | inside 3-sigma / NEES held out "
                 "| sim logs (inside / NEES) |", "|---|---|---|---|---|---|"]
        for lab in labels:
            for mode in ("filter", "smoother"):
                row = res[lab]
                h = [row[mode, n, n] for n in real]
                sim = row[mode, "sim"]
                lines.append(f"| {lab} | {mode} | {' / '.join(f'{x[0]:.2f}' for x in h)} | {np.mean([x[0] for x in h]):.2f} "
                             f"| {100 * np.mean([x[1] for x in h]):.1f} % / {np.mean([x[2] for x in h]):.2f} "
                             f"| {sim[0]:.2f} ({100 * sim[1]:.1f} % / {sim[2]:.2f}) |")
        lines += ["", "Leave-one-out choice (chosen on the other two datasets + the simulated logs, equal weight per log):",
                  "", "| mode | held-out 1 / 2 / 3 [deg] | mean | shipped profile | chosen |", "|---|---|---|---|---|"]
        for mode in ("filter", "smoother"):
            held_scores, chosen = [], []
            for held in real:
                train = [n for n in real if n != held]
                obj = [(sum(res[lab][mode, held, n][0] for n in train) + len(sims) * res[lab][mode, "sim"][0])
                       / (len(train) + len(sims)) for lab in labels]
                best = labels[int(np.argmin(obj))]
                chosen.append(best)
                held_scores.append(res[best][mode, held, held][0])
            shipped = [res[labels[0]][mode, h, h][0] for h in real]
            lines.append(f"| {mode} | {' / '.join(f'{x:.2f}' for x in held_scores)} | **{np.mean(held_scores):.2f}** | "
                         f"{np.mean(shipped):.2f} ({' / '.join(f'{x:.2f}' for x in shipped)}) | {'; '.join(chosen)} |")
        md = "\n".join(lines)
        print(md, flush=True)
        texts.append(md)
    _common.append_markdown("\n\n".join(texts), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
