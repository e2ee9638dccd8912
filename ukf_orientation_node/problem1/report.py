r"""Monte Carlo study, summary tables, the plot and the CSV files of Problem 1.

:func:`monte_carlo` simulates runs with seeds seed0, seed0 + 1, ... (draw order:
:func:`.model.simulate`), runs the EKF on all of them at once and, optionally, the exact
posterior.  :meth:`MonteCarloResult.table` summarises them at checkpoints k::

    err      = median over runs of |estimate_k - a|
    abs_err  = median over runs of |estimate_k - |a||
    cover    = fraction of runs with |estimate_k - a| < 2 std_k
    sign_ok  = fraction of runs with sign(mu_k) = sign(a)         (EKF)
    near_0   = fraction of runs with |mu_k| < |a| / 2              (EKF)
    p_neg    = median over runs of P(a < 0 | y_1:k)                (exact posterior)

Output files: ``ekf.csv`` (``k,x_true,y,mu,sigma``), ``exact_posterior.csv``
(``k,mean,std,p_negative,abs_mean,abs_std``), ``monte_carlo.csv`` (the table) and ``ekf.png``.
"""
from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ekf import EKFResult, run_ekf
from .model import DEFAULT_SETTINGS, MODEL, EKFSettings, Model, Simulation, simulate
from .posterior import Posterior, exact_posterior

__all__ = [
    "DEFAULT_CHECKPOINTS",
    "MonteCarloResult",
    "format_table",
    "monte_carlo",
    "plot",
    "write_ekf_csv",
    "write_posterior_csv",
    "write_table_csv",
]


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
            if self.post_mean is not None:  # then all post_* are set
                assert self.post_std is not None and self.post_p_negative is not None
                assert self.post_abs_mean is not None and self.post_abs_std is not None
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


def monte_carlo(runs: int, steps: int = 100, settings: EKFSettings = DEFAULT_SETTINGS,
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
        lines = [title + ":", "  ".join(n.rjust(w) for n, w in zip(names, width, strict=True))]
        for row in rows:
            cells = [f"{row['k']:d}"] + [f"{row[key]:.3f}" for key in keys]
            lines.append("  ".join(c.rjust(w) for c, w in zip(cells, width, strict=True)))
        blocks.append("\n".join(lines))
    return "\n".join(blocks)


# --------------------------------------------------------------------------- output

def plot(sim: Simulation, ekf: EKFResult, post: Posterior | None, path: Path | str,
         settings: EKFSettings = DEFAULT_SETTINGS) -> None:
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
    """The rows of :meth:`MonteCarloResult.table`, one CSV line each (header: their keys)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
