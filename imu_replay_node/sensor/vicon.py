"""Vicon truth, cleaned: dropouts and glitches removed, body angular velocity by differentiation.

Used by the calibration (``calibrate_imu``: the rig's rates against Vicon's) and by every grading
against Vicon (``ukf_orientation_node.offline.evaluation``): one clean-up for both.

1. **Clean-up.** NaN frames are dropouts. A *glitch* is a jump faster than ``MAX_BODY_RATE`` (no
   hand-held board turns that fast) that comes back within ``MAX_GLITCH_SECONDS``; the frames in
   between, and a margin around every jump, are dropped.
2. **Angular velocity.** Central difference on the manifold over +-2 frames,
   ``omega_i = log(q_{i-2}^-1 q_{i+2}) / (t_{i+2} - t_{i-2})``, body frame, rad/s (Vicon stamps
   jitter, some frames are microseconds apart).

Quaternions are Hamilton (w, x, y, z), body-to-world, world z up.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.logs import ViconLog

MAX_BODY_RATE = 20.0          # rad/s: faster Vicon steps are glitches
MAX_GLITCH_SECONDS = 0.5      # a jump and its return within this span bracket a glitch
GLITCH_MARGIN_FRAMES = 2
MAX_VICON_GAP = 0.05          # s: no interpolation across longer gaps
DIFF_HALF_WIDTH = 2           # frames each side of the central difference (Vicon stamps jitter)


@dataclass(frozen=True)
class ViconMotion:
    """Cleaned Vicon trajectory: quaternions (w, x, y, z) body-to-world and body rates (rad/s)."""

    path: Path
    t: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    valid: np.ndarray
    glitch_frames: int


def vicon_motion(vicon: ViconLog) -> ViconMotion:
    """Steps 1-2: drop dropouts and glitches, differentiate to body angular velocity."""
    t = vicon.t
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    q[vicon.valid] = quat.from_matrix(vicon.rotations[vicon.valid])
    valid = vicon.valid.copy()
    # Jumps between consecutive valid frames.
    idx = np.flatnonzero(valid)
    step = quat.angle(quat.multiply(quat.conjugate(q[idx[:-1]]), q[idx[1:]]))
    rate = step / np.maximum(np.diff(t[idx]), 0.01)  # Vicon stamps can be 14 us apart
    jumps = np.flatnonzero(rate > MAX_BODY_RATE)
    bad = np.zeros(len(t), bool)
    for a, b in zip(jumps[:-1], jumps[1:]):
        if t[idx[b + 1]] - t[idx[a]] <= MAX_GLITCH_SECONDS:
            bad[idx[a] + 1: idx[b] + 1] = True
    for j in jumps:
        lo, hi = idx[max(j - GLITCH_MARGIN_FRAMES, 0)], idx[min(j + 1 + GLITCH_MARGIN_FRAMES, len(idx) - 1)]
        bad[lo:hi + 1] = True
    glitch_frames = int(np.count_nonzero(bad & valid))
    valid &= ~bad
    omega = np.full((len(t), 3), np.nan)
    h = DIFF_HALF_WIDTH
    ok = np.zeros(len(t), bool)
    ok[h:-h] = (t[2 * h:] - t[:-2 * h]) <= 2 * h * MAX_VICON_GAP
    for k in range(-h, h + 1):
        ok[h:-h] &= valid[h + k:len(t) - h + k]
    i = np.flatnonzero(ok)
    omega[i] = quat.log(quat.multiply(quat.conjugate(q[i - h]), q[i + h])) / (t[i + h] - t[i - h])[:, None]
    return ViconMotion(path=vicon.path, t=t, q=q, omega=omega, valid=valid & ok, glitch_frames=glitch_frames)


def sample_motion(motion: ViconMotion, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vicon quaternion and body rate at ``t_query`` (already in Vicon time): (q, omega, ok)."""
    if np.count_nonzero(motion.valid) < 2:
        raise LogFormatError(motion.path, "rots", "expected Vicon frames with usable angular rates (runs of 5 or "
                             "more consecutive finite frames), found fewer than 2")
    q, ok = quat.interpolate(motion.t, motion.q, t_query, motion.valid, MAX_VICON_GAP)
    omega = np.empty((len(t_query), 3))
    for k in range(3):
        omega[:, k] = np.interp(t_query, motion.t[motion.valid], motion.omega[motion.valid, k])
    return q, omega, ok
