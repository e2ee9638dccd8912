r"""Exact posterior of ``a`` given y_1:k, from a grid (point-mass) filter (:func:`exact_posterior`).

The map (x_k, eps_k, a) -> ((-1)^k x_k, (-1)^(k+1) eps_k, -a) leaves x_0, the noise law and
every y_k = sqrt(x_k^2 + 1) + nu_k unchanged, so p(y_1:k | a) = p(y_1:k | -a) exactly: the data
carry no information about the sign of ``a``.  Equivalently, u_k = |x_k| is itself a Markov
chain whose law depends on |a| only::

    p(u' | u, a) = phi(u' - |a| u) + phi(u' + |a| u),   u, u' >= 0,  phi = N(0, q) pdf

and y_k depends on u_k only.  :func:`grid_log_likelihood` runs a point-mass (grid) filter
over x (or over u = |x|) for every ``a`` on a grid and accumulates the evidence
log p(y_1:k | a) = sum_j log p(y_j | y_1:j-1, a); the posterior is
p(a | y_1:k) = N(a; a_0, s_0^2) p(y_1:k | a) / Z_k, with Z_k from a quadrature rule on a
grid that is dense where the posterior is sharp (trapezoid in a smooth mapped variable).

The grid filter's many small matrix products run with OpenBLAS single-threaded
(:func:`_single_threaded_blas`).
"""
from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp

from .model import DEFAULT_SETTINGS, MODEL, EKFSettings, Model

__all__ = ["MAX_X_POINTS", "Posterior", "exact_posterior", "grid_log_likelihood"]


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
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

    def tau(v: np.ndarray | float) -> np.ndarray | float:  # smooth, odd, increasing: grid index as a function of a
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


def exact_posterior(y: np.ndarray, settings: EKFSettings = DEFAULT_SETTINGS, model: Model = MODEL, *,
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
