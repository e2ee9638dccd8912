r"""EKF estimate of ``a`` on the augmented state ``z = (x, a)`` (:func:`run_ekf`).

``a`` is a constant, optionally given an artificial random walk of variance ``q_a`` per step;
f, h and their Jacobians F, H are in :mod:`.model`::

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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import DEFAULT_SETTINGS, MODEL, EKFSettings, Model, f, h, jacobian_f, jacobian_h

__all__ = ["EKFResult", "run_ekf"]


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


def run_ekf(y: np.ndarray, settings: EKFSettings = DEFAULT_SETTINGS,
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
