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

Beyond the Appendix, and each switchable by ``FilterConfig``: the accelerometer update is gated
against dynamic acceleration (``| |a| - gravity |`` and the innovation's Mahalanobis distance); a
frozen gyroscope (stuck within one count for several samples while the board moves, or longer at a
rate while it rests) is replaced by a zero-rate pseudo measurement and a saturated one is not used;
a gyro bias is estimated from the initial static stretch; a gyro-bias **state** (n = 9: the error
state is (delta, d_omega, d_b), the gyro row measures ``omega + b``, b a random walk); rest
detection with a zero-rate pseudo measurement (:func:`_rest_detect`); the accelerometer low-passed
in an almost inertial frame (:func:`_accel_lowpass`, VQF's idea); and a magnetometer: a heading-only
update with disturbance rejection (:func:`_mag_step`, :func:`_mag_undisturbed`); orientation process
noise that grows with the gyro rate (:func:`_process_diagonal`) and process noise about the world
vertical (the heading, :func:`_predict`); a smoother whose gain is split about the world vertical in
9-D (:func:`_split_about_vertical`), whose 6-D forward pass may measure a zero-phase accelerometer
given from outside (:func:`zero_phase_sweep`). Every kernel works for n = 6 or 9 (the sizes come
from the arrays), so one compiled signature serves both.

The file, in order: the packed layouts; quaternions; small linear algebra; the unscented transform
(sigma points, mean, predict, update); the sensors, each with the measurement rows it contributes
(gyroscope, accelerometer, rest, magnetometer); the step and its loop; the smoother.

One compiled entry, :func:`run_log`, runs :func:`_step` (one sample: all of the above) over a
stretch of samples; ``NUMBA_DISABLE_JIT=1`` runs the very same code as plain numpy, for debugging.
The ROS node calls it once per message with a stretch of one sample (``QuaternionUKF.advance``),
``run_filter`` (the batch mode) once per log, so their outputs agree sample for sample. ``_step``
is inlined into ``run_log`` (``inline="always"``) rather than compiled on its own: numba emits
machine code for every compiled function together with everything it calls, so a separately
compiled step would be compiled twice, alone and inside the loop. The smoother's :func:`rts_smooth`
and :func:`zero_phase_sweep` are the other entries. :func:`separately_compiled` names the kernels
the compile helper process compiles beside the loop (``ukf_orientation_node.core.compile``).

Every ``@njit`` function of the filter lives in this one module: numba's cache keys a compiled
kernel on its own file only, so a kernel calling into another file could run stale code after an
edit there. The Python API (``QuaternionUKF``, ``run_filter``) is in
:mod:`ukf_orientation_node.core.ukf`, the parameters in :mod:`ukf_orientation_node.core.parameters`;
only ``ukf_orientation_node.core`` imports this module.

How the code is written, and why: every kernel is scalar loops over rows and explicit sums, with
no numpy array expressions, no ``@`` (BLAS) and no ``parallel=True``. At 6 x 6 and 12 sigma points
the loops are as fast as the array forms, and they compile several times faster: each array
expression or numpy call is a function numba must type and compile too (compile times:
``benchmarks/results.md``, startup). Kernels release the GIL (``nogil``), so ``run_filters`` runs
filters on Python threads.

Array layouts: sigma points are (2n, 4) quaternions (w, x, y, z) and (2n, n - 3) vectors; the
configuration, scalar state, counters and the frozen-gyro detector's state are flat arrays whose
layouts (:class:`Layout`: :data:`CONFIG`, :data:`STATE`, :data:`COUNTERS`, :data:`DETECTOR`) are
declared once below, so that one compiled signature serves the node's per-sample calls and the batch.
"""
from __future__ import annotations

import math

import numpy as np

from ukf_orientation_node.core._jit import njit

#: Options of every kernel: cached on disk (numba's cache, keyed on this file), GIL released.
JIT = dict(cache=True, nogil=True)
#: :func:`_step`'s: typed and compiled as part of its one caller, :func:`run_log`.
INLINED = dict(JIT, inline="always")


class Layout:
    """Named slots of a packed array, declared once as (name, size) pairs in order: the offsets and
    the array's size are derived. The kernels read the offsets as module constants (``P_*``, ``A_*``,
    ``C_*``, ``DET_*``, each assigned from its layout below; numba freezes them at compile time)."""

    def __init__(self, *fields: tuple[str, int]):
        self.fields = fields
        self._offsets: dict[str, int] = {}
        at = 0
        for name, size in fields:
            if name in self._offsets or size < 1:
                raise ValueError(f"layout: '{name}' twice or of size {size}")
            self._offsets[name] = at
            at += size
        self.size = at

    def offset(self, name: str) -> int:
        """Index of the first slot of ``name``."""
        return self._offsets[name]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.fields)


# ---------------------------------------------------------------------------------------------
# Packed layouts, declared once as (name, size): the offsets below are derived from them
# ---------------------------------------------------------------------------------------------
#: The configuration: :class:`~ukf_orientation_node.core.parameters.FilterConfig`'s fields, by name
#: (:func:`pack_config`); each size is the field's number of values.
CONFIG = Layout(
    ("gravity", 1), ("mean_tolerance", 1), ("mean_max_iterations", 1), ("accel_norm_gate", 1),
    ("accel_mahalanobis_gate", 1), ("frozen_gyro_samples", 1), ("frozen_gyro_tolerance", 1),
    ("frozen_accel_motion", 1), ("frozen_gyro_pseudo_std", 1), ("gyro_saturation", 1),
    ("startup_bias_seconds", 1), ("static_gyro_threshold", 1), ("static_accel_threshold", 1), ("max_dt", 1),
    ("initial_covariance", 6), ("process_noise", 6), ("measurement_noise", 6), ("gyro_bias_noise", 1),
    ("initial_gyro_bias_std", 1), ("accel_lowpass_seconds", 1), ("accel_lowpass_noise", 1), ("rest_seconds", 1),
    ("rest_gyro_threshold", 1), ("rest_accel_threshold", 1), ("rest_rate_std", 1), ("mag_heading_noise", 1),
    ("mag_norm_tolerance", 1), ("mag_dip_tolerance", 1), ("mag_rejection_seconds", 1),
    ("mag_reference_seconds", 1), ("declination", 1), ("mag_hard_iron", 3), ("mag_soft_iron", 9),
    ("mag_heading_gate", 1), ("max_angular_rate", 1), ("max_acceleration", 1), ("constant_dt", 1),
    ("max_stamp_jump", 1), ("rate_orientation_noise", 1), ("heading_process_noise", 1),
    ("accel_lowpass_estimate_frame", 1), ("frozen_gyro_still_samples", 1), ("accel_decouple_heading", 1),
)
#: Fields of FilterConfig that are not packed, and where they act instead.
UNPACKED = {"gyro_bias_estimation": "the state's size (QuaternionUKF)",
            "smoother_noise_scale": "FilterConfig.offline()",
            "smoother_accel_lowpass_seconds": "FilterConfig.offline()",
            "smoother_accel_lowpass_noise": "FilterConfig.offline()",
            "smoother_zero_phase_seconds": "FilterConfig.offline(), ukf.run_smoother",
            "smoother_zero_phase_noise": "FilterConfig.offline()",
            "smoother_decouple_heading": "rts_smooth's decouple (QuaternionUKF.smoother_decouples)"}
P_GRAVITY = CONFIG.offset("gravity")
P_MEAN_TOL = CONFIG.offset("mean_tolerance")
P_MEAN_ITER = CONFIG.offset("mean_max_iterations")
P_NORM_GATE = CONFIG.offset("accel_norm_gate")
P_MAHALANOBIS_GATE = CONFIG.offset("accel_mahalanobis_gate")
P_FROZEN_WINDOW = CONFIG.offset("frozen_gyro_samples")
P_FROZEN_TOL = CONFIG.offset("frozen_gyro_tolerance")
P_FROZEN_MOTION = CONFIG.offset("frozen_accel_motion")
P_PSEUDO_STD = CONFIG.offset("frozen_gyro_pseudo_std")
P_FROZEN_STILL = CONFIG.offset("frozen_gyro_still_samples")
P_SATURATION = CONFIG.offset("gyro_saturation")
P_STARTUP_SECONDS = CONFIG.offset("startup_bias_seconds")
P_STATIC_GYRO = CONFIG.offset("static_gyro_threshold")
P_STATIC_ACCEL = CONFIG.offset("static_accel_threshold")
P_MAX_DT = CONFIG.offset("max_dt")
P_INITIAL_COV = CONFIG.offset("initial_covariance")
P_PROCESS = CONFIG.offset("process_noise")
P_MEASUREMENT = CONFIG.offset("measurement_noise")
P_BIAS_NOISE = CONFIG.offset("gyro_bias_noise")
P_BIAS_STD = CONFIG.offset("initial_gyro_bias_std")
P_LOWPASS = CONFIG.offset("accel_lowpass_seconds")
P_LOWPASS_NOISE = CONFIG.offset("accel_lowpass_noise")
P_LOWPASS_ESTIMATE_FRAME = CONFIG.offset("accel_lowpass_estimate_frame")
P_ACCEL_DECOUPLE = CONFIG.offset("accel_decouple_heading")
P_REST_SECONDS = CONFIG.offset("rest_seconds")
P_REST_GYRO = CONFIG.offset("rest_gyro_threshold")
P_REST_ACCEL = CONFIG.offset("rest_accel_threshold")
P_REST_STD = CONFIG.offset("rest_rate_std")
P_MAG_NOISE = CONFIG.offset("mag_heading_noise")
P_MAG_NORM_TOL = CONFIG.offset("mag_norm_tolerance")
P_MAG_DIP_TOL = CONFIG.offset("mag_dip_tolerance")
P_MAG_REJECT_SECONDS = CONFIG.offset("mag_rejection_seconds")
P_MAG_REF_SECONDS = CONFIG.offset("mag_reference_seconds")
P_DECLINATION = CONFIG.offset("declination")
P_MAG_HARD = CONFIG.offset("mag_hard_iron")
P_MAG_SOFT = CONFIG.offset("mag_soft_iron")
P_MAG_GATE = CONFIG.offset("mag_heading_gate")
P_MAX_RATE = CONFIG.offset("max_angular_rate")
P_MAX_ACCEL = CONFIG.offset("max_acceleration")
P_CONSTANT_DT = CONFIG.offset("constant_dt")
P_MAX_STAMP_JUMP = CONFIG.offset("max_stamp_jump")
P_RATE_ROT_NOISE = CONFIG.offset("rate_orientation_noise")
P_HEADING_NOISE = CONFIG.offset("heading_process_noise")
N_PARAMS = CONFIG.size

#: The filter's scalar state (besides q, v and the covariance).
STATE = Layout(
    ("t", 1),                           # time of the last sample, s
    ("t0", 1),                          # time of the first sample, s
    ("initialized", 1),                 # 1 once the first sample set the attitude
    ("startup_done", 1),                # 1 once the start-up stretch ended
    ("static_n", 1),                    # static samples of the start-up stretch
    ("gyro_bias", 3),                   # fixed gyro bias (without the bias state), rad/s
    ("sum_gyro", 3),                    # start-up sums: gyro, rad/s
    ("sum_accel", 3),                   # accelerometer, m/s^2
    ("accel_d2", 1),                    # the last accelerometer innovation's squared Mahalanobis distance
    ("lp_init", 1),                     # accelerometer low-pass: started
    ("lp_q", 4),                        # its almost inertial frame (w, x, y, z)
    ("lp_accel", 3),                    # the low-passed specific force in that frame, m/s^2
    ("rest_gyro", 3),                   # rest detector: low-passed gyro, rad/s
    ("rest_accel", 3),                  # low-passed accelerometer, m/s^2
    ("quiet_seconds", 1),               # time the samples have been quiet, s
    ("mag_init", 1),                    # magnetometer: reference learned
    ("mag_norm", 1),                    # reference norm, T
    ("mag_dip", 1),                     # reference dip, rad
    ("mag_disturbed_seconds", 1),       # disturbance account, s
    ("mag_quiet_seconds", 1),           # time the field has agreed, s
    ("mag_cand_norm", 1),               # candidate reference norm, T
    ("mag_cand_dip", 1),                # candidate dip, rad
    ("mag_cand_seconds", 1),            # time the candidate has been steady, s
    ("lp_seconds", 1),                  # accelerometer low-pass: time since it (re)started, s
    ("mag_gated_seconds", 1),           # magnetometer: the heading gate's account, s
    ("last_stamp", 1),                  # input rules: the last used sample's stamp, s
    ("last_received", 1),               # its receive time, s (NaN: unknown)
    ("time_offset", 1),                 # filter time minus stamp (non-zero after stamps that did not advance)
    ("typical_dt", 1),                  # the typical step, s (what a gap is longer than)
    ("lp_estimate_frame", 1),           # accelerometer low-pass: 1 while in the estimate's frame
)
A_T = STATE.offset("t")
A_T0 = STATE.offset("t0")
A_INITIALIZED = STATE.offset("initialized")
A_STARTUP_DONE = STATE.offset("startup_done")
A_STATIC_N = STATE.offset("static_n")
A_GYRO_BIAS = STATE.offset("gyro_bias")
A_SUM_GYRO = STATE.offset("sum_gyro")
A_SUM_ACCEL = STATE.offset("sum_accel")
A_ACCEL_D2 = STATE.offset("accel_d2")
A_LP_INIT = STATE.offset("lp_init")
A_LP_Q = STATE.offset("lp_q")
A_LP_ACCEL = STATE.offset("lp_accel")
A_LP_ESTIMATE_FRAME = STATE.offset("lp_estimate_frame")
A_REST_GYRO = STATE.offset("rest_gyro")
A_REST_ACCEL = STATE.offset("rest_accel")
A_QUIET_SECONDS = STATE.offset("quiet_seconds")
A_MAG_INIT = STATE.offset("mag_init")
A_MAG_NORM = STATE.offset("mag_norm")
A_MAG_DIP = STATE.offset("mag_dip")
A_MAG_DISTURBED_SECONDS = STATE.offset("mag_disturbed_seconds")
A_MAG_QUIET_SECONDS = STATE.offset("mag_quiet_seconds")
A_MAG_CAND_NORM = STATE.offset("mag_cand_norm")
A_MAG_CAND_DIP = STATE.offset("mag_cand_dip")
A_MAG_CAND_SECONDS = STATE.offset("mag_cand_seconds")
A_LP_SECONDS = STATE.offset("lp_seconds")
A_MAG_GATED_SECONDS = STATE.offset("mag_gated_seconds")
A_LAST_STAMP = STATE.offset("last_stamp")
A_LAST_RECEIVED = STATE.offset("last_received")
A_TIME_OFFSET = STATE.offset("time_offset")
A_TYPICAL_DT = STATE.offset("typical_dt")
N_AUX = STATE.size

#: The counters (int64), the last step's flags included.
COUNTERS = Layout(
    ("samples", 1), ("accel_rejected", 1), ("frozen_samples", 1), ("frozen_episodes", 1), ("saturated", 1),
    ("clamped", 1), ("mean_iterations", 1), ("accel_used", 1), ("gyro_used", 1), ("rest_samples", 1),
    ("at_rest", 1), ("mag_samples", 1), ("mag_used", 1), ("mag_rejected", 1), ("mag_recoveries", 1),
    ("outcome", 1), ("dropped_nonfinite", 1), ("dropped_out_of_range", 1), ("dropped_out_of_order", 1),
    ("dropped_repeated_stamp", 1), ("stamps_not_advancing", 1), ("time_jump_resets", 1), ("state_resets", 1),
)
C_SAMPLES = COUNTERS.offset("samples")
C_ACCEL_REJECTED = COUNTERS.offset("accel_rejected")
C_FROZEN_SAMPLES = COUNTERS.offset("frozen_samples")
C_FROZEN_EPISODES = COUNTERS.offset("frozen_episodes")
C_SATURATED = COUNTERS.offset("saturated")
C_CLAMPED = COUNTERS.offset("clamped")
C_MEAN_ITERATIONS = COUNTERS.offset("mean_iterations")
C_ACCEL_USED = COUNTERS.offset("accel_used")
C_GYRO_USED = COUNTERS.offset("gyro_used")
C_REST_SAMPLES = COUNTERS.offset("rest_samples")
C_AT_REST = COUNTERS.offset("at_rest")
C_MAG_SAMPLES = COUNTERS.offset("mag_samples")
C_MAG_USED = COUNTERS.offset("mag_used")
C_MAG_REJECTED = COUNTERS.offset("mag_rejected")
C_MAG_RECOVERIES = COUNTERS.offset("mag_recoveries")
C_OUTCOME = COUNTERS.offset("outcome")
C_DROPPED_NONFINITE = COUNTERS.offset("dropped_nonfinite")
C_DROPPED_RANGE = COUNTERS.offset("dropped_out_of_range")
C_DROPPED_ORDER = COUNTERS.offset("dropped_out_of_order")
C_DROPPED_REPEATED = COUNTERS.offset("dropped_repeated_stamp")
C_NOT_ADVANCING = COUNTERS.offset("stamps_not_advancing")
C_TIME_JUMPS = COUNTERS.offset("time_jump_resets")
C_STATE_RESETS = COUNTERS.offset("state_resets")
N_COUNTS = COUNTERS.size

#: What the input rules (:func:`_admit`) did with a sample: used (its stamp; the receive time's
#: spacing, its stamp not having advanced; first after the filter restarted on a time jump, or
#: after :func:`_step` found its state not finite), or
#: dropped (a non-finite value; a value beyond max_angular_rate / max_acceleration; a stamp older
#: than the last; a repeated stamp without a receive time that advanced).
(USED, USED_RECEIVE_SPACING, USED_AFTER_RESTART, DROPPED_NONFINITE, DROPPED_OUT_OF_RANGE, DROPPED_OUT_OF_ORDER,
 DROPPED_REPEATED_STAMP) = range(7)
#: A step longer than this many typical steps (and than max_dt) is a gap in the input.
GAP_STEPS = 5.0
#: How fast the typical step follows longer steps (it follows shorter ones at once).
TYPICAL_DT_GAIN = 0.01

#: The detector's scalar state (one float array, so the compiled filter step can own it): the sample
#: count, the frozen flag, the episode count, the stuck value (x, y, z), and the current run of readings
#: within the tolerance: its length (samples) and its lowest and highest reading per axis.
DETECTOR = Layout(("count", 1), ("frozen", 1), ("episodes", 1), ("stuck", 3), ("run", 1), ("run_lo", 3),
                  ("run_hi", 3))
DET_COUNT = DETECTOR.offset("count")
DET_FROZEN = DETECTOR.offset("frozen")
DET_EPISODES = DETECTOR.offset("episodes")
DET_STUCK = DETECTOR.offset("stuck")
DET_RUN = DETECTOR.offset("run")
DET_RUN_LO = DETECTOR.offset("run_lo")
DET_RUN_HI = DETECTOR.offset("run_hi")
DET_SIZE = DETECTOR.size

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

#: Rows of the measurement vector z (9): accelerometer, gyroscope (model omega + bias), and a
#: zero-rate pseudo measurement of omega itself (at rest, or replacing a frozen gyro).
Z_ACCEL, Z_GYRO, Z_RATE = 0, 3, 6
N_Z = 9
#: Which row groups of z a step uses (the ``rows`` flags of :func:`_update`): one per sensor.
ROW_ACCEL, ROW_GYRO, ROW_RATE = 0, 1, 2


def pack_config(cfg) -> np.ndarray:
    """A :class:`~ukf_orientation_node.core.parameters.FilterConfig` as the flat array the kernels
    read: each field of :data:`CONFIG` at its offset."""
    p = np.empty(N_PARAMS)
    for name, size in CONFIG.fields:
        at = CONFIG.offset(name)
        p[at:at + size] = getattr(cfg, name)
    return p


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
def _norm3(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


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
def _vertical_in_body(q):
    """The world vertical in the body frame of one unit quaternion (w, x, y, z): the third row of R(q)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    u = np.empty(3)
    u[0] = 2.0 * (x * z - w * y)
    u[1] = 2.0 * (y * z + w * x)
    u[2] = 1.0 - 2.0 * (x * x + y * y)
    return u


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
def attitude_from_accel(accel, yaw):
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
# The unscented transform on the manifold: sigma points, mean, predict, update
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
def _process_diagonal(params, n, rate):
    """Process noise densities of the n error states: orientation, rate, then (n = 9) the gyro
    bias random walk ``gyro_bias_noise``. The orientation's grows with the gyro ``rate`` (rad/s,
    the bias-corrected gyro): ``+ rate_orientation_noise |rate|^2`` (gyro scale-factor,
    misalignment and timing errors make an orientation error proportional to the rate)."""
    out = np.empty(n)
    extra = params[P_RATE_ROT_NOISE] * (rate[0] * rate[0] + rate[1] * rate[1] + rate[2] * rate[2])
    for i in range(n):
        out[i] = params[P_PROCESS + i] if i < 6 else params[P_BIAS_NOISE]
        if i < 3:
            out[i] += extra
    return out


@njit(**JIT)
def _predict(q, v, cov, process_diag, dt, tol, max_iter, vertical_var):
    """Time update: returns (q-, v-, P-, C, gradient-descent iterations)::

        S = P + R dt (+ vertical_var u u^T on the orientation block, u: the world vertical in the
                      body frame; the step passes heading_process_noise dt)
        X_i = sigma points of (q, v, S)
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
    if vertical_var > 0.0:
        u = _vertical_in_body(q)
        for i in range(3):
            for j in range(3):
                s[i, j] += vertical_var * u[i] * u[j]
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


@njit(**JIT)
def _update(q, v, cov, z, noise, rows, params, decouple):
    """Measurement update with the row groups of z = (accel, gyro, rate) that ``rows`` (3 flags,
    ``ROW_*``) switch on, ``noise`` their variances (9)::

        Z_i = (R(X_i.q)^T [0, 0, g],  X_i.omega + X_i.bias,  X_i.omega)
        Szz = cov(Z) + Q;  Sxz = mean W_i (Z_i - zbar)^T;  K = Sxz Szz^-1;  d = K (z - zbar)
        q+ = q- exp(d[:3]);  v+ = v- + d[3:];  P+ = P- - K Szz K^T

    (without the bias state the gyro row's model is X_i.omega: ``z`` then holds the gyro minus
    the start-up bias). With ``decouple`` (9-D, where a magnetometer owns the heading, and 6-D with
    ``accel_decouple_heading``) the rotation part of the accelerometer's gain columns is projected
    off the world vertical, so the accelerometer corrects inclination only (gravity holds no
    heading; through the tilt-heading correlations of P it would turn the heading), while the gyro
    and rate rows keep their full gain (their heading corrections are the gyro's own), and
    ``P+ = P - K Sxz^T - Sxz K^T + K Szz K^T`` (exact for that gain); the same formula when
    ``accel_bias`` is false: the accelerometer rows then do not correct the bias (its gain rows are
    zero; a low-passed accelerometer's errors are correlated over its time constant and would teach
    the bias a drift that feeds back into the inertial frame). The accelerometer rows
    are dropped when the squared Mahalanobis distance of their innovation exceeds
    ``accel_mahalanobis_gate``. Returns (q+, v+, P+, accel_used, accel_d2):
    accel_d2 is that distance (NaN when the accelerometer was not offered).
    """
    use_accel, use_gyro, use_rate = rows[ROW_ACCEL], rows[ROW_GYRO], rows[ROW_RATE]
    gravity, mahalanobis_gate = params[P_GRAVITY], params[P_MAHALANOBIS_GATE]
    accel_bias = params[P_LOWPASS] <= 0.0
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
            saa[k, k] += noise[Z_ACCEL + k]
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
        szz[j, j] += noise[rows[j]]
    sxz = _mean_outer(dev, zc_used)
    szz, lowz = _make_pd(szz)
    gain = _gain(sxz, lowz)
    modified = use_accel and (decouple or (not accel_bias and n > 6))
    if decouple and use_accel:
        r = rotation_matrix(q)
        for j in range(3):                  # the accelerometer's columns come first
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
# Gyroscope: saturation, the frozen-gyro detector (core.faults.FrozenGyroDetector wraps it), its rows
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _gyro_saturated(gyro, saturation):
    """Whether a component of the gyro sample reaches ``saturation`` rad/s (its range)."""
    return abs(gyro[0]) >= saturation or abs(gyro[1]) >= saturation or abs(gyro[2]) >= saturation


@njit(**JIT)
def frozen_gyro_update(det, gyro_window, accel_window, gyro, accel, window, tolerance, accel_motion,
                       still_samples, still_rate):
    """One step of the frozen-gyro detector (``ukf_orientation_node.core.faults.FrozenGyroDetector``), in place.

    ``det`` (``DET_SIZE``) holds the sample count, the frozen flag, the episode count, the stuck
    value and (with the still rule) the current run of readings within ``tolerance``; ``gyro_window``/``accel_window``
    (>= ``window`` rows, 3 columns) the last samples. An episode starts when the last ``window``
    gyro readings are within ``tolerance`` peak to peak while the accelerometer moves by
    ``accel_motion`` or more, or (``still_samples`` > 0) when the run has lasted ``still_samples``
    at a reading whose norm is ``still_rate`` or more (a gyro stuck at a rate it cannot hold while
    the accelerometer is still); it ends with the first reading farther than ``tolerance`` from
    the stuck value. Returns True while the gyro is judged frozen (always False with ``window`` 0).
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
    if still_samples > 0:
        # the run: consecutive readings within the tolerance peak to peak on every axis
        in_run = det[DET_RUN] > 0.0
        for k in range(3):
            if max(det[DET_RUN_HI + k], gyro[k]) - min(det[DET_RUN_LO + k], gyro[k]) > tolerance:
                in_run = False
        for k in range(3):
            det[DET_RUN_LO + k] = min(det[DET_RUN_LO + k], gyro[k]) if in_run else gyro[k]
            det[DET_RUN_HI + k] = max(det[DET_RUN_HI + k], gyro[k]) if in_run else gyro[k]
        det[DET_RUN] = det[DET_RUN] + 1.0 if in_run else 1.0
    else:
        det[DET_RUN] = 0.0                  # switched on later, the run starts afresh
    if det[DET_FROZEN] != 0.0:
        for k in range(3):
            if abs(gyro[k] - det[DET_STUCK + k]) > tolerance:
                det[DET_FROZEN] = 0.0
        return det[DET_FROZEN] != 0.0
    if n >= window:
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
            return True
    if still_samples > 0 and det[DET_RUN] >= still_samples:
        rate2 = 0.0
        for k in range(3):
            rate2 += (0.5 * (det[DET_RUN_LO + k] + det[DET_RUN_HI + k])) ** 2
        if rate2 >= still_rate * still_rate:
            det[DET_FROZEN] = 1.0
            det[DET_EPISODES] += 1.0
            for k in range(3):
                det[DET_STUCK + k] = 0.5 * (det[DET_RUN_LO + k] + det[DET_RUN_HI + k])
    return det[DET_FROZEN] != 0.0


@njit(**JIT)
def _frozen_gyro(det, det_gyro, det_accel, counts, params, gyro, accel):
    """The frozen-gyro detector on this sample (``frozen_gyro_samples`` 0: off), counted."""
    frozen = frozen_gyro_update(det, det_gyro, det_accel, gyro, accel, int(params[P_FROZEN_WINDOW]),
                                params[P_FROZEN_TOL], params[P_FROZEN_MOTION], int(params[P_FROZEN_STILL]),
                                params[P_STATIC_GYRO])
    if frozen:
        counts[C_FROZEN_SAMPLES] += 1
    counts[C_FROZEN_EPISODES] = int(det[DET_EPISODES])
    return frozen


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
def _gyro_rows(z, noise, aux, params, gyro, dt_noise):
    """The gyroscope's rows of ``z``: the reading minus the start-up bias (without the bias state;
    with it the fixed bias is zero), rad/s, and their variance, density / dt
    (``measurement_noise[3:]``)."""
    for k in range(3):
        z[Z_GYRO + k] = gyro[k] - aux[A_GYRO_BIAS + k]
        noise[Z_GYRO + k] = params[P_MEASUREMENT + 3 + k] / dt_noise


# ---------------------------------------------------------------------------------------------
# Rest: the detector and the zero-rate rows
# ---------------------------------------------------------------------------------------------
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
def _rate_rows(z, noise, params, frozen, at_rest):
    """The zero-rate rows of ``z``: a pseudo measurement omega = 0 that replaces a ``frozen`` (not
    saturated) gyro (std ``frozen_gyro_pseudo_std``; inf: unused) and holds the rate ``at_rest``
    (std ``rest_rate_std``; inf: unused). Returns whether the rows are used."""
    rate_var = math.inf
    pseudo_std = params[P_PSEUDO_STD]
    if frozen and math.isfinite(pseudo_std):
        rate_var = pseudo_std * pseudo_std
    if at_rest and math.isfinite(params[P_REST_STD]):
        rate_var = min(rate_var, params[P_REST_STD] ** 2)
    for k in range(3):
        z[Z_RATE + k] = 0.0
        noise[Z_RATE + k] = rate_var
    return math.isfinite(rate_var)


# ---------------------------------------------------------------------------------------------
# Accelerometer: the low-pass in an almost inertial frame and its rows
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _lowpass_gain(dt, tau, elapsed):
    """Gain of one step of ``dt`` s of a first-order low-pass with time constant ``tau`` s that
    started ``elapsed`` s ago (this step included): ``1 - exp(-dt / tau)``, but at least the
    running mean's ``dt / elapsed``, so its first ``tau`` seconds do not linger on the first sample."""
    return max(1.0 - math.exp(-dt / tau), dt / max(elapsed, 1e-12))


@njit(**JIT)
def _accel_lowpass(aux, q, rate, dt, accel, tau, estimate_frame, restart):
    """The accelerometer low-passed in an almost inertial frame (VQF, Laidig & Seel 2023): the
    specific force is rotated into a frame ``I`` that follows the body's rotation, low-passed there
    with time constant ``tau`` s (first order; gravity is constant in ``I`` and passes, the body's
    own accelerations average out) and rotated back into the body frame. ``tau`` 0: the raw
    accelerometer.

    The frame ``I`` (body to ``I``, w, x, y, z) moves by the bias-corrected gyro ``rate`` (rad/s:
    the raw rate, not the filter's smoothed one, so quick turns and taps are followed at once)
    over each step, ``q_I <- q_I exp(rate dt)``: from its own last value (VQF's gyro-integrated
    frame), or, with ``estimate_frame``, from the filter's estimate ``q`` of the last step (the
    world frame, ENU). A gyro-integrated frame drifts with the gyro's scale and misalignment
    errors, and the low-pass lags that drift by ``tau`` (a tilt error of drift rate x ``tau`` in
    sustained rotation); the estimate's frame is held to gravity by the filter, so only its
    error's change over ``tau`` remains (``benchmarks/estimator_round2.md``).

    A gap (``restart``) or a change into the estimate's frame (the parameter set at run time) starts
    the filter over at the current sample (out of it, at the first magnetometer heading or by the
    parameter, the gyro-integrated frame continues from the last frame); for its first ``tau``
    seconds it is the running mean (gain ``dt / elapsed``), so the first samples do not linger."""
    out = np.empty(3)
    if tau <= 0.0:
        _set1(out, accel)
        return out
    frame = np.empty((1, 4))
    # into the estimate's frame the low-passed vector must start over; out of it, the gyro-integrated
    # frame simply continues from the last frame (the vector is held in its coordinates)
    switched_in = estimate_frame and aux[A_LP_ESTIMATE_FRAME] == 0.0
    aux[A_LP_ESTIMATE_FRAME] = 1.0 if estimate_frame else 0.0
    start = aux[A_LP_INIT] == 0.0 or restart or switched_in
    if start:
        frame[0, 0], frame[0, 1], frame[0, 2], frame[0, 3] = 1.0, 0.0, 0.0, 0.0
        if estimate_frame:
            _set1(frame[0], q)
        aux[A_LP_INIT] = 1.0
        aux[A_LP_SECONDS] = 0.0
        alpha = 1.0
    else:
        turn = np.empty((1, 3))
        for k in range(4):
            frame[0, k] = q[k] if estimate_frame else aux[A_LP_Q + k]
        for k in range(3):
            turn[0, k] = rate[k] * dt
        frame = _row(_normalized(_qmul(frame, _qexp(turn))[0]))
        aux[A_LP_SECONDS] += dt
        alpha = _lowpass_gain(dt, tau, aux[A_LP_SECONDS])
    r = rotation_matrix(frame[0])
    for i in range(3):
        a_i = r[i, 0] * accel[0] + r[i, 1] * accel[1] + r[i, 2] * accel[2]
        aux[A_LP_ACCEL + i] = a_i if start else aux[A_LP_ACCEL + i] + alpha * (a_i - aux[A_LP_ACCEL + i])
    for k in range(4):
        aux[A_LP_Q + k] = frame[0, k]
    for i in range(3):
        out[i] = (r[0, i] * aux[A_LP_ACCEL] + r[1, i] * aux[A_LP_ACCEL + 1] + r[2, i] * aux[A_LP_ACCEL + 2])
    return out


@njit(**JIT)
def _accel_rows(z, noise, params, accel, accel_norm, dt_noise):
    """The accelerometer's rows of ``z``: ``accel`` (the low-passed specific force, or the raw one
    without the low-pass), m/s^2, and their variance, density / dt (``accel_lowpass_noise`` for the
    low-passed one, else ``measurement_noise[:3]``). Returns whether the sample may be used: the
    raw reading's norm ``accel_norm`` is within ``accel_norm_gate`` of gravity.

    Noise *densities* (variance times seconds) make a sensor at any rate weigh the same per second
    of data."""
    lowpassed = params[P_LOWPASS] > 0.0
    for k in range(3):
        z[Z_ACCEL + k] = accel[k]
        noise[Z_ACCEL + k] = (params[P_LOWPASS_NOISE] if lowpassed else params[P_MEASUREMENT + k]) / dt_noise
    return abs(accel_norm - params[P_GRAVITY]) <= params[P_NORM_GATE]


#: :func:`zero_phase_sweep`'s carried state: the low-passed vector (3), seconds since its start,
#: the last used sample's stamp, and whether it has started.
SWEEP_STATE = 6


@njit(**JIT)
def zero_phase_sweep(t, q, x, used, tau, state, backward, out):
    """One sweep of the smoother's zero-phase accelerometer low-pass (VQF's offline variant low-passes
    forward and backward in an almost inertial frame; here the frame is the **world**, through the
    online filter's estimate ``q`` (T, 4; w, x, y, z, body to world), whose slow errors cancel on
    the way out and back): a first-order low-pass with time constant ``tau`` s over the samples
    ``used`` (T,) of a window, carrying ``state`` (:data:`SWEEP_STATE`) from window to window.

    Forward (``backward`` false): ``x`` the body-frame specific force (T, 3), m/s^2; ``out`` its
    world-frame low-pass ``R(q) x``. Backward, over the windows from the end of the log: ``x`` the
    forward sweep's output; ``out`` its low-pass in reverse time rotated back into the body frame,
    ``R(q)^T y``: together a symmetric (zero-phase) filter of the world-frame specific force, in
    which gravity passes and the body's own accelerations average out. Each sweep starts as the
    running mean (gain ``dt / elapsed`` for its first ``tau`` s, like :func:`_accel_lowpass`); a
    gap of ``dt`` forgets with its gain ``1 - exp(-dt / tau)`` (gravity is the same in the world
    frame across it). Unused rows of ``out`` are NaN."""
    n = t.shape[0]
    for j in range(n):
        k = n - 1 - j if backward else j
        if not used[k]:
            for i in range(3):
                out[k, i] = np.nan
            continue
        r = rotation_matrix(q[k])
        v = np.empty(3)
        for i in range(3):
            v[i] = x[k, i] if backward else r[i, 0] * x[k, 0] + r[i, 1] * x[k, 1] + r[i, 2] * x[k, 2]
        if state[5] == 0.0:
            for i in range(3):
                state[i] = v[i]
            state[3] = 0.0
            state[5] = 1.0
        else:
            dt = abs(t[k] - state[4])
            state[3] += dt
            alpha = _lowpass_gain(dt, tau, state[3])
            for i in range(3):
                state[i] += alpha * (v[i] - state[i])
        state[4] = t[k]
        for i in range(3):
            out[k, i] = (r[0, i] * state[0] + r[1, i] * state[1] + r[2, i] * state[2]) if backward else state[i]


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


# ---------------------------------------------------------------------------------------------
# The step: start-up, the sensors' rows, predict, update; the loop over a stretch of samples
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def initial_covariance(q, diagonal, n, bias_std):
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
def _initialise(q, v, cov, aux, params, t, accel):
    """First sample: attitude from the accelerometer (heading 0: it defines the world yaw), zero
    rate and bias, P_0 from ``initial_covariance``; the start-up stretch begins."""
    _set1(q, attitude_from_accel(accel, 0.0))
    for k in range(v.shape[0]):
        v[k] = 0.0
    _set2(cov, initial_covariance(q, params[P_INITIAL_COV:P_PROCESS], cov.shape[0], params[P_BIAS_STD]))
    aux[A_T] = t
    aux[A_T0] = t
    aux[A_INITIALIZED] = 1.0
    aux[A_STARTUP_DONE] = 1.0 if params[P_STARTUP_SECONDS] <= 0.0 else 0.0


@njit(**JIT)
def _time_step(aux, counts, t, max_dt):
    """Seconds since the last sample and whether it was a gap: a step longer than
    :func:`_gap_bound` is bridged with that bound (counted as clamped). The typical step follows
    shorter steps at once and longer ones slowly (``TYPICAL_DT_GAIN``), gaps not at all, so an IMU
    at any rate (5 Hz as well as 1 kHz) is integrated whole."""
    dt = t - aux[A_T]
    typical = aux[A_TYPICAL_DT]
    if dt > 0.0 and (typical == 0.0 or dt < typical):
        aux[A_TYPICAL_DT] = dt
    bound = _gap_bound(aux, max_dt)
    gap = dt > bound
    if gap:
        dt = bound
        counts[C_CLAMPED] += 1
    elif dt > typical > 0.0:
        aux[A_TYPICAL_DT] += TYPICAL_DT_GAIN * (dt - typical)
    aux[A_T] = t
    return dt, gap


@njit(**JIT)
def _gap_bound(aux, max_dt):
    """The longest step that is no gap, s: ``max_dt``, or ``GAP_STEPS`` typical steps of a slower IMU."""
    return max(max_dt, GAP_STEPS * aux[A_TYPICAL_DT])


#: Largest |gyro| (rad/s) or |accel| (m/s^2) component used even with the range checks off (``inf``):
#: no sensor reads it, and beyond it the filter's squares and sums lose all precision or overflow.
INPUT_CEILING = 1.0e6


@njit(**JIT)
def _admit(aux, counts, params, stamp, received, gyro, accel):
    """The input rules, the same for the node and the batch: whether this sample (``stamp`` and
    ``received`` s, NaN: receive time unknown; ``gyro`` rad/s, ``accel`` m/s^2) is used, and at
    which filter time. Returns (outcome, t): ``outcome`` one of ``USED``.. ``DROPPED_*`` (counted).

    * a non-finite value or stamp (NaN: a stamp no ROS time can be, nanosec >= 1e9), or a component
      beyond ``max_angular_rate`` / ``max_acceleration``: dropped;
    * ``constant_dt`` > 0: the stamps are ignored, every step is ``constant_dt`` (imu_tools' rule);
    * a stamp more than ``max_stamp_jump`` ahead of the last, or behind it by more than a gap
      (:func:`_gap_bound`): the source's clock jumped (set after boot, a looped replay, a restart):
      the filter restarts from this sample;
    * a stamp a little behind the last: dropped (out of order);
    * a stamp equal to the last (a driver that sends zero or repeated stamps): the receive time's
      spacing is used where it advanced, else the sample is dropped;
    * else: used at its stamp (plus the offset that stamps which did not advance left)."""
    finite = math.isfinite(stamp)
    for k in range(3):
        finite = finite and math.isfinite(gyro[k]) and math.isfinite(accel[k])
    if not finite:
        counts[C_DROPPED_NONFINITE] += 1
        return DROPPED_NONFINITE, 0.0
    if max(abs(gyro[0]), abs(gyro[1]), abs(gyro[2])) > min(params[P_MAX_RATE], INPUT_CEILING) or \
            max(abs(accel[0]), abs(accel[1]), abs(accel[2])) > min(params[P_MAX_ACCEL], INPUT_CEILING):
        counts[C_DROPPED_RANGE] += 1
        return DROPPED_OUT_OF_RANGE, 0.0
    if aux[A_INITIALIZED] == 0.0:
        aux[A_LAST_STAMP], aux[A_LAST_RECEIVED], aux[A_TIME_OFFSET] = stamp, received, 0.0
        return USED, stamp
    if params[P_CONSTANT_DT] > 0.0:
        aux[A_LAST_STAMP], aux[A_LAST_RECEIVED] = stamp, received
        return USED, aux[A_T] + params[P_CONSTANT_DT]
    step = stamp - aux[A_LAST_STAMP]
    if step > params[P_MAX_STAMP_JUMP] or step < -_gap_bound(aux, params[P_MAX_DT]):
        counts[C_TIME_JUMPS] += 1
        return USED_AFTER_RESTART, stamp
    if step < 0.0:
        counts[C_DROPPED_ORDER] += 1
        return DROPPED_OUT_OF_ORDER, 0.0
    if step == 0.0:
        if received > aux[A_LAST_RECEIVED]:       # False for NaN: no receive time to go by
            t = aux[A_T] + (received - aux[A_LAST_RECEIVED])
            aux[A_TIME_OFFSET] = t - stamp
            aux[A_LAST_RECEIVED] = received
            counts[C_NOT_ADVANCING] += 1
            return USED_RECEIVE_SPACING, t
        counts[C_DROPPED_REPEATED] += 1
        return DROPPED_REPEATED_STAMP, 0.0
    aux[A_LAST_STAMP], aux[A_LAST_RECEIVED] = stamp, received
    return USED, stamp + aux[A_TIME_OFFSET]


@njit(**JIT)
def _restart(aux, counts, det, stamp, received):
    """Forget the estimate (a time jump): the next step initialises from its accelerometer; the
    counters and the frozen-gyro detector's episode count are kept."""
    for i in range(aux.shape[0]):
        aux[i] = 0.0
    aux[A_ACCEL_D2] = math.nan
    aux[A_LAST_STAMP], aux[A_LAST_RECEIVED] = stamp, received
    episodes = det[DET_EPISODES]
    for i in range(det.shape[0]):
        det[i] = 0.0
    det[DET_EPISODES] = episodes


@njit(**JIT)
def _state_finite(q, v, cov):
    """Whether every number of the estimate (q, v, cov) is finite."""
    total = 0.0
    for k in range(4):
        total += q[k]
    for k in range(v.shape[0]):
        total += v[k]
    for i in range(cov.shape[0]):
        for j in range(cov.shape[1]):
            total += cov[i, j]
    return math.isfinite(total)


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
            _set1(q, attitude_from_accel(mean_accel, _yaw(q)))


@njit(**INLINED)
def _step(state, prediction, params, stamp, received, gyro, accel, accel_lowpassed, mag):
    """Process one IMU sample in place (see ``QuaternionUKF.step``); inlined into :func:`run_log`
    (never called from Python: that would compile it a second time).

    ``state`` = (q (4,), v (3,) = omega or (6,) = (omega, gyro bias), cov (n, n) with n = 3 +
    len(v), aux (:data:`STATE`), counts (:data:`COUNTERS`), and the frozen-gyro detector's det
    (:data:`DETECTOR`), gyro and accel windows); ``prediction`` = (q, v, cov, cross), written for
    the smoother: the prediction into this sample and Cov(x_k-1, x_k). ``params``:
    :func:`pack_config`. ``stamp`` and ``received`` s (NaN: receive time unknown), ``gyro``
    rad/s, ``accel`` m/s^2 (body frame), ``accel_lowpassed`` the low-passed accelerometer of this
    sample given from outside (m/s^2, body frame: the smoother's zero-phase one, :func:`zero_phase_sweep`)
    or NaN (none: :func:`_accel_lowpass` here), ``mag`` the magnetometer sample of this step (tesla,
    body frame) or NaN (none: 6-D). The outcome (:func:`_admit`) is left in ``counts[C_OUTCOME]``.

    Order: the input rules (a dropped sample changes nothing else), start-up (first sample, time
    step, the start-up bias stretch), the sensors' conditioning
    and measurement rows (gyroscope: frozen, saturated; rest; accelerometer: low-pass, norm gate),
    predict, the joint update of the rows in use, then the magnetometer's heading update. Should the
    estimate then not be finite, the filter restarts from this sample (``state_resets``; the outcome
    becomes ``USED_AFTER_RESTART``, so the smoother starts a new stretch there).
    """
    q, v, cov, aux, counts, det, det_gyro, det_accel = state
    pred_q, pred_v, pred_cov, cross = prediction
    n = cov.shape[0]
    outcome, t = _admit(aux, counts, params, stamp, received, gyro, accel)
    counts[C_OUTCOME] = outcome
    if outcome > USED_AFTER_RESTART:
        counts[C_ACCEL_USED] = counts[C_GYRO_USED] = counts[C_MAG_USED] = 0
        return
    if outcome == USED_AFTER_RESTART:
        _restart(aux, counts, det, stamp, received)
    first = aux[A_INITIALIZED] == 0.0
    if first:
        _initialise(q, v, cov, aux, params, t, accel)
    dt, gap = _time_step(aux, counts, t, params[P_MAX_DT])
    dt_noise = max(dt, NOISE_MIN_DT)
    restart = gap or first
    z = np.empty(N_Z)
    noise = np.empty(N_Z)
    rows = np.empty(3, dtype=np.bool_)
    # gyroscope: a frozen or saturated reading is no measurement
    frozen = _frozen_gyro(det, det_gyro, det_accel, counts, params, gyro, accel)
    accel_norm = _norm3(accel)
    if aux[A_STARTUP_DONE] == 0.0:
        _startup_stretch(q, v, aux, params, t, gyro, accel, accel_norm)
    saturated = _gyro_saturated(gyro, params[P_SATURATION])
    if saturated:
        counts[C_SATURATED] += 1
    gyro_measured = not (frozen or saturated)
    _gyro_rows(z, noise, aux, params, gyro, dt_noise)
    rows[ROW_GYRO] = gyro_measured
    # rest: a zero-rate pseudo measurement (also replacing a frozen gyro)
    at_rest = _rest_detect(aux, params, dt, gyro, accel, restart)
    counts[C_AT_REST] = 1 if at_rest else 0
    if at_rest:
        counts[C_REST_SAMPLES] += 1
    rows[ROW_RATE] = _rate_rows(z, noise, params, frozen and not saturated, at_rest)
    # accelerometer: low-passed in an almost inertial frame, gated by its norm
    # (the bias-corrected rate: the low-pass's frame and the rate-dependent process noise)
    rate = _corrected_rate(aux, v, gyro, gyro_measured)
    if math.isnan(accel_lowpassed[0]):
        # the estimate's frame only while no magnetometer heading is fused (6-D): in 9-D it cost the
        # heading (benchmarks/estimator_round2.md); a first field sample with this one counts as fused
        estimate_frame = (params[P_LOWPASS_ESTIMATE_FRAME] != 0.0 and aux[A_MAG_INIT] == 0.0
                          and not math.isfinite(mag[0]))
        accel_meas = _accel_lowpass(aux, q, rate, dt, accel, params[P_LOWPASS], estimate_frame, restart)
    else:
        accel_meas = accel_lowpassed
    rows[ROW_ACCEL] = _accel_rows(z, noise, params, accel_meas, accel_norm, dt_noise)

    if dt > 0.0:
        q_p, v_p, cov_p, c, iters = _predict(q, v, cov, _process_diagonal(params, n, rate), dt,
                                             params[P_MEAN_TOL], int(params[P_MEAN_ITER]),
                                             params[P_HEADING_NOISE] * dt)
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
    # inclination only once a magnetometer owns the heading, and in 6-D with accel_decouple_heading
    decouple = aux[A_MAG_INIT] != 0.0 or params[P_ACCEL_DECOUPLE] != 0.0
    q_u, v_u, cov_u, accel_used, d2 = _update(q, v, cov, z, noise, rows, params, decouple)
    _set1(q, q_u)
    _set1(v, v_u)
    _set2(cov, cov_u)
    aux[A_ACCEL_D2] = d2
    _mag_step(q, v, cov, aux, counts, params, mag, dt)
    counts[C_ACCEL_USED] = 1 if accel_used else 0
    counts[C_GYRO_USED] = 1 if gyro_measured else 0
    if not accel_used:
        counts[C_ACCEL_REJECTED] += 1
    counts[C_SAMPLES] += 1
    if not _state_finite(q, v, cov):
        # defence in depth (the input rules admit no value that should get here): the estimate is
        # lost, so the filter restarts from this sample as after a time jump, and says so
        _restart(aux, counts, det, stamp, received)
        _initialise(q, v, cov, aux, params, stamp, accel)
        _set1(pred_q, q)
        _set1(pred_v, v)
        _set2(pred_cov, cov)
        _set2(cross, cov)
        counts[C_STATE_RESETS] += 1
        counts[C_OUTCOME] = USED_AFTER_RESTART


@njit(**JIT)
def run_log(state, params, t, received, gyro, accel, accel_lowpassed, mag, out, pred, keep_predictions):
    """:func:`_step` over a stretch of samples (T >= 1), continuing from ``state``, writing each
    sample's results (``accel_lowpassed``: (T, 3) the low-passed accelerometer given from outside,
    or no rows: the filter's own low-pass; ``mag``: (T, 3) magnetometer samples, NaN rows where
    none, or no rows for a 6-D run); with ``keep_predictions`` the predictions and
    cross-covariances are kept in ``pred``
    (what :func:`rts_smooth` needs).

    ``t`` (T,) stamps and ``received`` (T,) receive times (no rows: unknown), s: the input rules'
    times (:func:`_admit`). ``state`` = (q, v, cov, aux, counts, det, det_gyro, det_accel), updated
    in place (what ``QuaternionUKF`` holds); ``out`` = (q, v, cov, accel_used, gyro_used, accel_d2,
    outcome) with T rows (a dropped sample's row holds the state as it was); ``pred`` = (q, v, cov,
    cross) with T rows when kept (else any).
    """
    q, v, cov, aux, counts = state[0], state[1], state[2], state[3], state[4]
    q_out, v_out, cov_out, accel_used, gyro_used, accel_d2, outcome = out
    q_pred, v_pred, cov_pred, cross = pred
    n = cov.shape[0]
    prediction = (np.empty(4), np.empty(n - 3), np.empty((n, n)), np.empty((n, n)))
    pq, pv, pc, cr = prediction
    no_row = np.full(3, np.nan)
    with_mag = mag.shape[0] == t.shape[0]
    with_received = received.shape[0] == t.shape[0]
    with_lowpassed = accel_lowpassed.shape[0] == t.shape[0]
    for k in range(t.shape[0]):
        _step(state, prediction, params, t[k], received[k] if with_received else math.nan, gyro[k], accel[k],
              accel_lowpassed[k] if with_lowpassed else no_row, mag[k] if with_mag else no_row)
        _set1(q_out[k], q)
        _set1(v_out[k], v)
        _set2(cov_out[k], cov)
        accel_used[k] = counts[C_ACCEL_USED] != 0
        gyro_used[k] = counts[C_GYRO_USED] != 0
        accel_d2[k] = aux[A_ACCEL_D2]
        outcome[k] = counts[C_OUTCOME]
        if keep_predictions:
            _set1(q_pred[k], pq)
            _set1(v_pred[k], pv)
            _set2(cov_pred[k], pc)
            _set2(cross[k], cr)


def separately_compiled() -> dict:
    """The kernels the compile helper process compiles on its own, beside the loop, by name
    (``ukf_orientation_node.core.compile``): the two largest the step calls (its loop reaches them
    last) and the smoother (compiled after the loop)."""
    return {"mag_step": _mag_step, "update": _update, "rts_smooth": rts_smooth}


# ---------------------------------------------------------------------------------------------
# The smoother
# ---------------------------------------------------------------------------------------------
@njit(**JIT)
def _split_about_vertical(gain, q_a, q_b):
    """In place: the orientation block ``gain[:3, :3]`` (rows: body frame of ``q_a``, columns: body
    frame of ``q_b``) without its vertical-horizontal cross terms: ``Pv_a G Pv_b + Ph_a G Ph_b``
    with ``Pv = u u^T`` (u: the world vertical in that body frame) and ``Ph = I - Pv``, written
    out as ``G - Pv_a G - G Pv_b + 2 Pv_a G Pv_b``. (The vertical comes from
    :func:`_vertical_in_body`, not :func:`rotation_matrix`: the smoother calling the cached
    ``rotation_matrix`` made later Python calls of it fail, "NRT_adapt_ndarray_to_python: descr
    is NULL".)"""
    g = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            g[i, j] = gain[i, j]
    ua = _vertical_in_body(q_a)
    ub = _vertical_in_body(q_b)
    gub = np.empty(3)      # G u_b
    uag = np.empty(3)      # u_a^T G
    for i in range(3):
        gub[i] = g[i, 0] * ub[0] + g[i, 1] * ub[1] + g[i, 2] * ub[2]
        uag[i] = ua[0] * g[0, i] + ua[1] * g[1, i] + ua[2] * g[2, i]
    s = ua[0] * gub[0] + ua[1] * gub[1] + ua[2] * gub[2]     # u_a^T G u_b
    for i in range(3):
        for j in range(3):
            gain[i, j] = g[i, j] - ua[i] * uag[j] - gub[i] * ub[j] + 2.0 * s * ua[i] * ub[j]


@njit(**JIT)
def rts_smooth(q, v, cov, q_p, v_p, cov_p, cross, decouple):
    """Unscented RTS smoother on the manifold: the backward pass over a filtered run, **in place**.

    Inputs per sample ``k`` (T of each): the filtered estimate ``(q, v, cov)[k]`` (overwritten
    with the smoothed one; ``v`` = omega or (omega, bias)), the prediction into ``k``
    ``(q_p, v_p, cov_p)[k]`` and ``cross[k] = Cov(x_k-1, x_k)``. For ``k = T-2 .. 0``::

        G_k   = C_k+1 P-_k+1^-1
        d     = ( log(q-_k+1^-1 q^s_k+1),  v^s_k+1 - v-_k+1 )
        q^s_k = q_k * exp((G_k d)[:3]),  v^s_k = v_k + (G_k d)[3:]
        P^s_k = P_k + G_k (P^s_k+1 - P-_k+1) G_k^T

    With ``decouple`` (a 9-D run: the magnetometer owns the heading, the accelerometer the
    inclination, as in the forward pass) the orientation block of ``G_k`` is split about the world
    vertical ``u`` (body frame, at ``k`` and at the prediction into ``k+1``):
    ``G_qq <- u_k u_k^T G_qq u_k+1 u_k+1^T + (I - u_k u_k^T) G_qq (I - u_k+1 u_k+1^T)``
    (:func:`_split_about_vertical`), so a heading difference does not tilt the smoothed estimate
    and a tilt difference does not turn it.
    """
    n = q.shape[0]
    dim = cov.shape[1]
    d = np.empty((dim, 1))
    for k in range(n - 2, -1, -1):
        pp, low = _make_pd(cov_p[k + 1])
        gain = _gain(cross[k + 1], low)
        if decouple:
            _split_about_vertical(gain, q[k], q_p[k + 1])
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
