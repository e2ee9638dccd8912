"""Hamilton unit quaternions, layout ``(w, x, y, z)``, vectorised over leading axes.

Conventions (stated once, used everywhere in the package):

* A quaternion array has shape ``(..., 4)`` ordered ``(w, x, y, z)`` (scalar first). ROS messages
  order ``(x, y, z, w)``: convert only at the message boundary.
* ``q`` is the body-to-world rotation: ``v_world = rotate(q, v_body)``; the matching rotation
  matrix is ``R = to_matrix(q)`` with ``v_world = R @ v_body`` (what Vicon's ``rots`` store).
* Products are Hamilton (``i j = k``); ``multiply(a, b)`` applies ``b`` first, then ``a``.
* ``exp``/``log`` map a rotation vector (axis * angle, rad) to a quaternion and back, with
  ``log`` returning the shortest rotation (``q`` and ``-q`` give the same vector).
* Euler angles are ZYX: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (scipy's ``"ZYX"`` intrinsic),
  returned as ``(roll, pitch, yaw)`` in radians.

This covers the seed's ``Quaternion.__mul__``, ``from_rotm`` and ``euler_angle``.
"""
from __future__ import annotations

import numpy as np

ArrayLike = np.ndarray


def multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product ``a * b`` (rotate by ``b``, then by ``a``); shapes broadcast, (..., 4)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def conjugate(q: ArrayLike) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion."""
    out = np.array(q, dtype=float, copy=True)
    out[..., 1:] *= -1.0
    return out


def normalize(q: ArrayLike) -> np.ndarray:
    """Unit quaternion with the same direction; raises ``ValueError`` on a zero or non-finite input."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n == 0.0):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return q / n


def canonical(q: ArrayLike) -> np.ndarray:
    """The representative with ``w >= 0`` of ``q ~ -q``."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def exp(rotvec: ArrayLike) -> np.ndarray:
    """Rotation vector (rad, shape (..., 3)) to unit quaternion (..., 4) (EK eq. 14: the 'vector quaternion')."""
    v = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    half = 0.5 * angle
    # sin(a/2)/a with its series for small angles (no division by zero).
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    out = np.empty(v.shape[:-1] + (4,))
    out[..., 0] = np.cos(half)
    out[..., 1:] = v * k[..., None]
    return out


def log(q: ArrayLike) -> np.ndarray:
    """Unit quaternion (..., 4) to the shortest rotation vector (..., 3), angle in [0, pi] rad."""
    q = canonical(q)
    w = np.clip(q[..., 0], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    k = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return q[..., 1:] * k[..., None]


def angle(q: ArrayLike) -> np.ndarray:
    """Rotation angle of ``q`` in [0, pi] rad."""
    q = np.asarray(q, dtype=float)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def rotate(q: ArrayLike, v: ArrayLike) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4): ``R(q) @ v``."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    # v' = v + 2 w (u x v) + 2 u x (u x v)
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def to_matrix(q: ArrayLike) -> np.ndarray:
    """Unit quaternion (..., 4) to rotation matrix (..., 3, 3) (body-to-world: ``v_w = R v_b``)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def from_matrix(r: ArrayLike) -> np.ndarray:
    """Rotation matrix (..., 3, 3) to unit quaternion (..., 4) with ``w >= 0`` (the seed's ``from_rotm``).

    Uses the numerically stable branch (largest of w, x, y, z) per matrix.
    """
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                     1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    best = np.argmax(cand, axis=-1)
    out = np.empty(r.shape[:-2] + (4,))
    # Each branch computed everywhere, then selected: vectorised and branch-free.
    s = 2.0 * np.sqrt(np.maximum(cand, 1e-300))
    b0 = np.stack([0.25 * s[..., 0], (r[..., 2, 1] - r[..., 1, 2]) / s[..., 0],
                   (r[..., 0, 2] - r[..., 2, 0]) / s[..., 0], (r[..., 1, 0] - r[..., 0, 1]) / s[..., 0]], -1)
    b1 = np.stack([(r[..., 2, 1] - r[..., 1, 2]) / s[..., 1], 0.25 * s[..., 1],
                   (r[..., 0, 1] + r[..., 1, 0]) / s[..., 1], (r[..., 0, 2] + r[..., 2, 0]) / s[..., 1]], -1)
    b2 = np.stack([(r[..., 0, 2] - r[..., 2, 0]) / s[..., 2], (r[..., 0, 1] + r[..., 1, 0]) / s[..., 2],
                   0.25 * s[..., 2], (r[..., 1, 2] + r[..., 2, 1]) / s[..., 2]], -1)
    b3 = np.stack([(r[..., 1, 0] - r[..., 0, 1]) / s[..., 3], (r[..., 0, 2] + r[..., 2, 0]) / s[..., 3],
                   (r[..., 1, 2] + r[..., 2, 1]) / s[..., 3], 0.25 * s[..., 3]], -1)
    for k, branch in enumerate((b0, b1, b2, b3)):
        sel = best == k
        out[sel] = branch[sel]
    return canonical(normalize(out))


def to_euler_zyx(q: ArrayLike) -> np.ndarray:
    """Unit quaternion (..., 4) to ``(roll, pitch, yaw)`` (..., 3), rad, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    The seed's ``euler_angle``. Pitch is in [-pi/2, pi/2]; near pitch = +-pi/2 roll and yaw are
    singular (only their sum/difference is defined).
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    sin_pitch = 2 * (w * y - z * x)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(sin_pitch, -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    # Gimbal lock (|pitch| = 90 deg): only yaw -+ roll is defined; report roll 0 (as scipy does)
    # and the yaw that reproduces the rotation, from R[0,1] = -sin(yaw), R[1,1] = cos(yaw).
    locked = np.abs(sin_pitch) >= 1.0 - 1e-14
    roll = np.where(locked, 0.0, roll)
    yaw = np.where(locked, np.arctan2(-2 * (x * y - w * z), 1 - 2 * (x * x + z * z)), yaw)
    return np.stack([roll, pitch, yaw], axis=-1)


def from_euler_zyx(rpy: ArrayLike) -> np.ndarray:
    """``(roll, pitch, yaw)`` (..., 3), rad, to unit quaternion: ``q = qz(yaw) * qy(pitch) * qx(roll)``."""
    rpy = np.asarray(rpy, dtype=float)
    cr, sr = np.cos(rpy[..., 0] / 2), np.sin(rpy[..., 0] / 2)
    cp, sp = np.cos(rpy[..., 1] / 2), np.sin(rpy[..., 1] / 2)
    cy, sy = np.cos(rpy[..., 2] / 2), np.sin(rpy[..., 2] / 2)
    return np.stack([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy], axis=-1)


def roll_pitch_from_accel(accel: ArrayLike) -> np.ndarray:
    """(..., 2) ZYX roll and pitch, rad, of a body whose accelerometer reads the specific force
    ``accel`` (..., 3), m/s^2 (+z up when level): gravity alone, no heading. The compiled filter's
    twin is ``kernels._attitude_from_accel`` (tested against this)."""
    a = np.asarray(accel, dtype=float)
    roll = np.arctan2(a[..., 1], a[..., 2])
    pitch = np.arctan2(-a[..., 0], np.hypot(a[..., 1], a[..., 2]))
    return np.stack([roll, pitch], axis=-1)


def interpolate(t_src: ArrayLike, q_src: ArrayLike, t_query: ArrayLike, valid: ArrayLike | None = None,
                max_gap: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Slerp a quaternion time series ``q_src`` (N, 4) at ``t_src`` (N,) to times ``t_query`` (M,).

    Returns ``(q (M, 4), ok (M,))``; ``ok`` is False where a query lies outside the series, next to
    an invalid sample (``valid`` False) or inside a gap longer than ``max_gap`` seconds.
    """
    t_src = np.asarray(t_src, dtype=float)
    q_src = canonical(np.asarray(q_src, dtype=float))
    t_query = np.asarray(t_query, dtype=float)
    valid = np.ones(t_src.shape, bool) if valid is None else np.asarray(valid, bool)
    hi = np.clip(np.searchsorted(t_src, t_query, side="right"), 1, len(t_src) - 1)
    lo = hi - 1
    span = t_src[hi] - t_src[lo]
    tau = np.where(span > 0, (t_query - t_src[lo]) / np.where(span > 0, span, 1.0), 0.0)
    ok = (t_query >= t_src[0]) & (t_query <= t_src[-1]) & valid[lo] & valid[hi] & (span <= max_gap)
    qa = np.where(ok[:, None], q_src[lo], [1.0, 0, 0, 0])
    qb = np.where(ok[:, None], q_src[hi], [1.0, 0, 0, 0])
    rel = log(multiply(conjugate(qa), qb))
    return multiply(qa, exp(rel * np.clip(tau, 0.0, 1.0)[:, None])), ok
