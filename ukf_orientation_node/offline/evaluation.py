"""Accuracy of an orientation estimate against Vicon ground truth.

Samples are matched by time: Vicon is slerped at each estimate's stamp (no extrapolation, no
interpolation across dropouts or gaps over 50 ms, glitch frames removed as in calibration).
Errors:

* rotation angle of ``R_vicon^T R_est`` (deg): the frame-independent error, well defined at
  pitch +-90 deg;
* per-axis ZYX Euler errors (roll, pitch, yaw; wrapped to +-180 deg).

Yaw is unobservable from gravity, so the estimate starts at yaw 0 while Vicon starts anywhere:
``yaw_aligned=True`` removes the initial yaw offset (the mean yaw difference over the first
matched second) by a fixed world-z rotation of the whole estimate; ``False`` compares raw.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from imu_replay_node.sensor.vicon import MAX_VICON_GAP, vicon_motion
from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor.logs import ViconLog
from imu_replay_node.sensor import quaternion as quat
from ukf_orientation_node.core.parameters import FilterConfig
from ukf_orientation_node.core.ukf import run_filter

if TYPE_CHECKING:                       # only the annotation: the simulator stays out of every start-up
    from imu_replay_node.sensor.simulator import SimulatedRun

ALIGN_SECONDS = 1.0


@dataclass(frozen=True)
class Accuracy:
    """RMS errors in degrees over ``samples`` matched samples."""

    rotation_rmse: float
    roll_rmse: float
    pitch_rmse: float
    yaw_rmse: float
    samples: int
    yaw_aligned: bool
    yaw_offset_deg: float
    euler_samples: int = -1     # samples of the roll/pitch/yaw columns (-1: all of ``samples``)

    def row(self) -> list[str]:
        euler = self.samples if self.euler_samples < 0 else self.euler_samples
        return [f"{self.rotation_rmse:.2f}", f"{self.roll_rmse:.2f}", f"{self.pitch_rmse:.2f}",
                f"{self.yaw_rmse:.2f}", str(self.samples) + (f" ({euler} Euler)" if euler != self.samples else "")]


#: Truth pitch (deg) beyond which a sample is left out of the roll/pitch/yaw columns: near +-90 deg
#: (gimbal lock) roll and yaw are not defined and their errors mean nothing; the rotation angle
#: column keeps every sample.
EULER_MAX_PITCH_DEG = 80.0


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi


def _euler_errors(q_est: np.ndarray, euler_true: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw errors (n, 3) rad of the samples whose truth pitch is within
    :data:`EULER_MAX_PITCH_DEG` (the others left out)."""
    keep = np.abs(euler_true[:, 1]) <= np.radians(EULER_MAX_PITCH_DEG)
    return _wrap(quat.to_euler_zyx(q_est[keep]) - euler_true[keep])


def match_vicon(vicon: ViconLog, t: np.ndarray, clock_offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vicon quaternions (w, x, y, z) at times ``t`` (IMU clock): (q (T, 4), ok (T,))."""
    motion = vicon_motion(vicon)
    return quat.interpolate(motion.t, motion.q, np.asarray(t) + clock_offset, motion.valid, MAX_VICON_GAP)


def rotation_errors(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Rotation angle of R_true^T R_est per sample, rad."""
    return quat.angle(quat.multiply(quat.conjugate(q_true), q_est))


def align_yaw(q_est: np.ndarray, q_true: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotate the estimate about world z so its yaw matches over the first ``ALIGN_SECONDS``."""
    first = t <= t[0] + ALIGN_SECONDS
    d = _wrap(quat.to_euler_zyx(q_true[first])[:, 2] - quat.to_euler_zyx(q_est[first])[:, 2])
    offset = float(np.arctan2(np.sin(d).mean(), np.cos(d).mean()))
    qz = np.array([np.cos(offset / 2), 0.0, 0.0, np.sin(offset / 2)])
    return quat.multiply(qz, q_est), offset


def accuracy(q_est: np.ndarray, t: np.ndarray, vicon: ViconLog, yaw_aligned: bool = True,
             clock_offset: float = 0.0) -> Accuracy:
    """RMS rotation-angle and Euler errors (deg) of ``q_est`` (T, 4) at ``t`` (T,) against ``vicon``."""
    q_true, ok = match_vicon(vicon, t, clock_offset)
    if ok.sum() == 0:
        raise LogFormatError(vicon.path, "ts", "expected Vicon frames overlapping the IMU log in time, found none")
    q_est, t, q_true = q_est[ok], np.asarray(t)[ok], q_true[ok]
    offset = 0.0
    if yaw_aligned:
        q_est, offset = align_yaw(q_est, q_true, t)
    rot = rotation_errors(q_est, q_true)
    e = _euler_errors(q_est, quat.to_euler_zyx(q_true))
    rms = lambda x: float(np.degrees(np.sqrt(np.mean(x ** 2)))) if x.size else math.nan  # noqa: E731
    return Accuracy(rotation_rmse=rms(rot), roll_rmse=rms(e[:, 0]), pitch_rmse=rms(e[:, 1]), yaw_rmse=rms(e[:, 2]),
                    samples=int(ok.sum()), yaw_aligned=yaw_aligned, yaw_offset_deg=float(np.degrees(offset)),
                    euler_samples=e.shape[0])


#: chi-square(3) quantile of the 3-sigma probability 0.9973 (a "3-sigma" bound on a 3-D error).
CHI2_3DOF_3SIGMA = 14.156


def consistency(q_est: np.ndarray, covariance: np.ndarray, t: np.ndarray, vicon: ViconLog,
                clock_offset: float = 0.0) -> tuple[float, float]:
    """How honest the reported orientation covariance is.

    Per matched sample, the body-frame error ``e = log(q_est^-1 q_vicon)`` (initial yaw aligned)
    and its squared Mahalanobis distance ``d2 = e^T P^-1 e`` under the filter's 3x3 orientation
    covariance. Returns (fraction of samples with d2 <= 14.156, the chi-square(3) 3-sigma bound;
    mean d2, which is 3 for a perfectly calibrated covariance).
    """
    q_true, ok = match_vicon(vicon, t, clock_offset)
    return truth_consistency(q_est[ok], covariance[ok], q_true[ok], np.asarray(t)[ok])


def truth_consistency(q_est: np.ndarray, covariance: np.ndarray, q_true: np.ndarray,
                      t: np.ndarray) -> tuple[float, float]:
    """:func:`consistency` against a truth ``q_true`` (T, 4) at the estimate's own samples (a
    simulated log's): (fraction with d2 <= 14.156, mean d2), initial yaw aligned."""
    q_est, _ = align_yaw(q_est, q_true, t)
    e = quat.log(quat.multiply(quat.conjugate(q_est), q_true))
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(covariance[:, :3, :3], e[:, :, None])[:, :, 0])
    return float(np.mean(d2 <= CHI2_3DOF_3SIGMA)), float(np.mean(d2))


def truth_rotation_rmse(q_est: np.ndarray, q_true: np.ndarray, t: np.ndarray) -> float:
    """RMS rotation angle (deg) of ``q_est`` against ``q_true`` at the same samples ``t`` (a
    simulated log's truth), initial yaw aligned (:func:`align_yaw`)."""
    q_est, _ = align_yaw(q_est, q_true, t)
    return float(np.degrees(np.sqrt(np.mean(rotation_errors(q_est, q_true) ** 2))))


def simulated_scores(config: FilterConfig, runs: Sequence[SimulatedRun], smooth: bool) -> tuple[float, float, float]:
    """Mean over ``runs`` (``simulator.varied_runs``) of the rotation RMSE (deg, initial yaw aligned), the
    share of samples inside the 3-sigma bound and the mean NEES (:func:`truth_consistency`) of
    ``run_filter`` with ``config``."""
    rows = []
    for r in runs:
        out = run_filter(r.t, r.gyro, r.accel, config, smooth=smooth)
        rows.append((truth_rotation_rmse(out.q, r.q_true, r.t),
                     *truth_consistency(out.q, out.covariance, r.q_true, r.t)))
    rmse, inside, nees = np.mean(rows, axis=0)
    return float(rmse), float(inside), float(nees)


#: What the table's "yaw aligned" column means (below any table with a row of each kind).
YAW_ALIGNED_NOTE = ("'yaw aligned' yes: the initial yaw offset (mean over the first second) is removed by one "
                    "rotation about world z, the filter's error; no: the raw error, which holds that offset too "
                    "(the motion capture's world has its own yaw: a 6-D filter starts at heading 0, and the "
                    "demo's simulated Vicon world at an arbitrary yaw).")


def markdown_table(rows: list[tuple[str, Accuracy]]) -> str:
    """Markdown table of named accuracies (with :data:`YAW_ALIGNED_NOTE` below it when it has a row
    of each kind)."""
    head = "| log | yaw aligned | rotation angle RMSE [deg] | roll [deg] | pitch [deg] | yaw [deg] | samples |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for name, acc in rows:
        lines.append("| " + " | ".join([name, "yes" if acc.yaw_aligned else "no"] + acc.row()) + " |")
    if any(0 <= acc.euler_samples < acc.samples for _, acc in rows):
        lines += ["", "(N Euler): the roll, pitch and yaw columns leave out the samples whose true pitch is "
                      f"beyond +-{EULER_MAX_PITCH_DEG:g} deg (near gimbal lock roll and yaw are undefined); the "
                      "rotation angle uses every sample."]
    if len({acc.yaw_aligned for _, acc in rows}) == 2:
        lines += ["", YAW_ALIGNED_NOTE]
    return "\n".join(lines)


@dataclass(frozen=True)
class BenchmarkErrors:
    """The BROAD benchmark's errors of one trial (Laidig et al. 2021), RMSE in degrees over the
    scored samples (``movement``, truth not NaN): inclination (what a 6-D filter is scored on),
    heading (needs a magnetometer) and total."""

    inclination_rmse: float
    heading_rmse: float
    total_rmse: float
    samples: int


def benchmark_error_angles(q_est: np.ndarray,
                           q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """BROAD's per-sample errors, rad, exactly: ``e = q_est * conj(q_true)`` (world frame,
    normalised); inclination ``2 acos(sqrt(e_w^2 + e_z^2))``, heading ``2 atan(|e_z / e_w|)``, total
    ``2 acos(|e_w|)`` (arguments clipped to [0, 1]); and where ``e`` is finite (the truth not NaN)."""
    e = quat.multiply(np.asarray(q_est, float), quat.conjugate(np.asarray(q_true, float)))
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    w, z = np.abs(e[:, 0]), e[:, 3]
    total = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        heading = 2.0 * np.arctan(np.abs(z / w))
    inclination = 2.0 * np.arccos(np.clip(np.sqrt(w ** 2 + z ** 2), 0.0, 1.0))
    return inclination, heading, total, np.all(np.isfinite(e), axis=1)


def signed_heading_error(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """The heading error of :func:`benchmark_error_angles` with its sign, rad: ``2 atan(e_z / e_w)``
    of ``e = q_est * conj(q_true)`` (a turn about the world vertical, positive counter-clockwise
    seen from above in ENU), unwrapped over the samples so that a heading that walks keeps walking.
    ``q_true`` rows must be finite (replace NaN truth and leave those samples out afterwards)."""
    e = quat.multiply(quat.normalize(np.asarray(q_est, float)), quat.conjugate(np.asarray(q_true, float)))
    return np.unwrap(2.0 * np.arctan(e[:, 3] / e[:, 0]))


def benchmark_errors(q_est: np.ndarray, q_true: np.ndarray, movement: np.ndarray | None = None) -> BenchmarkErrors:
    """BROAD's metric (:func:`benchmark_error_angles`): RMSE over the ``movement`` samples, NaN
    truth ignored, no alignment."""
    inclination, heading, total, ok = benchmark_error_angles(q_est, q_true)
    if movement is not None:
        ok &= np.asarray(movement, bool)
    rms = lambda x: float(np.degrees(np.sqrt(np.mean(x[ok] ** 2)))) if ok.any() else float("nan")  # noqa: E731
    return BenchmarkErrors(rms(inclination), rms(heading), rms(total), int(ok.sum()))


#: chi-square(2) quantile of the 3-sigma probability 0.9973 (a "3-sigma" bound on a 2-D error).
CHI2_2DOF_3SIGMA = 11.829


def inclination_nees(q_est: np.ndarray, covariance: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Per-sample squared Mahalanobis distance (2-dof NEES) of the **inclination** error.

    The world-frame error ``exp(e) = q_true q_est^-1`` (Hamilton w,x,y,z) is split into a rotation
    about the world z axis and the rest (swing-twist), whose rotation vector ``s`` (rad) is
    horizontal: the inclination error (2 dof, its angle is BROAD's inclination error). Returns
    ``s^T (R P R^T)_xy^-1 s`` under the x-y block of the world-axes covariance, shape (N,), NaN
    where the truth (or the estimate) is not finite.
    """
    q_est, q_true = np.asarray(q_est, float), np.asarray(q_true, float)
    e = quat.multiply(q_true, quat.conjugate(q_est))
    ok = np.all(np.isfinite(e), axis=1)
    d2 = np.full(len(e), np.nan)
    e = e[ok] / np.linalg.norm(e[ok], axis=1, keepdims=True)
    twist = np.zeros_like(e)
    twist[:, 0], twist[:, 3] = e[:, 0], e[:, 3]
    twist /= np.maximum(np.linalg.norm(twist, axis=1, keepdims=True), 1e-300)
    swing = quat.log(quat.multiply(e, quat.conjugate(twist)))[:, :2]
    r = quat.to_matrix(q_est[ok])
    p_world = np.einsum("nij,njk,nlk->nil", r, np.asarray(covariance)[ok][:, :3, :3], r)[:, :2, :2]
    d2[ok] = np.einsum("ni,ni->n", swing, np.linalg.solve(p_world, swing[:, :, None])[:, :, 0])
    return d2


def inclination_consistency(q_est: np.ndarray, covariance: np.ndarray, q_true: np.ndarray,
                            scored: np.ndarray | None = None) -> tuple[float, float]:
    """How honest the covariance is about the **inclination** (what a 6-D filter without a
    magnetometer can know; its heading is arbitrary), from ``inclination_nees``.

    Returns (fraction of scored samples with d2 <= 11.83, the chi-square(2) 3-sigma bound; mean
    d2, which is 2 for a perfectly calibrated covariance). ``scored``: which samples count (e.g.
    BROAD's ``movement``); truth NaN is skipped.
    """
    q_est, covariance, q_true = np.asarray(q_est), np.asarray(covariance), np.asarray(q_true)
    if scored is not None:
        keep = np.asarray(scored, bool)
        q_est, covariance, q_true = q_est[keep], covariance[keep], q_true[keep]
    d2 = inclination_nees(q_est, covariance, q_true)
    d2 = d2[~np.isnan(d2)]
    if d2.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(d2 <= CHI2_2DOF_3SIGMA)), float(np.mean(d2))


def broad_motion_type(trial: str) -> str:
    """``'08_undisturbed_fast_rotation_with_breaks_A'`` -> ``'undisturbed_fast_rotation_with_breaks'``."""
    parts = trial.split("_")[1:]
    return "_".join(parts[:-1] if len(parts) > 1 else parts)


def broad_folds(names: Sequence[str], k: int) -> np.ndarray:
    """Fold index of each trial: trials of one motion type dealt round robin over the folds, the
    next type starting where the last left off (so the folds are balanced in size and in kind)."""
    folds = np.empty(len(names), dtype=int)
    nxt = 0
    for kind in sorted({broad_motion_type(n) for n in names}):
        for i in [i for i, n in enumerate(names) if broad_motion_type(n) == kind]:
            folds[i] = nxt % k
            nxt += 1
    return folds


# -- the same, over a log fed chunk by chunk (ukf_batch's streamed runs) ----------------------------------
@dataclass(frozen=True)
class Evaluation:
    """What ``ukf_batch`` reports against Vicon: (yaw aligned, raw) accuracy and the consistency of
    the orientation covariance (fraction inside the 3-sigma bound, mean NEES)."""

    aligned: Accuracy
    raw: Accuracy
    inside: float
    nees: float


class StreamingEvaluation:
    """:func:`~ukf_orientation_node.offline.evaluation.accuracy` (yaw aligned and raw) and
    :func:`~ukf_orientation_node.offline.evaluation.consistency` over a log fed chunk by chunk: Vicon is
    slerped at each chunk's stamps, the first matched second (the yaw alignment) is held back until
    it is complete, then per-chunk sums of squared errors are accumulated. Equal to the whole-log
    functions up to the summation order (last digits)."""

    def __init__(self, vicon: ViconLog):
        self.vicon = vicon
        motion = vicon_motion(vicon)
        self._src = (motion.t, motion.q, motion.valid)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._t0: float | None = None
        self._qz: np.ndarray | None = None
        self._offset = 0.0
        self._sums = {key: np.zeros(4) for key in ("aligned", "raw")}
        self._n = self._n_euler = 0
        self._inside = 0
        self._d2 = 0.0

    def add(self, index: np.ndarray, t: np.ndarray, q: np.ndarray, cov: np.ndarray) -> None:
        """A chunk of the estimate: the samples' input indices (n,) (unused here: Vicon is matched
        by time), stamps (n,), quaternions (n, 4), covariances (n, 6, 6)."""
        q_true, ok = quat.interpolate(*self._src[:2], t, self._src[2], MAX_VICON_GAP)
        if not ok.any():
            return
        rows = (np.asarray(t)[ok], q[ok], q_true[ok], np.ascontiguousarray(cov[ok][:, :3, :3]))
        if self._qz is not None:
            self._accumulate(*rows)
            return
        if self._t0 is None:
            self._t0 = float(rows[0][0])
        self._pending.append(rows)
        if rows[0][-1] > self._t0 + ALIGN_SECONDS:
            self._flush()

    def _flush(self) -> None:
        t, q, q_true, cov = (np.concatenate(parts) for parts in zip(*self._pending))
        self._pending = []
        first = t <= t[0] + ALIGN_SECONDS
        d = _wrap(quat.to_euler_zyx(q_true[first])[:, 2] - quat.to_euler_zyx(q[first])[:, 2])
        self._offset = float(np.arctan2(np.sin(d).mean(), np.cos(d).mean()))
        self._qz = np.array([np.cos(self._offset / 2), 0.0, 0.0, np.sin(self._offset / 2)])
        self._accumulate(t, q, q_true, cov)

    def _accumulate(self, t, q, q_true, cov) -> None:
        assert self._qz is not None
        q_aligned = quat.multiply(self._qz, q)
        euler_true = quat.to_euler_zyx(q_true)
        for key, qe in (("aligned", q_aligned), ("raw", q)):
            rot = rotation_errors(qe, q_true)
            e = _euler_errors(qe, euler_true)
            self._sums[key] += [np.sum(rot ** 2), *np.sum(e ** 2, axis=0)]
        self._n_euler += int(np.count_nonzero(np.abs(euler_true[:, 1]) <= np.radians(EULER_MAX_PITCH_DEG)))
        err = quat.log(quat.multiply(quat.conjugate(q_aligned), q_true))
        d2 = np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
        self._inside += int(np.count_nonzero(d2 <= CHI2_3DOF_3SIGMA))
        self._d2 += float(np.sum(d2))
        self._n += t.shape[0]

    def result(self) -> Evaluation:
        if self._pending:
            self._flush()
        if self._n == 0:
            raise LogFormatError(self.vicon.path, "ts", "expected Vicon frames overlapping the IMU log in time, "
                                                        "found none")
        acc = {}
        for key, s in self._sums.items():
            with np.errstate(invalid="ignore"):
                rms = np.degrees(np.sqrt(s / np.array([self._n] + [self._n_euler] * 3)))
            aligned = key == "aligned"
            acc[key] = Accuracy(rotation_rmse=float(rms[0]), roll_rmse=float(rms[1]), pitch_rmse=float(rms[2]),
                                yaw_rmse=float(rms[3]), samples=self._n, yaw_aligned=aligned,
                                yaw_offset_deg=float(np.degrees(self._offset)) if aligned else 0.0,
                                euler_samples=self._n_euler)
        return Evaluation(acc["aligned"], acc["raw"], self._inside / self._n, self._d2 / self._n)


class StreamingBenchmark:
    """:func:`~ukf_orientation_node.offline.evaluation.benchmark_errors` (the BROAD metric) accumulated
    chunk by chunk against ``truth`` (T, 4) and ``movement`` (T,) of the whole log. A score is never
    taken over a silently shrunken set: :meth:`result` counts the scored samples that the input
    rules dropped (``dropped``) and raises on a non-finite estimate."""

    def __init__(self, truth: np.ndarray, movement: np.ndarray | None = None):
        self.truth, self.movement = truth, movement
        self._sums = np.zeros(3)
        self._n = 0
        self._covered = 0
        self._nonfinite = 0

    def add(self, index: np.ndarray, t: np.ndarray, q: np.ndarray, cov: np.ndarray) -> None:
        """A chunk of the estimate: the used samples' input indices (n,), stamps, quaternions (n, 4)."""
        scored = np.ones(index.shape[0], bool) if self.movement is None else np.asarray(self.movement[index], bool)
        self._nonfinite += int(np.count_nonzero(scored & ~np.all(np.isfinite(q), axis=1)))
        inclination, heading, total, ok = benchmark_error_angles(q, self.truth[index])
        self._covered += int(scored.sum())
        ok &= scored
        self._sums += [np.sum(inclination[ok] ** 2), np.sum(heading[ok] ** 2), np.sum(total[ok] ** 2)]
        self._n += int(ok.sum())

    @property
    def dropped(self) -> int:
        """Scored samples (``movement``) the estimate does not cover: dropped by the input rules."""
        total = self.truth.shape[0] if self.movement is None else int(np.count_nonzero(self.movement))
        return total - self._covered

    def result(self) -> BenchmarkErrors:
        """The metric over the scored samples that have truth; ``LogFormatError``-free, but a
        ``ValueError`` if an estimate of a scored sample is not finite (a score must not skip it)."""
        if self._nonfinite:
            raise ValueError(f"{self._nonfinite} scored samples have a non-finite estimate")
        rms = np.degrees(np.sqrt(self._sums / self._n)) if self._n else np.full(3, np.nan)
        return BenchmarkErrors(float(rms[0]), float(rms[1]), float(rms[2]), self._n)
