"""Problem 1: EKF estimate of the parameter a, the exact grid posterior and the CLI."""
from __future__ import annotations

import ast
import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO
from scipy import integrate

from ukf_orientation_node import problem1 as ep
from ukf_orientation_node.problem1.posterior import _single_threaded_blas
from ukf_orientation_node.problem1.report import format_table


@pytest.fixture(scope="module")
def sim0() -> ep.Simulation:
    return ep.simulate(-1.0, 100, seed=0)


@pytest.fixture(scope="module")
def post0(sim0) -> ep.Posterior:
    return ep.exact_posterior(sim0.y)


# --------------------------------------------------------------------------- simulation

def test_simulation_follows_documented_draw_order():
    sim = ep.simulate(-1.0, 7, seed=42)
    rng = np.random.default_rng(42)
    x0 = 1.0 + np.sqrt(2.0) * rng.standard_normal()
    x, y = [x0], []
    for _ in range(7):
        eps, nu = rng.standard_normal(), rng.standard_normal()  # interleaved, one stream
        x.append(-1.0 * x[-1] + eps)
        y.append(np.sqrt(x[-1] ** 2 + 1.0) + np.sqrt(0.5) * nu)
    np.testing.assert_allclose(sim.x, x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sim.y, y, rtol=0, atol=1e-12)


def test_simulation_prefix_property_and_seeding():
    long, short = ep.simulate(-1.0, 50, seed=3), ep.simulate(-1.0, 20, seed=3)
    np.testing.assert_array_equal(long.y[:20], short.y)
    np.testing.assert_array_equal(long.x[:21], short.x)
    assert not np.array_equal(ep.simulate(-1.0, 20, seed=4).y, short.y)


def test_simulated_noise_has_the_specified_variances():
    # 2000 runs of 5 steps: residuals y_k - h(x_k) must have variance 1/2, eps variance 1.
    sims = [ep.simulate(-1.0, 5, seed=s) for s in range(2000)]
    nu = np.concatenate([s.y - np.sqrt(s.x[1:] ** 2 + 1.0) for s in sims])
    eps = np.concatenate([s.x[1:] + s.x[:-1] for s in sims])  # x_k - a x_{k-1}, a = -1
    x0 = np.array([s.x[0] for s in sims])
    assert abs(nu.var() - 0.5) < 0.03 and abs(nu.mean()) < 0.02
    assert abs(eps.var() - 1.0) < 0.05
    assert abs(x0.mean() - 1.0) < 0.1 and abs(x0.var() - 2.0) < 0.2


# --------------------------------------------------------------------------- Jacobians

def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, 2.0, size=(50, 2))
    step = 1e-6
    F, H = ep.jacobian_f(z), ep.jacobian_h(z)
    assert F.shape == (50, 2, 2) and H.shape == (50, 1, 2)
    for j in range(2):
        dz = np.zeros(2)
        dz[j] = step
        np.testing.assert_allclose(F[:, :, j], (ep.f(z + dz) - ep.f(z - dz)) / (2 * step),
                                   atol=1e-7)
        np.testing.assert_allclose(H[:, 0, j], (ep.h(z + dz) - ep.h(z - dz)) / (2 * step),
                                   atol=1e-7)
    np.testing.assert_allclose(ep.f(z)[:, 0], z[:, 1] * z[:, 0])
    np.testing.assert_allclose(ep.h(z), np.sqrt(z[:, 0] ** 2 + 1.0))


# --------------------------------------------------------------------------- EKF

def test_ekf_covariance_is_positive_and_sigma_never_increases():
    for seed in range(5):
        res = ep.run_ekf(ep.simulate(-1.0, 100, seed).y)
        eig = np.linalg.eigvalsh(res.P)
        assert np.all(eig > 0.0)
        np.testing.assert_allclose(res.P, np.swapaxes(res.P, -1, -2), atol=1e-12)
        # q_a = 0: the predict step leaves P_aa unchanged and the update can only shrink it
        assert np.all(np.diff(res.sigma) <= 1e-12)
        assert res.sigma[0] < 1.0 and res.sigma[-1] < 0.1


def test_ekf_on_seed0_converges_to_the_wrong_sign(sim0):
    res = ep.run_ekf(sim0.y)                  # default prior a ~ N(0.5, 1)
    mu, sigma = res.mu[-1], res.sigma[-1]
    assert abs(mu - 0.9785) < 1e-3 and abs(sigma - 0.0244) < 1e-3     # measured values
    assert abs(mu - (-1.0)) > 50 * sigma      # mu_N +- sigma_N nowhere near the true a = -1
    assert abs(mu - 1.0) < 2 * sigma          # ... but consistent with -a = +1


def test_ekf_sign_is_inherited_from_the_prior(sim0):
    pos = ep.run_ekf(sim0.y, ep.EKFSettings(a0=0.5))
    neg = ep.run_ekf(sim0.y, ep.EKFSettings(a0=-0.5))
    np.testing.assert_allclose(neg.mu, -pos.mu, atol=1e-12)
    np.testing.assert_allclose(neg.sigma, pos.sigma, atol=1e-12)
    k = np.arange(1, sim0.y.size + 1)
    np.testing.assert_allclose(neg.z[:, 0], (-1.0) ** k * pos.z[:, 0], atol=1e-9)
    assert abs(neg.mu[-1] + 1.0) < 2 * neg.sigma[-1]   # the mirrored prior "finds" a = -1


def test_ekf_prior_mean_zero_is_a_fixed_point(sim0):
    res = ep.run_ekf(sim0.y, ep.EKFSettings(a0=0.0, var_a0=1.0, q_a=0.01))
    assert np.all(res.mu == 0.0) and np.all(res.z[:, 0] == 0.0)
    np.testing.assert_allclose(res.sigma ** 2, 1.0 + 0.01 * np.arange(1, 101), rtol=1e-12)


def test_ekf_batched_equals_single_runs():
    ys = np.stack([ep.simulate(-1.0, 30, s).y for s in range(4)])
    batched = ep.run_ekf(ys)
    for i in range(4):
        single = ep.run_ekf(ys[i])
        np.testing.assert_allclose(batched.z[i], single.z, atol=1e-12)
        np.testing.assert_allclose(batched.P[i], single.P, atol=1e-12)


def test_process_noise_on_a_keeps_sigma_larger(sim0):
    base = ep.run_ekf(sim0.y)
    noisy = ep.run_ekf(sim0.y, ep.EKFSettings(q_a=1e-3))
    assert noisy.sigma[-1] > 2 * base.sigma[-1]


# --------------------------------------------------------------------------- exact posterior

def test_posterior_is_normalised(post0):
    mass = (post0.density * post0.weights).sum(axis=-1)
    np.testing.assert_allclose(mass, 1.0, atol=1e-12)
    assert np.all(post0.density >= 0.0) and np.all(post0.weights > 0.0)
    np.testing.assert_allclose(post0.a, -post0.a[::-1], atol=1e-12)   # grid symmetric about 0


def test_likelihood_is_exactly_sign_symmetric():
    y = ep.simulate(-1.0, 100, seed=1).y
    a = np.linspace(-1.5, 1.5, 13)                                     # step 0.25
    signed = ep.grid_log_likelihood(y, a, folded=False)
    folded = ep.grid_log_likelihood(y, a, folded=True)
    np.testing.assert_allclose(signed, signed[:, ::-1], rtol=1e-10)    # p(y | a) = p(y | -a)
    np.testing.assert_allclose(signed, folded, rtol=1e-10)             # |x| filter is exact
    assert set(np.argsort(signed[-1])[-2:]) == {2, 10}                 # a = -1 and a = +1 ...
    assert signed[-1, 2] > signed[-1, 6] + 300                         # ... beat a = 0 (-351)


def test_grid_evidence_matches_quadrature_at_a_zero():
    # a = 0: x_k = eps_{k-1} i.i.d. N(0, 1), so p(y_1:k | 0) = prod_j int N(y_j; h(x), r) phi(x) dx
    y = ep.simulate(-1.0, 15, seed=2).y
    ll = ep.grid_log_likelihood(y, [0.0])[:, 0]

    def marginal(yk):
        def g(x):  # N(x; 0, 1) * N(yk; sqrt(x^2 + 1), 1/2)
            return (np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi)
                    * np.exp(-((yk - np.sqrt(x * x + 1)) ** 2)) / np.sqrt(np.pi))
        return integrate.quad(g, -12, 12, epsabs=1e-14)[0]

    expected = np.cumsum([np.log(marginal(v)) for v in y])
    np.testing.assert_allclose(ll, expected, rtol=1e-9, atol=1e-9)


def test_posterior_with_symmetric_prior_has_zero_mean():
    y = ep.simulate(-1.0, 60, seed=5).y
    post = ep.exact_posterior(y, ep.EKFSettings(a0=0.0, var_a0=1.0))
    assert np.max(np.abs(post.mean)) < 1e-9
    np.testing.assert_allclose(post.prob_negative, 0.5, atol=1e-9)
    assert abs(post.abs_mean[-1] - 1.0) < 3 * post.abs_std[-1]   # |a| is learned
    assert abs(post.std[-1] - post.abs_mean[-1]) < 0.01             # std ~ |a|: two modes


def test_posterior_of_seed0_is_bimodal_and_never_concentrates(sim0, post0):
    s = ep.EKFSettings()
    # |a| is learned: sharp, centred within 2 std of 1
    assert post0.abs_std[-1] < 0.03 and abs(post0.abs_mean[-1] - 1.0) < 2 * post0.abs_std[-1]
    # the sign is not: P(a < 0 | y) tends to the prior odds of -|a| vs +|a|
    m = post0.abs_mean[-1]
    limit = 1.0 / (1.0 + np.exp(2.0 * s.a0 * m / s.var_a0))
    assert abs(post0.prob_negative[-1] - limit) < 0.01
    assert 0.25 < post0.prob_negative[-1] < 0.3                      # measured 0.2745
    assert post0.std[-1] > 0.8 and 0.35 < post0.mean[-1] < 0.5       # measured 0.868, 0.4385
    # density at a = -1 and a = +1 both high, at a = 0 negligible
    d = post0.density[-1]
    i_neg, i_pos, i0 = (np.argmin(np.abs(post0.a - v)) for v in (-0.972, 0.972, 0.0))
    assert d[i_neg] > 0.1 * d[i_pos] and d[i0] < 1e-30 * d[i_pos]
    # the EKF std for a matches the exact std of |a| (same curvature, one mode)
    assert abs(ep.run_ekf(sim0.y).sigma[-1] - post0.abs_std[-1]) < 0.005


def test_posterior_quadrature_matches_a_fine_uniform_grid():
    y = ep.simulate(-1.0, 30, seed=0).y
    s = ep.EKFSettings()
    post = ep.exact_posterior(y, s)
    abs_a = np.linspace(0.0, post.a[-1], 2201)                  # spacing 0.0025
    ll = ep.grid_log_likelihood(y, abs_a)
    a = np.concatenate([-abs_a[:0:-1], abs_a])
    lp = -0.5 * (a - s.a0) ** 2 / s.var_a0 + np.concatenate([ll[:, :0:-1], ll], axis=-1)
    p = np.exp(lp - lp.max(axis=-1, keepdims=True))
    w = np.full(a.size, a[1] - a[0])
    w[[0, -1]] *= 0.5
    p /= (p * w).sum(-1, keepdims=True)
    mean = (p * w) @ a
    std = np.sqrt((p * w) @ a ** 2 - mean ** 2)
    np.testing.assert_allclose(post.mean, mean, atol=1e-6)
    np.testing.assert_allclose(post.std, std, atol=1e-6)


# --------------------------------------------------------------------------- Monte Carlo

def test_monte_carlo_matches_single_runs_and_table_is_sane():
    mc = ep.monte_carlo(12, 30, seed0=7)
    assert mc.mu.shape == (12, 30) and mc.post_mean.shape == (12, 30)
    single = ep.run_ekf(ep.simulate(-1.0, 30, seed=9).y)
    np.testing.assert_allclose(mc.mu[2], single.mu, atol=1e-12)
    rows = mc.table()
    assert [r["k"] for r in rows] == [1, 2, 5, 10, 20, 30]
    for r in rows:
        for key, v in r.items():
            if key.endswith(("cover", "sign_ok")):
                assert 0.0 <= v <= 1.0
    # the information about |a| grows with k: the median std of |a| shrinks
    assert rows[-1]["exact_abs_std"] < 0.5 * rows[0]["exact_abs_std"]
    assert rows[-1]["ekf_sigma"] < 0.25 * rows[0]["ekf_sigma"]
    text = format_table(rows).splitlines()
    assert text[0] == "EKF:" and "sign_ok" in text[1] and "exact posterior:" in text
    assert len(text) == 2 * (2 + len(rows))


# --------------------------------------------------------------------------- CLI

def _read_csv(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_cli_writes_csv_and_png(tmp_path, capsys):
    out = tmp_path / "new" / "dir"
    assert ep.main(["--seed", "0", "--steps", "25", "--out", str(out)]) == 0
    rows = _read_csv(out / "ekf.csv")
    assert ",".join(rows[0]) == "k,x_true,y,mu,sigma"
    assert len(rows) == 1 + 25
    assert [int(r[0]) for r in rows[1:]] == list(range(1, 26))
    sim = ep.simulate(-1.0, 25, 0)
    np.testing.assert_allclose([float(r[2]) for r in rows[1:]], sim.y, rtol=1e-15)
    np.testing.assert_allclose([float(r[1]) for r in rows[1:]], sim.x[1:], rtol=1e-15)
    assert all(float(r[4]) > 0 for r in rows[1:])
    png = (out / "ekf.png").read_bytes()
    assert len(png) > 10_000 and png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(_read_csv(out / "exact_posterior.csv")) == 1 + 25
    assert "EKF" in capsys.readouterr().out
    assert not (out / "monte_carlo.csv").exists()


def test_cli_monte_carlo_flag(tmp_path, capsys):
    assert ep.main(["--steps", "12", "--out", str(tmp_path), "--monte-carlo", "6"]) == 0
    rows = _read_csv(tmp_path / "monte_carlo.csv")
    assert rows[0][:3] == ["k", "ekf_err", "ekf_sigma"]
    assert [int(r[0]) for r in rows[1:]] == [1, 2, 5, 10, 12]
    assert "Monte Carlo: 6 runs" in capsys.readouterr().out


@pytest.mark.parametrize("bad", [["--steps", "0"], ["--steps", "-3"], ["--steps", "x"],
                                 ["--var-a0", "0"], ["--q-a", "-1"], ["--monte-carlo", "-1"],
                                 ["--seed", "-1"], ["--a0", "nan"]])
def test_cli_rejects_bad_arguments(tmp_path, capsys, bad):
    with pytest.raises(SystemExit) as exc:
        ep.main(bad + ["--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and "error:" in err[-1]
    assert not (tmp_path / "o").exists()


def test_module_runs_as_script(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ukf_orientation_node.problem1",
                           "--steps", "5", "--out", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr
    assert len(_read_csv(tmp_path / "ekf.csv")) == 6
    bad = subprocess.run([sys.executable, "-m", "ukf_orientation_node.problem1",
                          "--steps", "0"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "error:" in bad.stderr.splitlines()[-1]


def test_package_does_not_import_ros():
    files = sorted(Path(ep.__file__).parent.glob("*.py"))
    assert {f.name for f in files} >= {"__init__.py", "__main__.py", "model.py", "ekf.py", "posterior.py",
                                       "report.py", "cli.py"}
    names = set()
    for path in files:
        tree = ast.parse(path.read_text())
        names |= {alias.name.split(".")[0] for node in ast.walk(tree)
                  if isinstance(node, ast.Import) for alias in node.names}
        names |= {node.module.split(".")[0] for node in ast.walk(tree)   # level > 0: this package
                  if isinstance(node, ast.ImportFrom) and node.module and node.level == 0}
    assert names and not names & {"rclpy", "rosidl_runtime_py", "std_msgs", "sensor_msgs"}
    assert names <= {"__future__", "argparse", "collections", "contextlib", "csv", "ctypes", "sys", "time",
                     "dataclasses", "pathlib", "numpy", "scipy", "matplotlib"}
    assert all(hasattr(ep, name) for name in ep.__all__)


def test_blas_thread_limit_is_restored():
    import ctypes
    paths = [line.split()[-1] for line in open("/proc/self/maps") if "openblas64" in line]
    getter = getattr(ctypes.CDLL(paths[0]), "scipy_openblas_get_num_threads64_", None) \
        if paths else None
    if getter is None:
        pytest.skip("numpy is not linked against scipy-openblas64")
    getter.restype = ctypes.c_int
    before = getter()
    with _single_threaded_blas():
        assert getter() == 1
    assert getter() == before


def test_cli_explosive_a_skips_exact_posterior_or_fails_cleanly(tmp_path, capsys):
    # a = 1.3: |x| ~ 1e11 is beyond the grid filter -> EKF outputs only, warning on stderr
    assert ep.main(["--a-true", "1.3", "--out", str(tmp_path / "a")]) == 0
    assert (tmp_path / "a" / "ekf.png").stat().st_size > 10_000
    assert len(_read_csv(tmp_path / "a" / "ekf.csv")) == 101
    assert not (tmp_path / "a" / "exact_posterior.csv").exists()
    assert "exact posterior skipped" in capsys.readouterr().err
    # a = 3, N = 1000 overflows float64: one error line, exit 2, nothing written
    assert ep.main(["--a-true", "3", "--steps", "1000", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0]
    assert not (tmp_path / "b").exists()
