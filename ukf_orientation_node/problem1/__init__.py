r"""Problem 1: estimating the unknown scalar parameter ``a`` with an EKF, and the exact posterior.

System (all noises independent across time and of each other)::

    x_{k+1} = a x_k + eps_k,          eps_k ~ N(0, q),  q = 1
    y_k     = sqrt(x_k^2 + 1) + nu_k,  nu_k  ~ N(0, r),  r = 1/2   (variances)
    x_0 ~ N(1, 2),   observations D = {y_1, ..., y_N}   (there is no y_0)

Modules (pure numpy/scipy; no ROS imports):

* :mod:`.model`: the system, its simulation (:func:`simulate`, exact draw order), f, h and their
  Jacobians;
* :mod:`.ekf`: the EKF on the augmented state z = (x, a) (:func:`run_ekf`);
* :mod:`.posterior`: the exact posterior p(a | y_1:k) from a grid (point-mass) filter
  (:func:`grid_log_likelihood`, :func:`exact_posterior`);
* :mod:`.report`: Monte Carlo study, summary tables, plot and CSV files;
* :mod:`.cli`: the command line ``ekf_parameter_estimation``.

Two facts follow directly from the equations (both are checked in the tests):

* The EKF prior mean ``a_0 = 0`` is a fixed point: nothing is ever learned (see :mod:`.ekf`).
* The data carry no information about the sign of ``a``: p(y_1:k | a) = p(y_1:k | -a) exactly
  (see :mod:`.posterior`); the EKF's sign is inherited from its prior, not learned.

Run ``python -m ukf_orientation_node.problem1 -h``.
"""
from __future__ import annotations

from .cli import main
from .ekf import EKFResult, run_ekf
from .model import EKFSettings, Model, Simulation, f, h, jacobian_f, jacobian_h, simulate
from .posterior import Posterior, exact_posterior, grid_log_likelihood
from .report import MonteCarloResult, monte_carlo, plot

__all__ = [
    "EKFResult",
    "EKFSettings",
    "Model",
    "MonteCarloResult",
    "Posterior",
    "Simulation",
    "exact_posterior",
    "f",
    "grid_log_likelihood",
    "h",
    "jacobian_f",
    "jacobian_h",
    "main",
    "monte_carlo",
    "plot",
    "run_ekf",
    "simulate",
]
