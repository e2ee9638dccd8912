#!/usr/bin/env python3
"""The rig's frozen gyro, written into its real logs at every phase of the motion: what each detector rule costs.

Command (from the project root)::

    .venv/bin/python benchmarks/rig_freezes.py [--every 3] [--seconds 1.4] [--out FILE]

The course board's gyro freezes at the same counts in every log (about 382, 382, 384 on datasets 1 and 2, for
1.2-1.5 s; 0.29 rad/s through the shipped calibration), not at its rest reading and not at the last sample's.
Datasets 1 and 2 freeze while the board turns slowly; the unseen logs lose the most where they freeze
(issue 26: logs 4 and 5). Here the stuck counts are written into datasets 1-3 for ``--seconds`` s starting every
``--every`` s (one freeze per run, the log's own freezes kept), the log calibrated with the shipped calibration
and run with the rig profile, its frozen-gyro detector's still rule off and on (``frozen_gyro_still_samples``),
online and smoothed; scored against Vicon (rotation angle RMSE over the whole log, initial yaw aligned, as
``evaluation.accuracy``). Per freeze: the true rate over it (Vicon) sorts it into *at rest* (below 0.15 rad/s)
or *moving*. The clean logs' scores are the floor.

A second table calibrates (``calibrate_imu``'s fit) on datasets 1-3 with every at-rest freeze written in at
once, with one fit and with the second fit that leaves freezes at rest out, and scores the rig profile on the
clean logs with each calibration.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.sensor.calibration import calibrated_samples, default_calibration_file, load_calibration  # noqa: E402
from imu_replay_node.sensor.logs import load_dataset  # noqa: E402
from imu_replay_node.sensor.vicon import sample_motion, vicon_motion  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402
from ukf_orientation_node.offline.calibrate import align_log, fit_calibration  # noqa: E402
from ukf_orientation_node.offline.evaluation import accuracy  # noqa: E402

DATA = _common.RIG_DATA
#: The counts the rig's gyro sticks at (datasets 1 and 2, x y z).
STUCK_COUNTS = (382.0, 382.0, 384.0)
#: A freeze whose true mean rate is below this counts as one while the board rests, rad/s.
REST_RATE = 0.15


def scores(cfg: FilterConfig, s, imu, vicon) -> tuple[float, float]:
    """Rotation RMSE (deg) of the online filter and of the smoother."""
    return tuple(accuracy(run_filter(s.t, s.gyro, s.accel, cfg, smooth=smooth).q, imu.t, vicon).rotation_rmse
                 for smooth in (False, True))


def calibration_table(rig: FilterConfig, logs: dict, at_rest_counts: dict, n_rest: int) -> str:
    """Markdown: the calibration fitted on the clean logs and on the logs with every at-rest freeze
    written in (one fit, and the shipped second fit), and the rig profile on the clean logs with each."""
    clean = [align_log(imu, vicon, name=f"dataset {n}") for n, (imu, vicon) in logs.items()]
    frozen = [align_log(replace(imu, counts=at_rest_counts[n]), vicon, name=f"dataset {n}")
              for n, (imu, vicon) in logs.items()]
    fits = [("clean logs", fit_calibration(clean).calibration),
            ("freezes at rest, one fit", fit_calibration(frozen, leave_out_freezes_at_rest=False).calibration),
            ("freezes at rest, second fit (shipped)", fit_calibration(frozen).calibration)]
    reference = fits[0][1]
    lines = [f"Calibration on datasets 1-3 with all {n_rest} at-rest freezes written in at once (`calibrate_imu`'s "
             "fit), and the rig profile on the clean logs with it: gyro bias change against the clean logs' fit "
             "[counts] and sensitivity change [%], x y z; rotation RMSE [deg] on datasets 1 / 2 / 3, online "
             "(smoothed).", "",
             "| calibration | gyro bias change | gyro sensitivity change | datasets 1 / 2 / 3 |", "|---|---|---|---|"]
    for label, cal in fits:
        cells = []
        for imu, vicon in logs.values():
            s = calibrated_samples(imu.t, imu.counts, cal)
            online, smoothed = scores(rig, s, imu, vicon)
            cells.append(f"{online:.2f} ({smoothed:.2f})")
        bias = cal.gyro_bias - reference.gyro_bias
        sens = 100.0 * (cal.gyro_sensitivity / reference.gyro_sensitivity - 1.0)
        lines.append(f"| {label} | {' '.join(f'{b:+.3f}' for b in bias)} | {' '.join(f'{k:+.2f}' for k in sens)} "
                     f"| {' / '.join(cells)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--every", type=float, default=3.0, help="s between the freezes' starts")
    ap.add_argument("--seconds", type=float, default=1.4, help="length of each freeze, s")
    ap.add_argument("--still", type=int, nargs="+", default=None,
                    help="frozen_gyro_still_samples values to compare (default: 0 and the rig profile's)")
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    args = ap.parse_args(argv)
    warm_up()
    rig = load_filter_config(rig_params_file())
    stills = args.still or sorted({0, rig.frozen_gyro_still_samples})
    cfgs = [(f"still rule {'off' if n == 0 else f'{n} samples'}", rig.replace(frozen_gyro_still_samples=n))
            for n in stills]
    cal = load_calibration(default_calibration_file())
    rows = {label: {"rest": [], "moving": []} for label, _ in cfgs}
    clean_rows = []
    logs, at_rest_counts = {}, {}
    for n in (1, 2, 3):
        imu, vicon = load_dataset(DATA, n)
        logs[n] = imu, vicon
        at_rest_counts[n] = imu.counts.copy()
        after = imu.t - imu.t[0]
        _, omega, _ = sample_motion(vicon_motion(vicon), imu.t)
        clean = calibrated_samples(imu.t, imu.counts, cal)
        clean_rows.append(scores(rig, clean, imu, vicon))
        for start in np.arange(2.0, after[-1] - args.seconds - 1.0, args.every):
            inside = (after >= start) & (after < start + args.seconds)
            counts = imu.counts.copy()
            counts[inside, 3:] = STUCK_COUNTS
            s = calibrated_samples(imu.t, counts, cal)
            phase = "rest" if np.linalg.norm(omega[inside], axis=1).mean() < REST_RATE else "moving"
            if phase == "rest":
                at_rest_counts[n][inside, 3:] = STUCK_COUNTS
            for label, cfg in cfgs:
                rows[label][phase].append(scores(cfg, s, imu, vicon))
            print(f"  dataset {n} freeze at {start:5.1f} s ({phase}): " + ", ".join(
                f"{label} {rows[label][phase][-1][0]:.2f} / {rows[label][phase][-1][1]:.2f}" for label, _ in cfgs),
                flush=True)
    clean = np.array(clean_rows)
    n_rest, n_moving = (len(rows[cfgs[0][0]][p]) for p in ("rest", "moving"))
    lines = [f"The rig's stuck gyro counts written into datasets 1-3 for {args.seconds:g} s every {args.every:g} s "
             f"({n_rest} freezes while the board rests, {n_moving} while it moves; `benchmarks/rig_freezes.py`): "
             "rotation RMSE over the whole log [deg], mean (worst), online / smoothed. Clean logs (no freeze "
             f"written): {clean[:, 0].mean():.2f} / {clean[:, 1].mean():.2f}.", "",
             "| rig profile | at rest, online | at rest, smoothed | moving, online | moving, smoothed |",
             "|---|---|---|---|---|"]
    for label, _ in cfgs:
        cells = []
        for phase in ("rest", "moving"):
            r = np.array(rows[label][phase]).reshape(-1, 2)
            cells += [f"{r[:, k].mean():.2f} ({r[:, k].max():.2f})" if r.size else "-" for k in (0, 1)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", calibration_table(rig, logs, at_rest_counts, n_rest)]
    md = "\n".join(lines)
    print(md)
    _common.append_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
