"""Shared helpers of ``broad_breakdown.py`` and ``estimator_cv.py`` (not a benchmark itself).

Per-sample errors of the BROAD metric (``evaluation.benchmark_error_angles``), time phases of a
trial (rest, onset of motion, fast rotation, after fast rotation, high specific force, other) and
the motion class of a trial name, and the estimators (ours and VQF online / offline).
"""
from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.logs import SiLog, load_broad_log
from ukf_orientation_node.offline.evaluation import benchmark_error_angles
from ukf_orientation_node.core.ukf import FilterConfig, run_filter

BROAD_DIR = Path(os.environ.get("BROAD_DIR", Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"))

#: Motion classes of the 15 trials (by name).
CLASSES = {
    "slow rotation": ("01_", "03_", "04_"),
    "fast rotation": ("06_", "08_"),
    "slow translation": ("10_", "12_"),
    "fast translation": ("15_", "16_"),
    "tapping": ("24_",),
    "vibration": ("26_",),
    "stationary magnet": ("28_", "30_"),
    "attached magnet": ("32_", "34_"),
}


def motion_class(name: str) -> str:
    for cls, prefixes in CLASSES.items():
        if name.startswith(prefixes):
            return cls
    return "other"


def load_trials(data_dir: Path = BROAD_DIR) -> tuple[list[str], list[SiLog]]:
    files = sorted(glob.glob(str(Path(data_dir) / "*.mat")))
    return [Path(f).stem for f in files], [load_broad_log(f) for f in files]


# ---- estimators -------------------------------------------------------------------------------
def ours(log: SiLog, config: FilterConfig, smooth: bool, nine: bool = False):
    return run_filter(log.t, log.gyro, log.accel, config, smooth=smooth, mag=log.mag if nine else None)


def vqf_run(log: SiLog, offline: bool, nine: bool = False) -> dict:
    import vqf
    ts = float(log.t[1] - log.t[0])
    gyr, acc = np.ascontiguousarray(log.gyro), np.ascontiguousarray(log.accel)
    m = np.ascontiguousarray(log.mag * 1e6) if nine else None
    if offline:
        return vqf.offlineVQF(gyr, acc, m, ts)
    if m is None:
        return vqf.VQF(ts).updateBatch(gyr, acc)
    return vqf.VQF(ts).updateBatch(gyr, acc, m)


# ---- per-sample errors and NEES -------------------------------------------------------------------
@dataclass
class SampleErrors:
    inclination: np.ndarray   # rad, (T,)
    heading: np.ndarray       # rad
    ok: np.ndarray            # scored: movement and finite truth


def sample_errors(q: np.ndarray, log: SiLog) -> SampleErrors:
    inc, head, _, ok = benchmark_error_angles(quat.normalize(np.asarray(q)), log.truth)
    return SampleErrors(inc, head, ok & np.asarray(log.movement, bool))


def rmse_deg(x: np.ndarray, sel: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(x[sel] ** 2)))) if sel.any() else float("nan")


# ---- time phases ----------------------------------------------------------------------------------
PHASES = ("rest", "onset (2 s after rest)", "fast rotation (|w| > 3 rad/s)", "after fast (3 s)",
          "high specific force", "other motion")
ONSET_SECONDS = 2.0
FAST_RATE = 3.0
AFTER_FAST_SECONDS = 3.0
#: dynamic acceleration | |a| - g |, centred 0.25 s moving mean, above this (m/s^2)
HIGH_ACCEL = 1.0
ACCEL_WINDOW_SECONDS = 0.25


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x.copy()
    c = np.concatenate([[0.0], np.cumsum(x)])
    half = n // 2
    lo = np.clip(np.arange(len(x)) - half, 0, len(x))
    hi = np.clip(np.arange(len(x)) + half + 1, 0, len(x))
    return (c[hi] - c[lo]) / (hi - lo)


def _after(flag: np.ndarray, t: np.ndarray, seconds: float) -> np.ndarray:
    """Samples within ``seconds`` after the last sample where ``flag`` was True (flag itself excluded)."""
    last = np.where(flag, t, -np.inf)
    last = np.maximum.accumulate(last)
    return (~flag) & (t - last <= seconds)


def phases(log: SiLog, rest: np.ndarray) -> np.ndarray:
    """Exclusive phase index (into :data:`PHASES`) per sample, by priority: rest (VQF's rest
    detector), onset (the first 2 s after a rest), fast rotation (|gyro| > 3 rad/s), the 3 s after
    fast rotation, high specific force (| |a| - g |, 0.25 s moving mean, > 1 m/s^2), other motion."""
    t = log.t
    dt = float(np.median(np.diff(t)))
    wn = np.linalg.norm(log.gyro, axis=1)
    dyn = _moving_mean(np.abs(np.linalg.norm(log.accel, axis=1) - 9.81), int(round(ACCEL_WINDOW_SECONDS / dt)))
    rest = np.asarray(rest, bool)
    onset = _after(rest, t, ONSET_SECONDS)
    fast = wn > FAST_RATE
    after_fast = _after(fast, t, AFTER_FAST_SECONDS)
    high = dyn > HIGH_ACCEL
    out = np.full(len(t), 5)
    for idx, sel in reversed(list(enumerate([rest, onset, fast, after_fast, high]))):
        out[sel] = idx
    return out


MAG_PHASES = ("magnetic disturbance (VQF flag)", "after disturbance (10 s)", "rest", "fast rotation",
              "other motion")


def mag_phases(log: SiLog, rest: np.ndarray, disturbed: np.ndarray) -> np.ndarray:
    t = log.t
    wn = np.linalg.norm(log.gyro, axis=1)
    disturbed = np.asarray(disturbed, bool)
    after = _after(disturbed, t, 10.0)
    out = np.full(len(t), 4)
    for idx, sel in reversed(list(enumerate([disturbed, after, np.asarray(rest, bool), wn > FAST_RATE]))):
        out[sel] = idx
    return out


RATE_BINS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, np.inf)


def rate_bin(log: SiLog) -> np.ndarray:
    return np.digitize(np.linalg.norm(log.gyro, axis=1), RATE_BINS[1:-1])


def shifted_truth(log: SiLog, shift: float) -> SiLog:
    """``log`` with its truth slerped at ``t - shift dt`` (``shift`` in samples; 0: the log itself):
    the estimate at ``t_k`` is then compared with the truth ``shift`` samples earlier. NaN where the
    truth is NaN or outside the log."""
    if shift == 0.0:
        return log
    dt = float(log.t[1] - log.t[0])
    valid = np.all(np.isfinite(log.truth), axis=1)
    tr, ok = quat.interpolate(log.t, np.where(valid[:, None], log.truth, [1.0, 0.0, 0.0, 0.0]),
                              log.t - shift * dt, valid)
    tr[~ok] = np.nan
    return SiLog(path=log.path, t=log.t, gyro=log.gyro, accel=log.accel, truth=tr, movement=log.movement,
                 mag=log.mag)
