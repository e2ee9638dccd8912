"""Deterministic simulator of the rig: a hand-held IMU board tracked by Vicon, written as real logs.

Frames and units (REP 103): world ENU (z up), body axes of the board, m/s^2, rad/s, seconds;
quaternions are Hamilton ``(w, x, y, z)`` body-to-world (:mod:`imu_replay_node.sensor.quaternion`).

Clocks: the *true time* of an event is the IMU clock (``imu_ts = true_time``); Vicon stamps
its frames with its own clock ``vicon_ts = true_time + vicon_clock_offset``. So a Vicon frame
stamped ``t`` shows the board as it was at IMU time ``t - vicon_clock_offset``.

The trajectory is ``q(t) = q_big(t) * q_wobble(t)``:

* ``q_big = qz(yaw) qy(pitch) qx(roll)`` from smooth random Euler angles with large manoeuvres
  (full yaw turns, pitch excursions to 65-85 deg, roll excursions), body rate analytic;
* ``q_wobble = exp(r(t))`` with a band-limited rotation vector ``r`` (sums of random sinusoids,
  ~9 deg rms per axis, 0.2-1.5 Hz): the hand's small shaking, bounded so it never drifts away.

Both parts are closed-form in time, and so is the body angular velocity (Euler-rate kinematics
for ``q_big``, the right Jacobian of ``exp`` for ``q_wobble``): ``q_true`` and ``omega_true`` are
exactly consistent at any sample time, without an integration error or a loop over time.

All motion starts (1 s ramp) after a static stretch at a small random tilt. The hand also accelerates a little
(band-limited world-frame acceleration, zero when static). The accelerometer measures the body
specific force ``f = R^T (a_lin + [0, 0, g])``, the gyroscope the body angular velocity; both go
through :class:`ImuCalibration` (the *true* constants :data:`TRUE_CALIBRATION`, deliberately not the
class defaults), get white noise, are rounded and clipped to the 10-bit range.

Quirks of the real logs are reproduced: uneven IMU sample spacing (6-14 ms, two modes near 9.5
and 10.6 ms), Vicon at ~100 Hz with jitter, different start/stop times and a clock offset, NaN
dropouts, short Vicon glitches, and frozen-gyro episodes (all gyro channels stuck).

CLI::

    python -m imu_replay_node.sensor.simulator --out data --dataset 0 --seed 0 [--duration 40] [--force]

(``make_demo_log``; existing logs are replaced only with ``--force``, as ``make demo-data`` does.)
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from collections.abc import Sequence

import numpy as np
from scipy import io

from imu_replay_node.sensor.calibration import (ACCEL_COLUMNS, ADC_FULL_SCALE, G_PER_UNIT, GYRO_COLUMNS, ImuCalibration,
                                                calibrated_samples)
from imu_replay_node.common.errors import ParameterError, check_new_path, one_line_errors
from imu_replay_node.sensor.logs import imu_path, vicon_path
from imu_replay_node.sensor import quaternion as quat

#: The simulated board's true sensor constants (body axes x, y, z), plausible for this rig but
#: deliberately different from ``ImuCalibration()`` so that a calibration step has work to do.
TRUE_CALIBRATION = ImuCalibration(
    accel_bias=np.array([511.0, 501.0, 503.0]),
    accel_sensitivity=np.array([-332.0, -329.0, 338.0]),
    gyro_bias=np.array([373.6, 375.4, 369.8]),
    gyro_sensitivity=np.array([193.0, 196.0, 188.0]),
)

#: White noise of the raw readings before rounding, counts rms per channel.
ACCEL_NOISE_COUNTS = 1.0
GYRO_NOISE_COUNTS = 0.7
#: Gravity used for the specific force, m/s^2 (the calibration's 'g', so conversions round-trip).
GRAVITY = G_PER_UNIT
#: Unix time around which simulated logs start, s.
UNIX_START = 1.3e9
#: Ramp from the static stretch to full motion, s.
MOTION_RAMP = 1.0
#: Pitch/roll excursions: ramp out/back each take this fraction of the excursion; the motion
#: level drops to HOLD_CALM in between.
HOLD_RAMP_FRACTION = 0.3
HOLD_CALM = 0.05
#: Default length of a frozen-gyro episode, s.
FROZEN_SECONDS = 1.5
#: Vicon nominal frame period, s, and orientation noise, rad rms per axis.
VICON_PERIOD = 0.01
VICON_NOISE_RAD = 5e-4
#: Written Vicon matrix elements are rounded to multiples of 2**-VICON_RESOLUTION_BITS (2.3e-10),
#: far below the Vicon noise; the zero low mantissa bits shrink the compressed file by ~30 %.
VICON_RESOLUTION_BITS = 32


@dataclass(frozen=True)
class SimulatedLog:
    """A simulated recording and its ground truth.

    Attributes:
        t_imu: (T,) IMU sample times, unix s (IMU clock = true time).
        counts: (T, 6) uint16 raw counts in log row order [Ax, Ay, Az, Wz, Wx, Wy].
        q_true: (T, 4) true body-to-world quaternion (w, x, y, z) at ``t_imu``.
        omega_true: (T, 3) true body angular velocity, rad/s, at ``t_imu``.
        specific_force_true: (T, 3) true body specific force, m/s^2 (+g on z when level).
        accel_world_true: (T, 3) true linear acceleration of the board in the world frame, m/s^2.
        t_vicon: (M,) Vicon frame stamps, unix s on the Vicon clock.
        vicon_rotations: (M, 3, 3) body-to-world rotations as written (noise, NaN dropouts, glitches).
        q_vicon_true: (M, 4) true orientation at the Vicon frames' true times ``t_vicon - offset``.
        vicon_clock_offset: s; ``vicon_ts = true_time + vicon_clock_offset``.
        calibration: the true sensor constants used to make ``counts``.
        frozen_intervals: ``(t_start, t_end)`` in IMU time; gyro counts of every sample with
            ``t_start <= t_imu <= t_end`` equal those of the sample at ``t_start``.
        vicon_dropouts: ``(start, stop)`` half-open Vicon frame index ranges that are NaN.
        vicon_glitches: ``(start, stop)`` half-open Vicon frame index ranges with a rotation jump.
        vicon_glitch_angles: rad, size of each glitch's jump.
        static_seconds: length of the initial static stretch, s from ``t_imu[0]``.
        manoeuvres: ``(kind, t_start, t_end, amplitude_rad)`` of the large motions, s from ``t_imu[0]``;
            kind is ``"yaw_turn"``, ``"pitch"`` or ``"roll"``; the amplitude is the increment of that
            Euler angle of the large-motion part (pitch excursions target 65-85 deg of pitch).
        seed: the seed the log was generated with.
    """

    t_imu: np.ndarray
    counts: np.ndarray
    q_true: np.ndarray
    omega_true: np.ndarray
    specific_force_true: np.ndarray
    accel_world_true: np.ndarray
    t_vicon: np.ndarray
    vicon_rotations: np.ndarray
    q_vicon_true: np.ndarray
    vicon_clock_offset: float
    calibration: ImuCalibration
    frozen_intervals: list[tuple[float, float]] = field(default_factory=list)
    vicon_dropouts: list[tuple[int, int]] = field(default_factory=list)
    vicon_glitches: list[tuple[int, int]] = field(default_factory=list)
    vicon_glitch_angles: list[float] = field(default_factory=list)
    static_seconds: float = 3.0
    manoeuvres: list[tuple[str, float, float, float]] = field(default_factory=list)
    seed: int = 0


# -- smooth building blocks (value and time derivative) --------------------------------------------
def _smooth_step(t: np.ndarray, t0: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Raised-cosine step 0 -> 1 over ``[t0, t0 + length]`` and its derivative (1/s)."""
    u = np.clip((t - t0) / length, 0.0, 1.0)
    inside = (u > 0.0) & (u < 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * u)), np.where(inside, 0.5 * np.pi / length * np.sin(np.pi * u), 0.0)


@dataclass(frozen=True)
class _Sines:
    """Sum of sinusoids per column: ``sum_i a_i sin(2 pi f_i t + p_i)``; arrays (n, k)."""

    amp: np.ndarray
    freq: np.ndarray
    phase: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, n: int, k: int, f_lo: float, f_hi: float,
               rms: float) -> _Sines:
        """``n`` random sinusoids for each of ``k`` columns, scaled to ``rms`` per column."""
        freq = np.exp(rng.uniform(np.log(f_lo), np.log(f_hi), (n, k)))
        amp = rng.uniform(0.5, 1.0, (n, k))
        amp *= rms / np.sqrt(0.5 * np.sum(amp * amp, axis=0))
        return cls(amp, freq, rng.uniform(0.0, 2.0 * np.pi, (n, k)))

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values and derivatives at ``t`` (N,), each (N, k)."""
        w = 2.0 * np.pi * self.freq
        arg = t[:, None, None] * w + self.phase
        return np.sum(self.amp * np.sin(arg), axis=1), np.sum(self.amp * w * np.cos(arg), axis=1)


@dataclass(frozen=True)
class _Trajectory:
    """The board's motion as functions of time ``t`` (s since the IMU log start)."""

    rpy0: np.ndarray
    motion_start: float
    euler_sines: _Sines
    wobble_sines: _Sines
    accel_sines: _Sines
    manoeuvres: list[tuple[str, float, float, float]]

    def envelope(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motion level 0..1 and its derivative: 0 before the motion starts, and calmed to
        ``HOLD_CALM`` while a pitch or roll excursion holds its attitude (quasi-static samples at
        large tilts, as a person holding the board still gives, which calibration needs)."""
        e, de = _smooth_step(t, self.motion_start, MOTION_RAMP)
        calm, dcalm = np.ones_like(t), np.zeros_like(t)
        for kind, t0, t1, _ in self.manoeuvres:
            if kind == "yaw_turn":
                continue
            ramp = HOLD_RAMP_FRACTION * (t1 - t0)
            quiet = 0.5 * ramp
            down, ddown = _smooth_step(t, t0 + ramp, quiet)
            up, dup = _smooth_step(t, t1 - ramp - quiet, quiet)
            calm -= (1.0 - HOLD_CALM) * (down - up)
            dcalm -= (1.0 - HOLD_CALM) * (ddown - dup)
        return e * calm, de * calm + e * dcalm

    def euler(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ZYX Euler angles (roll, pitch, yaw) of ``q_big`` and their rates, (N, 3) each."""
        e, de = self.envelope(t)
        s, ds = self.euler_sines(t)
        ang = self.rpy0 + e[:, None] * s
        rate = de[:, None] * s + e[:, None] * ds
        axis = {"roll": 0, "pitch": 1, "yaw_turn": 2}
        for kind, t0, t1, amp in self.manoeuvres:
            i = axis[kind]
            if kind == "yaw_turn":
                v, dv = _smooth_step(t, t0, t1 - t0)
            else:  # go out, hold a little, come back
                ramp = HOLD_RAMP_FRACTION * (t1 - t0)
                up, dup = _smooth_step(t, t0, ramp)
                down, ddown = _smooth_step(t, t1 - ramp, ramp)
                v, dv = up - down, dup - ddown
            ang[:, i] += amp * v
            rate[:, i] += amp * dv
        return ang, rate

    def wobble(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q_wobble = exp(r)`` (N, 4) and its body angular velocity ``J_r(r) dr/dt`` (N, 3), rad/s."""
        e, de = self.envelope(t)
        s, ds = self.wobble_sines(t)
        r = e[:, None] * s
        dr = de[:, None] * s + e[:, None] * ds
        th = np.linalg.norm(r, axis=-1)
        small = th < 1e-4
        ths = np.where(small, 1.0, th)
        c1 = np.where(small, 0.5 - th * th / 24.0, (1.0 - np.cos(th)) / ths ** 2)
        c2 = np.where(small, 1.0 / 6.0 - th * th / 120.0, (th - np.sin(th)) / ths ** 3)
        rxdr = np.cross(r, dr)
        omega = dr - c1[:, None] * rxdr + c2[:, None] * np.cross(r, rxdr)
        return quat.exp(r), omega

    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True body-to-world quaternion (N, 4) and body angular velocity (N, 3) at ``t``."""
        (roll, pitch, yaw), (dr, dp, dy) = (a.T for a in self.euler(t))
        q_big = quat.from_euler_zyx(np.stack([roll, pitch, yaw], axis=-1))
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        omega_big = np.stack([dr - dy * sp, dp * cr + dy * cp * sr, -dp * sr + dy * cp * cr], axis=-1)
        q_w, omega_w = self.wobble(t)
        # q = A B  =>  omega_body = B^* omega_A B + omega_B
        omega = quat.rotate(quat.conjugate(q_w), omega_big) + omega_w
        return quat.canonical(quat.normalize(quat.multiply(q_big, q_w))), omega

    def accel_world(self, t: np.ndarray) -> np.ndarray:
        """Linear acceleration of the board in the world frame, m/s^2, (N, 3)."""
        return self.envelope(t)[0][:, None] * self.accel_sines(t)[0]


def _plan_manoeuvres(rng: np.random.Generator, t0: float, t1: float) -> list[tuple[str, float, float, float]]:
    """Sequential large motions between ``t0`` and ``t1`` (s): yaw turns, pitch and roll excursions."""
    kinds = ["yaw_turn", "pitch", "pitch", "roll"]
    plan: list[tuple[str, float, float, float]] = []
    t = t0 + rng.uniform(0.5, 2.0)
    n = 0
    while True:
        if n % len(kinds) == 0:
            order = list(rng.permutation(kinds))
            # alternate pitch signs so that both +60 and -60 deg are exceeded
            pitch_sign = rng.choice([-1.0, 1.0])
        kind = order[n % len(kinds)]
        if kind == "yaw_turn":
            length = rng.uniform(2.2, 4.0)
            amp = rng.choice([-1.0, 1.0]) * 2.0 * np.pi
        elif kind == "pitch":
            length = rng.uniform(3.0, 4.5)
            amp = pitch_sign * np.deg2rad(rng.uniform(65.0, 85.0))
            pitch_sign = -pitch_sign
        else:
            length = rng.uniform(3.0, 4.5)
            amp = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(40.0, 70.0))
        if t + length > t1:
            break
        plan.append((str(kind), float(t), float(t + length), float(amp)))
        t += length + rng.uniform(0.5, 2.5)
        n += 1
    return plan


def _imu_spacing(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` IMU sample intervals, s: modes near 9.52 and 10.6 ms, some spread, a few outliers, 6-14 ms."""
    mode = rng.random(n)
    dt = np.where(mode < 0.56, rng.normal(9.52e-3, 0.05e-3, n), rng.normal(10.61e-3, 0.05e-3, n))
    spread = mode > 0.93
    dt[spread] = rng.uniform(8.4e-3, 11.2e-3, int(spread.sum()))
    rare = rng.random(n) < 0.003
    dt[rare] = rng.uniform(6.2e-3, 13.8e-3, int(rare.sum()))
    return np.clip(dt, 6.0e-3, 14.0e-3)


def _slots(rng: np.random.Generator, lo: float, hi: float, lengths: Sequence[float]) -> list[float]:
    """Non-overlapping random starts in ``[lo, hi]``, one per equal slot, for items of ``lengths``."""
    n = len(lengths)
    if n == 0:
        return []
    width = (hi - lo) / n
    starts = []
    for i, length in enumerate(lengths):
        room = width - length
        if room <= 0:
            raise ParameterError(f"simulator: log too short to place {n} events of up to {max(lengths):g} "
                                 f"in {hi - lo:.2f} (increase 'duration' or reduce the event counts)")
        starts.append(lo + i * width + rng.uniform(0.1 * room, 0.9 * room))
    return starts


def _round_us(t: np.ndarray) -> np.ndarray:
    """Unix times rounded to the microsecond (like ``time.time()`` logs)."""
    return np.round(t * 1e6) / 1e6


def simulate(seed: int = 0, duration: float = 40.0, *, calibration: ImuCalibration | None = None,
             static_seconds: float = 3.0, vicon_clock_offset: float = 0.025, frozen_gyro_episodes: int = 1,
             vicon_dropouts: int = 2, vicon_glitches: int = 1, frozen_gyro_seconds: float = FROZEN_SECONDS,
             accel_noise_counts: float = ACCEL_NOISE_COUNTS,
             gyro_noise_counts: float = GYRO_NOISE_COUNTS) -> SimulatedLog:
    """Simulate one recording of the rig, deterministic for a ``seed``.

    Args:
        seed: seed of ``numpy.random.default_rng``.
        duration: length of the IMU log, s.
        calibration: true sensor constants; default :data:`TRUE_CALIBRATION`.
        static_seconds: the board lies still (small random tilt) for this long at the start, s.
        vicon_clock_offset: s, ``vicon_ts = true_time + vicon_clock_offset`` (IMU clock = true time).
        frozen_gyro_episodes: number of frozen-gyro episodes, placed after the static stretch.
        vicon_dropouts: number of NaN runs (3-25 frames) in the Vicon log.
        vicon_glitches: number of short (2-6 frames) 20-40 deg Vicon rotation jumps.
        frozen_gyro_seconds: length of each frozen episode, s.
        accel_noise_counts, gyro_noise_counts: white noise before rounding, counts rms.

    Raises:
        ParameterError: on invalid arguments or a log too short for the requested events.
    """
    cal = TRUE_CALIBRATION if calibration is None else calibration
    if not np.isfinite(duration) or duration <= 0:
        raise ParameterError(f"simulator: parameter 'duration': expected a positive number of seconds, got {duration}")
    if not 0.0 <= static_seconds < duration:
        raise ParameterError(f"simulator: parameter 'static_seconds': expected 0 <= value < duration "
                             f"({duration}), got {static_seconds}")
    for name, v in (("frozen_gyro_episodes", frozen_gyro_episodes), ("vicon_dropouts", vicon_dropouts),
                    ("vicon_glitches", vicon_glitches)):
        if int(v) != v or v < 0:
            raise ParameterError(f"simulator: parameter '{name}': expected a non-negative integer, got {v}")
    if not np.isfinite(vicon_clock_offset) or abs(vicon_clock_offset) > 1.0:
        raise ParameterError(f"simulator: parameter 'vicon_clock_offset': expected |offset| <= 1 s, "
                             f"got {vicon_clock_offset}")
    if frozen_gyro_episodes and not 0.0 < frozen_gyro_seconds:
        raise ParameterError(f"simulator: parameter 'frozen_gyro_seconds': expected > 0, got {frozen_gyro_seconds}")
    if accel_noise_counts < 0 or gyro_noise_counts < 0:
        raise ParameterError("simulator: noise levels must be >= 0 counts")

    rng = np.random.default_rng(seed)
    motion_start = float(static_seconds)

    # --- sample times (s since the IMU start, the true clock) --------------------------------------
    dt = _imu_spacing(rng, int(duration / 6.0e-3) + 2)
    t_rel = np.concatenate([[0.0], np.cumsum(dt)])
    t_rel = t_rel[t_rel <= duration]
    t_unix0 = float(np.round(UNIX_START + rng.uniform(0.0, 1e7), 6))
    t_imu = _round_us(t_unix0 + t_rel)
    t_rel = t_imu - t_unix0

    v_start = rng.uniform(-0.6, 0.6)
    v_end = t_rel[-1] + rng.uniform(-1.0, 1.0)
    n_v = int((v_end - v_start) / VICON_PERIOD) + 1
    dv = VICON_PERIOD + np.clip(rng.normal(0.0, 0.3e-3, n_v), -2e-3, 2e-3)
    dv[rng.random(n_v) < 0.004] += VICON_PERIOD  # an occasional missed frame
    v_true = v_start + np.concatenate([[0.0], np.cumsum(dv[:-1])])
    v_true = v_true[v_true <= v_end]
    t_vicon = _round_us(t_unix0 + v_true + vicon_clock_offset)
    v_true = t_vicon - vicon_clock_offset - t_unix0

    # --- trajectory ------------------------------------------------------------------------------------
    rpy0 = np.array([rng.normal(0.0, np.deg2rad(4.0)), rng.normal(0.0, np.deg2rad(4.0)),
                     rng.uniform(-np.pi, np.pi)])
    traj = _Trajectory(
        rpy0=rpy0, motion_start=motion_start,
        euler_sines=_Sines.random(rng, 3, 3, 0.08, 0.6, 0.22),
        wobble_sines=_Sines.random(rng, 4, 3, 0.2, 1.5, 0.15),
        accel_sines=_Sines.random(rng, 4, 3, 0.3, 3.0, 0.6 / np.sqrt(3.0)),
        manoeuvres=[])
    plan = _plan_manoeuvres(rng, motion_start + MOTION_RAMP, float(t_rel[-1]) - 0.5)
    if plan:
        # pitch excursions reach their target pitch on top of the small random motion
        base = traj.euler(np.array([0.5 * (m[1] + m[2]) for m in plan]))[0][:, 1]
        plan = [(k, a, b, float(amp - base[i]) if k == "pitch" else amp) for i, (k, a, b, amp) in enumerate(plan)]
    traj = replace(traj, manoeuvres=plan)

    q_true, omega_true = traj.state(t_rel)
    q_vicon_true, _ = traj.state(v_true)
    accel_world = traj.accel_world(t_rel)
    specific_force = quat.rotate(quat.conjugate(q_true), accel_world + np.array([0.0, 0.0, GRAVITY]))

    # --- IMU counts ------------------------------------------------------------------------------------
    n = t_rel.size
    ideal = np.empty((n, 6))
    ideal[:, ACCEL_COLUMNS] = cal.accel_counts(specific_force)
    ideal[:, GYRO_COLUMNS] = cal.gyro_counts(omega_true)
    noise = rng.standard_normal((n, 6))
    noise[:, ACCEL_COLUMNS] *= accel_noise_counts
    noise[:, GYRO_COLUMNS] *= gyro_noise_counts
    counts = np.clip(np.round(ideal + noise), 0, ADC_FULL_SCALE).astype(np.uint16)

    frozen: list[tuple[float, float]] = []
    lo, hi = motion_start + MOTION_RAMP, float(t_rel[-1]) - 0.3
    for s in _slots(rng, lo, hi, [frozen_gyro_seconds] * int(frozen_gyro_episodes)):
        i0 = int(np.searchsorted(t_rel, s))
        i1 = int(np.searchsorted(t_rel, s + frozen_gyro_seconds, side="right")) - 1
        counts[i0:i1 + 1, 3:6] = counts[i0, 3:6]
        frozen.append((float(t_imu[i0]), float(t_imu[i1])))

    # --- Vicon: noise, dropouts, glitches ---------------------------------------------------------------
    m = v_true.size
    q_meas = quat.multiply(q_vicon_true, quat.exp(rng.normal(0.0, VICON_NOISE_RAD, (m, 3))))
    rots = np.round(quat.to_matrix(q_meas) * 2.0 ** VICON_RESOLUTION_BITS) / 2.0 ** VICON_RESOLUTION_BITS
    events = ["dropout"] * int(vicon_dropouts) + ["glitch"] * int(vicon_glitches)
    events = [events[i] for i in rng.permutation(len(events))]
    lengths = [int(rng.integers(3, 26)) if e == "dropout" else int(rng.integers(2, 7)) for e in events]
    k_lo = int(np.searchsorted(v_true, max(0.5, motion_start)))
    k_hi = int(np.searchsorted(v_true, t_rel[-1] - 0.5))
    dropouts: list[tuple[int, int]] = []
    glitches: list[tuple[int, int]] = []
    glitch_angles: list[float] = []
    for kind, length, start in zip(events, lengths, _slots(rng, k_lo, k_hi, [ln + 10 for ln in lengths])):
        a = int(start) + 5
        b = a + length
        if kind == "dropout":
            rots[a:b] = np.nan
            dropouts.append((a, b))
        else:
            axis = rng.normal(size=3)
            angle = np.deg2rad(rng.uniform(20.0, 40.0))
            jump = quat.to_matrix(quat.exp(axis / np.linalg.norm(axis) * angle))
            rots[a:b] = jump @ rots[a:b]
            glitches.append((a, b))
            glitch_angles.append(float(angle))
    dropouts.sort()
    glitches.sort()

    for arr in (t_imu, counts, q_true, omega_true, specific_force, accel_world, t_vicon, rots, q_vicon_true):
        arr.setflags(write=False)
    return SimulatedLog(
        t_imu=t_imu, counts=counts, q_true=q_true, omega_true=omega_true,
        specific_force_true=specific_force, accel_world_true=accel_world,
        t_vicon=t_vicon, vicon_rotations=rots, q_vicon_true=q_vicon_true,
        vicon_clock_offset=float(vicon_clock_offset), calibration=cal, frozen_intervals=frozen,
        vicon_dropouts=dropouts, vicon_glitches=glitches, vicon_glitch_angles=glitch_angles,
        static_seconds=float(static_seconds), manoeuvres=list(traj.manoeuvres), seed=int(seed))


def shaken_specific_force(log: SimulatedLog, amplitude: float) -> np.ndarray:
    """``log``'s true specific force (T, 3; body frame, m/s^2) with a sustained horizontal shake of
    the whole body added in the world frame, ``amplitude sin(2 pi 1.3 t)`` along x and ``0.75
    amplitude sin(2 pi 0.9 t + 1)`` along y (m/s^2; t in s from the first IMU sample): a platform
    that keeps accelerating (a vehicle, a legged robot's gait), which an accelerometer low-pass must
    average out."""
    t = log.t_imu - log.t_imu[0]
    shake = np.column_stack([amplitude * np.sin(2 * np.pi * 1.3 * t),
                             0.75 * amplitude * np.sin(2 * np.pi * 0.9 * t + 1.0), 0.0 * t])
    return log.specific_force_true + np.einsum("nji,nj->ni", quat.to_matrix(log.q_true), shake)


def steady_spin(seconds: float = 40.0, rate: float = 200.0, tilt: float = 0.0,
                gravity: float = G_PER_UNIT) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A board tilted by ``tilt`` rad about x, at rest for 2 s, then turning steadily at 2 rad/s
    about a body axis 30 deg from its z axis, sampled at ``rate`` Hz for ``seconds``; the
    accelerometer sees gravity only. Returns t (s from 0), the true body rate (rad/s), the specific
    force (m/s^2, body frame) and the orientation (w, x, y, z; body to world, z up)."""
    t = np.arange(int(seconds * rate)) / rate
    axis = np.array([np.sin(np.radians(30.0)), 0.0, np.cos(np.radians(30.0))])
    w = np.outer(2.0 * (t > 2.0), axis)
    q = np.empty((t.size, 4))
    q[0] = [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]
    for i in range(1, t.size):
        q[i] = quat.multiply(q[i - 1][None], quat.exp((w[i] / rate)[None]))[0]
    return t, w, quat.rotate(quat.conjugate(q), np.tile([0.0, 0.0, gravity], (t.size, 1))), q


#: How far a simulated log's gyro sensitivity is off the nominal constants (per axis, relative std): the
#: rig's own logs differ by a few per cent (dataset 3's by about 5 %).
VARIED_SENSITIVITY_SPREAD = 0.02


def varied_logs(count: int, *, first_seed: int = 300, duration: float = 60.0) -> list[SimulatedLog]:
    """``count`` recordings that vary as the rig's logs do, for tuning and scoring a profile beyond three logs.

    Log ``i`` is :func:`simulate` with seed ``first_seed + i``: its true gyro sensitivity is
    :data:`TRUE_CALIBRATION`'s times ``1 + N(0, VARIED_SENSITIVITY_SPREAD)`` per axis (drawn with seed
    ``first_seed + 700 + i``), every other log (odd ``i``) holds one 1 s frozen-gyro gap, the Vicon log has
    no faults. A filter run on them is given :data:`TRUE_CALIBRATION` (the nominal constants, as a shipped
    calibration is to an unseen log) and scored against ``q_true`` at the IMU samples.
    """
    logs = []
    for i in range(count):
        rng = np.random.default_rng(first_seed + 700 + i)
        sensitivity = TRUE_CALIBRATION.gyro_sensitivity * (1.0 + rng.normal(0.0, VARIED_SENSITIVITY_SPREAD, 3))
        logs.append(simulate(seed=first_seed + i, duration=duration,
                             calibration=replace(TRUE_CALIBRATION, gyro_sensitivity=sensitivity),
                             frozen_gyro_episodes=i % 2, frozen_gyro_seconds=1.0, vicon_dropouts=0, vicon_glitches=0))
    return logs


@dataclass(frozen=True)
class SimulatedRun:
    """A simulated log as a filter given the nominal constants sees it: body-frame samples (``t`` s as ROS
    stamps, ``gyro`` rad/s, ``accel`` m/s^2, calibrated with :data:`TRUE_CALIBRATION`) and the true
    orientation ``q_true`` (w, x, y, z, body to world) at them."""

    name: str
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    q_true: np.ndarray


def varied_runs(count: int, first_seed: int = 300) -> list[SimulatedRun]:
    """:func:`varied_logs` as :class:`SimulatedRun`: what ``tools/tune.py`` and ``benchmarks/rig_cv.py``
    score a rig profile on."""
    runs = []
    for log in varied_logs(count, first_seed=first_seed):
        s = calibrated_samples(log.t_imu, log.counts, TRUE_CALIBRATION)
        runs.append(SimulatedRun(f"simulated {log.seed}", s.t, s.gyro, s.accel, log.q_true))
    return runs


def write_mat(log: SimulatedLog, data_dir: str | Path, dataset: int | str) -> tuple[Path, Path]:
    """Write ``imu/imuRaw<dataset>.mat`` and ``vicon/viconRot<dataset>.mat`` under ``data_dir``
    (both under temporary names first, then renamed: never a half-written log or half a pair).

    Layout of the real rig: ``vals`` uint16 (6, T), ``ts`` float64 (1, T); ``rots`` float64
    (3, 3, M), ``ts`` float64 (1, M). Returns the two paths.
    """
    ip, vp = imu_path(data_dir, dataset), vicon_path(data_dir, dataset)
    partials: list[tuple[Path, Path]] = []
    try:
        for path, arrays in ((ip, {"vals": np.ascontiguousarray(log.counts.T, dtype=np.uint16),
                                   "ts": np.asarray(log.t_imu, dtype=np.float64)[None, :]}),
                             (vp, {"rots": np.ascontiguousarray(np.moveaxis(log.vicon_rotations, 0, 2),
                                                                dtype=np.float64),
                                   "ts": np.asarray(log.t_vicon, dtype=np.float64)[None, :]})):
            path.parent.mkdir(parents=True, exist_ok=True)
            partials.append((path.with_name(f".{path.name}.partial"), path))
            io.savemat(str(partials[-1][0]), arrays, appendmat=False, do_compression=True)
        for partial, path in partials:
            partial.replace(path)
    finally:
        for partial, _ in partials:
            partial.unlink(missing_ok=True)
    return ip, vp


def _dataset_number(text: str) -> str:
    """argparse type of ``--dataset``: digits only (they become part of the file names, as given:
    ``01`` is ``imuRaw01.mat``, the name ``ukf_batch --dataset 01`` reads)."""
    if not (text.isascii() and text.isdigit()):
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return text


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    """CLI: simulate a log and write it in the real layout; prints the paths and sizes."""
    p = argparse.ArgumentParser(prog="make_demo_log", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("data"), help="data directory (gets imu/ and vicon/)")
    p.add_argument("--dataset", type=_dataset_number, default="0",
                   help="dataset number N of imuRawN.mat / viconRotN.mat (default 0)")
    p.add_argument("--force", action="store_true", help="replace existing files of that dataset number "
                   "(without it, existing logs are never overwritten)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=40.0, help="IMU log length, s")
    p.add_argument("--static-seconds", type=float, default=3.0, help="initial static stretch, s")
    p.add_argument("--vicon-clock-offset", type=float, default=0.025,
                   help="s; vicon_ts = true_time + offset (IMU clock = true time)")
    p.add_argument("--frozen-gyro-episodes", type=int, default=1)
    p.add_argument("--frozen-gyro-seconds", type=float, default=FROZEN_SECONDS)
    p.add_argument("--vicon-dropouts", type=int, default=2)
    p.add_argument("--vicon-glitches", type=int, default=1)
    a = p.parse_args(argv)
    for path in (imu_path(a.out, a.dataset), vicon_path(a.out, a.dataset)):    # before simulating
        check_new_path(path, "--out/--dataset", replace_flag="--force", replace=a.force)
    t0 = time.perf_counter()
    log = simulate(a.seed, a.duration, static_seconds=a.static_seconds, vicon_clock_offset=a.vicon_clock_offset,
                   frozen_gyro_episodes=a.frozen_gyro_episodes, frozen_gyro_seconds=a.frozen_gyro_seconds,
                   vicon_dropouts=a.vicon_dropouts, vicon_glitches=a.vicon_glitches)
    paths = write_mat(log, a.out, a.dataset)
    elapsed = time.perf_counter() - t0
    for path in paths:
        print(f"{path}  {path.stat().st_size / 1024:.1f} KiB")
    print(f"{len(log.t_imu)} IMU samples, {len(log.t_vicon)} Vicon frames, seed {a.seed}, {elapsed:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
