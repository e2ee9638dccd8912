r"""Problem 1: estimating the unknown scalar parameter ``a`` with an EKF, and the exact posterior.

System (all noises independent across time and of each other)::

    x_{k+1} = a x_k + eps_k,          eps_k ~ N(0, q),  q = 1
    y_k     = sqrt(x_k^2 + 1) + nu_k,  nu_k  ~ N(0, r),  r = 1/2   (variances)
    x_0 ~ N(1, 2),   observations D = {y_1, ..., y_N}   (there is no y_0)

Simulation (:func:`simulate`), exactly::

    rng = numpy.random.default_rng(seed)
    x_0 = 1 + sqrt(2) * rng.standard_normal()        # 1st draw
    w   = rng.standard_normal((N, 2))                # then 2N draws, row by row
    x_k = a x_{k-1} + sqrt(q) * w[k-1, 0]            # eps_{k-1}, k = 1..N
    y_k = sqrt(x_k^2 + 1) + sqrt(r) * w[k-1, 1]      # nu_k
    (std = sqrt(variance); the stream is eps_0, nu_1, eps_1, nu_2, ... so the first k
    observations do not depend on N)

EKF on the augmented state ``z = (x, a)`` (:func:`run_ekf`); ``a`` is a constant, optionally
given an artificial random walk of variance ``q_a`` per step::

    f(z) = (a x, a)                      F = df/dz = [[d(ax)/dx, d(ax)/da],  = [[a, x],
                                                      [da/dx,    da/da   ]]    [0, 1]]
    h(z) = sqrt(x^2 + 1)                 H = dh/dz = [(1/2)(x^2 + 1)^(-1/2) 2x, 0]
                                                   = [x / sqrt(x^2 + 1), 0]
    Q = diag(q, q_a),  R = r    (eps_k enters x only; a is independent of x_0 a priori)

    prior    z_0|0 = (1, a_0),  P_0|0 = diag(2, s_0^2)
    predict  z_k|k-1 = f(z_k-1|k-1),  P_k|k-1 = F P_k-1|k-1 F^T + Q     (F at z_k-1|k-1)
    update   S = H P H^T + R,  K = P H^T / S                            (H at z_k|k-1)
             z_k|k = z_k|k-1 + K (y_k - h(z_k|k-1))
             P_k|k = (I - K H) P_k|k-1 (I - K H)^T + K R K^T           (Joseph form)
    mu_k = z_k|k[1],  sigma_k^2 = P_k|k[1, 1]

Two facts follow directly from these equations (both are checked in the tests):

* ``a_0 = 0`` is a fixed point: x_1|0 = a_0 x_0|0 = 0, so H = 0, K = 0 and nothing is ever
  learned (mu_k = 0, sigma_k^2 = s_0^2 + k q_a).  The default prior mean is therefore 0.5.
* The EKF is equivariant under a_0 -> -a_0: every mu_k changes sign exactly (x_k|k picks up
  a factor (-1)^k).  Its sign is inherited from the prior, not learned from the data.

Exact posterior (:func:`exact_posterior`).  The map (x_k, eps_k, a) -> ((-1)^k x_k,
(-1)^(k+1) eps_k, -a) leaves x_0, the noise law and every y_k = sqrt(x_k^2 + 1) + nu_k
unchanged, so p(y_1:k | a) = p(y_1:k | -a) exactly: the data carry no information about the
sign of ``a``.  Equivalently, u_k = |x_k| is itself a Markov chain whose law depends on |a|
only::

    p(u' | u, a) = phi(u' - |a| u) + phi(u' + |a| u),   u, u' >= 0,  phi = N(0, q) pdf

and y_k depends on u_k only.  :func:`grid_log_likelihood` runs a point-mass (grid) filter
over x (or over u = |x|) for every ``a`` on a grid and accumulates the evidence
log p(y_1:k | a) = sum_j log p(y_j | y_1:j-1, a); the posterior is
p(a | y_1:k) = N(a; a_0, s_0^2) p(y_1:k | a) / Z_k, with Z_k from a quadrature rule on a
grid that is dense where the posterior is sharp (trapezoid in a smooth mapped variable).

Pure numpy/scipy; no ROS imports.  Run ``python -m ukf_orientation_node.ekf_parameter -h``.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import ctypes
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.special import logsumexp

__all__ = [
    "Model", "EKFSettings", "Simulation", "EKFResult", "Posterior", "MonteCarloResult",
    "simulate", "f", "jacobian_f", "h", "jacobian_h", "run_ekf", "grid_log_likelihood",
    "exact_posterior", "monte_carlo", "plot", "main",
]


# --------------------------------------------------------------------------- model & settings

@dataclass(frozen=True)
class Model:
    """The known part of the system: noise variances and the law of x_0."""

    q: float = 1.0        # Var(eps_k)
    r: float = 0.5        # Var(nu_k)
    x0_mean: float = 1.0  # E[x_0]
    x0_var: float = 2.0   # Var(x_0)


@dataclass(frozen=True)
class EKFSettings:
    """Documented choices of the estimator: the prior a ~ N(a0, var_a0) and the random walk on a.

    ``a0 = 0`` is an EKF fixed point (see module docstring), hence the default 0.5.  ``q_a = 0``
    means ``a`` is treated as exactly constant (it is).  The exact posterior uses the same prior.
    """

    a0: float = 0.5
    var_a0: float = 1.0
    q_a: float = 0.0

    def __post_init__(self) -> None:
        if not (self.var_a0 > 0.0 and np.isfinite(self.var_a0)):
            raise ValueError("var_a0 must be positive and finite")
        if not (self.q_a >= 0.0 and np.isfinite(self.q_a)):
            raise ValueError("q_a must be >= 0")
        if not np.isfinite(self.a0):
            raise ValueError("a0 must be finite")


MODEL = Model()


# --------------------------------------------------------------------------- simulation

@dataclass(frozen=True)
class Simulation:
    """One simulated data set: ``x[k]`` for k = 0..N and ``y[k-1]`` = y_k for k = 1..N."""

    a: float
    seed: int
    x: np.ndarray
    y: np.ndarray


def simulate(a: float = -1.0, steps: int = 100, seed: int = 0, model: Model = MODEL) -> Simulation:
    """Simulate x_0..x_N and y_1..y_N with ``default_rng(seed)`` (draw order: module docstring)."""
    if steps < 1:
        raise ValueError("steps must be >= 1")
    rng = np.random.default_rng(seed)
    x = np.empty(steps + 1)
    x[0] = model.x0_mean + np.sqrt(model.x0_var) * rng.standard_normal()
    w = rng.standard_normal((steps, 2))
    with np.errstate(over="ignore", invalid="ignore"):  # |a| > 1 may overflow: caller checks
        for k in range(1, steps + 1):
            x[k] = a * x[k - 1] + np.sqrt(model.q) * w[k - 1, 0]
        y = np.sqrt(x[1:] ** 2 + 1.0) + np.sqrt(model.r) * w[:, 1]
    return Simulation(a=float(a), seed=int(seed), x=x, y=y)


# --------------------------------------------------------------------------- EKF

def f(z: np.ndarray) -> np.ndarray:
    """Process model f(x, a) = (a x, a); ``z`` has shape (..., 2)."""
    z = np.asarray(z, dtype=float)
    return np.stack([z[..., 1] * z[..., 0], z[..., 1]], axis=-1)


def jacobian_f(z: np.ndarray) -> np.ndarray:
    """F = df/dz = [[a, x], [0, 1]], shape (..., 2, 2)."""
    z = np.asarray(z, dtype=float)
    F = np.zeros(z.shape[:-1] + (2, 2))
    F[..., 0, 0] = z[..., 1]
    F[..., 0, 1] = z[..., 0]
    F[..., 1, 1] = 1.0
    return F


def h(z: np.ndarray) -> np.ndarray:
    """Measurement model h(x, a) = sqrt(x^2 + 1), shape (...,)."""
    z = np.asarray(z, dtype=float)
    return np.sqrt(z[..., 0] ** 2 + 1.0)


def jacobian_h(z: np.ndarray) -> np.ndarray:
    """H = dh/dz = [x / sqrt(x^2 + 1), 0], shape (..., 1, 2)."""
    z = np.asarray(z, dtype=float)
    H = np.zeros(z.shape[:-1] + (1, 2))
    H[..., 0, 0] = z[..., 0] / np.sqrt(z[..., 0] ** 2 + 1.0)
    return H


@dataclass(frozen=True)
class EKFResult:
    """Filtered means ``z`` (..., N, 2) and covariances ``P`` (..., N, 2, 2) for k = 1..N."""

    z: np.ndarray
    P: np.ndarray

    @property
    def mu(self) -> np.ndarray:
        """mu_k = E[a | y_1:k] as estimated by the EKF, shape (..., N)."""
        return self.z[..., 1]

    @property
    def sigma(self) -> np.ndarray:
        """sigma_k = sqrt(Var(a | y_1:k)) as estimated by the EKF, shape (..., N)."""
        return np.sqrt(self.P[..., 1, 1])


def run_ekf(y: np.ndarray, settings: EKFSettings = EKFSettings(),
            model: Model = MODEL) -> EKFResult:
    """EKF over z = (x, a) for ``y`` of shape (..., N); leading axes are independent runs."""
    y = np.asarray(y, dtype=float)
    batch, n = y.shape[:-1], y.shape[-1]
    z = np.broadcast_to(np.array([model.x0_mean, settings.a0]), batch + (2,)).copy()
    P = np.broadcast_to(np.diag([model.x0_var, settings.var_a0]), batch + (2, 2)).copy()
    Q = np.diag([model.q, settings.q_a])
    eye = np.eye(2)
    zs = np.empty(batch + (n, 2))
    Ps = np.empty(batch + (n, 2, 2))
    for k in range(n):
        # predict: z = f(z), P = F P F^T + Q  (F evaluated at the previous posterior mean)
        F = jacobian_f(z)
        z = f(z)
        P = F @ P @ np.swapaxes(F, -1, -2) + Q
        # update with y_k: S = H P H^T + R, K = P H^T / S
        H = jacobian_h(z)                                     # (..., 1, 2)
        Ht = np.swapaxes(H, -1, -2)                           # (..., 2, 1)
        S = (H @ P @ Ht)[..., 0, 0] + model.r                 # (...,)
        K = (P @ Ht)[..., 0] / S[..., None]                   # (..., 2)
        z = z + K * (y[..., k] - h(z))[..., None]
        IKH = eye - K[..., :, None] * H                       # (..., 2, 2)
        P = IKH @ P @ np.swapaxes(IKH, -1, -2) + model.r * K[..., :, None] * K[..., None, :]
        zs[..., k, :] = z
        Ps[..., k, :, :] = P
    return EKFResult(z=zs, P=Ps)


# --------------------------------------------------------------------------- exact posterior

@contextlib.contextmanager
def _single_threaded_blas():
    """Run the loaded OpenBLAS libraries single-threaded inside the block (else a no-op).

    The grid filter does ~10^4 small products (~170 x 170 times 170 x 100): threading them
    gains little on an idle machine and was ~8x slower on a busy one (measured, 2 cores).
    """
    controls = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "openblas" in line and "/" in line})
        for path in paths:
            lib = ctypes.CDLL(path)
            for name in ("scipy_openblas_{}_num_threads64_", "openblas_{}_num_threads64_",
                         "scipy_openblas_{}_num_threads", "openblas_{}_num_threads"):
                setter = getattr(lib, name.format("set"), None)
                getter = getattr(lib, name.format("get"), None)
                if setter is not None and getter is not None:
                    getter.restype = ctypes.c_int
                    controls.append((setter, int(getter())))
                    break
    except OSError:
        pass
    for setter, _ in controls:
        setter(ctypes.c_int(1))
    try:
        yield
    finally:
        for setter, old in controls:
            setter(ctypes.c_int(old))


def _log_normal_pdf(x: np.ndarray, mean: np.ndarray | float, var: float) -> np.ndarray:
    return -0.5 * (x - mean) ** 2 / var - 0.5 * np.log(2.0 * np.pi * var)


def _x_half_width(y: np.ndarray, model: Model) -> float:
    """Grid half-width: beyond max(y) + 8 the likelihood is < exp(-64 / (2 r)) of its peak."""
    return float(max(np.max(y) + 8.0, abs(model.x0_mean) + 10.0 * np.sqrt(model.x0_var)))


MAX_X_POINTS = 1500  # per axis; a = -1, N = 100 needs ~170 (max y ~ 35)


def grid_log_likelihood(y: np.ndarray, a_values: np.ndarray, *, dx: float = 0.25,
                        folded: bool = True, model: Model = MODEL) -> np.ndarray:
    """Cumulative evidence log p(y_1:k | a) for every k and every value in ``a_values``.

    Point-mass filter on the midpoint grid x_i = (i + 1/2) dx (masses p_i), for each a:
    ``pred_i = sum_j phi(x_i - a x_j) p_j dx``, ``c_k = sum_i N(y_k; sqrt(x_i^2 + 1), r) pred_i``,
    ``p = lik * pred / c_k`` and log p(y_1:k | a) = sum_{j<=k} log c_j.

    ``folded=True`` filters u = |x| >= 0 with the kernel phi(u - |a| v) + phi(u + |a| v) (it
    uses only |a|); ``folded=False`` filters signed x on a grid symmetric about 0 (slower; used to
    verify the sign symmetry).  ``y`` has shape (..., N); the result has shape (..., N, len(a)).
    Mass leaving the grid (|x| > max(y) + 8) is dropped; it has negligible likelihood.
    """
    y = np.asarray(y, dtype=float)
    batch, n = y.shape[:-1], y.shape[-1]
    yb = y.reshape(-1, n)                                            # (M, N)
    a_values = np.atleast_1d(np.asarray(a_values, dtype=float))
    if not np.all(np.isfinite(y)):
        raise ValueError("observations must be finite")
    half = _x_half_width(y, model)
    if half / dx > MAX_X_POINTS:
        raise ValueError(f"max(y) = {np.max(y):.3g} needs more than {MAX_X_POINTS} x-grid "
                         "points (|x| grows too fast for the grid filter)")
    u = (np.arange(int(np.ceil(half / dx))) + 0.5) * dx              # u >= 0 midpoints
    x = u if folded else np.concatenate([-u[::-1], u])
    # log-likelihood of every y_k at every grid point, shifted per (k, run) to avoid underflow
    loglik = _log_normal_pdf(yb.T[:, None, :], np.sqrt(x ** 2 + 1.0)[None, :, None], model.r)
    shift = loglik.max(axis=1)                                       # (N, M)
    lik = np.exp(loglik - shift[:, None, :])                         # (N, len(x), M)
    p0 = np.exp(_log_normal_pdf(x, model.x0_mean, model.x0_var))
    if folded:
        p0 = p0 + np.exp(_log_normal_pdf(-x, model.x0_mean, model.x0_var))
    p0 = p0 / p0.sum()
    out = np.empty((len(a_values), n, yb.shape[0]))
    c_norm = dx / np.sqrt(2.0 * np.pi * model.q)
    with _single_threaded_blas():
        _grid_filter(x, a_values, folded, p0, lik, shift, model.q, c_norm, out)
    return out.transpose(2, 1, 0).reshape(batch + (n, len(a_values)))


def _grid_filter(x: np.ndarray, a_values: np.ndarray, folded: bool, p0: np.ndarray,
                 lik: np.ndarray, shift: np.ndarray, q: float, c_norm: float,
                 out: np.ndarray) -> None:
    """Inner loop of :func:`grid_log_likelihood`: fills out[ia, k, run] = log p(y_1:k | a)."""
    n, runs = lik.shape[0], lik.shape[2]
    for ia, a in enumerate(a_values):
        d = x[:, None] - (abs(a) if folded else a) * x[None, :]
        T = np.exp(-0.5 * d * d / q)                                 # T_ij = phi(x_i - a x_j)
        if folded:
            d = x[:, None] + abs(a) * x[None, :]
            T += np.exp(-0.5 * d * d / q)                            # ... + phi(u_i + |a| u_j)
        T *= c_norm
        p = np.repeat(p0[:, None], runs, axis=1)                     # (len(x), runs)
        w = np.empty_like(p)
        total = np.zeros(runs)
        with np.errstate(divide="ignore"):
            for k in range(n):
                np.matmul(T, p, out=w)                               # predict
                w *= lik[k]                                          # update (unnormalised)
                c = w.sum(axis=0)                                    # p(y_k | y_1:k-1, a)
                total += np.log(c) + shift[k]
                np.divide(w, np.maximum(c, 1e-300), out=p)           # c = 0: all mass lost
                out[ia, k] = total


@dataclass(frozen=True)
class Posterior:
    """Exact posterior of ``a`` on a grid: ``density[..., k-1, i]`` = p(a_i | y_1:k), k = 1..N.

    ``weights`` are quadrature weights, so ``(density * weights).sum(-1) == 1``.
    """

    a: np.ndarray
    weights: np.ndarray
    density: np.ndarray
    mean: np.ndarray = field(init=False)
    std: np.ndarray = field(init=False)
    prob_negative: np.ndarray = field(init=False)
    abs_mean: np.ndarray = field(init=False)
    abs_std: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        w = self.density * self.weights
        mean = w @ self.a
        var = np.maximum(w @ self.a ** 2 - mean ** 2, 0.0)
        abs_mean = w @ np.abs(self.a)
        abs_var = np.maximum(w @ self.a ** 2 - abs_mean ** 2, 0.0)
        neg = np.where(self.a < 0.0, 1.0, np.where(self.a == 0.0, 0.5, 0.0))
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", np.sqrt(var))
        object.__setattr__(self, "prob_negative", w @ neg)
        object.__setattr__(self, "abs_mean", abs_mean)
        object.__setattr__(self, "abs_std", np.sqrt(abs_var))


def _trapezoid_weights(a: np.ndarray) -> np.ndarray:
    d = np.diff(a)
    w = np.zeros_like(a)
    w[:-1] += 0.5 * d
    w[1:] += 0.5 * d
    return w


def _abs_posterior_moments(b: np.ndarray, ll_last: np.ndarray, settings: EKFSettings
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of |a| given y_1:N on a uniform grid ``b`` >= 0 (prior folded onto |a|)."""
    prior = np.logaddexp(_log_normal_pdf(b, settings.a0, settings.var_a0),
                         _log_normal_pdf(-b, settings.a0, settings.var_a0))
    lp = (prior + ll_last).reshape(-1, b.size)
    w = np.exp(lp - lp.max(axis=-1, keepdims=True)) * _trapezoid_weights(b)
    w /= w.sum(axis=-1, keepdims=True)
    m = w @ b
    return m, np.sqrt(np.maximum(w @ b ** 2 - m ** 2, 0.0))


def _abs_a_grid(y: np.ndarray, settings: EKFSettings, model: Model, da_coarse: float, dt: float,
                h_max: float, dx: float, a_max: float | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|a| grid for :func:`exact_posterior`, its quadrature weights, and log p(y_1:k | |a|) on
    it, shape (..., N, n).

    Locate the final posterior of |a|: a coarse pass (spacing ``da_coarse`` on [0, a_max]), then
    zoom passes (17 points on [min(m - 4 s), max(m + 4 s)] +- the previous spacing) until the
    spacing resolves the std.  This gives a centre c (median over runs of E[|a| | y_1:N]) and a
    width w (smallest std).  The final grid is a_j = tau^-1(j) for the smooth odd map
    tau(a) = a / h_max + (asinh((a - c) / w) + asinh((a + c) / w)) / dt,
    i.e. spacing ~ dt w at a = +-c, ~ dt |a -+ c| nearby and at most h_max.  The weights are
    the trapezoidal rule in the uniform variable tau (w_j = 1 / tau'(a_j)), which stays
    spectrally accurate for smooth integrands (the plain trapezoid on the non-uniform a_j would
    be only second order), so a few hundred points resolve the prior and a posterior with
    std ~ 0.01 alike.
    """
    if a_max is None:
        a_max = abs(settings.a0) + 5.0 * np.sqrt(settings.var_a0)
    b = np.linspace(0.0, a_max, int(np.ceil(a_max / da_coarse)) + 1)
    m, s = _abs_posterior_moments(
        b, grid_log_likelihood(y, b, dx=dx, folded=True, model=model)[..., -1, :], settings)
    h = b[1] - b[0]
    for _ in range(10):
        if np.min(s) >= h:
            break
        lo = max(float(np.min(m - 4.0 * s)) - h, 0.0)
        hi = min(float(np.max(m + 4.0 * s)) + h, a_max)
        if (hi - lo) / 16.0 > 0.8 * h:  # the runs' modes are spread out: cannot zoom further
            break
        b = np.linspace(lo, hi, 17)
        m, s = _abs_posterior_moments(
            b, grid_log_likelihood(y, b, dx=dx, folded=True, model=model)[..., -1, :], settings)
        h = b[1] - b[0]
    c = float(np.median(m))
    width = float(np.clip(np.min(s), 1e-4, 0.2))

    def tau(v: np.ndarray) -> np.ndarray:  # smooth, odd, increasing: grid index as a function of a
        return v / h_max + (np.arcsinh((v - c) / width) + np.arcsinh((v + c) / width)) / dt

    def dtau(v: np.ndarray) -> np.ndarray:
        return 1.0 / h_max + (1.0 / np.hypot(width, v - c) + 1.0 / np.hypot(width, v + c)) / dt

    target = np.linspace(0.0, tau(a_max), int(np.ceil(tau(a_max))) + 1)
    lo, hi = np.zeros_like(target), np.full_like(target, a_max)
    for _ in range(60):  # bisection: the grid must be the exact image of a uniform one
        mid = 0.5 * (lo + hi)
        below = tau(mid) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    grid = 0.5 * (lo + hi)
    grid[0], grid[-1] = 0.0, a_max
    weights = (target[1] - target[0]) / dtau(grid)  # da = (da/dtau) dtau, exact for the map
    weights[-1] *= 0.5
    return grid, weights, grid_log_likelihood(y, grid, dx=dx, folded=True, model=model)


def exact_posterior(y: np.ndarray, settings: EKFSettings = EKFSettings(), model: Model = MODEL, *,
                    da_coarse: float = 0.2, dt: float = 0.15, h_max: float = 0.1,
                    dx: float = 0.25, a_max: float | None = None) -> Posterior:
    """p(a | y_1:k) = N(a; a0, var_a0) p(y_1:k | |a|) / Z_k on a grid symmetric about 0, k = 1..N.

    The evidence comes from the folded grid filter (:func:`grid_log_likelihood`) on |a| and is
    mirrored to a < 0 (exact, see module docstring).  Grid on [-a_max, a_max] (default
    a_max = |a0| + 5 sqrt(var_a0)), denser around the final posterior of |a| (see
    :func:`_abs_a_grid`); ``dx`` is the x-grid step.  ``y`` may be batched, shape (..., N),
    and then shares one grid.
    """
    abs_a, abs_w, ll = _abs_a_grid(np.asarray(y, dtype=float), settings, model, da_coarse, dt,
                                   h_max, dx, a_max)
    a = np.concatenate([-abs_a[:0:-1], abs_a])
    weights = np.concatenate([abs_w[:0:-1], abs_w])
    lp = _log_normal_pdf(a, settings.a0, settings.var_a0) + np.concatenate(
        [ll[..., :0:-1], ll], axis=-1)
    lp = lp - logsumexp(lp + np.log(weights), axis=-1, keepdims=True)
    return Posterior(a=a, weights=weights, density=np.exp(lp))


# --------------------------------------------------------------------------- Monte Carlo

DEFAULT_CHECKPOINTS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)


@dataclass(frozen=True)
class MonteCarloResult:
    """Per-run EKF and exact-posterior summaries, shape (runs, N); run i uses seed seed0 + i."""

    a_true: float
    seed0: int
    settings: EKFSettings
    mu: np.ndarray
    sigma: np.ndarray
    post_mean: np.ndarray | None
    post_std: np.ndarray | None
    post_p_negative: np.ndarray | None
    post_abs_mean: np.ndarray | None
    post_abs_std: np.ndarray | None

    def table(self, checkpoints: Sequence[int] | None = None) -> list[dict[str, float]]:
        """Summary rows at the given k (default: 1, 2, 5, 10, ... up to N, plus N).

        ``*_err`` are medians over runs of |estimate - a|, ``*_abs_err`` of |estimate - |a||,
        ``*_cover`` the fraction of runs with |estimate - a| < 2 std (``*_abs_cover``: for |a|,
        using |mu_k| for the EKF and E[|a| | y] +- 2 std(|a|) for the exact posterior);
        ``ekf_sign_ok`` / ``ekf_near_0`` are the fractions with sign(mu_k) = sign(a) and with
        |mu_k| < |a| / 2; ``exact_p_neg`` is the median of P(a < 0 | y_1:k).
        """
        n = self.mu.shape[1]
        if checkpoints is None:
            checkpoints = [k for k in DEFAULT_CHECKPOINTS if k < n] + [n]
        a, abs_a = self.a_true, abs(self.a_true)
        rows = []
        for k in checkpoints:
            i = k - 1
            mu, sg = self.mu[:, i], self.sigma[:, i]
            row = {
                "k": k,
                "ekf_err": float(np.median(np.abs(mu - a))),
                "ekf_sigma": float(np.median(sg)),
                "ekf_cover": float(np.mean(np.abs(mu - a) < 2.0 * sg)),
                "ekf_sign_ok": float(np.mean(np.sign(mu) == np.sign(a))),
                "ekf_near_0": float(np.mean(np.abs(mu) < 0.5 * abs_a)),
                "ekf_abs_err": float(np.median(np.abs(np.abs(mu) - abs_a))),
                "ekf_abs_cover": float(np.mean(np.abs(np.abs(mu) - abs_a) < 2.0 * sg)),
            }
            if self.post_mean is not None:
                pm, ps = self.post_mean[:, i], self.post_std[:, i]
                am, asd = self.post_abs_mean[:, i], self.post_abs_std[:, i]
                row.update({
                    "exact_err": float(np.median(np.abs(pm - a))),
                    "exact_std": float(np.median(ps)),
                    "exact_cover": float(np.mean(np.abs(pm - a) < 2.0 * ps)),
                    "exact_p_neg": float(np.median(self.post_p_negative[:, i])),
                    "exact_abs_err": float(np.median(np.abs(am - abs_a))),
                    "exact_abs_std": float(np.median(asd)),
                    "exact_abs_cover": float(np.mean(np.abs(am - abs_a) < 2.0 * asd)),
                })
            rows.append(row)
        return rows


def monte_carlo(runs: int, steps: int = 100, settings: EKFSettings = EKFSettings(),
                model: Model = MODEL, *, a_true: float = -1.0, seed0: int = 0,
                exact: bool = True, batch: int = 100, dx: float = 0.4) -> MonteCarloResult:
    """Simulate ``runs`` data sets (seeds seed0, seed0 + 1, ...) and run the EKF on all at once
    (vectorised over runs); with ``exact`` also the exact posterior, ``batch`` runs sharing one
    grid.  The x-grid step ``dx = 0.4`` (vs 0.25 for single runs) changed the posterior moments of
    200 runs by <= 3e-6 and makes the grid filter ~2.5x cheaper."""
    if runs < 1 or steps < 1:
        raise ValueError("runs and steps must be >= 1")
    y = np.stack([simulate(a_true, steps, seed0 + i, model).y for i in range(runs)])
    ekf = run_ekf(y, settings, model)
    post = {}
    if exact:
        parts = [exact_posterior(y[i:i + batch], settings, model, dx=dx)
                 for i in range(0, runs, batch)]
        for name in ("mean", "std", "prob_negative", "abs_mean", "abs_std"):
            post[name] = np.concatenate([getattr(p, name) for p in parts], axis=0)
    return MonteCarloResult(
        a_true=float(a_true), seed0=int(seed0), settings=settings, mu=ekf.mu, sigma=ekf.sigma,
        post_mean=post.get("mean"), post_std=post.get("std"),
        post_p_negative=post.get("prob_negative"), post_abs_mean=post.get("abs_mean"),
        post_abs_std=post.get("abs_std"))


def format_table(rows: list[dict[str, float]]) -> str:
    """Text rendering of :meth:`MonteCarloResult.table`: one block per prefix (ekf, exact)."""
    if not rows:
        return ""
    blocks = []
    for prefix, title in (("ekf_", "EKF"), ("exact_", "exact posterior")):
        keys = [key for key in rows[0] if key.startswith(prefix)]
        if not keys:
            continue
        names = ["k"] + [key[len(prefix):] for key in keys]
        width = [max(len(name), 6) for name in names]
        lines = [title + ":", "  ".join(n.rjust(w) for n, w in zip(names, width))]
        for row in rows:
            cells = [f"{row['k']:d}"] + [f"{row[key]:.3f}" for key in keys]
            lines.append("  ".join(c.rjust(w) for c, w in zip(cells, width)))
        blocks.append("\n".join(lines))
    return "\n".join(blocks)


# --------------------------------------------------------------------------- output

def plot(sim: Simulation, ekf: EKFResult, post: Posterior | None, path: Path | str,
         settings: EKFSettings = EKFSettings()) -> None:
    """Left: true a and mu_k +- sigma_k against k.  Right: the exact posterior p(a | y_1:k)."""
    from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

    k = np.arange(1, sim.y.size + 1)
    ncols = 1 if post is None else 2
    fig = Figure(figsize=(6.0 * ncols, 4.2), layout="constrained")
    axes = fig.subplots(1, ncols, squeeze=False, sharey=True)
    ax = axes[0, 0]
    ax.axhline(sim.a, color="tab:red", ls="--", lw=1.5, label=f"true a = {sim.a:g}")
    ax.axhline(-sim.a, color="tab:red", ls=":", lw=1.0, label=f"-a = {-sim.a:g} (same data law)")
    ax.fill_between(k, ekf.mu - ekf.sigma, ekf.mu + ekf.sigma, color="tab:blue", alpha=0.25,
                    label=r"$\mu_k \pm \sigma_k$")
    ax.plot(k, ekf.mu, color="tab:blue", lw=1.5, label=r"EKF $\mu_k$")
    ax.set_xlabel("k")
    ax.set_ylabel("a")
    ax.set_title(f"EKF, seed {sim.seed}: prior a ~ N({settings.a0:g}, {settings.var_a0:g}), "
                 f"q_a = {settings.q_a:g}", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    if post is not None:
        ax = axes[0, 1]
        dens = post.density / post.density.max(axis=-1, keepdims=True)
        ax.pcolormesh(k, post.a, dens.T, shading="nearest", cmap="Greys", vmin=0.0, vmax=1.0)
        ax.axhline(sim.a, color="tab:red", ls="--", lw=1.5, label=f"true a = {sim.a:g}")
        ax.plot(k, post.mean, color="tab:orange", lw=1.5, label="posterior mean")
        ax.plot(k, post.mean + post.std, color="tab:orange", lw=1.0, ls="--",
                label="mean +- std")
        ax.plot(k, post.mean - post.std, color="tab:orange", lw=1.0, ls="--")
        ax.set_xlabel("k")
        ax.set_title("exact posterior p(a | y_1:k), each column scaled to max 1", fontsize=10)
        ax.legend(loc="lower right", fontsize=8)
        ax.set_ylim(-2.5, 2.5)
    fig.savefig(path, dpi=110)


def write_ekf_csv(path: Path | str, sim: Simulation, ekf: EKFResult) -> None:
    """``k,x_true,y,mu,sigma`` for k = 1..N."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["k", "x_true", "y", "mu", "sigma"])
        for i in range(sim.y.size):
            w.writerow([i + 1, repr(float(sim.x[i + 1])), repr(float(sim.y[i])),
                        repr(float(ekf.mu[i])), repr(float(ekf.sigma[i]))])


def write_posterior_csv(path: Path | str, post: Posterior) -> None:
    """``k,mean,std,p_negative,abs_mean,abs_std`` of the exact posterior for k = 1..N."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["k", "mean", "std", "p_negative", "abs_mean", "abs_std"])
        for i in range(post.mean.size):
            w.writerow([i + 1] + [repr(float(v[i])) for v in (post.mean, post.std,
                                                              post.prob_negative,
                                                              post.abs_mean, post.abs_std)])


def write_table_csv(path: Path | str, rows: list[dict[str, float]]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


# --------------------------------------------------------------------------- CLI

def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        return value
    return parse


def _float(lo: float | None = None, strict: bool = False):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not np.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if lo is not None and (value <= lo if strict else value < lo):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {lo}, got {value}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ekf_parameter_estimation",
        description="Problem 1: EKF estimate of a in x_{k+1} = a x_k + eps, "
                    "y = sqrt(x^2 + 1) + nu, and the exact posterior p(a | y_1:k).")
    p.add_argument("--seed", type=_int_at_least(0), default=0, help="simulation seed (default 0)")
    p.add_argument("--steps", type=_int_at_least(1), default=100,
                   help="number of observations N (default 100)")
    p.add_argument("--out", type=Path, default=Path("out/ekf_parameter"),
                   help="output directory (created if needed)")
    p.add_argument("--a-true", type=_float(), default=-1.0, help="true a (default -1)")
    p.add_argument("--a0", type=_float(), default=EKFSettings.a0,
                   help="prior mean of a (default 0.5; 0 is an EKF fixed point)")
    p.add_argument("--var-a0", type=_float(0.0, strict=True), default=EKFSettings.var_a0,
                   help="prior variance of a (default 1)")
    p.add_argument("--q-a", type=_float(0.0), default=EKFSettings.q_a,
                   help="artificial random-walk variance on a per step (default 0)")
    p.add_argument("--monte-carlo", type=_int_at_least(0), default=0, metavar="M",
                   help="also run M seeds (seed, seed+1, ...), print a table and write "
                        "monte_carlo.csv")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``ekf_parameter_estimation``; returns the exit code."""
    args = build_parser().parse_args(argv)
    settings = EKFSettings(a0=args.a0, var_a0=args.var_a0, q_a=args.q_a)
    sim = simulate(args.a_true, args.steps, args.seed)
    if not np.all(np.isfinite(sim.y)) or np.max(np.abs(sim.y)) > 1e100:
        print("ekf_parameter_estimation: error: the simulation diverged (|x| > 1e100); "
              "use fewer --steps or a smaller |--a-true|", file=sys.stderr)
        return 2
    ekf = run_ekf(sim.y, settings)
    try:
        post = exact_posterior(sim.y, settings)
    except ValueError as exc:  # |x| too large for the grid filter: EKF outputs only
        print(f"ekf_parameter_estimation: warning: exact posterior skipped: {exc}",
              file=sys.stderr)
        post = None
    mc = None
    if args.monte_carlo:
        t0 = time.perf_counter()
        try:
            mc = monte_carlo(args.monte_carlo, args.steps, settings, a_true=args.a_true,
                             seed0=args.seed)
        except ValueError as exc:
            print(f"ekf_parameter_estimation: warning: Monte Carlo without the exact posterior: "
                  f"{exc}", file=sys.stderr)
            mc = monte_carlo(args.monte_carlo, args.steps, settings, a_true=args.a_true,
                             seed0=args.seed, exact=False)
        mc_time = time.perf_counter() - t0
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "ekf.csv", out / "ekf.png"]
    write_ekf_csv(out / "ekf.csv", sim, ekf)
    plot(sim, ekf, post, out / "ekf.png", settings)
    print(f"seed {args.seed}, N = {args.steps}, true a = {args.a_true:g}, prior a ~ "
          f"N({settings.a0:g}, {settings.var_a0:g}), q_a = {settings.q_a:g}")
    print(f"EKF:   mu_N = {ekf.mu[-1]:+.4f}, sigma_N = {ekf.sigma[-1]:.4f}")
    if post is not None:
        write_posterior_csv(out / "exact_posterior.csv", post)
        written.append(out / "exact_posterior.csv")
        print(f"exact: E[a|y] = {post.mean[-1]:+.4f}, std = {post.std[-1]:.4f}, "
              f"P(a<0|y) = {post.prob_negative[-1]:.4f}, E[|a| | y] = {post.abs_mean[-1]:.4f} "
              f"+- {post.abs_std[-1]:.4f}")
    if mc is not None:
        rows = mc.table()
        write_table_csv(out / "monte_carlo.csv", rows)
        written.append(out / "monte_carlo.csv")
        print(f"Monte Carlo: {args.monte_carlo} runs (seeds {args.seed}.."
              f"{args.seed + args.monte_carlo - 1}), {mc_time:.1f} s")
        print(format_table(rows))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
