"""Kraft's quaternion Unscented Kalman Filter for orientation (the seed's Appendix A): the Python API.

State and frames (Hamilton quaternions, layout ``(w, x, y, z)``): the mean ``x = (q, omega)``, ``q``
the body-to-world rotation (world ENU, z up, REP 103), ``omega`` the body angular velocity in
rad/s; the 6 x 6 covariance ``P`` over the error ``(delta, d_omega)`` with the orientation error a
body-frame rotation vector, ``q_true = q * exp(delta)``. With ``gyro_bias_estimation`` the state
is ``(q, omega, b)`` (b: gyro bias, rad/s, body frame) and ``P`` is 9 x 9. The equations of one step are in
:mod:`ukf_orientation_node.core.kernels`, which holds the compiled code; the parameters and their table
are in :mod:`ukf_orientation_node.core.parameters`.

:class:`QuaternionUKF` (what the ROS node calls per message) and :func:`run_filter` (the batch:
the same compiled step looped over a log in compiled code) run one compiled function,
``kernels.run_log`` (the node with stretches of one sample), so their outputs agree sample for
sample; :func:`run_filters` runs many configurations at once.
``NUMBA_DISABLE_JIT=1`` runs the very same code as plain numpy, for debugging.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

from ukf_orientation_node.core import kernels
from ukf_orientation_node.core.kernels import (
    A_ACCEL_D2, A_GYRO_BIAS, A_INITIALIZED, A_MAG_INIT, A_STARTUP_DONE, A_T, C_ACCEL_REJECTED, C_ACCEL_USED, C_AT_REST,
    C_CLAMPED, C_FROZEN_EPISODES, C_FROZEN_SAMPLES, C_GYRO_USED, C_MAG_RECOVERIES, C_MAG_REJECTED, C_MAG_SAMPLES,
    C_MAG_USED, C_MEAN_ITERATIONS, C_REST_SAMPLES, C_SAMPLES, C_SATURATED, DET_EPISODES, DET_SIZE, N_AUX, N_COUNTS,
    SWEEP_STATE, USED_AFTER_RESTART, pack_config, rotation_matrix, rts_smooth, run_log, world_covariance,
    zero_phase_sweep)
from ukf_orientation_node.core.kernels import (  # noqa: F401 - the input rules' outcomes, public here
    C_DROPPED_NONFINITE, C_DROPPED_ORDER, C_DROPPED_RANGE, C_DROPPED_REPEATED, C_NOT_ADVANCING, C_OUTCOME,
    C_STATE_RESETS, C_TIME_JUMPS, DROPPED_NONFINITE, DROPPED_OUT_OF_ORDER, DROPPED_OUT_OF_RANGE,
    DROPPED_REPEATED_STAMP, USED, USED_RECEIVE_SPACING)
from ukf_orientation_node.core.parameters import FilterConfig

__all__ = ["DROPPED_NONFINITE", "DROPPED_OUT_OF_ORDER", "DROPPED_OUT_OF_RANGE", "DROPPED_REPEATED_STAMP",
           "USED", "USED_AFTER_RESTART", "USED_RECEIVE_SPACING", "OUTCOMES",
           "FilterConfig", "FilterOutput", "FilterStatus", "QuaternionUKF", "attitude_from_accel",
           "initial_covariance", "rotation_matrix", "rts_smooth", "run_filter", "run_filters", "run_smoother",
           "warm_up", "world_covariance", "ZeroPhaseLowpass", "zero_phase_accel"]


def initial_covariance(q: np.ndarray, diagonal: Iterable[float], state_size: int = 6,
                       bias_std: float = 0.0) -> np.ndarray:
    """P_0 (n x n, body-frame errors) from ``initial_covariance``: its orientation part is given
    about the **world** axes (x, y: tilt, z: heading) and rotated into the body frame at ``q``;
    with ``state_size`` 9 the gyro bias block is ``bias_std^2`` (rad/s)^2.

    The start heading defines the world frame's yaw, so a tiny z variance pins that gauge (the
    smoother then cannot shift the whole log's yaw)."""
    return kernels.initial_covariance(np.asarray(q, dtype=float), np.asarray(tuple(diagonal), dtype=float),
                               int(state_size), float(bias_std))


def attitude_from_accel(accel: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """Body-to-world quaternion (w, x, y, z) whose gravity matches the specific force ``accel``
    (body frame, m/s^2; +z up when level): roll and pitch from gravity, the given yaw (rad)."""
    return kernels.attitude_from_accel(np.asarray(accel, dtype=float), float(yaw))


#: What the input rules did with a sample (``FilterOutput.outcome``, :meth:`QuaternionUKF.advance`),
#: by code: a short text for logs and diagnostics. Codes up to ``USED_AFTER_RESTART`` are used samples.
OUTCOMES = {USED: "used", USED_RECEIVE_SPACING: "used at the receive time's spacing (stamp not advancing)",
            USED_AFTER_RESTART: "used, the filter restarted (the stamps jumped, or its state was not finite)",
            DROPPED_NONFINITE: "dropped: a non-finite value or an invalid stamp", DROPPED_OUT_OF_RANGE:
            "dropped: beyond max_angular_rate or max_acceleration",
            DROPPED_OUT_OF_ORDER: "dropped: stamp older than the last",
            DROPPED_REPEATED_STAMP: "dropped: stamps not advancing (and no receive time)"}


@dataclass
class FilterStatus:
    """What happened in the last :meth:`QuaternionUKF.step` and counters since the last reset."""

    accel_used: bool = False
    gyro_used: bool = False
    accel_mahalanobis2: float = math.nan
    mean_iterations: int = 0
    samples: int = 0
    accel_rejected: int = 0
    gyro_frozen_samples: int = 0
    frozen_episodes: int = 0
    gyro_saturated_samples: int = 0
    clamped_steps: int = 0
    startup_done: bool = False
    at_rest: bool = False
    rest_samples: int = 0
    mag_used: bool = False
    mag_samples: int = 0
    mag_rejected: int = 0
    mag_recoveries: int = 0
    outcome: int = USED
    dropped_nonfinite: int = 0
    dropped_out_of_range: int = 0
    dropped_out_of_order: int = 0
    dropped_repeated_stamp: int = 0
    stamps_not_advancing: int = 0
    time_jump_resets: int = 0
    state_resets: int = 0

    @classmethod
    def _from_state(cls, counts: np.ndarray, aux: np.ndarray) -> FilterStatus:
        c = [int(v) for v in counts]
        return cls(accel_used=bool(c[C_ACCEL_USED]), gyro_used=bool(c[C_GYRO_USED]),
                   accel_mahalanobis2=float(aux[A_ACCEL_D2]), mean_iterations=c[C_MEAN_ITERATIONS],
                   samples=c[C_SAMPLES], accel_rejected=c[C_ACCEL_REJECTED], gyro_frozen_samples=c[C_FROZEN_SAMPLES],
                   frozen_episodes=c[C_FROZEN_EPISODES], gyro_saturated_samples=c[C_SATURATED],
                   clamped_steps=c[C_CLAMPED], startup_done=bool(aux[A_STARTUP_DONE]), at_rest=bool(c[C_AT_REST]),
                   rest_samples=c[C_REST_SAMPLES], mag_used=bool(c[C_MAG_USED]), mag_samples=c[C_MAG_SAMPLES],
                   mag_rejected=c[C_MAG_REJECTED], mag_recoveries=c[C_MAG_RECOVERIES], outcome=c[C_OUTCOME],
                   dropped_nonfinite=c[C_DROPPED_NONFINITE], dropped_out_of_range=c[C_DROPPED_RANGE],
                   dropped_out_of_order=c[C_DROPPED_ORDER], dropped_repeated_stamp=c[C_DROPPED_REPEATED],
                   stamps_not_advancing=c[C_NOT_ADVANCING], time_jump_resets=c[C_TIME_JUMPS],
                   state_resets=c[C_STATE_RESETS])


_NO_ROWS = np.empty((0, 3))     # a (T, 3) argument not given (6-D: no magnetometer; no outside low-pass)
_NO_TIMES = np.empty(0)          # the receive times of a stretch without them


class _OneSample:
    """Buffers of a one-sample stretch of ``run_log`` (what :meth:`QuaternionUKF.step` passes):
    the inputs are copied in, so any 3-sequence works and the compiled signature is always the same."""

    def __init__(self, n: int):
        self.t = np.empty(1)
        self.received = np.empty(1)
        self.gyro = np.empty((1, 3))
        self.accel = np.empty((1, 3))
        self.mag = np.empty((1, 3))
        self.out = _outputs(1, n)
        self.pred = (np.empty((1, 4)), np.empty((1, n - 3)), np.empty((1, n, n)), np.empty((1, n, n)))


def _outputs(n: int, d: int) -> tuple[np.ndarray, ...]:
    """``run_log``'s ``out`` arrays for n samples of a d-state filter."""
    return (np.empty((n, 4)), np.empty((n, d - 3)), np.empty((n, d, d)), np.empty(n, dtype=bool),
            np.empty(n, dtype=bool), np.empty(n), np.empty(n, dtype=np.int8))


@dataclass(frozen=True)
class FilterOutput:
    """Result of :func:`run_filter` over a whole log (T samples).

    Attributes:
        t: (T,) sample times, s.
        q: (T, 4) body-to-world quaternions (w, x, y, z).
        omega: (T, 3) body angular velocity estimates, rad/s.
        covariance: (T, n, n) body-frame error covariances (n = 6, or 9 with the bias state).
        gyro_bias: (T, 3) gyro bias estimates, rad/s, with ``gyro_bias_estimation``; else None.
        accel_used, gyro_used: (T,) bool, which measurements each step used.
        accel_mahalanobis2: (T,) squared Mahalanobis distance of each accelerometer innovation
            (NaN where the accelerometer was gated by its norm).
        outcome: (T,) int8, what the input rules did with each sample (:data:`OUTCOMES`); a
            dropped sample's row holds the estimate as it was (``used`` is the mask of the others).
        status: the filter's counters at the end.
        predictions: with ``keep_predictions``, (q (T, 4), v (T, n - 3), covariance (T, n, n),
            cross (T, n, n)): the prediction into each sample and Cov(x_k-1, x_k), ``v`` = omega
            or (omega, bias); else None.
    """

    t: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    covariance: np.ndarray
    accel_used: np.ndarray
    gyro_used: np.ndarray
    accel_mahalanobis2: np.ndarray
    outcome: np.ndarray
    status: FilterStatus = field(default_factory=FilterStatus)
    gyro_bias: np.ndarray | None = None
    predictions: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def used(self) -> np.ndarray:
        """(T,) bool: the samples the input rules used."""
        return self.outcome <= USED_AFTER_RESTART


class QuaternionUKF:
    """Quaternion UKF over (q, omega) (and the gyro bias with ``gyro_bias_estimation``), one sample
    at a time.

    >>> ukf = QuaternionUKF(FilterConfig())
    >>> ukf.step(t, gyro_rad_s, accel_m_s2)   # first call initialises from the accelerometer
    >>> ukf.q, ukf.omega, ukf.covariance     # (w, x, y, z) body-to-world, rad/s body, n x n body-frame

    The step is the compiled ``kernels.run_log`` over one sample; the state lives in arrays it
    updates in place (the properties return copies).
    """

    def __init__(self, config: FilterConfig | None = None):
        self.config = config or FilterConfig()
        self._params = pack_config(self.config)
        self.reset()

    def reset(self, keep_counters: bool = False) -> None:
        """Forget the state; the next :meth:`step` initialises from its accelerometer reading
        (``keep_counters``: the input and fault counters go on, as the node's diagnostics want)."""
        counts = getattr(self, "_counts", None) if keep_counters else None
        n = self.config.state_size
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._v = np.zeros(n - 3)            # omega, or (omega, gyro bias)
        self._cov = initial_covariance(self._q, self.config.initial_covariance, n, self.config.initial_gyro_bias_std)
        self._aux = np.zeros(N_AUX)
        self._aux[A_ACCEL_D2] = math.nan
        self._counts = counts if counts is not None else np.zeros(N_COUNTS, dtype=np.int64)
        self._new_detector(episodes=int(self._counts[C_FROZEN_EPISODES]) if counts is not None else 0)
        self._one = _OneSample(n)

    def _new_detector(self, episodes: int) -> None:
        rows = max(self.config.frozen_gyro_samples, 1)
        self._det = np.zeros(DET_SIZE)
        self._det[DET_EPISODES] = episodes
        self._det_gyro = np.zeros((rows, 3))
        self._det_accel = np.zeros((rows, 3))

    q = property(lambda self: self._q.copy(), doc="body-to-world orientation (w, x, y, z)")
    omega = property(lambda self: self._v[:3].copy(), doc="body angular velocity, rad/s")
    covariance = property(lambda self: self._cov.copy(), doc="n x n covariance of the body-frame error")
    t = property(lambda self: float(self._aux[A_T]) if self.initialized else None, doc="time of the last sample, s")
    initialized = property(lambda self: bool(self._aux[A_INITIALIZED]))
    gyro_bias = property(lambda self: (self._v[3:6] if self._v.shape[0] > 3
                                       else self._aux[A_GYRO_BIAS:A_GYRO_BIAS + 3]).copy(),
                         doc="gyro bias, rad/s, body frame: the bias state's estimate, or without it the "
                             "start-up stretch's mean (zero until it ends)")
    status = property(lambda self: FilterStatus._from_state(self._counts, self._aux),
                      doc="flags of the last step and counters since the last reset")

    def set_config(self, config: FilterConfig) -> None:
        """Use new tuning from the next sample on (the state is kept; a changed frozen-gyro
        detector starts over, its episode count kept). ``gyro_bias_estimation`` (the state's size)
        cannot change: build a new filter."""
        old = self.config
        if config.state_size != old.state_size:
            raise ValueError("gyro_bias_estimation changes the state size; build a new QuaternionUKF")
        self.config = config
        self._params = pack_config(config)
        if (config.frozen_gyro_samples, config.frozen_gyro_tolerance, config.frozen_accel_motion) != \
                (old.frozen_gyro_samples, old.frozen_gyro_tolerance, old.frozen_accel_motion):
            self._new_detector(episodes=int(self._det[DET_EPISODES]))

    def run(self, t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, smooth: bool = False,
            keep_predictions: bool = False, mag: np.ndarray | None = None,
            received: np.ndarray | None = None, accel_lowpassed: np.ndarray | None = None) -> FilterOutput:
        """Process a stretch of samples in compiled code, continuing from the current state (call it
        again with the next stretch to stream a long log in bounded memory): ``t`` (T,) s, ``gyro``
        (T, 3) rad/s, ``accel`` (T, 3) m/s^2. Exactly :meth:`step` per sample. ``smooth``: RTS-smooth
        the stretch afterwards (meaningful for a whole log from a fresh filter).
        ``keep_predictions``: also return, in :attr:`FilterOutput.predictions`, each sample's
        prediction and cross-covariance (what a smoother run over several stretches needs).
        ``mag``: (T, 3) magnetometer samples, tesla, body frame, NaN rows where a step has none
        (None: 6-D). ``received``: (T,) receive times, s (None: unknown), what the input rules go
        by where stamps do not advance. ``t`` are the samples' stamps: the input rules
        (:data:`OUTCOMES`) decide which are used and at which time. ``accel_lowpassed``: (T, 3)
        m/s^2, body frame, the accelerometer measurement to use instead of the filter's own
        low-pass (the smoother's zero-phase one, :func:`zero_phase_accel`; None: its own)."""
        t, gyro, accel = _log_arrays(t, gyro, accel)
        mag = _rows_array(mag, t.shape[0], "mag", "(NaN rows where none)")
        lowpassed = _rows_array(accel_lowpassed, t.shape[0], "accel_lowpassed", "")
        received = _received_array(received, t.shape[0])
        n = t.shape[0]
        keep = smooth or keep_predictions
        m = n if keep else 1        # predictions are kept only when asked for or smoothed
        d = self._cov.shape[0]
        out = _outputs(n, d)
        pred = (np.empty((m, 4)), np.empty((m, d - 3)), np.empty((m, d, d)), np.empty((m, d, d)))
        run_log(self._state(), self._params, t, received, gyro, accel, lowpassed, mag, out, pred, keep)
        if smooth and n > 1:
            smooth_segments(out, pred, self.smoother_decouples)
        v = out[1]
        return FilterOutput(t=t, q=out[0], omega=v[:, :3], covariance=out[2], accel_used=out[3], gyro_used=out[4],
                            accel_mahalanobis2=out[5], outcome=out[6], status=self.status,
                            gyro_bias=v[:, 3:6] if d > 6 else None,
                            predictions=pred if keep_predictions else None)

    @property
    def smoother_decouples(self) -> bool:
        """Whether the smoother splits its gain about the world vertical (``rts_smooth``'s
        ``decouple``): ``smoother_decouple_heading`` and the magnetometer was used (a 9-D run,
        whose forward pass decouples too)."""
        return bool(self.config.smoother_decouple_heading and self._aux[A_MAG_INIT] != 0.0)

    def step(self, t: float, gyro: ArrayLike, accel: ArrayLike, mag: ArrayLike | None = None,
             received: float = math.nan) -> FilterStatus:
        """Process one IMU sample.

        Args:
            t: the sample's stamp, s (any epoch; only differences are used).
            gyro: body angular velocity, rad/s (x, y, z).
            accel: body specific force, m/s^2 (x, y, z; +gravity on z when level).
            mag: a magnetometer sample for this step, tesla, body frame (None: none).
            received: the sample's receive time, s (NaN: unknown): where stamps do not advance,
                its spacing is used.

        The input rules decide whether and when the sample is used (``status.outcome``,
        :data:`OUTCOMES`): bad values and stamps are dropped and counted, never fed to the filter.
        """
        self.advance(t, gyro, accel, mag, received)
        return self.status

    def advance(self, t: float, gyro: ArrayLike, accel: ArrayLike, mag: ArrayLike | None = None,
                received: float = math.nan) -> int:
        """:meth:`step` without building its :class:`FilterStatus` (the node's per-message path):
        returns the sample's outcome (:data:`OUTCOMES`; ``<= USED_AFTER_RESTART``: used). The inputs
        are copied (the caller may reuse them), ``mag`` NaN counts as no sample."""
        one = self._one
        one.t[0] = t
        one.received[0] = received
        one.gyro[0] = gyro
        one.accel[0] = accel
        if mag is not None:
            one.mag[0] = mag
        run_log(self._state(), self._params, one.t, one.received, one.gyro, one.accel, _NO_ROWS,
                _NO_ROWS if mag is None else one.mag, one.out, one.pred, False)
        return int(self._counts[C_OUTCOME])

    def _state(self) -> tuple[np.ndarray, ...]:
        """The arrays ``run_log`` updates in place: (q, v, cov, aux, counts, det, det_gyro, det_accel)."""
        return (self._q, self._v, self._cov, self._aux, self._counts, self._det, self._det_gyro, self._det_accel)

    def views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, omega, covariance)``: the state arrays themselves, not copies (read them before
        the next :meth:`step`, :meth:`advance` or :meth:`reset`, and do not write them); the
        covariance is n x n (orientation, rate, bias)."""
        return self._q, self._v[:3], self._cov


def run_filter(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, config: FilterConfig | None = None,
               smooth: bool = False, mag: np.ndarray | None = None, received: np.ndarray | None = None) -> FilterOutput:
    """Run the filter over a whole log: ``t`` (T,) s, ``gyro`` (T, 3) rad/s, ``accel`` (T, 3)
    m/s^2, body frame; the same compiled step the ROS node runs, looped in compiled code.

    With ``smooth=True`` the result is the unscented Rauch-Tung-Striebel smoother's
    (:func:`rts_smooth`, :func:`run_smoother`): each estimate then uses the whole log, past and
    future (offline only).
    ``mag`` (T, 3), tesla, NaN rows where none: 9-D fusion (heading relative to magnetic north).
    ``received`` (T,) s: the samples' receive times (a bag's log times), for stamps that do not advance.
    """
    config = config or FilterConfig()
    if smooth:
        return run_smoother(t, gyro, accel, config, mag=mag, received=received)
    return QuaternionUKF(config).run(t, gyro, accel, mag=mag, received=received)


def run_smoother(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, config: FilterConfig,
                 mag: np.ndarray | None = None, received: np.ndarray | None = None) -> FilterOutput:
    """The smoother over a whole log (the inputs as :func:`run_filter`'s): the forward pass with
    ``config.offline(magnetometer)``, then the RTS backward pass. In 6-D with
    ``smoother_zero_phase_seconds`` > 0 its accelerometer is :func:`zero_phase_accel` of the
    online filter's estimate (one online pass first); otherwise the forward pass's own causal
    low-pass (``smoother_accel_lowpass_seconds``)."""
    lowpassed = None
    if config.smoother_zero_phase(mag is not None):
        online = QuaternionUKF(config).run(t, gyro, accel, received=received)
        lowpassed = zero_phase_accel(online.t, online.q, accel, online.used, config.smoother_zero_phase_seconds)
    return QuaternionUKF(config.offline(mag is not None)).run(t, gyro, accel, True, mag=mag, received=received,
                                                              accel_lowpassed=lowpassed)


class ZeroPhaseLowpass:
    """The 6-D smoother's zero-phase accelerometer over a log in windows
    (:func:`kernels.zero_phase_sweep`): :meth:`forward` over the windows front to back, then
    :meth:`backward` over them back to front (each sweep carries its own state from window to
    window), equal to :func:`zero_phase_accel` over the whole log. ``tau`` s."""

    def __init__(self, tau: float):
        self.tau = float(tau)
        self._forward = np.zeros(SWEEP_STATE)
        self._backward = np.zeros(SWEEP_STATE)

    def forward(self, t: np.ndarray, q: np.ndarray, accel: np.ndarray, used: np.ndarray) -> np.ndarray:
        """The next window front to back: ``accel`` (T, 3) body frame, m/s^2 -> the world-frame
        low-pass (T, 3) (NaN rows where not ``used``); ``q`` (T, 4) the online estimate (w, x, y, z)."""
        return self._sweep(t, q, accel, used, self._forward, False)

    def backward(self, t: np.ndarray, q: np.ndarray, world: np.ndarray, used: np.ndarray) -> np.ndarray:
        """The next window back to front: :meth:`forward`'s output of it -> the zero-phase
        accelerometer (T, 3), body frame, m/s^2."""
        return self._sweep(t, q, world, used, self._backward, True)

    def _sweep(self, t, q, x, used, state, backward: bool) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=float)
        out = np.empty_like(x)
        zero_phase_sweep(np.ascontiguousarray(t, dtype=float), np.ascontiguousarray(q, dtype=float), x,
                         np.ascontiguousarray(used, dtype=bool), self.tau, state, backward, out)
        return out


def zero_phase_accel(t: np.ndarray, q: np.ndarray, accel: np.ndarray, used: np.ndarray, tau: float) -> np.ndarray:
    """The accelerometer (T, 3), m/s^2, body frame, low-passed with time constant ``tau`` s forward
    and backward in the world frame of the estimate ``q`` (T, 4; w, x, y, z, body to world) over
    the samples ``used`` (T,) (:func:`kernels.zero_phase_sweep`; NaN rows elsewhere): what the 6-D
    smoother's forward pass measures. ``t`` (T,) s."""
    lowpass = ZeroPhaseLowpass(tau)
    return lowpass.backward(t, q, lowpass.forward(t, q, accel, used), used)


def smooth_segments(out: tuple[np.ndarray, ...], pred: tuple[np.ndarray, ...], decouple: bool = False) -> None:
    """RTS-smooth a filtered run in place (``run_log``'s ``out`` and ``pred``): over the used
    samples only, each stretch between filter restarts (time jumps) on its own; a dropped sample's
    row then holds the smoothed estimate of the used sample before it. ``decouple``: the gain split
    about the world vertical (:attr:`QuaternionUKF.smoother_decouples`)."""
    outcome = out[6]
    used = np.flatnonzero(outcome <= USED_AFTER_RESTART)
    if used.size == outcome.size and not np.any(outcome == USED_AFTER_RESTART):
        rts_smooth(out[0], out[1], out[2], *pred, decouple)      # every sample used: in place, no copies
        return
    starts = [0] + [i for i in range(1, used.size) if outcome[used[i]] == USED_AFTER_RESTART] + [used.size]
    for a, b in zip(starts[:-1], starts[1:]):
        rows = used[a:b]
        if rows.size > 1:
            state = [np.ascontiguousarray(x[rows]) for x in out[:3]]
            rts_smooth(*state, *(np.ascontiguousarray(x[rows]) for x in pred), decouple)
            for x, smoothed in zip(out[:3], state):
                x[rows] = smoothed
    if used.size:
        fill = np.maximum.accumulate(np.where(outcome <= USED_AFTER_RESTART, np.arange(outcome.size), 0))
        for x in out[:3]:
            x[:] = x[fill]


def _log_arrays(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.ascontiguousarray(t, dtype=float)
    gyro = np.ascontiguousarray(gyro, dtype=float)
    accel = np.ascontiguousarray(accel, dtype=float)
    n = t.shape[0]
    if t.ndim != 1 or gyro.shape != (n, 3) or accel.shape != (n, 3):
        raise ValueError(f"expected t of shape (T,) and gyro and accel of shape (T, 3), got "
                         f"{t.shape}, {gyro.shape} and {accel.shape}")
    return t, gyro, accel


def _received_array(received: np.ndarray | None, n: int) -> np.ndarray:
    """The receive-time argument of the compiled loop: (T,) float64, or no rows (unknown)."""
    if received is None:
        return _NO_TIMES
    received = np.ascontiguousarray(received, dtype=float)
    if received.shape != (n,):
        raise ValueError(f"expected received of shape ({n},), got {received.shape}")
    return received


def _rows_array(x: np.ndarray | None, n: int, name: str, note: str) -> np.ndarray:
    """A (T, 3) argument of the compiled loop (``mag``, ``accel_lowpassed``): float64, or no rows (not given)."""
    if x is None:
        return _NO_ROWS
    x = np.ascontiguousarray(x, dtype=float)
    if x.shape != (n, 3):
        raise ValueError(f"expected {name} of shape ({n}, 3){' ' + note if note else ''}, got {x.shape}")
    return x


def run_filters(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                configs: Iterable[FilterConfig], smooth: bool = False,
                threads: int | None = None, mag: np.ndarray | None = None) -> list[FilterOutput]:
    """:func:`run_filter` for several configurations of one log, the filters run in parallel on
    ``threads`` Python threads (default: one per CPU; the compiled loop releases the GIL); what a
    tuner needs. Each result is what that configuration gives alone."""
    t, gyro, accel = _log_arrays(t, gyro, accel)
    configs = list(configs)
    one = lambda config: run_filter(t, gyro, accel, config, smooth, mag=mag)  # noqa: E731
    workers = min(len(configs), threads or os.cpu_count() or 1)
    if workers <= 1:
        return [one(c) for c in configs]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(one, configs))


def warm_up(batch: bool = True) -> None:
    """Compile (or load from numba's cache) every kernel signature before real data arrives: the
    filter loop (what the node runs per sample and the batch per log) and, with ``batch``, the
    smoother (``ukf_orientation_node.core.compile`` does the same on two processes)."""
    config = FilterConfig(frozen_gyro_samples=2, frozen_accel_motion=1.0, accel_norm_gate=1.0,
                          accel_mahalanobis_gate=5.0)
    level = np.array([0.0, 0.0, 9.81])
    accel = np.array([level, level, level * 2.0, level])
    ukf = QuaternionUKF(config)
    for k in range(accel.shape[0]):
        ukf.step(0.01 * k, np.zeros(3), accel[k], None if k < 2 else np.array([0.0, 2e-5, -4e-5]))
    world_covariance(ukf._q, ukf._cov)      # the outputs' world-axes covariance (node and bags)
    if batch:
        run_filter(0.01 * np.arange(accel.shape[0]), np.zeros((accel.shape[0], 3)), accel, config, smooth=True)
