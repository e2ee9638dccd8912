#!/usr/bin/env python3
"""What a gyro scale correction could gain on BROAD: per-trial and pooled oracles (truth-chosen, never shipped).

Command (from the project root)::

    .venv/bin/python benchmarks/gyro_scale_oracle.py [--out FILE]

An upper bound for gyro scale-factor estimation (a state, or an offline self-calibration): each
trial's gyro is multiplied per body axis by ``1 + s`` and the 6-D inclination RMSE (BROAD's metric,
generic defaults ``FilterConfig()``) is minimised over ``s`` by the truth itself, axis by axis
(x, y, z once, over :data:`SCALES`), separately online and RTS-smoothed. Then one scale for every
axis and trial (:data:`POOLED`), chosen on two of ``evaluation.broad_folds``' three folds and
scored on the third: whether the sensor's scale error is a property of the device that carries
over between trials; VQF (online and offline, its defaults) with the same pooled scales, to tell a
property of the sensor from one of this filter. Neither oracle is a filter: both choose with the
truth. A filter would have to find the scale from the gyro and accelerometer alone.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import dataclasses  # noqa: E402

import numpy as np  # noqa: E402

import _broad_eval as be  # noqa: E402
from imu_replay_node.sensor.logs import SiLog  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, warm_up  # noqa: E402
from ukf_orientation_node.offline.evaluation import broad_folds  # noqa: E402

#: Relative gyro scale errors tried per axis by the per-trial oracle.
SCALES = (-0.01, -0.005, -0.0025, 0.0, 0.0025, 0.005, 0.01)
#: One scale error for all three axes, tried on every trial (the pooled oracle).
POOLED = (0.0, 0.0025, 0.005)


def inclination(log: SiLog, config: FilterConfig, scale: np.ndarray, smooth: bool) -> float:
    """6-D inclination RMSE [deg] of the filter on ``log`` with its gyro times ``1 + scale`` (per axis)."""
    scaled = dataclasses.replace(log, gyro=np.ascontiguousarray(log.gyro * (1.0 + np.asarray(scale))))
    errors = be.sample_errors(be.ours(scaled, config, smooth).q, log)
    return be.rmse_deg(errors.inclination, errors.ok)


def vqf_inclination(log: SiLog, scale: float, offline: bool) -> float:
    """VQF's 6-D inclination RMSE [deg] on ``log`` with its gyro times ``1 + scale``."""
    scaled = dataclasses.replace(log, gyro=np.ascontiguousarray(log.gyro * (1.0 + scale)))
    errors = be.sample_errors(be.vqf_run(scaled, offline)["quat6D"], log)
    return be.rmse_deg(errors.inclination, errors.ok)


def per_trial_oracle(log: SiLog, config: FilterConfig, smooth: bool) -> tuple[float, float, np.ndarray]:
    """(RMSE as shipped, best RMSE, best scale per axis) by one pass of coordinate descent over :data:`SCALES`."""
    scale = np.zeros(3)
    base = best = inclination(log, config, scale, smooth)
    for axis in range(3):
        for s in SCALES:
            if s == 0.0:
                continue
            trial = scale.copy()
            trial[axis] = s
            value = inclination(log, config, trial, smooth)
            if value < best:
                best, scale = value, trial
    return base, best, scale


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    args = ap.parse_args(argv)
    warm_up()
    config = FilterConfig()
    names, logs = be.load_trials()
    rows, totals = [], {False: [], True: []}
    pooled = {smooth: np.empty((len(POOLED), len(logs))) for smooth in (False, True)}
    vqf = {offline: np.array([[vqf_inclination(log, s, offline) for log in logs] for s in POOLED])
           for offline in (False, True)}
    for i, (name, log) in enumerate(zip(names, logs)):
        cells = [name]
        for smooth in (False, True):
            base, best, scale = per_trial_oracle(log, config, smooth)
            totals[smooth].append((base, best))
            cells.append(f"{base:.3f} -> {best:.3f} ({' '.join(f'{100 * s:+.2f}' for s in scale)})")
            for j, s in enumerate(POOLED):
                pooled[smooth][j, i] = base if s == 0.0 else inclination(log, config, np.full(3, s), smooth)
        rows.append(cells)
        print(" | ".join(cells), flush=True)
    folds = broad_folds(names, 3)
    mean = {smooth: np.mean(totals[smooth], axis=0) for smooth in (False, True)}
    rows.append(["**mean of the 15**", *(f"**{mean[s][0]:.3f} -> {mean[s][1]:.3f}**" for s in (False, True))])
    pooled_rows = []
    for smooth in (False, True):
        table = pooled[smooth]
        held = np.empty(len(logs))
        choices = []
        for k in range(3):
            train = folds != k
            j = int(np.argmin(table[:, train].mean(axis=1)))
            held[~train] = table[j, ~train]
            choices.append(f"{100 * POOLED[j]:+.2f}")
        per_fold = " / ".join(f"{held[folds == k].mean():.3f}" for k in range(3))
        pooled_rows.append(["smoothed" if smooth else "online",
                            *(f"{table[j].mean():.3f}" for j in range(len(POOLED))),
                            f"{held.mean():.3f} ({per_fold}; chose {', '.join(choices)} %)"])
    pooled_rows += [["offline VQF" if offline else "VQF", *(f"{v:.3f}" for v in vqf[offline].mean(axis=1)), ""]
                    for offline in (False, True)]
    md = ("Gyro scale oracle on BROAD (`benchmarks/gyro_scale_oracle.py`; 6-D inclination RMSE [deg], generic "
          "defaults; chosen with the truth, so an upper bound, not a filter). Per trial: as shipped -> with the best "
          "scale error per axis (x y z, %), online and smoothed.\n\n"
          + _common.md_table(["trial", "online", "smoothed"], rows)
          + "\n\nOne scale error for every axis and trial (mean of the 15 trials), and chosen on two folds, scored on "
          "the third (mean; per fold):\n\n"
          + _common.md_table(["", *(f"{100 * s:+.2f} %" for s in POOLED), "held out"], pooled_rows))
    print(md)
    _common.append_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
