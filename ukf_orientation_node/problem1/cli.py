"""Command line of Problem 1: ``ekf_parameter_estimation`` (or ``python -m ukf_orientation_node.problem1``).

Simulates one data set, runs the EKF (:mod:`.ekf`) and the exact posterior (:mod:`.posterior`)
on it, optionally a Monte Carlo study (:mod:`.report`), and writes the CSV files and the plot.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .ekf import run_ekf
from .model import EKFSettings, simulate
from .posterior import exact_posterior
from .report import format_table, monte_carlo, plot, write_ekf_csv, write_posterior_csv, write_table_csv

__all__ = ["build_parser", "main"]


def _int_at_least(lo: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``lo``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        return value
    return parse


def _float(lo: float | None = None, strict: bool = False) -> Callable[[str], float]:
    """argparse type: a finite number, >= ``lo`` (> ``lo`` if ``strict``) when ``lo`` is given."""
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
    """The argument parser of ``ekf_parameter_estimation``."""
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
    out: Path = args.out
    # a bad --out fails before the work, in one line; the folder is made only when there is something to write
    blocked = next((p for p in (out, *out.parents) if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        where = "is an existing file" if blocked == out else f"lies under {blocked}, which is a file"
        print(f"ekf_parameter_estimation: error: --out {out}: {where}; expected a folder path (existing or new)",
              file=sys.stderr)
        return 2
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
