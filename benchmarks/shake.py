#!/usr/bin/env python3
"""The online accelerometer low-pass's frame and time constant under sustained body accelerations, simulated.

Command (from the project root)::

    .venv/bin/python benchmarks/shake.py [--seeds 5] [--out FILE]

BROAD (``estimator_cv.py --grid estimate_frame``) chose the 6-D low-pass in the estimate's frame: there its
gain is the hand-held trials' sustained rotation, where a gyro scale error turns VQF's gyro-integrated frame
away from the world. This is the other side, which BROAD's hand-held trials hardly contain: a body that keeps
accelerating (a vehicle, a legged robot's gait). Hand motion from ``imu_replay_node.sensor.simulator`` (40 s,
seeds 7 on) plus a horizontal world-frame shake of ``A`` m/s^2 (``A sin(2 pi 1.3 t)`` along x,
``0.75 A sin(2 pi 0.9 t + 1)`` along y), the true rates as the gyro (``scale`` 1) or scaled by 1.01 on every
axis; the generic defaults (6-D), the low-pass in each frame and with each time constant. Score: BROAD's
inclination RMSE (deg) after the first 8 s (the start-up's first attitude comes from a shaken sample either
way), mean and worst over the seeds. Plus ``simulator.steady_spin`` (2 rad/s about an axis 30 deg
from body z, 1 % scale error, 40 s at 200 Hz, after 20 s), where the estimate's frame is the better one.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.sensor import simulator  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402
from ukf_orientation_node.offline.evaluation import benchmark_error_angles  # noqa: E402

BASE = FilterConfig()
#: (label, configuration): the raw accelerometer, VQF's gyro-integrated frame, the estimate's frame (shipped: 2 s).
CONFIGS = [("raw accelerometer", BASE.replace(accel_lowpass_seconds=0.0)),
           ("gyro-integrated frame, 2 s", BASE.replace(accel_lowpass_estimate_frame=False))] + [
    (f"estimate frame, {tau:g} s" + (" (shipped)" if tau == BASE.accel_lowpass_seconds else ""),
     BASE.replace(accel_lowpass_seconds=tau)) for tau in (1.0, 2.0, 3.0)]
AMPLITUDES = (0.0, 2.0, 4.0)
SCALES = (1.0, 1.01)


def shaken(seed: int, amplitude: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Simulated hand motion plus the horizontal shake (``simulator.shaken_specific_force``): t (s),
    true body rate (rad/s), specific force (m/s^2, body frame), true orientation (w, x, y, z; body to
    world)."""
    log = simulator.simulate(seed=seed, duration=40.0, frozen_gyro_episodes=0)
    return log.t_imu - log.t_imu[0], log.omega_true, simulator.shaken_specific_force(log, amplitude), log.q_true


def inclination_rmse(cfg: FilterConfig, t, gyro, accel, q_true, after: float) -> float:
    late = t > after
    inc = benchmark_error_angles(run_filter(t, gyro, accel, cfg).q[late], q_true[late])[0]
    return float(np.degrees(np.sqrt(np.mean(inc ** 2))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="append the markdown here")
    args = ap.parse_args(argv)
    warm_up()
    seeds = range(7, 7 + args.seeds)
    logs = {(s, a): shaken(s, a) for s in seeds for a in AMPLITUDES}
    head = ["shake [m/s^2]", "gyro scale"] + [label for label, _ in CONFIGS]
    lines = [f"Simulated hand motion plus a sustained horizontal shake, {args.seeds} seeds (7-{6 + args.seeds}): "
             "inclination RMSE after 8 s, mean (worst) [deg]; the generic defaults, 6-D "
             "(`benchmarks/shake.py`).", "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for a in AMPLITUDES:
        for scale in SCALES:
            cells = []
            for _, cfg in CONFIGS:
                r = [inclination_rmse(cfg, t, scale * w, f, q, 8.0) for t, w, f, q in (logs[s, a] for s in seeds)]
                cells.append(f"{np.mean(r):.2f} ({max(r):.2f})")
            lines.append(f"| {a:g} | {scale:g} | " + " | ".join(cells) + " |")
            print(lines[-1], flush=True)
    t, w, f, q = simulator.steady_spin()
    lines.append("| steady spin, 2 rad/s | 1.01 | " + " | ".join(
        f"{inclination_rmse(cfg, t, 1.01 * w, f, q, 20.0):.2f}" for _, cfg in CONFIGS) + " |")
    md = "\n".join(lines)
    print(md)
    _common.append_markdown(md, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
