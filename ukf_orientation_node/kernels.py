"""Compiled kernels of Kraft's quaternion Unscented Kalman Filter (the seed's Appendix A).

State and frames (Hamilton quaternions, layout ``(w, x, y, z)``):

* mean ``x = (q, omega)`` in R^7: ``q`` the body-to-world rotation (world z up, REP 103),
  ``omega`` the body angular velocity in rad/s;
* covariance ``P`` (6 x 6) over the error ``(delta, d_omega)`` where the orientation error
  ``delta`` is a rotation vector in the **body** frame: ``q_true = q * exp(delta)``.

One step of the filter, given ``dt`` and a measurement ``z = (a, g)`` (accelerometer specific force
in m/s^2, gyroscope in rad/s, both body frame)::

    predict  S = P + R dt                                  (process noise before the sigma points)
             L = chol(S);  W = sqrt(n) [L, -L]             (2n = 12 deviation columns, n = 6)
             X_i = (q * exp(W_i[:3]),  omega + W_i[3:])    (sigma points on the manifold)
             Y_i = (X_i.q * exp(X_i.omega dt), X_i.omega)  (process model, deterministic)
             q- = quaternion mean of Y_i.q by gradient descent (EK sec. 3.4):
                    e_i = log(qbar^-1 * Y_i.q),  qbar <- qbar * exp(mean e_i)  until |mean e| < tol
             P- = (1/2n) sum_i [e_i; Y_i.omega - omega-] [..]^T
    update   X_i from (q-, omega-, P-) as above
             Z_i = (R(X_i.q)^T [0, 0, gravity],  X_i.omega)     (accelerometer = gravity in body)
             Szz = cov(Z) + Q,  Sxz = (1/2n) sum_i W_i (Z_i - zbar)^T,  K = Sxz Szz^-1
             d = K (z - zbar);  q+ = q- * exp(d[:3]);  omega+ = omega- + d[3:]
             P+ = P- - K Szz K^T   (symmetrised, kept positive definite)

Beyond the Appendix, and each switchable by :class:`FilterConfig`: the accelerometer update is
gated against dynamic acceleration (``| |a| - gravity |`` and the innovation's Mahalanobis
distance); a frozen gyroscope (stuck within one count for several samples while the board moves)
is replaced by a zero-rate pseudo measurement and a saturated one is not used; a gyro bias is
estimated from the initial static stretch; a gyro-bias **state** (n = 9: the error state is
(delta, d_omega, d_b), the gyro row measures ``omega + b``, b a random walk); rest detection with
a zero-rate pseudo measurement (:func:`_rest_detect`); the accelerometer low-passed in an almost
inertial frame (:func:`_accel_lowpass`, VQF's idea); and a magnetometer: a heading-only update
with disturbance rejection (:func:`_mag_step`, :func:`_mag_undisturbed`). Every kernel works for
n = 6 or 9 (the sizes come from the arrays), so one compiled signature serves both.

One compiled entry, :func:`_run_log`, runs :func:`_step` (one sample: all of the above, predict,
update) over a stretch of samples; ``NUMBA_DISABLE_JIT=1`` runs the very same code as plain numpy,
for debugging. The ROS node calls it once per message with a stretch of one sample (through
``QuaternionUKF.step``), ``run_filter`` (the batch mode) once per log, so their outputs agree sample
for sample. ``_step`` is inlined into ``_run_log`` (``inline="always"``) rather than compiled on its
own: numba optimises and emits machine code for every compiled function together with everything
it calls, so a separately compiled step would have been compiled twice, alone and inside the loop
(about 2.5 s of a 19 s cold compile, ``benchmarks/startup.py``). The smoother :func:`rts_smooth` is
the other entry.

Every ``@njit`` function of the filter lives in this one module: numba's cache keys a compiled
kernel on its own file only, so a kernel calling into another file could run stale code after an
edit there. The Python API (:class:`~ukf_orientation_node.ukf.QuaternionUKF`, ``run_filter``) is in
:mod:`ukf_orientation_node.ukf`, the parameters in :mod:`ukf_orientation_node.parameters`.

How the code is written, and why: every kernel is scalar loops over rows and explicit sums, with
no numpy array expressions, no ``@`` (BLAS) and no ``parallel=True``. At 6 x 6 and 12 sigma points
the loops are as fast as the array forms, and they compile several times faster: each array
expression or numpy call is a function numba must type and compile too (the first version, with
them, took 65 s to compile cold; this one about a sixth of that, ``benchmarks/startup.py``).
Kernels release the GIL (``nogil``), so ``run_filters`` runs filters on Python threads.

Array layouts: sigma points are (12, 4) quaternions (w, x, y, z) and (12, 3) vectors; the filter's
configuration, scalar state and counters are packed into flat arrays (``P_*``, ``A_*``, ``C_*``
indices below) so that one compiled signature serves the node's per-sample calls and the batch.
"""
from __future__ import annotations

import math

import numpy as np

from ukf_orientation_node._jit import njit

#: Options of every kernel: cached on disk (numba's cache, keyed on this file), GIL released.
JIT = dict(cache=True, nogil=True)
#: :func:`_step`'s: typed and compiled as part of its one caller, :func:`_run_log`.
INLINED = dict(JIT, inline="always")


# ---------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z) and rotation vectors, row-wise over (n, 4) and (n, 3) arrays
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _qmul(a, b):
    """Row-wise Hamilton product of (n, 4) arrays (either may have one row)."""
    n = max(a.shape[0], b.shape[0])
    out = np.empty((n, 4))
    for i in range(n):
        ia = i if a.shape[0] > 1 else 0
        ib = i if b.shape[0] > 1 else 0
        aw, ax, ay, az = a[ia, 0], a[ia, 1], a[ia, 2], a[ia, 3]
        bw, bx, by, bz = b[ib, 0], b[ib, 1], b[ib, 2], b[ib, 3]
        out[i, 0] = aw * bw - ax * bx - ay * by - az * bz
        out[i, 1] = aw * bx + ax * bw + ay * bz - az * by
        out[i, 2] = aw * by - ax * bz + ay * bw + az * bx
        out[i, 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


@njit(**JIT)
def _qexp(v):
    """Rotation vectors (n, 3), rad -> unit quaternions (n, 4)."""
    out = np.empty((v.shape[0], 4))
    for i in range(v.shape[0]):
        angle = math.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2)
        half = 0.5 * angle
        k = 0.5 - angle * angle / 48.0 if angle < 1e-8 else math.sin(half) / angle
        out[i, 0] = math.cos(half)
        out[i, 1] = v[i, 0] * k
        out[i, 2] = v[i, 1] * k
        out[i, 3] = v[i, 2] * k
    return out


@njit(**JIT)
def _qlog(q):
    """Unit quaternions (n, 4) -> shortest rotation vectors (n, 3) (q and -q give the same)."""
    out = np.empty((q.shape[0], 3))
    for i in range(q.shape[0]):
        sign = -1.0 if q[i, 0] < 0.0 else 1.0
        w = min(abs(q[i, 0]), 1.0)
        s = math.sqrt(q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
        k = sign * (2.0 if s < 1e-12 else 2.0 * math.atan2(s, w) / s)
        out[i, 0] = q[i, 1] * k
        out[i, 1] = q[i, 2] * k
        out[i, 2] = q[i, 3] * k
    return out


@njit(**JIT)
def _qconj(q):
    """Conjugates (inverse rotations) of unit quaternions (n, 4)."""
    out = np.empty((q.shape[0], 4))
    for i in range(q.shape[0]):
        out[i, 0] = q[i, 0]
        out[i, 1] = -q[i, 1]
        out[i, 2] = -q[i, 2]
        out[i, 3] = -q[i, 3]
    return out


@njit(**JIT)
def _row(v):
    """A 1-D array as a one-row 2-D array (a copy)."""
    out = np.empty((1, v.shape[0]))
    for k in range(v.shape[0]):
        out[0, k] = v[k]
    return out


@njit(**JIT)
def _set1(dst, src):
    """``dst[:] = src`` for 1-D arrays (a loop: cheaper to compile than numpy's slice assignment)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@njit(**JIT)
def _set2(dst, src):
    """``dst[:, :] = src`` for 2-D arrays."""
    for i in range(dst.shape[0]):
        for j in range(dst.shape[1]):
            dst[i, j] = src[i, j]


@njit(**JIT)
def _normalized(q):
    """One quaternion (4,) scaled to unit norm."""
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out = np.empty(4)
    for k in range(4):
        out[k] = q[k] / norm
    return out


@njit(**JIT)
def _gravity_in_body(q, gravity):
    """R(q)^T [0, 0, gravity] for quaternions (n, 4): the accelerometer model (specific force)."""
    out = np.empty((q.shape[0], 3))
    for i in range(q.shape[0]):
        w, x, y, z = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        out[i, 0] = 2.0 * (x * z - w * y) * gravity
        out[i, 1] = 2.0 * (y * z + w * x) * gravity
        out[i, 2] = (1.0 - 2.0 * (x * x + y * y)) * gravity
    return out


@njit(**JIT)
def rotation_matrix(q):
    """Body-to-world rotation matrix of one unit quaternion (w, x, y, z): the compiled twin of
    ``quaternion.to_matrix`` for a single quaternion (1 us instead of 18 us per call)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0] = 1 - 2 * (y * y + z * z)
    r[0, 1] = 2 * (x * y - w * z)
    r[0, 2] = 2 * (x * z + w * y)
    r[1, 0] = 2 * (x * y + w * z)
    r[1, 1] = 1 - 2 * (x * x + z * z)
    r[1, 2] = 2 * (y * z - w * x)
    r[2, 0] = 2 * (x * z - w * y)
    r[2, 1] = 2 * (y * z + w * x)
    r[2, 2] = 1 - 2 * (x * x + y * y)
    return r


@njit(**JIT)
def world_covariance(q, cov):
    """``R P R^T`` with ``R`` the rotation matrix of ``q`` (w, x, y, z) and ``P`` the upper-left 3x3
    block of ``cov`` (the filter's 6x6 or that block alone): the body-frame orientation-error
    covariance about the world axes, as the outputs publish it (one compiled call instead of a
    rotation matrix and two numpy matrix products)."""
    r = rotation_matrix(q)
    t = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            t[i, j] = r[i, 0] * cov[0, j] + r[i, 1] * cov[1, j] + r[i, 2] * cov[2, j]
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = t[i, 0] * r[j, 0] + t[i, 1] * r[j, 1] + t[i, 2] * r[j, 2]
    return out


@njit(**JIT)
def _yaw(q):
    """ZYX yaw of one unit quaternion, rad (``quaternion.to_euler_zyx(q)[2]``, gimbal lock included)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if abs(2 * (w * y - z * x)) >= 1.0 - 1e-14:
        return math.atan2(-2 * (x * y - w * z), 1 - 2 * (x * x + z * z))
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@njit(**JIT)
def _attitude_from_accel(accel, yaw):
    """Quaternion whose gravity matches ``accel`` (roll, pitch) with the given yaw
    (``quaternion.from_euler_zyx``)."""
    roll = math.atan2(accel[1], accel[2])
    pitch = math.atan2(-accel[0], math.hypot(accel[1], accel[2]))
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    out = np.empty(4)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = sr * cp * cy - cr * sp * sy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy
    return out


# ---------------------------------------------------------------------------------------------
# Small dense linear algebra (explicit sums: a BLAS call costs more than the product at 6 x 6)
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _mm(a, b):
    """``a @ b`` of two C-contiguous matrices."""
    n, k = a.shape
    m = b.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for r in range(k):
                acc += a[i, r] * b[r, j]
            out[i, j] = acc
    return out


@njit(**JIT)
def _transpose(a):
    """``a.T`` as a C-contiguous copy."""
    out = np.empty((a.shape[1], a.shape[0]))
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[j, i] = a[i, j]
    return out


@njit(**JIT)
def _mean_outer(a, b):
    """``a.T @ b / n`` for deviations ``a`` (n, p) and ``b`` (n, m): a sample (cross-)covariance."""
    n, p = a.shape
    m = b.shape[1]
    out = np.empty((p, m))
    for i in range(p):
        for j in range(m):
            acc = 0.0
            for r in range(n):
                acc += a[r, i] * b[r, j]
            out[i, j] = acc / n
    return out


@njit(**JIT)
def _column_means(a):
    """Mean of each column of (n, m) ``a``."""
    out = np.empty(a.shape[1])
    for j in range(a.shape[1]):
        acc = 0.0
        for i in range(a.shape[0]):
            acc += a[i, j]
        out[j] = acc / a.shape[0]
    return out


@njit(**JIT)
def _symmetrized(a):
    """``(a + a^T) / 2``."""
    n = a.shape[0]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (a[i, j] + a[j, i])
    return out


@njit(**JIT)
def _cholesky(a):
    """Lower Cholesky factor of a symmetric matrix; returns (L, ok) with ok False if not PD."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if not s > 0.0:
            return low, False
        d = math.sqrt(s)
        low[j, j] = d
        for i in range(j + 1, n):
            acc = a[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            low[i, j] = acc / d
    return low, True


@njit(**JIT)
def _make_pd(a):
    """Symmetrise ``a`` and return (a, L): a jitter is added to the diagonal until the Cholesky
    factor exists (a non-finite matrix becomes the identity rather than loop forever)."""
    n = a.shape[0]
    a = _symmetrized(a)
    low, ok = _cholesky(a)
    trace = 0.0
    for i in range(n):
        trace += a[i, i]
    jitter = 1e-12 * max(trace / n, 1e-12)
    tries = 0
    while not ok and tries < 40:
        for i in range(n):
            a[i, i] += jitter
        jitter *= 10.0
        tries += 1
        low, ok = _cholesky(a)
    if not ok:
        for i in range(n):
            for j in range(n):
                a[i, j] = 1.0 if i == j else 0.0
        low = np.empty((n, n))
        _set2(low, a)
    return a, low


@njit(**JIT)
def _chol_solve(low, b):
    """Solve (L L^T) x = b for x, b of shape (n, m)."""
    n = low.shape[0]
    m = b.shape[1]
    y = np.empty((n, m))
    for i in range(n):
        for c in range(m):
            acc = b[i, c]
            for k in range(i):
                acc -= low[i, k] * y[k, c]
            y[i, c] = acc / low[i, i]
    x = np.empty((n, m))
    for i in range(n - 1, -1, -1):
        for c in range(m):
            acc = y[i, c]
            for k in range(i + 1, n):
                acc -= low[k, i] * x[k, c]
            x[i, c] = acc / low[i, i]
    return x


@njit(**JIT)
def _gain(cross, low_s):
    """Kalman gain ``K = C S^-1`` from the cross-covariance ``C`` (p, m) and ``S = L L^T`` (m, m)."""
    return _transpose(_chol_solve(low_s, _transpose(cross)))


# ---------------------------------------------------------------------------------------------
# The unscented transform on the manifold
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _sigma_points(q, v, low):
    """Sigma points of N((q, v), L L^T) with n = L's size (6, or 9 with the gyro-bias state) and
    W = sqrt(n) [L, -L]: (2n, 4) quaternions ``q * exp(W_i[:3])``, (2n, n - 3) vectors
    ``v + W_i[3:]`` (v = omega, or (omega, bias)) and the (2n, n) deviations W_i."""
    n = low.shape[0]
    m = 2 * n
    scale = math.sqrt(n)
    dev = np.empty((m, n))
    for i in range(n):
        for j in range(n):
            dev[i, j] = scale * low[j, i]
            dev[n + i, j] = -scale * low[j, i]
    rot = np.empty((m, 3))
    xv = np.empty((m, n - 3))
    for i in range(m):
        for k in range(3):
            rot[i, k] = dev[i, k]
        for k in range(n - 3):
            xv[i, k] = v[k] + dev[i, 3 + k]
    return _qmul(_row(q), _qexp(rot)), xv, dev


@njit(**JIT)
def _quaternion_mean(quats, q_init, tol, max_iter):
    """Gradient-descent mean of unit quaternions (EK sec. 3.4) with body-frame errors::

        e_i = log(qbar^-1 q_i),  qbar <- qbar exp(mean_i e_i)   until |mean e| < tol

    Returns (mean, errors (n, 3) relative to the mean, iterations used).
    """
    n = quats.shape[0]
    qbar = _row(q_init)
    errors = np.empty((n, 3))
    it = 0
    while it < max_iter:
        it += 1
        errors = _qlog(_qmul(_qconj(qbar), quats))
        mean_err = _row(_column_means(errors))
        qbar = _qmul(qbar, _qexp(mean_err))
        for i in range(n):
            for k in range(3):
                errors[i, k] -= mean_err[0, k]
        if math.sqrt(mean_err[0, 0] ** 2 + mean_err[0, 1] ** 2 + mean_err[0, 2] ** 2) < tol:
            break
    return _normalized(qbar[0]), errors, it


@njit(**JIT)
def _predict(q, v, cov, process_diag, dt, tol, max_iter):
    """Time update: returns (q-, v-, P-, C, gradient-descent iterations)::

        S = P + R dt;  X_i = sigma points of (q, v, S)
        Y_i = (X_i.q exp(X_i.omega dt), X_i.v)        (rate and bias: random walks)
        q- = quaternion mean of Y_i.q;  v- = mean Y_i.v;  P- = mean [e_i; dv_i][e_i; dv_i]^T

    ``C = Cov(x_k, x_k+1)`` (n x n, body-frame errors at the two means) is what the RTS smoother
    needs. The sigma points sample ``x_k + w`` (noise added before them), so their cross-covariance
    ``C_s`` is mapped back with the Gaussian regression ``C = P S^-1 C_s``.
    """
    n = cov.shape[0]
    m = 2 * n
    s = np.empty((n, n))
    _set2(s, cov)
    for i in range(n):
        s[i, i] += process_diag[i] * dt
    s, low = _make_pd(s)
    xq, xv, sig_dev = _sigma_points(q, v, low)
    step = np.empty((m, 3))
    for i in range(m):
        for k in range(3):
            step[i, k] = xv[i, k] * dt
    yq = _qmul(xq, _qexp(step))
    omega_dt = np.empty((1, 3))
    for k in range(3):
        omega_dt[0, k] = v[k] * dt
    q_init = _qmul(_row(q), _qexp(omega_dt))[0]
    q_pred, errors, iters = _quaternion_mean(yq, q_init, tol, max_iter)
    v_pred = _column_means(xv)
    dev = np.empty((m, n))
    for i in range(m):
        for k in range(3):
            dev[i, k] = errors[i, k]
        for k in range(n - 3):
            dev[i, 3 + k] = xv[i, k] - v_pred[k]
    cov_pred = _mean_outer(dev, dev)
    cross = _mm(cov, _chol_solve(low, _mean_outer(sig_dev, dev)))
    return q_pred, v_pred, _symmetrized(cov_pred), cross, iters


#: Rows of the measurement vector z (9): accelerometer, gyroscope (model omega + bias), and a
#: zero-rate pseudo measurement of omega itself (at rest, or replacing a frozen gyro).
Z_ACCEL, Z_GYRO, Z_RATE = 0, 3, 6
N_Z = 9


@njit(**JIT)
def _update(q, v, cov, z, meas_diag, use_accel, use_gyro, use_rate, gravity, mahalanobis_gate, decouple,
            accel_bias):
    """Measurement update with the rows of z = (accel, gyro, rate) that are in use::

        Z_i = (R(X_i.q)^T [0, 0, g],  X_i.omega + X_i.bias,  X_i.omega)
        Szz = cov(Z) + Q;  Sxz = mean W_i (Z_i - zbar)^T;  K = Sxz Szz^-1;  d = K (z - zbar)
        q+ = q- exp(d[:3]);  v+ = v- + d[3:];  P+ = P- - K Szz K^T

    (without the bias state the gyro row's model is X_i.omega: ``z`` then holds the gyro minus
    the start-up bias). With ``decouple`` (9-D: a magnetometer owns the heading) the gain's
    rotation part is projected off the world vertical, so these rows correct inclination only,
    and ``P+ = P - K Sxz^T - Sxz K^T + K Szz K^T`` (exact for that gain); the same formula when
    ``accel_bias`` is false: the accelerometer rows then do not correct the bias (its gain rows are
    zero; a low-passed accelerometer's errors are correlated over its time constant and would teach
    the bias a drift that feeds back into the inertial frame). The accelerometer rows
    are dropped when the squared Mahalanobis distance of their innovation exceeds
    ``mahalanobis_gate``. Returns (q+, v+, P+, accel_used, accel_d2):
    accel_d2 is that distance (NaN when the accelerometer was not offered).
    """
    n = cov.shape[0]
    m = 2 * n
    cov, low = _make_pd(cov)
    xq, xv, dev = _sigma_points(q, v, low)
    zs = np.empty((m, N_Z))
    gb = _gravity_in_body(xq, gravity)
    for i in range(m):
        for k in range(3):
            zs[i, Z_ACCEL + k] = gb[i, k]
            zs[i, Z_GYRO + k] = xv[i, k] + xv[i, 3 + k] if n > 6 else xv[i, k]
            zs[i, Z_RATE + k] = xv[i, k]
    zbar = _column_means(zs)
    zc = np.empty((m, N_Z))
    for i in range(m):
        for k in range(N_Z):
            zc[i, k] = zs[i, k] - zbar[k]
    accel_d2 = np.nan
    if use_accel:
        za = np.empty((m, 3))
        for i in range(m):
            for k in range(3):
                za[i, k] = zc[i, Z_ACCEL + k]
        saa = _mean_outer(za, za)
        for k in range(3):
            saa[k, k] += meas_diag[Z_ACCEL + k]
        saa, lowa = _make_pd(saa)
        nu_a = np.empty((3, 1))
        for k in range(3):
            nu_a[k, 0] = z[Z_ACCEL + k] - zbar[Z_ACCEL + k]
        solved = _chol_solve(lowa, nu_a)
        accel_d2 = 0.0
        for k in range(3):
            accel_d2 += nu_a[k, 0] * solved[k, 0]
        if accel_d2 > mahalanobis_gate:
            use_accel = False
    rows = np.empty(N_Z, dtype=np.int64)
    r = 0
    for k in range(N_Z):
        if (use_accel and k < Z_GYRO) or (use_gyro and Z_GYRO <= k < Z_RATE) or (use_rate and k >= Z_RATE):
            rows[r] = k
            r += 1
    if r == 0:
        return q, v, cov, use_accel, accel_d2
    zc_used = np.empty((m, r))
    nu = np.empty((r, 1))
    for j in range(r):
        row = rows[j]
        for i in range(m):
            zc_used[i, j] = zc[i, row]
        nu[j, 0] = z[row] - zbar[row]
    szz = _mean_outer(zc_used, zc_used)
    for j in range(r):
        szz[j, j] += meas_diag[rows[j]]
    sxz = _mean_outer(dev, zc_used)
    szz, lowz = _make_pd(szz)
    gain = _gain(sxz, lowz)
    modified = decouple or (not accel_bias and use_accel and n > 6)
    if decouple:
        r = rotation_matrix(q)
        for j in range(gain.shape[1]):
            along = r[2, 0] * gain[0, j] + r[2, 1] * gain[1, j] + r[2, 2] * gain[2, j]
            for k in range(3):
                gain[k, j] -= along * r[2, k]
    if not accel_bias and use_accel:
        for j in range(3):                  # the accelerometer's columns come first
            for k in range(6, n):
                gain[k, j] = 0.0
    d = _mm(gain, nu)
    rot = np.empty((1, 3))
    for k in range(3):
        rot[0, k] = d[k, 0]
    q_new = _normalized(_qmul(_row(q), _qexp(rot))[0])
    v_new = np.empty(n - 3)
    for k in range(n - 3):
        v_new[k] = v[k] + d[3 + k, 0]
    correction = _mm(_mm(gain, szz), _transpose(gain))
    if modified:            # P - correction = P - K Sxz^T - Sxz K^T + K Szz K^T
        kc = _mm(gain, _transpose(sxz))
        for i in range(n):
            for j in range(n):
                correction[i, j] = kc[i, j] + kc[j, i] - correction[i, j]
    cov_new = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            cov_new[i, j] = cov[i, j] - correction[i, j]
    cov_new, _ = _make_pd(cov_new)
    return q_new, v_new, cov_new, use_accel, accel_d2


# ---------------------------------------------------------------------------------------------
# Frozen-gyro detector (ukf_orientation_node.faults.FrozenGyroDetector wraps it; the step uses it)
# ---------------------------------------------------------------------------------------------
# Layout of the detector's scalar state (one float array, so the compiled filter step can own it):
DET_COUNT, DET_FROZEN, DET_EPISODES, DET_STUCK = 0, 1, 2, 3     # DET_STUCK: 3 values (x, y, z)
DET_SIZE = 6


@njit(**JIT)
def frozen_gyro_update(det, gyro_window, accel_window, gyro, accel, window, tolerance, accel_motion):
    """One step of the frozen-gyro detector (``ukf_orientation_node.faults.FrozenGyroDetector``), in place.

    ``det`` (``DET_SIZE``) holds the sample count, the frozen flag, the episode count and the stuck
    value; ``gyro_window``/``accel_window`` (>= ``window`` rows, 3 columns) the last samples.
    Returns True while the gyro is judged frozen (always False with ``window`` 0).
    """
    if window <= 0:
        return False
    n = int(det[DET_COUNT])
    i = n % window
    for k in range(3):
        gyro_window[i, k] = gyro[k]
        accel_window[i, k] = accel[k]
    n += 1
    det[DET_COUNT] = n
    if det[DET_FROZEN] != 0.0:
        for k in range(3):
            if abs(gyro[k] - det[DET_STUCK + k]) > tolerance:
                det[DET_FROZEN] = 0.0
    elif n >= window:
        gyro_spread = 0.0
        accel_spread = 0.0
        for k in range(3):
            g_hi = g_lo = gyro_window[0, k]
            a_hi = a_lo = accel_window[0, k]
            for j in range(1, window):
                g_hi = max(g_hi, gyro_window[j, k])
                g_lo = min(g_lo, gyro_window[j, k])
                a_hi = max(a_hi, accel_window[j, k])
                a_lo = min(a_lo, accel_window[j, k])
            gyro_spread = max(gyro_spread, g_hi - g_lo)
            accel_spread = max(accel_spread, a_hi - a_lo)
        if gyro_spread <= tolerance and accel_spread >= accel_motion:
            det[DET_FROZEN] = 1.0
            det[DET_EPISODES] += 1.0
            for k in range(3):
                g_hi = g_lo = gyro_window[0, k]
                for j in range(1, window):
                    g_hi = max(g_hi, gyro_window[j, k])
                    g_lo = min(g_lo, gyro_window[j, k])
                det[DET_STUCK + k] = 0.5 * (g_hi + g_lo)
    return det[DET_FROZEN] != 0.0


# ---------------------------------------------------------------------------------------------
# One filter step: input conditioning (dt clamp, frozen and saturated gyro, start-up bias, norm
# gate) + predict + update. The node's per-sample calls and the batch's whole-log loop run this
# one function, so they agree sample for sample.
# ---------------------------------------------------------------------------------------------
# Layout of the packed configuration (FilterConfig -> float array, see _pack_config):
(P_GRAVITY, P_MEAN_TOL, P_MEAN_ITER, P_NORM_GATE, P_MAHALANOBIS_GATE, P_FROZEN_WINDOW, P_FROZEN_TOL,
 P_FROZEN_MOTION, P_PSEUDO_STD, P_SATURATION, P_STARTUP_SECONDS, P_STATIC_GYRO, P_STATIC_ACCEL,
 P_MAX_DT) = range(14)
P_INITIAL_COV, P_PROCESS, P_MEASUREMENT = 14, 20, 26      # 6 values each
(P_BIAS_NOISE, P_BIAS_STD, P_LOWPASS, P_LOWPASS_NOISE, P_REST_SECONDS, P_REST_GYRO, P_REST_ACCEL,
 P_REST_STD) = range(32, 40)
(P_MAG_NOISE, P_MAG_NORM_TOL, P_MAG_DIP_TOL, P_MAG_REJECT_SECONDS, P_MAG_REF_SECONDS, P_DECLINATION) = range(40, 46)
P_MAG_HARD, P_MAG_SOFT = 46, 49                            # hard iron (3, tesla), soft iron (9, row-major)
P_MAG_GATE = 58
N_PARAMS = 59
# Layout of the filter's scalar state:
(A_T, A_T0, A_INITIALIZED, A_STARTUP_DONE, A_STATIC_N) = range(5)
A_GYRO_BIAS, A_SUM_GYRO, A_SUM_ACCEL = 5, 8, 11            # 3 values each
A_ACCEL_D2 = 14
A_LP_INIT, A_LP_Q, A_LP_ACCEL = 15, 16, 20                 # low-pass: flag, frame (4), accel (3)
A_REST_GYRO, A_REST_ACCEL, A_QUIET_SECONDS = 23, 26, 29    # rest detector: gyro (3), accel (3) low-passed
(A_MAG_INIT, A_MAG_NORM, A_MAG_DIP, A_MAG_DISTURBED_SECONDS, A_MAG_QUIET_SECONDS, A_MAG_CAND_NORM,
 A_MAG_CAND_DIP, A_MAG_CAND_SECONDS) = range(30, 38)      # magnetometer: reference, disturbance, candidate
A_LP_SECONDS = 38                                          # low-pass: time since it (re)started
A_MAG_GATED_SECONDS = 39                                   # magnetometer: heading gate's account
N_AUX = 40
# Layout of the counters (int64), the last step's flags included:
(C_SAMPLES, C_ACCEL_REJECTED, C_FROZEN_SAMPLES, C_FROZEN_EPISODES, C_SATURATED, C_CLAMPED,
 C_MEAN_ITERATIONS, C_ACCEL_USED, C_GYRO_USED, C_REST_SAMPLES, C_AT_REST, C_MAG_SAMPLES, C_MAG_USED,
 C_MAG_REJECTED, C_MAG_RECOVERIES) = range(15)
N_COUNTS = 15
#: Shortest dt used to turn noise densities into a sample's variance, s (the first sample has dt 0).
NOISE_MIN_DT = 1e-5
#: Time constant of the rest detector's low-pass filters, s (VQF's restFilterTau).
REST_FILTER_SECONDS = 0.5
#: The field must agree with the reference this long before a disturbance ends, s (VQF's magMinUndisturbedTime).
MAG_MIN_UNDISTURBED_SECONDS = 0.5
#: A disturbance's field must stay this steady before it may become the new reference, s; its
#: norm and dip are low-passed with time constant MAG_CANDIDATE_FILTER_SECONDS.
MAG_CANDIDATE_SECONDS = 5.0
MAG_CANDIDATE_FILTER_SECONDS = 1.0


def _pack_config(cfg) -> np.ndarray:
    """A :class:`~ukf_orientation_node.parameters.FilterConfig` as the flat array the kernels read."""
    p = np.empty(N_PARAMS)
    p[:P_INITIAL_COV] = (cfg.gravity, cfg.mean_tolerance, cfg.mean_max_iterations, cfg.accel_norm_gate,
                         cfg.accel_mahalanobis_gate, cfg.frozen_gyro_samples, cfg.frozen_gyro_tolerance,
                         cfg.frozen_accel_motion, cfg.frozen_gyro_pseudo_std, cfg.gyro_saturation,
                         cfg.startup_bias_seconds, cfg.static_gyro_threshold, cfg.static_accel_threshold,
                         cfg.max_dt)
    p[P_INITIAL_COV:P_PROCESS] = cfg.initial_covariance
    p[P_PROCESS:P_MEASUREMENT] = cfg.process_noise
    p[P_MEASUREMENT:P_BIAS_NOISE] = cfg.measurement_noise
    p[P_BIAS_NOISE:P_MAG_NOISE] = (cfg.gyro_bias_noise, cfg.initial_gyro_bias_std, cfg.accel_lowpass_seconds,
                                   cfg.accel_lowpass_noise, cfg.rest_seconds, cfg.rest_gyro_threshold,
                                   cfg.rest_accel_threshold, cfg.rest_rate_std)
    p[P_MAG_NOISE:P_MAG_HARD] = (cfg.mag_heading_noise, cfg.mag_norm_tolerance, cfg.mag_dip_tolerance,
                                 cfg.mag_rejection_seconds, cfg.mag_reference_seconds, cfg.declination)
    p[P_MAG_HARD:P_MAG_SOFT] = cfg.mag_hard_iron
    p[P_MAG_SOFT:P_MAG_GATE] = cfg.mag_soft_iron
    p[P_MAG_GATE] = cfg.mag_heading_gate
    return p


@njit(**JIT)
def _initial_covariance(q, diagonal, n, bias_std):
    """P_0 (n x n, body-frame errors) from a diagonal whose orientation part is about the **world**
    axes: ``R^T diag(d[:3]) R`` at ``q``; the rate part as given; with the bias state (n = 9)
    ``bias_std^2`` for each bias axis."""
    r = rotation_matrix(q)
    cov = np.zeros((n, n))
    for i in range(n):
        cov[i, i] = diagonal[i] if i < 6 else bias_std * bias_std
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += r[k, i] * diagonal[k] * r[k, j]
            cov[i, j] = acc
    return cov


@njit(**JIT)
def _norm3(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@njit(**JIT)
def _initialise(q, v, cov, aux, params, t, accel):
    """First sample: attitude from the accelerometer (heading 0: it defines the world yaw), zero
    rate and bias, P_0 from ``initial_covariance``; the start-up stretch begins."""
    _set1(q, _attitude_from_accel(accel, 0.0))
    for k in range(v.shape[0]):
        v[k] = 0.0
    _set2(cov, _initial_covariance(q, params[P_INITIAL_COV:P_PROCESS], cov.shape[0], params[P_BIAS_STD]))
    aux[A_T] = t
    aux[A_T0] = t
    aux[A_INITIALIZED] = 1.0
    aux[A_STARTUP_DONE] = 1.0 if params[P_STARTUP_SECONDS] <= 0.0 else 0.0


@njit(**JIT)
def _time_step(aux, counts, t, max_dt):
    """Seconds since the last sample and whether it was a gap: a gap longer than ``max_dt`` is
    bridged with ``max_dt``."""
    dt = t - aux[A_T]
    gap = dt > max_dt
    if gap:
        dt = max_dt
        counts[C_CLAMPED] += 1
    aux[A_T] = t
    return dt, gap


@njit(**JIT)
def _startup_stretch(q, v, aux, params, t, gyro, accel, accel_norm):
    """Average gyro and accelerometer over the initial static stretch (``startup_bias_seconds``);
    when it ends (time up or motion), take the mean gyro as bias (the bias state's mean, or the
    fixed bias without it) and re-level the attitude from the mean accelerometer, heading kept."""
    static = (_norm3(gyro) < params[P_STATIC_GYRO]
              and abs(accel_norm - params[P_GRAVITY]) < params[P_STATIC_ACCEL])
    if static:
        for k in range(3):
            aux[A_SUM_GYRO + k] += gyro[k]
            aux[A_SUM_ACCEL + k] += accel[k]
        aux[A_STATIC_N] += 1.0
    if not static or t - aux[A_T0] >= params[P_STARTUP_SECONDS]:
        aux[A_STARTUP_DONE] = 1.0
        n_static = aux[A_STATIC_N]
        if n_static >= 10:
            mean_accel = np.empty(3)
            for k in range(3):
                bias = aux[A_SUM_GYRO + k] / n_static
                if v.shape[0] > 3:          # the bias state takes it; omega + bias is kept
                    v[k] -= bias - v[3 + k]
                    v[3 + k] = bias
                else:
                    aux[A_GYRO_BIAS + k] = bias
                    v[k] -= bias
                mean_accel[k] = aux[A_SUM_ACCEL + k] / n_static
            _set1(q, _attitude_from_accel(mean_accel, _yaw(q)))


@njit(**JIT)
def _accel_lowpass(aux, rate, dt, accel, tau, restart):
    """The accelerometer low-passed in an almost inertial frame (VQF, Laidig & Seel 2023): the
    frame ``I`` follows the body by integrating the bias-corrected gyro ``rate`` (rad/s: the raw
    rate, not the filter's smoothed one, so quick turns and taps are followed at once; ``q_I <- q_I
    exp(rate dt)``), the specific force is rotated into it, low-passed there with time constant
    ``tau`` s (first order; gravity is constant in ``I`` and passes, the body's own accelerations
    average out) and rotated back into the body frame. ``tau`` 0: the raw accelerometer. A gap
    (``restart``) starts the filter over at the current sample; for its first ``tau`` seconds it
    is the running mean (gain ``dt / elapsed``), so the first samples do not linger."""
    out = np.empty(3)
    if tau <= 0.0:
        _set1(out, accel)
        return out
    frame = np.empty((1, 4))
    if aux[A_LP_INIT] == 0.0 or restart:
        frame[0, 0], frame[0, 1], frame[0, 2], frame[0, 3] = 1.0, 0.0, 0.0, 0.0
        for k in range(3):
            aux[A_LP_ACCEL + k] = accel[k]
        aux[A_LP_INIT] = 1.0
        aux[A_LP_SECONDS] = 0.0
        r = rotation_matrix(frame[0])
    else:
        turn = np.empty((1, 3))
        for k in range(4):
            frame[0, k] = aux[A_LP_Q + k]
        for k in range(3):
            turn[0, k] = rate[k] * dt
        frame = _row(_normalized(_qmul(frame, _qexp(turn))[0]))
        r = rotation_matrix(frame[0])
        aux[A_LP_SECONDS] += dt
        alpha = max(1.0 - math.exp(-dt / tau), dt / max(aux[A_LP_SECONDS], 1e-12))
        for i in range(3):
            a_i = r[i, 0] * accel[0] + r[i, 1] * accel[1] + r[i, 2] * accel[2]
            aux[A_LP_ACCEL + i] += alpha * (a_i - aux[A_LP_ACCEL + i])
    for k in range(4):
        aux[A_LP_Q + k] = frame[0, k]
    for i in range(3):
        out[i] = (r[0, i] * aux[A_LP_ACCEL] + r[1, i] * aux[A_LP_ACCEL + 1] + r[2, i] * aux[A_LP_ACCEL + 2])
    return out


@njit(**JIT)
def _corrected_rate(aux, v, gyro, usable):
    """The gyro minus the bias estimate (the bias state's, else the start-up one), rad/s; the
    filter's rate estimate instead while the gyro is not ``usable`` (frozen or saturated)."""
    out = np.empty(3)
    for k in range(3):
        if not usable:
            out[k] = v[k]
        else:
            out[k] = gyro[k] - (v[3 + k] if v.shape[0] > 3 else aux[A_GYRO_BIAS + k])
    return out


@njit(**JIT)
def _rest_detect(aux, params, dt, gyro, accel, restart):
    """Rest detector (after VQF): gyro and accelerometer are low-passed (``REST_FILTER_SECONDS``);
    a sample is quiet when each deviates from its low-passed value by less than
    ``rest_gyro_threshold`` rad/s and ``rest_accel_threshold`` m/s^2 and the low-passed gyro is
    below ``static_gyro_threshold`` (the largest bias); the board is at rest after
    ``rest_seconds`` of quiet samples. Returns whether it is at rest (False with ``rest_seconds`` 0)."""
    if params[P_REST_SECONDS] <= 0.0:
        return False
    beta = 1.0 if restart else 1.0 - math.exp(-dt / REST_FILTER_SECONDS)
    dg2 = da2 = g2 = 0.0
    for k in range(3):
        aux[A_REST_GYRO + k] += beta * (gyro[k] - aux[A_REST_GYRO + k])
        aux[A_REST_ACCEL + k] += beta * (accel[k] - aux[A_REST_ACCEL + k])
        dg2 += (gyro[k] - aux[A_REST_GYRO + k]) ** 2
        da2 += (accel[k] - aux[A_REST_ACCEL + k]) ** 2
        g2 += aux[A_REST_GYRO + k] ** 2
    quiet = (dg2 < params[P_REST_GYRO] ** 2 and da2 < params[P_REST_ACCEL] ** 2
             and g2 < params[P_STATIC_GYRO] ** 2)
    aux[A_QUIET_SECONDS] = aux[A_QUIET_SECONDS] + dt if quiet and not restart else 0.0
    return aux[A_QUIET_SECONDS] >= params[P_REST_SECONDS]


@njit(**JIT)
def _gyro_saturated(gyro, saturation):
    """Whether a component of the gyro sample reaches ``saturation`` rad/s (its range)."""
    return abs(gyro[0]) >= saturation or abs(gyro[1]) >= saturation or abs(gyro[2]) >= saturation


@njit(**JIT)
def _measurement(aux, counts, params, gyro, accel, frozen, saturated, at_rest, dt):
    """The measurement ``z = (accel, gyro - fixed bias, 0)``, its noise diagonal Q (9) and which
    rows are used: the gyro rows not when saturated or frozen; the zero-rate rows (a pseudo
    measurement omega = 0) replace a frozen gyro (std ``frozen_gyro_pseudo_std``; inf: unused) and
    hold the rate at rest (std ``rest_rate_std``; inf: unused). Returns (z, q_diag, use_gyro,
    use_rate): the gyro rows are used exactly when the gyro measured (neither frozen nor
    saturated). ``accel`` is the (possibly low-passed) accelerometer.

    ``measurement_noise`` holds noise *densities* (variance times seconds): the sample's variance is
    density / dt, so a sensor at any rate gets the same weight per second of data; a low-passed
    accelerometer has its own density (``accel_lowpass_noise``)."""
    z = np.empty(N_Z)
    meas_diag = np.empty(N_Z)
    dt_noise = max(dt, NOISE_MIN_DT)
    for k in range(6):
        meas_diag[k] = params[P_MEASUREMENT + k] / dt_noise
    if params[P_LOWPASS] > 0.0:
        for k in range(3):
            meas_diag[Z_ACCEL + k] = params[P_LOWPASS_NOISE] / dt_noise
    for k in range(3):
        z[Z_ACCEL + k] = accel[k]
        z[Z_GYRO + k] = gyro[k] - aux[A_GYRO_BIAS + k]
        z[Z_RATE + k] = 0.0
    if saturated:
        counts[C_SATURATED] += 1
    gyro_measured = not (frozen or saturated)
    rate_var = math.inf
    pseudo_std = params[P_PSEUDO_STD]
    if frozen and not saturated and math.isfinite(pseudo_std):
        rate_var = pseudo_std * pseudo_std
    if at_rest and math.isfinite(params[P_REST_STD]):
        rate_var = min(rate_var, params[P_REST_STD] ** 2)
    for k in range(3):
        meas_diag[Z_RATE + k] = rate_var
    return z, meas_diag, gyro_measured, math.isfinite(rate_var)


@njit(**JIT)
def _process_diagonal(params, n):
    """Process noise densities of the n error states: orientation, rate, then (n = 9) the gyro
    bias random walk ``gyro_bias_noise``."""
    out = np.empty(n)
    for i in range(n):
        out[i] = params[P_PROCESS + i] if i < 6 else params[P_BIAS_NOISE]
    return out


# ---------------------------------------------------------------------------------------------
# Magnetometer: heading-only update with disturbance rejection (after VQF, Laidig & Seel 2023)
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _wrap(angle):
    """An angle wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(**JIT)
def _field_heading(q, m):
    """Azimuth (rad, from the world x = east axis, counter-clockwise about z = up) of the
    horizontal part of the body-frame field ``m`` expressed in the world frame by ``q``."""
    r = rotation_matrix(q)
    east = r[0, 0] * m[0] + r[0, 1] * m[1] + r[0, 2] * m[2]
    north = r[1, 0] * m[0] + r[1, 1] * m[1] + r[1, 2] * m[2]
    return math.atan2(north, east)


@njit(**JIT)
def _calibrated_field(params, mag):
    """``soft_iron (mag - hard_iron)``: the magnetometer sample (tesla, body frame) corrected."""
    out = np.empty(3)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += params[P_MAG_SOFT + 3 * i + j] * (mag[j] - params[P_MAG_HARD + j])
        out[i] = acc
    return out


@njit(**JIT)
def _turn_heading(q, angle):
    """``exp(angle e_z) q``: q turned about the world's vertical by ``angle`` rad."""
    turn = np.empty((1, 4))
    turn[0, 0], turn[0, 1], turn[0, 2], turn[0, 3] = math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle)
    return _normalized(_qmul(turn, _row(q))[0])


@njit(**JIT)
def _take_field_heading(q, cov, m, north, variance):
    """Turn ``q`` about the world vertical so that the field ``m`` points to ``north`` (rad from
    east) and add ``variance`` (rad^2) to the heading's: the start, or a recovery, of the heading."""
    _set1(q, _turn_heading(q, _wrap(north - _field_heading(q, m))))
    r = rotation_matrix(q)
    for i in range(3):
        for j in range(3):
            cov[i, j] += variance * r[2, i] * r[2, j]


@njit(**JIT)
def _mag_undisturbed(aux, counts, params, norm, dip, dt):
    """Magnetic disturbance rejection (after VQF): whether this sample (norm in tesla, dip in rad)
    may be fused.

    A sample agrees with the reference when its norm is within ``mag_norm_tolerance`` (fraction)
    and its dip within ``mag_dip_tolerance`` of the reference's; a disturbance begins at a sample
    that does not and ends only after ``MAG_MIN_UNDISTURBED_SECONDS`` of agreeing samples (a field
    that agrees now and then by chance, as near a magnet fixed to the sensor, stays rejected).
    Rejected time accumulates (and decays at twice the rate while undisturbed); after
    ``mag_rejection_seconds`` a disturbed field that has been steady (norm and dip within the
    tolerances of their 1 s low-pass) for ``MAG_CANDIDATE_SECONDS`` becomes the new reference
    (recovery: the field has changed for good, e.g. another room). An unsteady one, which has no
    heading to give, never does: the filter then carries on 6-D."""
    agrees = (abs(norm - aux[A_MAG_NORM]) <= params[P_MAG_NORM_TOL] * aux[A_MAG_NORM]
              and abs(dip - aux[A_MAG_DIP]) <= params[P_MAG_DIP_TOL])
    aux[A_MAG_QUIET_SECONDS] = aux[A_MAG_QUIET_SECONDS] + dt if agrees else 0.0
    if aux[A_MAG_QUIET_SECONDS] >= MAG_MIN_UNDISTURBED_SECONDS or (agrees and aux[A_MAG_DISTURBED_SECONDS] == 0.0):
        aux[A_MAG_DISTURBED_SECONDS] = max(aux[A_MAG_DISTURBED_SECONDS] - 2.0 * dt, 0.0)
        aux[A_MAG_CAND_SECONDS] = 0.0
        beta = 1.0 - math.exp(-dt / params[P_MAG_REF_SECONDS])
        aux[A_MAG_NORM] += beta * (norm - aux[A_MAG_NORM])
        aux[A_MAG_DIP] += beta * (dip - aux[A_MAG_DIP])
        return True
    # disturbed: follow the candidate field, and take it as the new reference once steady long enough
    aux[A_MAG_DISTURBED_SECONDS] += dt
    steady = (aux[A_MAG_CAND_SECONDS] > 0.0
              and abs(norm - aux[A_MAG_CAND_NORM]) <= params[P_MAG_NORM_TOL] * aux[A_MAG_CAND_NORM]
              and abs(dip - aux[A_MAG_CAND_DIP]) <= params[P_MAG_DIP_TOL])
    if steady:
        gamma = 1.0 - math.exp(-dt / MAG_CANDIDATE_FILTER_SECONDS)
        aux[A_MAG_CAND_NORM] += gamma * (norm - aux[A_MAG_CAND_NORM])
        aux[A_MAG_CAND_DIP] += gamma * (dip - aux[A_MAG_CAND_DIP])
        aux[A_MAG_CAND_SECONDS] += dt
    else:
        aux[A_MAG_CAND_NORM], aux[A_MAG_CAND_DIP], aux[A_MAG_CAND_SECONDS] = norm, dip, 1e-9
    if (aux[A_MAG_DISTURBED_SECONDS] >= params[P_MAG_REJECT_SECONDS]
            and aux[A_MAG_CAND_SECONDS] >= MAG_CANDIDATE_SECONDS):
        aux[A_MAG_NORM], aux[A_MAG_DIP] = aux[A_MAG_CAND_NORM], aux[A_MAG_CAND_DIP]
        aux[A_MAG_DISTURBED_SECONDS], aux[A_MAG_QUIET_SECONDS] = 0.0, MAG_MIN_UNDISTURBED_SECONDS
        counts[C_MAG_RECOVERIES] += 1
        return True
    return False


@njit(**JIT)
def _mag_step(q, v, cov, aux, counts, params, mag, dt):
    """One magnetometer sample (tesla, body frame; NaN: none), in place.

    The reference field is learned from the data: its norm and dip (angle below the horizon, from
    the filter's vertical) at the first sample, then low-passed (``mag_reference_seconds``) while
    undisturbed; :func:`_mag_undisturbed` decides which samples are used. The first sample sets the heading (the
    horizontal field points to magnetic north, the world's +y in ENU, turned by ``declination``)
    and widens the heading's variance to the initial tilt's.

    The update is heading only. With ``psi_i`` the azimuth of the field under sigma point ``i``::

        h_i = psi_i (unwrapped about the mean's),  S = var(h) + mag_heading_noise / dt
        K = Cov(x, h) S^-1, its rotation part projected on the world vertical (a disturbed field
        cannot tilt the estimate), its rate and bias part zero;  nu = wrap(psi_north - mean h);  x+ = x + K nu
        P+ = P - K Cov(x, h)^T - Cov(x, h) K^T + K S K^T      (exact for any gain K)
    """
    counts[C_MAG_USED] = 0
    if not (math.isfinite(mag[0]) and math.isfinite(mag[1]) and math.isfinite(mag[2])):
        return
    counts[C_MAG_SAMPLES] += 1
    m = _calibrated_field(params, mag)
    norm = _norm3(m)
    if not norm > 0.0:
        counts[C_MAG_REJECTED] += 1
        return
    r = rotation_matrix(q)
    up_dot = r[2, 0] * m[0] + r[2, 1] * m[1] + r[2, 2] * m[2]
    dip = math.asin(min(max(-up_dot / norm, -1.0), 1.0))
    north = 0.5 * math.pi - params[P_DECLINATION]
    n = cov.shape[0]
    if aux[A_MAG_INIT] == 0.0:
        aux[A_MAG_INIT], aux[A_MAG_NORM], aux[A_MAG_DIP], aux[A_MAG_DISTURBED_SECONDS] = 1.0, norm, dip, 0.0
        _take_field_heading(q, cov, m, north, params[P_INITIAL_COV])
        counts[C_MAG_USED] = 1
        return
    if not _mag_undisturbed(aux, counts, params, norm, dip, dt):
        counts[C_MAG_REJECTED] += 1
        return
    prior, low = _make_pd(cov)           # a copy: the state ``cov`` is written at the end
    xq, _, dev = _sigma_points(q, v, low)
    ns = 2 * n
    psi0 = _field_heading(q, m)
    h = np.empty(ns)
    hbar = 0.0
    for i in range(ns):
        h[i] = psi0 + _wrap(_field_heading(xq[i], m) - psi0)
        hbar += h[i]
    hbar /= ns
    szz = params[P_MAG_NOISE] / max(dt, NOISE_MIN_DT)
    sxz = np.zeros(n)
    for i in range(ns):
        szz += (h[i] - hbar) ** 2 / ns
        for j in range(n):
            sxz[j] += dev[i, j] * (h[i] - hbar) / ns
    gain = np.empty(n)
    for j in range(n):
        gain[j] = sxz[j] / szz
    # heading only: of the rotation keep the turn about the world vertical (body-frame axis
    # r[2, :]); rate and bias are left alone (a field bent by a magnet would teach a wrong bias)
    vertical = r[2, 0] * gain[0] + r[2, 1] * gain[1] + r[2, 2] * gain[2]
    for k in range(3):
        gain[k] = vertical * r[2, k]
    for k in range(3, n):
        gain[k] = 0.0
    nu = _wrap(north - hbar)
    # heading gate: a field whose heading disagrees with the prediction by more than 3 sigma of the
    # heading plus mag_heading_gate is disturbed too (norm and dip can agree by chance near a magnet
    # on the sensor); gated for mag_rejection_seconds on balance, the field's heading is taken as is
    prior_std = math.sqrt(max(szz - params[P_MAG_NOISE] / max(dt, NOISE_MIN_DT), 0.0))
    if abs(nu) > 3.0 * prior_std + params[P_MAG_GATE]:
        aux[A_MAG_GATED_SECONDS] += dt
        if aux[A_MAG_GATED_SECONDS] < params[P_MAG_REJECT_SECONDS]:
            counts[C_MAG_REJECTED] += 1
            return
        _take_field_heading(q, cov, m, north, params[P_INITIAL_COV])
        aux[A_MAG_GATED_SECONDS] = 0.0
        counts[C_MAG_RECOVERIES] += 1
        counts[C_MAG_USED] = 1
        return
    aux[A_MAG_GATED_SECONDS] = max(aux[A_MAG_GATED_SECONDS] - dt, 0.0)
    rot = np.empty((1, 3))
    for k in range(3):
        rot[0, k] = gain[k] * nu
    _set1(q, _normalized(_qmul(_row(q), _qexp(rot))[0]))
    for k in range(n - 3):
        v[k] += gain[3 + k] * nu
    new = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            new[i, j] = prior[i, j] - gain[i] * sxz[j] - sxz[i] * gain[j] + gain[i] * szz * gain[j]
    new, _ = _make_pd(new)
    _set2(cov, new)
    counts[C_MAG_USED] = 1


@njit(**INLINED)
def _step(q, v, cov, aux, counts, det, det_gyro, det_accel, pred_q, pred_v, pred_cov, cross,
          params, t, gyro, accel, mag):
    """Process one IMU sample in place (see ``QuaternionUKF.step``); inlined into :func:`_run_log`
    (never called from Python: that would compile it a second time).

    State: ``q`` (4,), ``v`` (3,) = omega or (6,) = (omega, gyro bias), ``cov`` (n, n) with n = 3 +
    len(v), ``aux`` (N_AUX), ``counts`` (N_COUNTS), the detector's ``det``/``det_gyro``/``det_accel``;
    written for the smoother: the prediction into this sample ``pred_*`` and ``cross`` =
    Cov(x_k-1, x_k). ``params``: :func:`_pack_config`. ``mag``: the magnetometer sample of this
    step (tesla, body frame) or NaN (none: 6-D).
    """
    n = cov.shape[0]
    if aux[A_INITIALIZED] == 0.0:
        _initialise(q, v, cov, aux, params, t, accel)
    dt, gap = _time_step(aux, counts, t, params[P_MAX_DT])
    frozen = frozen_gyro_update(det, det_gyro, det_accel, gyro, accel, int(params[P_FROZEN_WINDOW]),
                                params[P_FROZEN_TOL], params[P_FROZEN_MOTION])
    if frozen:
        counts[C_FROZEN_SAMPLES] += 1
    counts[C_FROZEN_EPISODES] = int(det[DET_EPISODES])
    accel_norm = _norm3(accel)
    if aux[A_STARTUP_DONE] == 0.0:
        _startup_stretch(q, v, aux, params, t, gyro, accel, accel_norm)
    restart = gap or counts[C_SAMPLES] == 0
    at_rest = _rest_detect(aux, params, dt, gyro, accel, restart)
    counts[C_AT_REST] = 1 if at_rest else 0
    if at_rest:
        counts[C_REST_SAMPLES] += 1
    saturated = _gyro_saturated(gyro, params[P_SATURATION])
    accel_meas = _accel_lowpass(aux, _corrected_rate(aux, v, gyro, not (frozen or saturated)), dt, accel,
                                params[P_LOWPASS], restart)
    use_accel = abs(accel_norm - params[P_GRAVITY]) <= params[P_NORM_GATE]
    z, meas_diag, use_gyro, use_rate = _measurement(aux, counts, params, gyro, accel_meas, frozen, saturated,
                                                    at_rest, dt)

    if dt > 0.0:
        q_p, v_p, cov_p, c, iters = _predict(q, v, cov, _process_diagonal(params, n), dt,
                                             params[P_MEAN_TOL], int(params[P_MEAN_ITER]))
        _set1(q, q_p)
        _set1(v, v_p)
        _set2(cov, cov_p)
        _set2(cross, c)
        counts[C_MEAN_ITERATIONS] = iters
    else:  # first sample: the identity transition
        _set2(cross, cov)
    _set1(pred_q, q)
    _set1(pred_v, v)
    _set2(pred_cov, cov)
    q_u, v_u, cov_u, accel_used, d2 = _update(q, v, cov, z, meas_diag, use_accel, use_gyro, use_rate,
                                              params[P_GRAVITY], params[P_MAHALANOBIS_GATE], aux[A_MAG_INIT] != 0.0,
                                              params[P_LOWPASS] <= 0.0)
    _set1(q, q_u)
    _set1(v, v_u)
    _set2(cov, cov_u)
    aux[A_ACCEL_D2] = d2
    _mag_step(q, v, cov, aux, counts, params, mag, dt)
    counts[C_ACCEL_USED] = 1 if accel_used else 0
    counts[C_GYRO_USED] = 1 if use_gyro else 0
    if not accel_used:
        counts[C_ACCEL_REJECTED] += 1
    counts[C_SAMPLES] += 1


@njit(**JIT)
def _run_log(state, params, t, gyro, accel, mag, out, pred, keep_predictions):
    """:func:`_step` over a stretch of samples (T >= 1), continuing from ``state``, writing each
    sample's results (``mag``: (T, 3) magnetometer samples, NaN rows where none, or no rows for a
    6-D run); with ``keep_predictions`` the predictions and cross-covariances are kept in ``pred``
    (what :func:`rts_smooth` needs).

    ``state`` = (q, v, cov, aux, counts, det, det_gyro, det_accel), updated in place (what
    ``QuaternionUKF`` holds); ``out`` = (q, v, cov, accel_used, gyro_used, accel_d2) with T
    rows; ``pred`` = (q, v, cov, cross) with T rows when kept (else any).
    """
    q, v, cov, aux, counts, det, det_gyro, det_accel = state
    q_out, v_out, cov_out, accel_used, gyro_used, accel_d2 = out
    q_pred, v_pred, cov_pred, cross = pred
    n = cov.shape[0]
    pq, pv, pc, cr = np.empty(4), np.empty(n - 3), np.empty((n, n)), np.empty((n, n))
    no_mag = np.full(3, np.nan)
    with_mag = mag.shape[0] == t.shape[0]
    for k in range(t.shape[0]):
        _step(q, v, cov, aux, counts, det, det_gyro, det_accel, pq, pv, pc, cr, params, t[k], gyro[k], accel[k],
              mag[k] if with_mag else no_mag)
        _set1(q_out[k], q)
        _set1(v_out[k], v)
        _set2(cov_out[k], cov)
        accel_used[k] = counts[C_ACCEL_USED] != 0
        gyro_used[k] = counts[C_GYRO_USED] != 0
        accel_d2[k] = aux[A_ACCEL_D2]
        if keep_predictions:
            _set1(q_pred[k], pq)
            _set1(v_pred[k], pv)
            _set2(cov_pred[k], pc)
            _set2(cross[k], cr)


@njit(**JIT)
def rts_smooth(q, v, cov, q_p, v_p, cov_p, cross):
    """Unscented RTS smoother on the manifold: the backward pass over a filtered run, **in place**.

    Inputs per sample ``k`` (T of each): the filtered estimate ``(q, v, cov)[k]`` (overwritten
    with the smoothed one; ``v`` = omega or (omega, bias)), the prediction into ``k``
    ``(q_p, v_p, cov_p)[k]`` and ``cross[k] = Cov(x_k-1, x_k)``. For ``k = T-2 .. 0``::

        G_k   = C_k+1 P-_k+1^-1
        d     = ( log(q-_k+1^-1 q^s_k+1),  v^s_k+1 - v-_k+1 )
        q^s_k = q_k * exp((G_k d)[:3]),  v^s_k = v_k + (G_k d)[3:]
        P^s_k = P_k + G_k (P^s_k+1 - P-_k+1) G_k^T
    """
    n = q.shape[0]
    dim = cov.shape[1]
    d = np.empty((dim, 1))
    for k in range(n - 2, -1, -1):
        pp, low = _make_pd(cov_p[k + 1])
        gain = _gain(cross[k + 1], low)
        rot = _qlog(_qmul(_qconj(_row(q_p[k + 1])), _row(q[k + 1])))
        for i in range(3):
            d[i, 0] = rot[0, i]
        for i in range(dim - 3):
            d[3 + i, 0] = v[k + 1, i] - v_p[k + 1, i]
        dx = _mm(gain, d)
        step = np.empty((1, 3))
        for i in range(3):
            step[0, i] = dx[i, 0]
        _set1(q[k], _normalized(_qmul(_row(q[k]), _qexp(step))[0]))
        for i in range(dim - 3):
            v[k, i] += dx[3 + i, 0]
        diff = np.empty((dim, dim))
        for i in range(dim):
            for j in range(dim):
                diff[i, j] = cov[k + 1, i, j] - pp[i, j]
        correction = _mm(_mm(gain, diff), _transpose(gain))
        c = np.empty((dim, dim))
        for i in range(dim):
            for j in range(dim):
                c[i, j] = cov[k, i, j] + correction[i, j]
        c, _ = _make_pd(c)
        _set2(cov[k], c)
