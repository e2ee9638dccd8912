#!/usr/bin/env python3
"""How fast the gyro-integrated heading walks away on BROAD: ours and VQF in 6-D, per trial.

Command (from the project root)::

    .venv/bin/python benchmarks/heading_drift.py [--out FILE]

Without a magnetometer, or while a disturbed one is rejected, the heading is the gyro's integral and nothing
corrects it. Per trial, over the scored (``movement``) samples, the signed heading error of the 6-D estimate
(BROAD's ``e = q_est * conj(q_true)``, ``2 atan(e_z / e_w)``, unwrapped) is fitted by least squares as
``c + a t + s * turn(t)``: ``a`` a constant drift (a bias error about the vertical, deg/s), ``s`` a share of the
true turn about the world vertical so far (``turn`` the truth-rotated gyro's z integrated: a gyro scale or
misalignment error, %), ``c`` the arbitrary 6-D start heading. Also the residual's std and, for context, the
share of the scored samples VQF flags as magnetically disturbed (9-D) and both 9-D heading RMSEs. Generic
defaults (``FilterConfig()``); VQF with its defaults.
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
from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, warm_up  # noqa: E402
from ukf_orientation_node.offline.evaluation import signed_heading_error  # noqa: E402


def drift_fit(t: np.ndarray, heading: np.ndarray, turn: np.ndarray) -> tuple[float, float, float]:
    """Least squares ``heading = c + a t + s turn``: (a deg/s, s %, residual std deg)."""
    design = np.c_[np.ones_like(t), t - t[0], turn - turn[0]]
    coef, *_ = np.linalg.lstsq(design, heading, rcond=None)
    residual = heading - design @ coef
    return float(np.degrees(coef[1])), float(100.0 * coef[2]), float(np.degrees(residual.std()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    args = ap.parse_args(argv)
    warm_up()
    cfg = FilterConfig()
    names, logs = be.load_trials()
    rows = []
    for name, log in zip(names, logs):
        valid = np.all(np.isfinite(log.truth), axis=1)
        truth = np.where(valid[:, None], log.truth, [1.0, 0.0, 0.0, 0.0])
        dt = np.diff(log.t, prepend=log.t[0])
        turn = np.cumsum(quat.rotate(truth, log.gyro)[:, 2] * dt)
        scored = valid & np.asarray(log.movement, bool)
        cells = []
        for q in (be.ours(log, cfg, smooth=False).q, be.vqf_run(log, offline=False)["quat6D"]):
            heading = signed_heading_error(q, truth)
            a, s, r = drift_fit(log.t[scored], heading[scored], turn[scored])
            cells.append(f"{a:+.3f} / {s:+.2f} / {r:.2f}")
        vqf9 = be.vqf_run(log, offline=False, nine=True)
        ours9 = be.sample_errors(be.ours(log, cfg, smooth=False, nine=True).q, log)
        theirs9 = be.sample_errors(vqf9["quat9D"], log)
        disturbed = float(np.mean(np.asarray(vqf9["magDistDetected"], bool)[scored]))
        span = float(np.degrees(np.sum(np.abs(np.diff(turn[scored])))))
        rows.append([name, *cells, f"{span:.0f}", f"{100 * disturbed:.0f} %",
                     f"{be.rmse_deg(ours9.heading, ours9.ok):.2f} / {be.rmse_deg(theirs9.heading, theirs9.ok):.2f}"])
        print(" | ".join(rows[-1]), flush=True)
    md = ("6-D heading error on BROAD fitted as a drift plus a share of the turn about the vertical "
          "(`benchmarks/heading_drift.py`): drift [deg/s] / share of the turn [%] / residual std [deg], over the "
          "scored samples; the turn about the vertical they span [deg]; VQF's magnetic-disturbance flag (9-D) "
          "[share of the scored samples]; 9-D heading RMSE ours / VQF [deg].\n\n"
          + _common.md_table(["trial", "ours 6-D", "VQF 6-D", "|turn| [deg]", "VQF: disturbed",
                              "9-D heading ours / VQF"], rows))
    print(md)
    _common.append_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
