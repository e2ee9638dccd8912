"""Magnetometer hard- and soft-iron calibration by ellipsoid fitting (pure numpy, no rclpy).

Sensor model (body frame, tesla)::

    m = D b + h + noise,        |b| = F for every orientation (a homogeneous field)

``h`` is the hard-iron offset (magnetised material moving with the sensor, sensor offsets) and
``D`` the soft-iron distortion (scale factors, axis misalignment, induced fields). The samples
of a sensor turned through many orientations therefore lie on an ellipsoid centred at ``h``. The
calibration inverts it::

    m_cal = S (m - h)           |m_cal| = F

with ``S`` symmetric positive definite (of all matrices ``R D^-1`` that do this, with ``R`` a
rotation, the one without rotation: a calibration cannot know how the sensor is mounted, and the
accelerometer and gyroscope axes must keep their meaning) and ``det S = 1`` (the calibration
keeps the ellipsoid's volume: ``F`` is the geometric mean of its semi-axes, the *fitted field
norm*). The sensor's absolute scale cannot be found from the data alone; a heading filter needs
only directions, and ``F`` is reported for a plausibility check (Earth: 25-65 uT).

The fit (:func:`fit_ellipsoid`):

1. **Coverage check** before any fit: the samples' spread along their weakest principal
   direction must be at least ``min_spread`` (5 %) of their mean magnitude. Turning the sensor
   through all orientations spreads every axis by about ``F / sqrt(3)`` (58 % of the norm); a few
   degrees of tilt, one orientation or rotations about one axis only give about the noise.
2. **Algebraic fit**, Li & Griffiths (2004), "Least squares ellipsoid specific fitting"
   (Proc. Geometric Modeling and Processing, doi:10.1109/GMAP.2004.1290055): the general quadric
   ``v . [x^2, y^2, z^2, 2yz, 2xz, 2xy, 2x, 2y, 2z, 1] = 0`` under the constraint
   ``4J - I^2 = 1`` that makes it an ellipsoid, one generalised eigenproblem on the centred and
   scaled samples (numerically sound at tesla magnitudes).
3. **Refinement** (``refine=True``): Levenberg-Marquardt on the radial residuals
   ``|S (m_i - h)| / F - 1`` over ``h`` and the six elements of ``S``, starting from step 2: it
   minimises what is reported, the deviation of ``|m_cal|`` from the norm (the algebraic fit
   minimises an algebraic distance, which weighs the samples unevenly). On clean simulated data
   the two agree closely; the refinement never reports a larger relative residual (% of F).
4. **Checks after the fit**: the quadric is an ellipsoid; the samples determine it: the
   Gauss-Newton matrix ``J^T J`` of the radial residuals (centred, scaled samples) has a smallest
   to largest eigenvalue ratio of at least ``min_condition`` (4e-4: an even cover gives about
   0.2, BROAD's rotation trials 1.5e-3 to 5e-2; partial covers whose fit slides along a valley of
   nearly equal residual, e.g. a hard iron of 170 uT and a norm of 109 uT, 1e-7 to 1e-4); and
   the calibrated directions ``m_cal / |m_cal|`` cover the sphere (smallest eigenvalue of their
   second-moment matrix at least ``min_direction_moment``: 1/3 for an even cover, 0 for
   rotations about one axis). The formal standard error of the hard iron (white noise assumed,
   so optimistic for real logs) is reported as well.

Every problem is a :class:`~imu_replay_node.common.errors.ParameterError` whose one-line message names
what was found and what was expected.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from imu_replay_node.common.errors import ParameterError
from imu_replay_node.common.config_files import read_node_parameters

#: Tesla per microtesla (the BROAD logs' ``imu_mag`` unit).
TESLA_PER_MICROTESLA = 1e-6
#: Node whose parameters hold the magnetometer calibration (the filter applies it).
MAG_CALIBRATION_NODE = "ukf_orientation_node"
#: Its two parameter names: hard iron [x, y, z] (T), soft iron (9 values, row-major, dimensionless).
MAG_PARAMETER_NAMES = ("mag_hard_iron", "mag_soft_iron")
#: Fewest finite samples an ellipsoid is fitted to (9 unknowns; far more are needed in practice).
MIN_SAMPLES = 50
#: Default coverage thresholds, see the module docstring.
MIN_SPREAD = 0.05
MIN_DIRECTION_MOMENT = 0.02
MIN_CONDITION = 4e-4
#: A residual after calibration above this (% of F) is flagged in the report: no ellipsoid explains the
#: samples (a field that is not homogeneous: iron or a magnet nearby, or one that moved relative to the sensor).
RESIDUAL_WARNING_PERCENT = 5.0
#: Plausible range of the Earth's field strength, T (for reports; not enforced by the fit).
EARTH_FIELD_RANGE = (25e-6, 65e-6)


def _matrix3(name: str, value, shape: tuple[int, ...], source: str = "") -> np.ndarray:
    where = f"{source}: " if source else ""
    n = int(np.prod(shape))
    what = "3 numbers (x, y, z)" if n == 3 else "9 numbers (a 3x3 matrix, row-major)"
    if isinstance(value, (bool, np.bool_, str, bytes)) or (
            isinstance(value, (list, tuple)) and any(isinstance(x, (bool, np.bool_)) for x in value)):
        raise ParameterError(f"{where}parameter '{name}': expected {what}, got {value!r}")
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}parameter '{name}': expected {what}, got {value!r}") from None
    if v.size != n or v.ndim not in (1, len(shape)) or (v.ndim == len(shape) and v.shape != shape):
        raise ParameterError(f"{where}parameter '{name}': expected {what}, got {value!r}")
    if not np.all(np.isfinite(v)):
        raise ParameterError(f"{where}parameter '{name}': expected finite numbers, got {value!r}")
    return v.reshape(shape).copy()


@dataclass(frozen=True)
class MagCalibration:
    """Hard- and soft-iron correction ``m_cal = soft_iron @ (m - hard_iron)``.

    Attributes:
        hard_iron: (3,) offset, tesla, body x, y, z.
        soft_iron: (3, 3) dimensionless matrix (the fit returns it symmetric, positive definite,
            determinant 1); must be invertible.
    """

    hard_iron: np.ndarray = field(default_factory=lambda: np.zeros(3))
    soft_iron: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        h = _matrix3("mag_hard_iron", self.hard_iron, (3,))
        s = _matrix3("mag_soft_iron", self.soft_iron, (3, 3))
        if abs(np.linalg.det(s)) < 1e-9 * max(1.0, float(np.abs(s).max()) ** 3):
            raise ParameterError(f"parameter 'mag_soft_iron': expected an invertible 3x3 matrix, got "
                                 f"{s.ravel().tolist()} (determinant {np.linalg.det(s):.3g})")
        for a in (h, s):
            a.setflags(write=False)
        object.__setattr__(self, "hard_iron", h)
        object.__setattr__(self, "soft_iron", s)

    def apply(self, m: np.ndarray) -> np.ndarray:
        """Calibrated field: ``soft_iron @ (m - hard_iron)`` for each row of ``m`` (T, 3) or for one
        (3,) sample, tesla in, tesla out (body frame)."""
        return (np.asarray(m, dtype=float) - self.hard_iron) @ self.soft_iron.T

    # -- ROS parameter form --------------------------------------------------------------------
    def as_parameters(self) -> dict[str, list[float]]:
        """``mag_hard_iron`` [x, y, z] (T) and ``mag_soft_iron`` (9 values, row-major) as float lists."""
        return {"mag_hard_iron": [float(x) for x in self.hard_iron],
                "mag_soft_iron": [float(x) for x in self.soft_iron.ravel()]}

    @classmethod
    def from_parameters(cls, params: dict, source: str = "") -> MagCalibration:
        """From a mapping with ``mag_hard_iron`` and ``mag_soft_iron``; a missing one is the identity
        correction (no offset, identity matrix). Raises :class:`ParameterError`."""
        h = _matrix3("mag_hard_iron", params.get("mag_hard_iron", [0.0, 0.0, 0.0]), (3,), source)
        s = _matrix3("mag_soft_iron", params.get("mag_soft_iron", np.eye(3).ravel().tolist()), (3, 3), source)
        try:
            return cls(hard_iron=h, soft_iron=s)
        except ParameterError as exc:
            raise ParameterError(f"{source}: {exc}" if source else str(exc)) from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> MagCalibration:
        """Read it from a ROS 2 parameters file (``ukf_orientation_node: ros__parameters: ...``)."""
        return cls.from_parameters(read_node_parameters(path, MAG_CALIBRATION_NODE), source=str(path))


@dataclass(frozen=True)
class MagFit:
    """Result of :func:`fit_ellipsoid`.

    Attributes:
        calibration: the hard/soft-iron correction.
        field_norm: F, tesla: the radius of the sphere the calibration maps the samples onto.
        samples: number of samples fitted.
        rms_before: RMS of ``|m| - mean|m|`` of the raw samples, tesla (their deviation from the best
            sphere about the sensor's origin, i.e. what an uncalibrated heading sees).
        rms_after: RMS of ``|m_cal| - F``, tesla.
        max_after: largest ``| |m_cal| - F |``, tesla.
        mean_norm_before: mean ``|m|`` of the raw samples, tesla.
        direction_moments: (3,) eigenvalues (ascending) of the second-moment matrix of the
            calibrated directions ``m_cal / |m_cal|`` (sum 1; 1/3 each for an even cover).
        iterations: refinement iterations run (0: algebraic fit only).
        condition: smallest / largest eigenvalue of ``J^T J`` at the solution (see the module
            docstring; the larger, the better the samples determine the calibration).
        hard_iron_std: (3,) formal standard error of the hard iron, tesla (white noise assumed).
    """

    calibration: MagCalibration
    field_norm: float
    samples: int
    rms_before: float
    rms_after: float
    max_after: float
    mean_norm_before: float
    direction_moments: np.ndarray
    iterations: int
    condition: float
    hard_iron_std: np.ndarray

    @property
    def rms_before_percent(self) -> float:
        """:attr:`rms_before` in % of :attr:`mean_norm_before`."""
        return 100.0 * self.rms_before / self.mean_norm_before

    @property
    def rms_after_percent(self) -> float:
        """:attr:`rms_after` in % of :attr:`field_norm`."""
        return 100.0 * self.rms_after / self.field_norm

    def report(self) -> str:
        """Human-readable summary: norm, residuals before/after (uT and %), the matrices."""
        uT = 1e6
        h = self.calibration.hard_iron * uT
        s = self.calibration.soft_iron
        low, high = EARTH_FIELD_RANGE
        plausible = "within" if low <= self.field_norm <= high else "OUTSIDE"
        lines = [
            f"samples:              {self.samples}",
            f"fitted field norm F:  {self.field_norm * uT:.2f} uT ({plausible} the Earth's "
            f"{low * uT:.0f}-{high * uT:.0f} uT)",
            f"residual before:      {self.rms_before * uT:.3f} uT RMS ({self.rms_before_percent:.2f} % of the mean "
            f"|m| {self.mean_norm_before * uT:.2f} uT)",
            f"residual after:       {self.rms_after * uT:.3f} uT RMS ({self.rms_after_percent:.2f} % of F), "
            f"max {self.max_after * uT:.3f} uT",
            "direction cover:      " + " ".join(f"{v:.3f}" for v in self.direction_moments)
            + " (eigenvalues of the calibrated directions' second moments; 1/3 each = even)",
            f"conditioning:         {self.condition:.3g} (smallest / largest eigenvalue of J^T J; refused below "
            f"{MIN_CONDITION:g})",
            f"refinement:           {self.iterations} iterations",
            "hard iron [uT]:       " + "  ".join(f"{v:+.4f}" for v in h)
            + "   (formal std " + " ".join(f"{v:.3f}" for v in self.hard_iron_std * uT) + ")",
            "soft iron (det 1):",
            *("    " + "  ".join(f"{v:+.6f}" for v in row) for row in s),
        ]
        if self.rms_after_percent > RESIDUAL_WARNING_PERCENT:
            lines.append(f"warning: the residual after calibration is above {RESIDUAL_WARNING_PERCENT:g} % of F: no "
                         f"single ellipsoid explains these samples (iron or a magnet nearby, or one that moved "
                         f"relative to the sensor); fit a stretch without it")
        return "\n".join(lines)


# -- the fit -----------------------------------------------------------------------------------------
def _design(x: np.ndarray) -> np.ndarray:
    """(N, 10) rows ``[x^2, y^2, z^2, 2yz, 2xz, 2xy, 2x, 2y, 2z, 1]``."""
    a, b, c = x[:, 0], x[:, 1], x[:, 2]
    return np.column_stack([a * a, b * b, c * c, 2 * b * c, 2 * a * c, 2 * a * b, 2 * a, 2 * b, 2 * c,
                            np.ones_like(a)])


def _li_griffiths(x: np.ndarray) -> np.ndarray:
    """Ellipsoid-specific algebraic fit (Li & Griffiths 2004, k = 4): the 10 quadric coefficients
    ``[a, b, c, f, g, h, p, q, r, d]`` of ``a x^2 + b y^2 + c z^2 + 2f yz + 2g xz + 2h xy + 2p x + 2q y
    + 2r z + d = 0``, scaled so that ``4J - I^2 = 1``. Raises :class:`ParameterError` when no
    ellipsoid fits."""
    d = _design(x)
    s = d.T @ d
    s11, s12, s22 = s[:6, :6], s[:6, 6:], s[6:, 6:]
    k = 4.0
    c1 = np.zeros((6, 6))
    c1[:3, :3] = k / 2.0 - 1.0
    np.fill_diagonal(c1[:3, :3], -1.0)
    c1[3:, 3:] = -k * np.eye(3)
    try:
        t = np.linalg.solve(s22, s12.T)                     # S22^-1 S12^T
        m = np.linalg.solve(c1, s11 - s12 @ t)
    except np.linalg.LinAlgError:
        raise ParameterError("magnetometer samples: the quadric fit is singular; expected samples that span "
                             "many orientations") from None
    w, v = np.linalg.eig(m)
    w, v = np.real(w), np.real(v)
    candidates = np.flatnonzero(w > 0)
    if candidates.size == 0:
        raise ParameterError("magnetometer samples: no ellipsoid fits them (no positive eigenvalue in the "
                             "Li-Griffiths fit); expected samples that span many orientations")
    v1 = v[:, candidates[np.argmax(w[candidates])]]
    return np.concatenate([v1, -t @ v1])


def _quadric_to_calibration(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``h`` and matrix ``M`` of ``(x - h)^T M (x - h) = 1`` from quadric coefficients;
    raises :class:`ParameterError` when the quadric is not an ellipsoid."""
    a, b, c, f, g, hh, p, q, r, d = v
    A = np.array([[a, hh, g], [hh, b, f], [g, f, c]])
    lin = np.array([p, q, r])
    if np.trace(A) < 0:
        A, lin, d = -A, -lin, -d
    try:
        centre = -np.linalg.solve(A, lin)
    except np.linalg.LinAlgError:
        raise ParameterError("magnetometer samples: the fitted quadric has no centre; expected samples that "
                             "span many orientations") from None
    kk = float(centre @ A @ centre - d)
    ev = np.linalg.eigvalsh(A)
    if kk <= 0 or ev[0] <= 0:
        raise ParameterError(f"magnetometer samples: the fitted quadric is not an ellipsoid (eigenvalues "
                             f"{np.round(ev / max(abs(ev).max(), 1e-300), 4).tolist()}); expected samples that "
                             f"span many orientations in a homogeneous field")
    return centre, A / kk


def _sqrtm_spd(m: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (m + m.T))
    return (v * np.sqrt(np.maximum(w, 0.0))) @ v.T


#: Index pairs of the six free elements of the symmetric soft-iron matrix.
_SYM = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))


def _sym_from(theta: np.ndarray) -> np.ndarray:
    s = np.empty((3, 3))
    for k, (i, j) in enumerate(_SYM):
        s[i, j] = s[j, i] = theta[k]
    return s


def _residuals(x: np.ndarray, centre: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``r = |S (x - h)| - 1`` with ``d = x - h`` and ``u = S d``."""
    d = x - centre
    u = d @ s.T
    return np.linalg.norm(u, axis=1) - 1.0, d, u


def _jacobian(s: np.ndarray, d: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N, 9) derivatives of ``|S d|`` (``d = x - h``, ``u = S d``) by ``h`` (3) and the six free
    elements of the symmetric ``S`` (order :data:`_SYM`)."""
    n = np.maximum(np.linalg.norm(u, axis=1), 1e-300)
    jac = np.empty((d.shape[0], 9))
    jac[:, :3] = -(u @ s) / n[:, None]                  # d|S d| / dh = -(S^T u)^T / |u|
    for k, (i, j) in enumerate(_SYM):
        col = u[:, i] * d[:, j] if i == j else u[:, i] * d[:, j] + u[:, j] * d[:, i]
        jac[:, 3 + k] = col / n
    return jac


def _refine(x: np.ndarray, centre: np.ndarray, s: np.ndarray, max_iterations: int = 100,
            tolerance: float = 1e-12) -> tuple[np.ndarray, np.ndarray, int]:
    """Levenberg-Marquardt on ``sum (|S (x_i - h)| - 1)^2`` over ``h`` (3) and symmetric ``S`` (6)."""
    theta = np.concatenate([centre, [s[i, j] for i, j in _SYM]])
    r, d, u = _residuals(x, centre, s)
    cost = float(r @ r)
    lam = 1e-3
    it = 0
    while it < max_iterations:
        it += 1
        jac = _jacobian(_sym_from(theta[3:]), d, u)
        jtj, jtr = jac.T @ jac, jac.T @ r
        improved, rel = False, 0.0
        while lam < 1e12:
            step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr)
            cand = theta + step
            r_c, d_c, u_c = _residuals(x, cand[:3], _sym_from(cand[3:]))
            cost_c = float(r_c @ r_c)
            if cost_c < cost:
                rel = (cost - cost_c) / max(cost, 1e-300)
                theta, r, d, u, cost = cand, r_c, d_c, u_c, cost_c
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < tolerance or np.abs(step).max() < 1e-12:
            break
    return theta[:3], _sym_from(theta[3:]), it


def check_coverage(m: np.ndarray, min_spread: float = MIN_SPREAD) -> None:
    """Raise :class:`ParameterError` unless the samples (N, 3) spread along every principal direction
    by at least ``min_spread`` times their mean magnitude (std; see the module docstring)."""
    centred = m - m.mean(axis=0)
    w, v = np.linalg.eigh(centred.T @ centred / m.shape[0])
    spread = np.sqrt(np.maximum(w, 0.0))
    mean_norm = float(np.linalg.norm(m, axis=1).mean())
    if mean_norm <= 0 or spread[0] < min_spread * mean_norm:
        axis = v[:, 0] * np.sign(v[np.argmax(np.abs(v[:, 0])), 0])
        raise ParameterError(
            f"magnetometer samples span too few orientations: their spread along the weakest direction "
            f"(body {(np.round(axis, 2) + 0.0).tolist()}) is {spread[0] * 1e6:.3g} uT (std), "
            f"{100 * spread[0] / max(mean_norm, 1e-300):.2g} % of their mean magnitude {mean_norm * 1e6:.3g} uT; "
            f"expected >= {100 * min_spread:.3g} % (turn the sensor through many orientations: every axis then "
            f"sweeps about the field norm / sqrt(3), 58 %)")


def fit_ellipsoid(m: np.ndarray, *, refine: bool = True, min_spread: float = MIN_SPREAD,
                  min_condition: float = MIN_CONDITION,
                  min_direction_moment: float = MIN_DIRECTION_MOMENT) -> MagFit:
    """Fit the hard/soft-iron calibration to magnetometer samples.

    Args:
        m: (N, 3) magnetic field samples, tesla, body frame, taken while the sensor is turned
            through many orientations in a homogeneous field (any order).
        refine: Levenberg-Marquardt refinement of the algebraic fit (recommended).
        min_spread: coverage check before the fit (fraction of the mean magnitude, see the module
            docstring); 0 switches it off.
        min_condition: conditioning check after the fit (smallest / largest eigenvalue of the
            Gauss-Newton matrix); 0 switches it off.
        min_direction_moment: coverage check after the fit (smallest eigenvalue of the calibrated
            directions' second-moment matrix); 0 switches it off.

    Returns:
        A :class:`MagFit`: the calibration mapping the ellipsoid onto a sphere of radius
        ``field_norm`` (soft iron symmetric, determinant 1) and the residual statistics.

    Raises:
        ParameterError: wrong shape, too few or non-finite samples, too few orientations, or no
            ellipsoid fits; the message says what was expected.
    """
    m = np.asarray(m, dtype=float)
    if m.ndim != 2 or m.shape[1] != 3:
        raise ParameterError(f"magnetometer samples: expected an (N, 3) array, got shape {m.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(m), axis=1))
    if bad.size:
        raise ParameterError(f"magnetometer samples: expected finite values, got {m[bad[0]].tolist()} at row "
                             f"{bad[0]} ({bad.size} such rows)")
    if m.shape[0] < MIN_SAMPLES:
        raise ParameterError(f"magnetometer samples: expected at least {MIN_SAMPLES} samples, got {m.shape[0]}")
    if min_spread > 0:
        check_coverage(m, min_spread)
    # centre and scale: the quadric's columns then have comparable magnitudes (tesla^2 ~ 1e-9)
    offset = m.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((m - offset) ** 2, axis=1))))
    if not scale > 0:
        raise ParameterError("magnetometer samples: all samples are equal; expected samples that span many "
                             "orientations")
    x = (m - offset) / scale
    centre, mat = _quadric_to_calibration(_li_griffiths(x))
    s = _sqrtm_spd(mat)                                  # |S (x - c)| = 1 on the fitted ellipsoid
    iterations = 0
    if refine:
        centre, s, iterations = _refine(x, centre, s)
        if np.linalg.eigvalsh(s)[0] <= 0:
            raise ParameterError("magnetometer samples: the refined fit is not an ellipsoid; expected samples "
                                 "that span many orientations in a homogeneous field")
    r, d, u = _residuals(x, centre, s)
    jac = _jacobian(s, d, u)
    jtj = jac.T @ jac
    ev = np.linalg.eigvalsh(jtj)
    condition = float(ev[0] / ev[-1]) if ev[-1] > 0 else 0.0
    if min_condition > 0 and condition < min_condition:
        raise ParameterError(f"magnetometer samples do not determine the ellipsoid: the fit is ill-conditioned "
                             f"(smallest / largest eigenvalue of J^T J {condition:.2g}; expected >= "
                             f"{min_condition:g}): turn the sensor through more orientations, about all three axes")
    cov = np.linalg.pinv(jtj) * float(r @ r) / max(x.shape[0] - 9, 1)
    det = float(np.linalg.det(s))
    norm_x = det ** (-1.0 / 3.0)                         # F in the scaled units: det(S F) = 1
    soft = s * norm_x
    hard = offset + scale * centre
    field_norm = norm_x * scale
    calibration = MagCalibration(hard_iron=hard, soft_iron=0.5 * (soft + soft.T))
    cal = calibration.apply(m)
    norms = np.linalg.norm(cal, axis=1)
    dirs = cal / np.maximum(norms, 1e-300)[:, None]
    moments = np.linalg.eigvalsh(dirs.T @ dirs / m.shape[0])
    if min_direction_moment > 0 and moments[0] < min_direction_moment:
        raise ParameterError(f"magnetometer samples span too few orientations: the calibrated directions' "
                             f"smallest second moment is {moments[0]:.3g}; expected >= {min_direction_moment:g} "
                             f"(1/3 for an even cover of the sphere; turn the sensor about more than one axis)")
    raw_norms = np.linalg.norm(m, axis=1)
    mean_before = float(raw_norms.mean())
    return MagFit(calibration=calibration, field_norm=field_norm, samples=int(m.shape[0]),
                  rms_before=float(np.sqrt(np.mean((raw_norms - mean_before) ** 2))),
                  rms_after=float(np.sqrt(np.mean((norms - field_norm) ** 2))),
                  max_after=float(np.abs(norms - field_norm).max()), mean_norm_before=mean_before,
                  direction_moments=moments, iterations=iterations, condition=condition,
                  hard_iron_std=scale * np.sqrt(np.maximum(np.diag(cov)[:3], 0.0)))


def match_to_imu(t_imu: np.ndarray, t_mag: np.ndarray, mag: np.ndarray, max_age: float) -> np.ndarray:
    """The magnetometer sample each IMU sample fuses, by stamp (the filter node's rule): a sample
    of stamp ``s`` goes to the first IMU sample stamped after ``s`` (in the IMU samples' order: one
    stamped later than every IMU sample before it), if that is at most ``max_age`` seconds later
    (else it is dropped); of several for one IMU sample the latest wins. A magnetometer sample
    published right after the IMU sample of the same stamp is thus fused with the next one, which
    is when the node has it whatever the order of arrival.

    ``t_imu`` (T,) s in the order the samples come (NaN: invalid); ``t_mag`` (M,) s, increasing; ``mag`` (M, 3)
    tesla. Returns (T, 3) with NaN rows for IMU samples without a magnetometer sample (what
    ``run_filter(mag=...)`` takes).
    """
    t_imu, t_mag = np.asarray(t_imu, float), np.asarray(t_mag, float)
    out = np.full((t_imu.shape[0], 3), np.nan)
    if t_imu.shape[0] == 0:
        return out
    # a sample is taken where the stamps first pass it (an invalid, NaN stamp passes nothing)
    latest = np.maximum.accumulate(np.where(np.isnan(t_imu), -np.inf, t_imu))
    k = np.searchsorted(latest, t_mag, side="right")
    ok = k < t_imu.shape[0]
    ok[ok] &= t_imu[k[ok]] - t_mag[ok] <= max_age
    j = np.flatnonzero(ok)
    out[k[j]] = np.asarray(mag, float)[j]          # fancy assignment: the last (latest) j of a k wins
    return out
