#!/usr/bin/env python3
"""Fingerprints of the filter's outputs: SHA-256 of every output array, to prove a refactor is
behaviour-preserving (bit-identical), not merely close.

Command (from the project root)::

    .venv/bin/python tools/fingerprint.py --out before.json            # on the old commit
    .venv/bin/python tools/fingerprint.py --compare before.json        # on the new one: exit 1 on any difference

What is fingerprinted (each: quaternions, rate, covariance, gyro bias, flags, Mahalanobis distances):

* the course rig's logs (``../shared/data/hw2_p2`` datasets 1-3, and the bundled demo log 0)
  through the shipped calibration and the rig profile, online filter and RTS smoother, plus
  ``estimate_rot``, the seed's Appendix configuration, and the per-sample path the node runs
  (``QuaternionUKF.step`` sample by sample);
* the BROAD trials (``../shared/data/broad``) with the generic defaults: 6-D and 9-D, online and
  smoothed, and the per-sample 9-D path.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from imu_replay_node.sensor.calibration import calibrated_samples
from imu_replay_node.sensor.logs import imu_path, load_broad_log, load_imu_log
from ukf_orientation_node import FilterConfig, QuaternionUKF, estimate_rot, run_filter
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file
from imu_replay_node.sensor.calibration import load_calibration

REPO = Path(__file__).resolve().parents[1]
RIG = REPO.parent / "shared" / "data" / "hw2_p2"
BROAD = REPO.parent / "shared" / "data" / "broad"


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:24]


def output_digest(out) -> str:
    return digest(out.t, out.q, out.omega, out.covariance, out.gyro_bias, out.accel_used, out.gyro_used,
                  out.accel_mahalanobis2)


def stepwise_digest(t, gyro, accel, config, mag=None) -> str:
    ukf = QuaternionUKF(config)
    q = np.empty((len(t), 4))
    cov = np.empty((len(t), config.state_size, config.state_size))
    for k in range(len(t)):
        ukf.step(t[k], gyro[k], accel[k], None if mag is None else mag[k])
        q[k], cov[k] = ukf.q, ukf.covariance
    return digest(q, cov)


def fingerprints(broad_trials: int) -> dict[str, str]:
    result: dict[str, str] = {}
    calibration = load_calibration()
    rig = load_filter_config(rig_params_file())
    logs = [(f"rig{n}", RIG, n) for n in (1, 2, 3) if imu_path(RIG, n).is_file()] + [("demo0", REPO / "data", 0)]
    for name, folder, n in logs:
        imu = load_imu_log(imu_path(folder, n))
        s = calibrated_samples(imu.t, imu.counts, calibration)
        for smooth in (False, True):
            result[f"{name}/{'smoother' if smooth else 'filter'}"] = output_digest(
                run_filter(s.t, s.gyro, s.accel, rig, smooth=smooth))
        result[f"{name}/appendix"] = output_digest(run_filter(s.t, s.gyro, s.accel, FilterConfig.appendix()))
        result[f"{name}/estimate_rot"] = digest(*estimate_rot(n, folder))
        if name in ("rig1", "demo0"):
            result[f"{name}/per-sample"] = stepwise_digest(s.t, s.gyro, s.accel, rig)
    generic = FilterConfig()
    for path in sorted(BROAD.glob("*.mat"))[:broad_trials]:
        log = load_broad_log(path)
        for mag in (None, log.mag):
            for smooth in (False, True):
                key = f"broad/{path.stem}/{'9D' if mag is not None else '6D'}/{'smoother' if smooth else 'filter'}"
                result[key] = output_digest(run_filter(log.t, log.gyro, log.accel, generic, smooth=smooth, mag=mag))
        if path.stem.startswith("01_"):
            result[f"broad/{path.stem}/9D/per-sample"] = stepwise_digest(log.t, log.gyro, log.accel, generic, log.mag)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, help="write the fingerprints (JSON) here")
    parser.add_argument("--compare", type=Path, help="compare with fingerprints written before; exit 1 on a difference")
    parser.add_argument("--broad-trials", type=int, default=15, help="BROAD trials to include (default: all 15)")
    args = parser.parse_args(argv)
    now = fingerprints(args.broad_trials)
    if args.out:
        args.out.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
    print(f"{len(now)} fingerprints")
    if args.compare:
        before = json.loads(args.compare.read_text())
        differ = sorted(k for k in before.keys() & now.keys() if before[k] != now[k])
        missing = sorted(before.keys() ^ now.keys())
        for k in differ:
            print(f"DIFFERENT {k}: {before[k]} -> {now[k]}")
        for k in missing:
            print(f"only in one run: {k}")
        print(f"{len(before.keys() & now.keys()) - len(differ)} identical, {len(differ)} different, "
              f"{len(missing)} in one run only")
        return 1 if differ or missing else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
