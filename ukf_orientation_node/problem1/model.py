r"""The system of Problem 1, its simulation, and the process and measurement models of the EKF.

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

Models on the augmented state ``z = (x, a)`` (used by :func:`.ekf.run_ekf`)::

    f(z) = (a x, a)                      F = df/dz = [[d(ax)/dx, d(ax)/da],  = [[a, x],
                                                      [da/dx,    da/da   ]]    [0, 1]]
    h(z) = sqrt(x^2 + 1)                 H = dh/dz = [(1/2)(x^2 + 1)^(-1/2) 2x, 0]
                                                   = [x / sqrt(x^2 + 1), 0]
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_SETTINGS",
    "MODEL",
    "EKFSettings",
    "Model",
    "Simulation",
    "f",
    "h",
    "jacobian_f",
    "jacobian_h",
    "simulate",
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

    ``a0 = 0`` is an EKF fixed point (see :mod:`.ekf`), hence the default 0.5.  ``q_a = 0``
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
#: Default estimator settings; frozen, so one shared instance is a safe argument default.
DEFAULT_SETTINGS = EKFSettings()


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


# --------------------------------------------------------------------------- models of the EKF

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
