#!/usr/bin/env python3
"""What the magnetometer's pairing costs on BROAD: the benchmark's against the node's (and ``ukf_batch --mag``'s).

Command (from the project root)::

    .venv/bin/python benchmarks/mag_pairing.py [--out FILE]

BROAD samples its magnetometer with its IMU: row k of ``imu_mag`` has the stamp of IMU sample k.
``benchmarks/broad.py`` (the README's 9-D row) fuses it in step k, as VQF gets it. The node fuses a
magnetometer sample at the first IMU sample stamped *after* it, so that a sample published right
after its IMU sample is fused the same whatever the order of arrival; ``ukf_batch --mag`` follows the
node (``match_to_imu``), so node and batch agree sample for sample. On BROAD that fuses every field
sample one IMU sample (3.5 ms) late. This script scores both pairings, 9-D heading RMSE (BROAD's
metric, the ``movement`` samples), online and RTS-smoothed, generic defaults (``FilterConfig()``).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402

import numpy as np  # noqa: E402

import _broad_eval as be  # noqa: E402
from imu_replay_node.sensor.logs import SiLog  # noqa: E402
from imu_replay_node.sensor.magnetometer import match_to_imu  # noqa: E402
from ukf_orientation_node.core.parameters import PARAMETERS  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402
from ukf_orientation_node.offline.evaluation import broad_folds  # noqa: E402


def heading(log: SiLog, mag: np.ndarray, config: FilterConfig, smooth: bool) -> float:
    """9-D heading RMSE [deg] of the filter on ``log`` fusing ``mag`` ((T, 3) tesla, NaN rows: none)."""
    errors = be.sample_errors(run_filter(log.t, log.gyro, log.accel, config, smooth=smooth, mag=mag).q, log)
    return be.rmse_deg(errors.heading, errors.ok)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    args = ap.parse_args(argv)
    warm_up()
    config = FilterConfig()
    max_age = float(PARAMETERS["mag_max_age"].default)
    names, logs = be.load_trials()
    columns = ("online, same sample (broad.py)", "online, next sample (node, ukf_batch)",
               "smoothed, same sample", "smoothed, next sample")
    scores = np.empty((len(logs), 4))
    for i, (name, log) in enumerate(zip(names, logs)):
        node_mag = match_to_imu(log.t, log.t, log.mag, max_age)
        scores[i] = [heading(log, mag, config, smooth) for smooth in (False, True) for mag in (log.mag, node_mag)]
        print(f"{name}: " + ", ".join(f"{c} {s:.3f}" for c, s in zip(columns, scores[i])), flush=True)
    folds = broad_folds(names, 3)
    rows = [[name] + [f"{s:.2f}" for s in row] for name, row in zip(names, scores)]
    rows.append(["**mean of the 15**"] + [f"**{s:.3f}**" for s in scores.mean(axis=0)])
    rows.append(["folds 1 / 2 / 3"] + [" / ".join(f"{scores[folds == k, j].mean():.2f}" for k in range(3))
                                       for j in range(4)])
    md = (f"9-D heading RMSE [deg] on BROAD by the magnetometer's pairing (`benchmarks/mag_pairing.py`, "
          f"{_common.code_state()}; generic defaults; what it means: the script's docstring):\n\n"
          + _common.md_table(["trial", *columns], rows))
    print(md)
    _common.append_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
