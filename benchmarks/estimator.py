#!/usr/bin/env python3
"""The estimator's extensions one by one, on both sensors: what each adds to the seed's UKF.

Command (from the project root)::

    .venv/bin/python benchmarks/estimator.py [--broad ../shared/data/broad] [--rig ../shared/data/hw2_p2]

Rows, each the previous plus one switch (``FilterConfig``): the seed's Appendix UKF
(``FilterConfig.appendix()``, the generic noise values), + start-up bias, + gyro-bias state,
+ rest detection, + accelerometer low-pass (= the generic defaults, ``config/ukf.yaml``). Scored:

* BROAD (Laidig et al. 2021, CC BY 4.0; 6-D): mean inclination RMSE over the trials, online and
  RTS-smoothed, and the fraction of samples inside the inclination's 3-sigma bound;
* the course rig (datasets 1-3 with the shipped calibration): mean rotation-angle RMSE (initial
  yaw aligned) with the rig profile's noise values and board checks and the same switches.

These are in-sample numbers on the data here (the held-out ones: ``tools/tune.py``,
``benchmarks/broad.py --cv``). Writes section ``estimator`` of ``benchmarks/results.md``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from imu_replay_node.sensor.calibration import load_calibration  # noqa: E402
from imu_replay_node.sensor.logs import load_broad_log, load_dataset  # noqa: E402
from ukf_orientation_node.offline.batch import run_log  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file  # noqa: E402
from ukf_orientation_node.offline.evaluation import accuracy, benchmark_errors, inclination_consistency  # noqa: E402
from ukf_orientation_node.core.parameters import FilterConfig  # noqa: E402
from ukf_orientation_node.core.ukf import run_filters  # noqa: E402

STEPS = (("Appendix UKF (seed)", {}),
         ("+ start-up bias", {"startup_bias_seconds": 1.0}),
         ("+ gyro-bias state", {"gyro_bias_estimation": True}),
         ("+ rest detection", {"rest_seconds": 1.5}),
         ("+ accelerometer low-pass (= generic defaults)", {"accel_lowpass_seconds": 2.0}))


def ladder(base: FilterConfig) -> list[FilterConfig]:
    """The configurations of :data:`STEPS` on top of ``base`` with every extension off."""
    cfgs, changes = [], {}
    off = dict(startup_bias_seconds=0.0, gyro_bias_estimation=False, rest_seconds=0.0, accel_lowpass_seconds=0.0)
    for _, step in STEPS:
        changes.update(step)
        cfgs.append(base.replace(**{**off, **changes}))
    return cfgs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--broad", type=Path, default=Path("../shared/data/broad"))
    ap.add_argument("--rig", type=Path, default=Path("../shared/data/hw2_p2"))
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = ap.parse_args(argv)
    generic = load_filter_config()
    cfgs = ladder(generic)
    assert cfgs[-1] == generic, "the last step must be the generic defaults"
    rows = [[name] for name, _ in STEPS]
    files = sorted(args.broad.glob("*.mat"))
    if files:
        trials = [load_broad_log(f) for f in files]
        for smooth in (False, True):
            rmse, inside = np.zeros((len(cfgs), len(trials))), np.zeros((len(cfgs), len(trials)))
            for j, log in enumerate(trials):
                for i, out in enumerate(run_filters(log.t, log.gyro, log.accel, cfgs, smooth=smooth)):
                    rmse[i, j] = benchmark_errors(quat.normalize(out.q), log.truth, log.movement).inclination_rmse
                    inside[i, j] = inclination_consistency(out.q, out.covariance, log.truth, log.movement)[0]
            for i in range(len(cfgs)):
                rows[i] += [f"{rmse[i].mean():.3f}", f"{100 * inside[i].mean():.1f} %"]
                print(f"BROAD {'smoothed' if smooth else 'online'}: {STEPS[i][0]:48s} {rmse[i].mean():.3f} deg, "
                      f"{100 * inside[i].mean():.1f} % inside 3-sigma", flush=True)
    rig_dir = args.rig
    if (rig_dir / "imu").is_dir():
        rig = load_filter_config(rig_params_file())
        cal = load_calibration()
        logs = [load_dataset(rig_dir, n) for n in (1, 2, 3)]
        for i, cfg in enumerate(ladder(rig)):
            scores = [np.mean([accuracy(out.q, out.t, vicon).rotation_rmse
                               for out, vicon in ((run_log(imu, cal, cfg, smooth=s).output, v) for imu, v in logs)])
                      for s in (False, True)]
            rows[i] += [f"{scores[0]:.2f}", f"{scores[1]:.2f}"]
            print(f"rig: {STEPS[i][0]:48s} filter {scores[0]:.2f}, smoother {scores[1]:.2f} deg", flush=True)
    head = ["configuration"]
    if files:
        head += ["BROAD online [deg]", "inside 3-sigma", "BROAD smoothed [deg]", "inside 3-sigma"]
    if (rig_dir / "imu").is_dir():
        head += ["rig filter [deg]", "rig smoother [deg]"]
    body = f"""Command: `{_common.command_line()}`; code: {_common.code_state()}. In-sample on the data here: BROAD
(15 trials, mean inclination RMSE, 6-D) and the course rig (datasets 1-3, mean rotation RMSE, yaw aligned, rig
profile's noise values and board checks). Each row adds one switch to the row above.

{_common.md_table(head, rows)}

{_common.machine_table()}
"""
    _common.update_section(args.out / "results.md", "estimator", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
