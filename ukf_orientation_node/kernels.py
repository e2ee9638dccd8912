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
estimated from the initial static stretch.

One compiled function, :func:`_step`, processes a sample (all of the above, predict, update);
``NUMBA_DISABLE_JIT=1`` runs the very same code as plain numpy, for debugging. The ROS node calls
it once per message through :meth:`QuaternionUKF.step`; :func:`run_filter` (the batch mode) loops

Every ``@njit`` function of the filter lives in this one module: numba's cache keys a compiled
kernel on its own file only, so a kernel calling into another file could run stale code after an
edit there. The Python API (:class:`~ukf_orientation_node.ukf.QuaternionUKF`, ``run_filter``) is in
:mod:`ukf_orientation_node.ukf`, the parameters in :mod:`ukf_orientation_node.parameters`.

Array layouts: sigma points are (12, 4) quaternions (w, x, y, z) and (12, 3) vectors; the filter's
configuration, scalar state and counters are packed into flat arrays (``P_*``, ``A_*``, ``C_*``
indices below) so that one compiled signature serves the node's per-sample calls and the batch.
"""
from __future__ import annotations

import math

import numpy as np

from ukf_orientation_node._jit import njit, prange

N_STATE = 6
N_SIGMA = 2 * N_STATE
SIGMA_SCALE = math.sqrt(N_STATE)

# ---------------------------------------------------------------------------------------------
# Compiled kernels: arrays of sigma points are (12, 4) quaternions and (12, 3) vectors.
# Small loops over rows and explicit sums instead of array expressions: at these sizes numba's
# temporaries and BLAS calls cost more than the arithmetic. The same code runs under plain numpy.
# ---------------------------------------------------------------------------------------------
@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


@njit(cache=True)
def _qconj(q):
    out = -q
    out[:, 0] = q[:, 0]
    return out


@njit(cache=True)
def _gravity_in_body(q, gravity):
    """R(q)^T [0, 0, gravity] for quaternions (n, 4): the accelerometer model (specific force)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((q.shape[0], 3))
    out[:, 0] = 2.0 * (x * z - w * y) * gravity
    out[:, 1] = 2.0 * (y * z + w * x) * gravity
    out[:, 2] = (1.0 - 2.0 * (x * x + y * y)) * gravity
    return out


@njit(cache=True)
def _cholesky(a):
    """Lower Cholesky factor of a symmetric matrix; returns (L, ok) with ok False if not PD."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        s = a[j, j]
        for k in range(j):          # explicit sums: a BLAS call per dot costs more than the dot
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


@njit(cache=True)
def _make_pd(a):
    """Symmetrise ``a`` and return (a, L): a jitter is added until the Cholesky factor exists."""
    a = 0.5 * (a + a.T)
    low, ok = _cholesky(a)
    jitter = 1e-12 * max(np.trace(a) / a.shape[0], 1e-12)
    tries = 0
    while not ok and tries < 40:
        a = a + jitter * np.eye(a.shape[0])
        jitter *= 10.0
        tries += 1
        low, ok = _cholesky(a)
    if not ok:  # non-finite input: fall back to the identity rather than loop forever
        a = np.eye(a.shape[0])
        low = np.eye(a.shape[0])
    return a, low


@njit(cache=True)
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


@njit(cache=True)
def _mm(a, b):
    """``a @ b`` for the filter's small matrices by explicit sums (a BLAS call costs more than the
    product at these sizes); either operand may be a transposed view."""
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


@njit(cache=True)
def _sigma_points(q, omega, low):
    """Sigma points of N((q, omega), L L^T): (12, 4) quaternions, (12, 3) rates, (12, 6) deviations."""
    dev = np.empty((N_SIGMA, N_STATE))
    dev[:N_STATE] = SIGMA_SCALE * low.T
    dev[N_STATE:] = -SIGMA_SCALE * low.T
    xq = _qmul(q.reshape(1, 4), _qexp(dev[:, :3]))
    xw = omega.reshape(1, 3) + dev[:, 3:]
    return xq, xw, dev


@njit(cache=True)
def _quaternion_mean(quats, q_init, tol, max_iter):
    """Gradient-descent mean of unit quaternions (EK sec. 3.4) with body-frame errors.

    Returns (mean, errors (n, 3) relative to the mean, iterations used).
    """
    qbar = q_init.reshape(1, 4).copy()
    errors = np.empty((quats.shape[0], 3))
    it = 0
    while it < max_iter:
        it += 1
        errors = _qlog(_qmul(_qconj(qbar), quats))
        mean_err = np.empty((1, 3))
        mean_err[0, 0] = errors[:, 0].mean()
        mean_err[0, 1] = errors[:, 1].mean()
        mean_err[0, 2] = errors[:, 2].mean()
        qbar = _qmul(qbar, _qexp(mean_err))
        errors = errors - mean_err
        if math.sqrt(mean_err[0, 0] ** 2 + mean_err[0, 1] ** 2 + mean_err[0, 2] ** 2) < tol:
            break
    return qbar[0] / np.sqrt(np.sum(qbar[0] ** 2)), errors, it


@njit(cache=True)
def _predict(q, omega, cov, process_diag, dt, tol, max_iter):
    """Time update: returns (q-, omega-, P-, C, gradient-descent iterations).

    ``C = Cov(x_k, x_k+1)`` (6x6, body-frame errors at the two means) is what the RTS smoother
    needs. The sigma points sample ``x_k + w`` (noise added before them), so their cross-covariance
    ``C_s`` is mapped back with the Gaussian regression ``C = P S^-1 C_s``.
    """
    s = cov.copy()
    for i in range(N_STATE):
        s[i, i] += process_diag[i] * dt
    s, low = _make_pd(s)
    xq, xw, sig_dev = _sigma_points(q, omega, low)
    yq = _qmul(xq, _qexp(xw * dt))
    q_init = _qmul(q.reshape(1, 4), _qexp(omega.reshape(1, 3) * dt))[0]
    q_pred, errors, iters = _quaternion_mean(yq, q_init, tol, max_iter)
    omega_pred = np.empty(3)
    for k in range(3):
        omega_pred[k] = xw[:, k].mean()
    dev = np.empty((N_SIGMA, N_STATE))
    dev[:, :3] = errors
    dev[:, 3:] = xw - omega_pred.reshape(1, 3)
    cov_pred = _mm(dev.T, dev) / N_SIGMA
    cross = _mm(cov, _chol_solve(low, _mm(sig_dev.T, dev) / N_SIGMA))
    return q_pred, omega_pred, 0.5 * (cov_pred + cov_pred.T), cross, iters


@njit(cache=True)
def _update(q, omega, cov, z, meas_diag, use_accel, use_gyro, gravity, mahalanobis_gate):
    """Measurement update with the rows of z that are in use.

    Returns (q+, omega+, P+, accel_used, accel_d2): accel_d2 is the squared Mahalanobis distance
    of the accelerometer innovation (NaN when the accelerometer was not offered).
    """
    cov, low = _make_pd(cov)
    xq, xw, dev = _sigma_points(q, omega, low)
    zs = np.empty((N_SIGMA, 6))
    zs[:, :3] = _gravity_in_body(xq, gravity)
    zs[:, 3:] = xw
    zbar = np.empty(6)
    for k in range(6):
        zbar[k] = zs[:, k].mean()
    zc = zs - zbar.reshape(1, 6)
    accel_d2 = np.nan
    if use_accel:
        za = np.ascontiguousarray(zc[:, :3])
        saa = _mm(za.T, za) / N_SIGMA
        for k in range(3):
            saa[k, k] += meas_diag[k]
        saa, lowa = _make_pd(saa)
        nu_a = (z[:3] - zbar[:3]).reshape(3, 1)
        accel_d2 = _mm(nu_a.T, _chol_solve(lowa, nu_a))[0, 0]
        if accel_d2 > mahalanobis_gate:
            use_accel = False
    m = (3 if use_accel else 0) + (3 if use_gyro else 0)
    if m == 0:
        return q, omega, cov, use_accel, accel_d2
    rows = np.empty(m, dtype=np.int64)
    j = 0
    for k in range(6):
        if (k < 3 and use_accel) or (k >= 3 and use_gyro):
            rows[j] = k
            j += 1
    zc_used = np.empty((N_SIGMA, m))
    nu = np.empty((m, 1))
    for j in range(m):
        zc_used[:, j] = zc[:, rows[j]]
        nu[j, 0] = z[rows[j]] - zbar[rows[j]]
    szz = _mm(zc_used.T, zc_used) / N_SIGMA
    for j in range(m):
        szz[j, j] += meas_diag[rows[j]]
    sxz = _mm(dev.T, zc_used) / N_SIGMA
    szz, lowz = _make_pd(szz)
    gain = _chol_solve(lowz, np.ascontiguousarray(sxz.T)).T         # K = Sxz Szz^-1 (Szz symmetric)
    d = _mm(gain, nu)[:, 0]
    q_new = _qmul(q.reshape(1, 4), _qexp(d[:3].copy().reshape(1, 3)))[0]
    q_new = q_new / np.sqrt(np.sum(q_new ** 2))
    omega_new = omega + d[3:]
    cov_new = cov - _mm(_mm(gain, szz), gain.T)
    cov_new, _ = _make_pd(cov_new)
    return q_new, omega_new, cov_new, use_accel, accel_d2


# ---------------------------------------------------------------------------------------------
# Frozen-gyro detector, compiled (the filter step below and ukf_orientation_node.faults use it)
# ---------------------------------------------------------------------------------------------
# Layout of the detector's scalar state (one float array, so the compiled filter step can own it):
DET_COUNT, DET_FROZEN, DET_EPISODES, DET_STUCK = 0, 1, 2, 3     # DET_STUCK: 3 values (x, y, z)
DET_SIZE = 6


@njit(cache=True)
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
        g_hi, g_lo = np.empty(3), np.empty(3)
        accel_spread = 0.0
        for k in range(3):
            g_hi[k] = g_lo[k] = gyro_window[0, k]
            a_hi = a_lo = accel_window[0, k]
            for j in range(1, window):
                g_hi[k] = max(g_hi[k], gyro_window[j, k])
                g_lo[k] = min(g_lo[k], gyro_window[j, k])
                a_hi = max(a_hi, accel_window[j, k])
                a_lo = min(a_lo, accel_window[j, k])
            accel_spread = max(accel_spread, a_hi - a_lo)
        if np.max(g_hi - g_lo) <= tolerance and accel_spread >= accel_motion:
            det[DET_FROZEN] = 1.0
            det[DET_EPISODES] += 1.0
            for k in range(3):
                det[DET_STUCK + k] = 0.5 * (g_hi[k] + g_lo[k])
    return det[DET_FROZEN] != 0.0


# ---------------------------------------------------------------------------------------------
# One filter step, compiled: input conditioning (dt clamp, frozen and saturated gyro, start-up
# bias, norm gate) + predict + update. The node's per-sample calls and the batch's whole-log loop
# run this one function, so they agree sample for sample.
# ---------------------------------------------------------------------------------------------
# Layout of the packed configuration (FilterConfig -> float array, see _pack_config):
(P_GRAVITY, P_MEAN_TOL, P_MEAN_ITER, P_NORM_GATE, P_MAHALANOBIS_GATE, P_FROZEN_WINDOW, P_FROZEN_TOL,
 P_FROZEN_MOTION, P_PSEUDO_STD, P_SATURATION, P_STARTUP_SECONDS, P_STATIC_GYRO, P_STATIC_ACCEL,
 P_MAX_DT) = range(14)
P_INITIAL_COV, P_PROCESS, P_MEASUREMENT = 14, 20, 26      # 6 values each
N_PARAMS = 32
# Layout of the filter's scalar state:
(A_T, A_T0, A_INITIALIZED, A_STARTUP_DONE, A_STATIC_N) = range(5)
A_GYRO_BIAS, A_SUM_GYRO, A_SUM_ACCEL = 5, 8, 11            # 3 values each
A_ACCEL_D2 = 14
N_AUX = 15
# Layout of the counters (int64), the last step's flags included:
(C_SAMPLES, C_ACCEL_REJECTED, C_FROZEN_SAMPLES, C_FROZEN_EPISODES, C_SATURATED, C_CLAMPED,
 C_MEAN_ITERATIONS, C_ACCEL_USED, C_GYRO_USED) = range(9)
N_COUNTS = 9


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
    p[P_MEASUREMENT:] = cfg.measurement_noise
    return p


@njit(cache=True)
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


@njit(cache=True)
def _yaw(q):
    """ZYX yaw of one unit quaternion, rad (``quaternion.to_euler_zyx(q)[2]``, gimbal lock included)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if abs(2 * (w * y - z * x)) >= 1.0 - 1e-14:
        return math.atan2(-2 * (x * y - w * z), 1 - 2 * (x * x + z * z))
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@njit(cache=True)
def _attitude_from_accel(accel, yaw):
    """Quaternion whose gravity matches ``accel`` (roll, pitch) with the given yaw
    (``quaternion.from_euler_zyx``)."""
    roll = math.atan2(accel[1], accel[2])
    pitch = math.atan2(-accel[0], math.hypot(accel[1], accel[2]))
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


@njit(cache=True)
def _initial_covariance(q, diagonal):
    r = rotation_matrix(q)
    cov = np.diag(diagonal.copy())
    cov[:3, :3] = r.T @ np.diag(diagonal[:3].copy()) @ r
    return cov


@njit(cache=True)
def _norm3(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@njit(cache=True)
def _step(q, omega, cov, aux, counts, det, det_gyro, det_accel, pred_q, pred_omega, pred_cov, cross,
          params, t, gyro, accel):
    """Process one IMU sample in place (see :meth:`QuaternionUKF.step`).

    State: ``q`` (4,), ``omega`` (3,), ``cov`` (6, 6), ``aux`` (N_AUX), ``counts`` (N_COUNTS), the
    detector's ``det``/``det_gyro``/``det_accel``; written for the smoother: the prediction into
    this sample ``pred_*`` and ``cross`` = Cov(x_k-1, x_k). ``params``: :func:`_pack_config`.
    """
    gravity = params[P_GRAVITY]
    if aux[A_INITIALIZED] == 0.0:
        q[:] = _attitude_from_accel(accel, 0.0)
        omega[:] = 0.0
        cov[:, :] = _initial_covariance(q, params[P_INITIAL_COV:P_PROCESS])
        aux[A_T] = t
        aux[A_T0] = t
        aux[A_INITIALIZED] = 1.0
        aux[A_STARTUP_DONE] = 1.0 if params[P_STARTUP_SECONDS] <= 0.0 else 0.0
    dt = t - aux[A_T]
    if dt > params[P_MAX_DT]:
        dt = params[P_MAX_DT]
        counts[C_CLAMPED] += 1
    aux[A_T] = t

    frozen = frozen_gyro_update(det, det_gyro, det_accel, gyro, accel, int(params[P_FROZEN_WINDOW]),
                                params[P_FROZEN_TOL], params[P_FROZEN_MOTION])
    if frozen:
        counts[C_FROZEN_SAMPLES] += 1
    counts[C_FROZEN_EPISODES] = int(det[DET_EPISODES])

    accel_norm = _norm3(accel)
    if aux[A_STARTUP_DONE] == 0.0:
        # average gyro and accelerometer over the initial static stretch; at its end take the mean
        # gyro as bias and re-level the attitude (heading kept) from the mean accelerometer
        static = _norm3(gyro) < params[P_STATIC_GYRO] and abs(accel_norm - gravity) < params[P_STATIC_ACCEL]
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
                    aux[A_GYRO_BIAS + k] = aux[A_SUM_GYRO + k] / n_static
                    mean_accel[k] = aux[A_SUM_ACCEL + k] / n_static
                q[:] = _attitude_from_accel(mean_accel, _yaw(q))
                for k in range(3):
                    omega[k] -= aux[A_GYRO_BIAS + k]

    use_accel = abs(accel_norm - gravity) <= params[P_NORM_GATE]
    z = np.empty(6)
    meas_diag = params[P_MEASUREMENT:].copy()
    saturated = False
    for k in range(3):
        z[k] = accel[k]
        z[3 + k] = gyro[k] - aux[A_GYRO_BIAS + k]
        if abs(gyro[k]) >= params[P_SATURATION]:
            saturated = True
    if saturated:
        counts[C_SATURATED] += 1
    use_gyro = not (frozen or saturated)
    pseudo_std = params[P_PSEUDO_STD]
    if frozen and not saturated and math.isfinite(pseudo_std):
        for k in range(3):
            z[3 + k] = 0.0
            meas_diag[3 + k] = pseudo_std * pseudo_std
        use_gyro = True

    if dt > 0.0:
        q_p, omega_p, cov_p, c, iters = _predict(q, omega, cov, params[P_PROCESS:P_MEASUREMENT], dt,
                                                 params[P_MEAN_TOL], int(params[P_MEAN_ITER]))
        q[:] = q_p
        omega[:] = omega_p
        cov[:, :] = cov_p
        cross[:, :] = c
        counts[C_MEAN_ITERATIONS] = iters
    else:  # first sample: the identity transition
        cross[:, :] = cov
    pred_q[:] = q
    pred_omega[:] = omega
    pred_cov[:, :] = cov
    q_u, omega_u, cov_u, accel_used, d2 = _update(q, omega, cov, z, meas_diag, use_accel, use_gyro,
                                                  gravity, params[P_MAHALANOBIS_GATE])
    q[:] = q_u
    omega[:] = omega_u
    cov[:, :] = cov_u
    aux[A_ACCEL_D2] = d2
    counts[C_ACCEL_USED] = 1 if accel_used else 0
    counts[C_GYRO_USED] = 1 if (use_gyro and not frozen) else 0
    if not accel_used:
        counts[C_ACCEL_REJECTED] += 1
    counts[C_SAMPLES] += 1


@njit(cache=True)
def _run_log(t, gyro, accel, params, window_rows, keep_predictions, q_out, omega_out, cov_out, accel_used,
             gyro_used, accel_d2, q_pred, omega_pred, cov_pred, cross, counts, aux):
    """:func:`_step` over a whole log from a fresh filter, writing each sample's results
    (``counts`` and ``aux``, zero on entry, hold the filter's counters and scalar state at the end).

    ``window_rows``: rows of the detector's buffers (>= the configured window). With
    ``keep_predictions`` the predictions and cross-covariances are written too (for the smoother).
    """
    q = np.array([1.0, 0.0, 0.0, 0.0])
    omega = np.zeros(3)
    cov = np.diag(params[P_INITIAL_COV:P_PROCESS].copy())
    det = np.zeros(DET_SIZE)
    det_gyro = np.zeros((window_rows, 3))
    det_accel = np.zeros((window_rows, 3))
    pq, pw, pc, cr = np.empty(4), np.empty(3), np.empty((6, 6)), np.empty((6, 6))
    for k in range(t.shape[0]):
        _step(q, omega, cov, aux, counts, det, det_gyro, det_accel, pq, pw, pc, cr, params, t[k], gyro[k], accel[k])
        q_out[k] = q
        omega_out[k] = omega
        cov_out[k] = cov
        accel_used[k] = counts[C_ACCEL_USED] != 0
        gyro_used[k] = counts[C_GYRO_USED] != 0
        accel_d2[k] = aux[A_ACCEL_D2]
        if keep_predictions:
            q_pred[k] = pq
            omega_pred[k] = pw
            cov_pred[k] = pc
            cross[k] = cr


@njit(cache=True, parallel=True)
def _run_logs(t, gyro, accel, params, window_rows, smooth, q_out, omega_out, cov_out, accel_used, gyro_used,
              accel_d2, q_pred, omega_pred, cov_pred, cross, counts, aux):
    """:func:`_run_log` (then, with ``smooth``, :func:`rts_smooth`) for K filters at once:
    ``params`` (K, N_PARAMS), arrays with a leading K (the prediction arrays may have one row per
    filter when not smoothing), the filters spread over numba's threads (``NUMBA_NUM_THREADS``)."""
    for j in prange(params.shape[0]):
        _run_log(t, gyro, accel, params[j], window_rows, smooth, q_out[j], omega_out[j], cov_out[j],
                 accel_used[j], gyro_used[j], accel_d2[j], q_pred[j], omega_pred[j], cov_pred[j], cross[j],
                 counts[j], aux[j])
        if smooth and t.shape[0] > 1:
            q_s, omega_s, cov_s = rts_smooth(q_out[j], omega_out[j], cov_out[j], q_pred[j], omega_pred[j],
                                             cov_pred[j], cross[j])
            q_out[j][:] = q_s
            omega_out[j][:] = omega_s
            cov_out[j][:] = cov_s


@njit(cache=True)
def rts_smooth(q_f, omega_f, cov_f, q_p, omega_p, cov_p, cross):
    """Unscented RTS smoother on the manifold (backward pass over a filtered run).

    Inputs per sample ``k`` (T of each): the filtered estimate ``(q_f, omega_f, cov_f)[k]``, the
    prediction into ``k`` ``(q_p, omega_p, cov_p)[k]`` and ``cross[k] = Cov(x_k-1, x_k)``. For
    ``k = T-2 .. 0``::

        G_k   = C_k+1 P-_k+1^-1
        d     = ( log(q-_k+1^-1 q^s_k+1),  omega^s_k+1 - omega-_k+1 )
        q^s_k = q_k * exp((G_k d)[:3]),  omega^s_k = omega_k + (G_k d)[3:]
        P^s_k = P_k + G_k (P^s_k+1 - P-_k+1) G_k^T

    Returns the smoothed ``(q, omega, covariance)``.
    """
    n = q_f.shape[0]
    q_s = q_f.copy()
    omega_s = omega_f.copy()
    cov_s = cov_f.copy()
    for k in range(n - 2, -1, -1):
        pp, low = _make_pd(cov_p[k + 1])
        gain = _chol_solve(low, np.ascontiguousarray(cross[k + 1].T)).T
        d = np.empty(6)
        d[:3] = _qlog(_qmul(_qconj(q_p[k + 1].copy().reshape(1, 4)), q_s[k + 1].copy().reshape(1, 4)))[0]
        d[3:] = omega_s[k + 1] - omega_p[k + 1]
        dx = gain @ d
        qk = _qmul(q_f[k].copy().reshape(1, 4), _qexp(dx[:3].copy().reshape(1, 3)))[0]
        q_s[k] = qk / np.sqrt(np.sum(qk ** 2))
        omega_s[k] = omega_f[k] + dx[3:]
        c = cov_f[k] + gain @ (cov_s[k + 1] - pp) @ gain.T
        c, _ = _make_pd(c)
        cov_s[k] = c
    return q_s, omega_s, cov_s
