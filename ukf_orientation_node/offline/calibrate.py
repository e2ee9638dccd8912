"""Automatic IMU calibration against Vicon (console script ``calibrate_imu``).

Method, per log and then pooled over the logs given:

1. **Vicon clean-up.** NaN frames are dropouts. A *glitch* is a jump faster than
   ``MAX_BODY_RATE`` (no hand-held board turns that fast) that comes back within
   ``MAX_GLITCH_SECONDS``; the frames in between, and a margin around every jump, are dropped.
2. **Vicon angular velocity.** Central difference on the manifold over +-2 frames,
   ``omega_i = log(q_{i-2}^-1 q_{i+2}) / (t_{i+2} - t_{i-2})``, body frame, rad/s (Vicon stamps
   jitter, some frames are microseconds apart).
3. **Clock offset.** The offset ``c`` (Vicon time = IMU time + c) maximises the summed squared
   correlation between each raw gyro channel and the matching Vicon angular velocity component
   sampled at ``t_imu + c`` (coarse grid, then a parabola through the best three points).
   Correlation is invariant to bias and sensitivity, so no calibration is needed for this.
4. **Frozen samples.** Stretches where the gyro is stuck (within one count on every channel
   while the accelerometer shows motion, :class:`~ukf_orientation_node.core.faults.FrozenGyroDetector`)
   are excluded, as are saturated counts. A freeze while the board rests shows no accelerometer
   motion; it is found after a first fit of steps 5-7: a run of ``STILL_SAMPLES`` readings within one
   count at a calibrated rate of ``STILL_RATE`` or more (the filter's still rule, ``frozen_gyro_still_samples``
   and ``static_gyro_threshold`` of ``config/penn_rig.yaml``; a resting board reads its bias, which
   calibrates to about 0). Steps 5-7 are then fitted again without it (step 6 does not use the
   gyro and comes out the same).
5. **Gyroscope.** Per body axis, a robust (Huber IRLS) straight-line fit
   ``omega_vicon = (raw - bias) / k`` gives the bias (counts) and ``sensitivity = k * 3300/1023``
   mV/(rad/s). Vicon's rate is the response, not the regressor: its differentiation noise would
   otherwise bias the slope on axes with little motion (errors in variables).
6. **Accelerometer.** At quasi-static samples (Vicon angular speed below
   ``STATIC_RATE`` and angular acceleration small) the specific force is gravity expressed in the
   body frame, ``u = R^T [0, 0, 1]`` in g. Per axis a robust fit ``raw = bias + k * u`` gives the
   bias and ``sensitivity = k * 3300/1023`` mV/g (negative on the flipped x and y axes).

7. **Gyroscope, refined.** Starting from step 5, bias and sensitivity are refined so that the
   integrated gyro reproduces Vicon's relative rotation over 0.3 s windows (robust nonlinear
   least squares, :func:`refine_gyro_by_integration`): no differentiated Vicon in the fit, and
   what the filter needs (integrated rates) is what is matched.

The residual of each fit is reported in SI units; so are the samples used and the clock offsets.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from collections.abc import Sequence

import numpy as np

from imu_replay_node.sensor.calibration import (ACCEL_COLUMNS, ADC_FULL_SCALE, ADC_REFERENCE_MV, G_PER_UNIT,
                                         GYRO_COLUMNS, ImuCalibration)
from imu_replay_node.common.errors import LogFormatError, ParameterError, check_new_path, one_line_errors
from ukf_orientation_node.core.faults import FrozenGyroDetector
from imu_replay_node.sensor.logs import ImuLog, ViconLog, load_dataset, vicon_path
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.vicon import ViconMotion, sample_motion, vicon_motion

INTEGRATION_STEPS = 30        # IMU samples per gyro-integration window (about 0.3 s)
FROZEN_WINDOW = 10           # samples, see ukf_orientation_node.core.faults
STILL_SAMPLES = 15            # samples: a longer run of one count at a rate is a freeze (config/penn_rig.yaml)
STILL_RATE = 0.1              # rad/s: the rate that run must show through the first fit
STATIC_RATE = 0.6             # rad/s
STATIC_ANGULAR_ACCEL = 6.0    # rad/s^2
OFFSET_SEARCH = 0.5           # s, +- range of the clock-offset search
OFFSET_STEP = 0.002           # s
_MV_PER_COUNT = ADC_REFERENCE_MV / ADC_FULL_SCALE


def frozen_mask(counts: np.ndarray, window: int = FROZEN_WINDOW) -> np.ndarray:
    """True where the gyro is stuck or saturated: :class:`FrozenGyroDetector` on raw counts (stuck
    within 1 count while the accelerometer moves by 3 counts or more); offline, so the first
    ``window`` samples of each episode are marked too."""
    g = counts[:, list(GYRO_COLUMNS)]
    a = counts[:, list(ACCEL_COLUMNS)]
    detector = FrozenGyroDetector(window, tolerance=1.0, accel_motion=3.0)
    mask = np.zeros(len(counts), bool)
    for k in range(len(counts)):
        was = detector.frozen
        if detector.update(g[k], a[k]):
            mask[k] = True
            if not was:
                mask[max(0, k - window + 1):k] = True
    saturated = np.any((g <= 1) | (g >= ADC_FULL_SCALE - 1), axis=1)
    return mask | saturated


def stuck_runs(gyro_counts: np.ndarray, tolerance: float = 1.0) -> np.ndarray:
    """Per sample, the length (samples) of the run of readings it belongs to that stay within
    ``tolerance`` counts (max - min) on every channel; runs are cut greedily from the start, as the
    frozen-gyro detector's still rule cuts them. ``gyro_counts``: (T, 3) raw counts."""
    g = np.asarray(gyro_counts, dtype=float)
    runs = np.empty(len(g), dtype=np.int64)
    start = 0
    lo = hi = g[0] if len(g) else None
    for k in range(1, len(g)):
        lo_k, hi_k = np.minimum(lo, g[k]), np.maximum(hi, g[k])
        if np.all(hi_k - lo_k <= tolerance):
            lo, hi = lo_k, hi_k
            continue
        runs[start:k] = k - start
        start, lo, hi = k, g[k], g[k]
    runs[start:] = len(g) - start
    return runs


def estimate_clock_offset(imu: ImuLog, motion: ViconMotion) -> float:
    """Step 3: Vicon clock minus IMU clock, s."""
    gyro = imu.counts[:, list(GYRO_COLUMNS)]
    usable = ~frozen_mask(imu.counts)

    def score(c: float) -> float:
        _, omega, ok = sample_motion(motion, imu.t + c)
        m = ok & usable
        if m.sum() < 100:
            return -np.inf
        total = 0.0
        for k in range(3):
            r = np.corrcoef(gyro[m, k], omega[m, k])[0, 1]
            total += r * r if np.isfinite(r) else 0.0
        return total

    grid = np.arange(-OFFSET_SEARCH, OFFSET_SEARCH + 1e-12, OFFSET_STEP)
    scores = np.array([score(c) for c in grid])
    if not np.isfinite(scores).any():
        raise LogFormatError(imu.path, "ts", "expected IMU and Vicon logs that overlap in time "
                             f"(IMU {imu.t[0]:.3f}..{imu.t[-1]:.3f} s), found too few common samples")
    k = int(np.nanargmax(scores))
    if 0 < k < len(grid) - 1 and np.all(np.isfinite(scores[k - 1:k + 2])):
        y0, y1, y2 = scores[k - 1:k + 2]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            return float(grid[k] + 0.5 * OFFSET_STEP * (y0 - y2) / denom)
    return float(grid[k])


def huber_line(x: np.ndarray, y: np.ndarray, prior_weights: np.ndarray | None = None,
               iterations: int = 30) -> tuple[float, float, float]:
    """Robust fit ``y = a + b x`` by iteratively re-weighted least squares (Huber, k = 1.345 sigma).

    Returns (a, b, robust residual scale in units of y).
    """
    prior = np.ones_like(x) if prior_weights is None else prior_weights
    w = prior.copy()
    a = b = 0.0
    scale = 1.0
    design = np.column_stack([np.ones_like(x), x])
    for _ in range(iterations):
        sw = np.sqrt(w)
        (a, b), *_ = np.linalg.lstsq(design * sw[:, None], y * sw, rcond=None)
        r = y - a - b * x
        scale = max(1.4826 * np.median(np.abs(r - np.median(r))), 1e-9)
        u = np.abs(r) / (1.345 * scale)
        w = prior * np.where(u <= 1.0, 1.0, 1.0 / u)
    return float(a), float(b), float(scale)


@dataclass(frozen=True)
class AlignedLog:
    """One log's IMU samples matched to Vicon at the estimated clock offset."""

    name: str
    t: np.ndarray          # (M,) IMU times of the usable samples, s
    index: np.ndarray      # (M,) their sample numbers in the log
    counts: np.ndarray     # (M, 6) raw counts of usable samples
    q_vicon: np.ndarray    # (M, 4) Vicon attitude at those samples
    omega_vicon: np.ndarray  # (M, 3) Vicon body rate
    static: np.ndarray     # (M,) quasi-static samples (accelerometer fit)
    gyro_ok: np.ndarray    # (M,) usable for the gyro fit (not frozen or saturated)
    stuck_run: np.ndarray  # (M,) length of the run of one-count readings each sample is in (stuck_runs)
    clock_offset: float
    glitch_frames: int
    dropout_frames: int


def align_log(imu: ImuLog, vicon: ViconLog, name: str = "") -> AlignedLog:
    """Steps 1-4 for one log."""
    motion = vicon_motion(vicon)
    offset = estimate_clock_offset(imu, motion)
    q, omega, ok = sample_motion(motion, imu.t + offset)
    dt = np.gradient(imu.t)
    ang_acc = np.linalg.norm(np.gradient(omega, axis=0), axis=1) / dt
    speed = np.linalg.norm(omega, axis=1)
    static = (speed < STATIC_RATE) & (ang_acc < STATIC_ANGULAR_ACCEL)
    gyro_ok = ~frozen_mask(imu.counts)
    runs = stuck_runs(imu.counts[:, list(GYRO_COLUMNS)])
    return AlignedLog(name=name or imu.path.stem, t=imu.t[ok], index=np.flatnonzero(ok), counts=imu.counts[ok],
                      q_vicon=q[ok], omega_vicon=omega[ok],
                      static=static[ok], gyro_ok=gyro_ok[ok], stuck_run=runs[ok], clock_offset=offset,
                      glitch_frames=motion.glitch_frames, dropout_frames=int(np.count_nonzero(~vicon.valid)))


@dataclass(frozen=True)
class AxisFit:
    value_bias: float
    value_sensitivity: float
    residual: float
    samples: int


@dataclass(frozen=True)
class CalibrationResult:
    calibration: ImuCalibration
    accel: tuple[AxisFit, ...]                    # x, y, z
    gyro_rate: tuple[AxisFit, ...]     # step 5, the starting point
    gyro: tuple[AxisFit, ...]          # step 7, what is shipped
    logs: tuple[AlignedLog, ...]

    def report(self) -> str:
        """Per-axis table (value, residual, samples) and per-log clock offsets."""
        lines = ["sensor     axis  bias [counts]  sensitivity              residual (robust sd)  samples",
                 "(gyro-rate: step 5 rate fit; gyro: step 7 integration fit, residual per 0.3 s window, "
                 "'samples' = windows)"]
        for sensor, fits, unit, runit in (("accel", self.accel, "mV/g", "m/s^2"),
                                          ("gyro-rate", self.gyro_rate, "mV/(rad/s)", "rad/s"),
                                          ("gyro", self.gyro, "mV/(rad/s)", "rad/win")):
            for axis, f in zip("xyz", fits):
                lines.append(f"{sensor:<10} {axis:<5} {f.value_bias:13.2f}  {f.value_sensitivity:9.2f} {unit:<12}"
                             f"  {f.residual:8.4f} {runit:<10}  {f.samples:7d}")
        lines.append("")
        lines.append("log           clock offset (Vicon - IMU)  matched samples  quasi-static  frozen/saturated"
                     "  Vicon dropouts  glitch frames")
        for log in self.logs:
            lines.append(f"{log.name:<13} {1000 * log.clock_offset:+10.1f} ms {len(log.counts):24d} "
                         f"{int(log.static.sum()):13d} {int((~log.gyro_ok).sum()):17d} {log.dropout_frames:15d}"
                         f" {log.glitch_frames:14d}")
        return "\n".join(lines)


def still_frozen(log: AlignedLog, calibration: ImuCalibration) -> np.ndarray:
    """(M,) samples of ``log`` in a freeze while the board rests (step 4's second half): a run of at
    least ``STILL_SAMPLES`` one-count readings whose rate through ``calibration`` is ``STILL_RATE`` or more."""
    rate = np.linalg.norm(calibration.gyro(log.counts), axis=1)
    return (log.stuck_run >= STILL_SAMPLES) & (rate >= STILL_RATE)


def fit_calibration(logs: Sequence[AlignedLog], leave_out_freezes_at_rest: bool = True) -> CalibrationResult:
    """Steps 5-7 pooled over ``logs``; with ``leave_out_freezes_at_rest`` fitted again without the
    freezes at rest the first fit reveals (step 4; the result's ``logs`` then have those samples out
    of ``gyro_ok``), else once with ``gyro_ok`` as given."""
    result = _fit_once(logs)
    if not leave_out_freezes_at_rest:
        return result
    frozen = [still_frozen(log, result.calibration) & log.gyro_ok for log in logs]
    if not any(f.any() for f in frozen):
        return result
    return _fit_once([replace(log, gyro_ok=log.gyro_ok & ~f) for log, f in zip(logs, frozen)])


def _fit_once(logs: Sequence[AlignedLog]) -> CalibrationResult:
    """Steps 5-7 pooled over ``logs``, with their ``gyro_ok`` as given."""
    counts = np.concatenate([log.counts for log in logs])
    q = np.concatenate([log.q_vicon for log in logs])
    omega = np.concatenate([log.omega_vicon for log in logs])
    static = np.concatenate([log.static for log in logs])
    gyro_ok = np.concatenate([log.gyro_ok for log in logs])
    if static.sum() < 50 or gyro_ok.sum() < 200:
        raise LogFormatError(logs[0].name, None, "expected enough matched IMU/Vicon samples to calibrate "
                             f"(got {int(static.sum())} quasi-static, {int(gyro_ok.sum())} gyro samples)")
    gravity_body = quat.rotate(quat.conjugate(q[static]), np.array([0.0, 0.0, 1.0]))
    accel_fits, gyro_fits = [], []
    for axis, col in enumerate(ACCEL_COLUMNS):
        a, b, s = huber_line(gravity_body[:, axis], counts[static, col])
        accel_fits.append(AxisFit(a, b * _MV_PER_COUNT, s * _MV_PER_COUNT * G_PER_UNIT / abs(b * _MV_PER_COUNT),
                                  int(static.sum())))
    for axis, col in enumerate(GYRO_COLUMNS):
        # omega on counts (not counts on omega): the regressor must be the low-noise side, else the
        # Vicon differentiation noise attenuates the slope on axes with little motion.
        a, b, s = huber_line(counts[gyro_ok, col], omega[gyro_ok, axis])
        gyro_fits.append(AxisFit(-a / b, _MV_PER_COUNT / b, s, int(gyro_ok.sum())))
    bias, sens, resid, windows = refine_gyro_by_integration(
        logs, np.array([f.value_bias for f in gyro_fits]), np.array([f.value_sensitivity for f in gyro_fits]))
    integrated = tuple(AxisFit(float(b), float(k), resid, windows) for b, k in zip(bias, sens))
    cal = ImuCalibration(accel_bias=np.array([f.value_bias for f in accel_fits]),
                         accel_sensitivity=np.array([f.value_sensitivity for f in accel_fits]),
                         gyro_bias=bias, gyro_sensitivity=sens)
    return CalibrationResult(calibration=cal, accel=tuple(accel_fits), gyro_rate=tuple(gyro_fits), gyro=integrated,
                             logs=tuple(logs))


def _integration_windows(log: AlignedLog, length: int, stride: int) -> np.ndarray:
    """Start positions (into the log's usable samples) of windows of ``length`` steps that are
    contiguous in the log and free of frozen or saturated gyro samples."""
    starts = np.arange(0, len(log.t) - length, stride)
    contiguous = (log.index[starts + length] - log.index[starts]) == length
    bad = np.r_[0, np.cumsum(~log.gyro_ok)]
    clean = (bad[starts + length + 1] - bad[starts]) == 0
    return starts[contiguous & clean]


def refine_gyro_by_integration(logs: Sequence[AlignedLog], bias: np.ndarray, sensitivity: np.ndarray,
                               length: int = INTEGRATION_STEPS, stride: int = 10
                               ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Step 7: bias and sensitivity that make the integrated gyro reproduce Vicon's rotation over
    short windows (``length`` samples), by robust nonlinear least squares.

    Residual per window: ``log((R_a^T R_b)_vicon^-1 * prod_k exp(omega_k dt_k))``, rad. Unlike
    the rate fit this needs no differentiation of Vicon, so no noise sits in a regressor.
    Returns (bias, sensitivity, robust residual rad, windows used).
    """
    from scipy.optimize import least_squares
    segments = []
    for log in logs:
        starts = _integration_windows(log, length, stride)
        if starts.size == 0:
            continue
        idx = starts[:, None] + np.arange(length + 1)[None, :]
        raw = log.counts[idx[:, :-1]][:, :, list(GYRO_COLUMNS)]
        dt = np.diff(log.t[idx], axis=1)
        rel = quat.multiply(quat.conjugate(log.q_vicon[starts]), log.q_vicon[starts + length])
        segments.append((raw, dt, rel))
    if not segments:
        return bias, sensitivity, float("nan"), 0
    raw = np.concatenate([r for r, _, _ in segments])
    dt = np.concatenate([d for _, d, _ in segments])
    rel = np.concatenate([q for _, _, q in segments])

    def residual(p: np.ndarray) -> np.ndarray:
        omega = (raw - p[:3]) * (_MV_PER_COUNT / p[3:])
        q = np.tile([1.0, 0.0, 0.0, 0.0], (len(raw), 1))
        for k in range(length):
            q = quat.multiply(q, quat.exp(omega[:, k] * dt[:, k, None]))
        return quat.log(quat.multiply(quat.conjugate(rel), q)).ravel()

    sol = least_squares(residual, np.r_[bias, sensitivity], loss="soft_l1", f_scale=0.01,
                        x_scale=np.r_[[1.0] * 3, [10.0] * 3])
    r = residual(sol.x)
    return sol.x[:3], sol.x[3:], float(1.4826 * np.median(np.abs(r))), len(raw)


def calibrate(data_dir: str | Path, datasets: Sequence[int | str]) -> CalibrationResult:
    """Calibrate from ``<data_dir>/imu/imuRaw<N>.mat`` and ``<data_dir>/vicon/viconRot<N>.mat``."""
    aligned = []
    for n in datasets:
        imu, vicon = load_dataset(data_dir, n)
        if vicon is None:
            raise LogFormatError(Path(data_dir) / "vicon" / f"viconRot{n}.mat", None,
                                 "file not found (calibration needs Vicon ground truth)")
        aligned.append(align_log(imu, vicon, name=f"dataset {n}"))
    return fit_calibration(aligned)


MAX_TILT_PITCH = np.radians(60.0)   # roll is singular near pitch +-90 deg


def accel_tilt_errors(cal: ImuCalibration, log: AlignedLog) -> dict[str, np.ndarray]:
    """Accelerometer attitude against Vicon at the quasi-static samples, rad.

    ``tilt``: angle between the measured and Vicon-predicted gravity direction (all samples);
    ``roll``/``pitch``: accelerometer Euler angles minus Vicon's where |pitch| < 60 deg.
    """
    a = cal.accel(log.counts[log.static])
    u = quat.rotate(quat.conjugate(log.q_vicon[log.static]), np.array([0.0, 0.0, 1.0]))
    cosang = np.sum(a * u, axis=1) / np.linalg.norm(a, axis=1)
    roll, pitch = quat.roll_pitch_from_accel(a).T
    rpy = quat.to_euler_zyx(log.q_vicon[log.static])
    away = np.abs(rpy[:, 1]) < MAX_TILT_PITCH
    wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    return {"tilt": np.arccos(np.clip(cosang, -1.0, 1.0)), "roll": wrap(roll - rpy[:, 0])[away],
            "pitch": wrap(pitch - rpy[:, 1])[away]}


def leave_one_out(data_dir: str | Path, datasets: Sequence[int | str]) -> list[dict]:
    """Calibrate on all logs but one, measure accelerometer roll/pitch against Vicon on that one."""
    aligned = {}
    for n in datasets:
        imu, vicon = load_dataset(data_dir, n)
        if vicon is None:
            raise LogFormatError(vicon_path(data_dir, n), None, "file not found; leave-one-out needs Vicon")
        aligned[n] = align_log(imu, vicon, name=f"dataset {n}")
    rows = []
    for held in datasets:
        result = fit_calibration([aligned[n] for n in datasets if n != held])
        err = accel_tilt_errors(result.calibration, aligned[held])
        rms = {k: float(np.degrees(np.sqrt(np.mean(v ** 2)))) for k, v in err.items()}
        rest = result.calibration.accel(aligned[held].counts[aligned[held].static])
        rows.append({"held_out": held, "tilt_rmse_deg": rms["tilt"], "roll_rmse_deg": rms["roll"],
                     "pitch_rmse_deg": rms["pitch"], "samples": int(err["tilt"].size),
                     "accel_norm_mean": float(np.linalg.norm(rest, axis=1).mean())})
    return rows


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="calibrate_imu", description=__doc__.split("\n")[0])
    parser.add_argument("--data-dir", required=True, type=Path, help="folder with imu/ and vicon/")
    parser.add_argument("--dataset", action="append", required=True, help="dataset number (repeatable)")
    parser.add_argument("--out", type=Path, help="new YAML file to write (ROS 2 parameters of imu_replay_node)")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists (without it, an "
                        "existing file is never overwritten)")
    parser.add_argument("--leave-one-out", action="store_true",
                        help="also report accelerometer roll/pitch vs Vicon on each held-out log")
    args = parser.parse_args(argv)
    repeated = sorted({n for n in args.dataset if args.dataset.count(n) > 1})
    if repeated:
        raise ParameterError(f"--dataset {repeated[0]}: given twice; expected each dataset once")
    if args.leave_one_out and len(args.dataset) < 2:
        raise ParameterError(f"--leave-one-out: calibrates on the other datasets, so expected at least 2 "
                             f"--dataset, got {len(args.dataset)}")
    if args.out is not None:        # before the fit: a bad path fails at once
        check_new_path(args.out, "--out", replace_flag="--force", replace=args.force)
    result = calibrate(args.data_dir, args.dataset)
    print(result.report())
    if args.leave_one_out:
        print("\nleave-one-out: calibrate on the other logs, accelerometer tilt vs Vicon at quasi-static samples")
        print("(roll/pitch where |pitch| < 60 deg; tilt = angle between measured and Vicon gravity direction)")
        print("held out   tilt RMSE [deg]  roll RMSE [deg]  pitch RMSE [deg]  mean |a| [m/s^2]  samples")
        for row in leave_one_out(args.data_dir, args.dataset):
            print(f"{row['held_out']:<10} {row['tilt_rmse_deg']:15.2f} {row['roll_rmse_deg']:16.2f}"
                  f" {row['pitch_rmse_deg']:17.2f} {row['accel_norm_mean']:17.3f} {row['samples']:8d}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        result.calibration.to_yaml(args.out, comment=(
            f"Fitted by: calibrate_imu --data-dir {args.data_dir} "
            + " ".join(f"--dataset {d}" for d in args.dataset) + "\n"
            "accel_bias [counts], accel_sensitivity [mV/g, signed], gyro_bias [counts], "
            "gyro_sensitivity [mV/(rad/s)], body axis order x y z."))
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
