#!/usr/bin/env python3
"""Accuracy and speed of our quaternion UKF against open-source orientation filters.

Command (from the project root)::

    .venv/bin/python benchmarks/accuracy_speed.py --data-dir ../shared/data/hw2_p2 [--datasets 1 2 3] [--out benchmarks]

All filters get the same input: the raw logs calibrated with the shipped ``config/calibration.yaml``
(``load_calibration()``), sample times as the node sees them (through ROS stamps), the real,
non-uniform time step of every sample, and the same start attitude (roll and pitch from the first
accelerometer sample, yaw 0: ``ukf.attitude_from_accel``). No magnetometer (the rig has none).

Filters:

* ours: ``ukf.run_filter`` with the shipped ``config/ukf.yaml`` (tuned elsewhere, by ``tools/tune``;
  *not* re-tuned here, so its figures are not held-out figures);
* ``ahrs`` 0.4.0 Madgwick (gain beta), Mahony (k_P, k_I = 0), EKF (accelerometer noise std, gyro
  noise std left at the library's 0.3 rad/s), ``imufusion`` 1.3.3 ``Ahrs`` (gain; acceleration
  rejection off as in the binding's defaults, plus a variant with the C library's recommended
  10 deg rejection / 5 s recovery).

Tuning protocol of the baselines: a 1-D log-spaced grid over the gain; for every held-out log the
gain with the lowest mean rotation-angle RMSE on the *other* logs is chosen and the held-out log
is scored with it (leave-one-out). With a single dataset there is nothing to leave out and the
gain is tuned in-sample (flagged in the output).

Metrics: ``evaluation.accuracy(..., yaw_aligned=True)``: RMSE of the rotation angle of
``R_vicon^T R_est`` and of ZYX roll, pitch, yaw (deg), after removing the initial yaw offset.
Speed: samples per second, best of 5 runs over the whole first dataset, this process, one thread.
Ours also in ``NUMBA_DISABLE_JIT=1`` (plain numpy) mode in a subprocess on a shortened log.

Before anything is scored, every baseline's frame convention is checked on synthetic data (static
tilted board; rotation at a known body rate from a known attitude) against ours (body-to-world,
world z up, specific force +g on z when level) and its output conjugated if that is what matches.

Writes ``<out>/results.md`` (section ``accuracy_speed``), ``<out>/accuracy_speed.png`` and
``<out>/accuracy_speed.json`` (all numbers).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # (sets nothing on import)

_common.pin_threads()

import argparse  # noqa: E402
import hashlib  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from ukf_orientation_node.core.profiles import default_params_file, load_filter_config  # noqa: E402
from ukf_orientation_node.offline.evaluation import Accuracy, accuracy  # noqa: E402
from ukf_orientation_node.core.ukf import (  # noqa: E402
    FilterConfig,
    FilterStatus,
    QuaternionUKF,
    attitude_from_accel,
    run_filter,
    warm_up,
)

G = 9.81
SPEED_REPEATS = 5
NUMPY_SAMPLES = 400


# ---------------------------------------------------------------------------------------------
# Baselines: each is run(t, gyro rad/s, accel m/s^2, q0 (w,x,y,z) body-to-world, gain) -> (T, 4)
# ---------------------------------------------------------------------------------------------
def _ahrs_loop(update: Callable[..., np.ndarray], t: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
               q0: np.ndarray) -> np.ndarray:
    """Run an ahrs filter's ``update(q_prev, gyro, accel, dt=...)`` over a log from ``q0``."""
    dt = np.diff(t)
    q = np.empty((t.size, 4))
    q[0] = q0
    for k in range(1, t.size):
        q[k] = update(q[k - 1], gyro[k], accel[k], dt=dt[k - 1])
    return q


def run_madgwick(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, q0: np.ndarray, gain: float) -> np.ndarray:
    """``ahrs`` Madgwick with gain beta = ``gain``."""
    from ahrs.filters import Madgwick
    f = Madgwick(gain=float(gain))
    return _ahrs_loop(f.updateIMU, t, gyro, accel, q0)


def make_mahony(k_i: float) -> Callable[..., np.ndarray]:
    """Runner of ``ahrs`` Mahony with k_P = gain and the integral gain ``k_i``."""
    def run_mahony(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, q0: np.ndarray, gain: float) -> np.ndarray:
        from ahrs.filters import Mahony
        f = Mahony(k_P=float(gain))
        # the constructor rejects k_I = 0 ("must be a non-zero number"); the update itself allows it
        f.k_I = float(k_i)
        f.b = np.zeros(3)
        return _ahrs_loop(f.updateIMU, t, gyro, accel, q0)
    return run_mahony


def make_ekf(frame: str) -> Callable[..., np.ndarray]:
    """Runner of the ``ahrs`` EKF in ``frame`` (gain: accelerometer noise std)."""
    def run_ekf(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, q0: np.ndarray, gain: float) -> np.ndarray:
        from ahrs.filters import EKF
        # gain = accelerometer noise std (of the normalised accelerometer); gyro std stays 0.3 rad/s
        f = EKF(frame=frame, var_acc=float(gain) ** 2)
        return _ahrs_loop(f.update, t, gyro, accel, q0)
    return run_ekf


def make_fusion(rejection: bool) -> Callable[..., np.ndarray]:
    """Runner of ``imufusion`` Ahrs with the given gain, acceleration rejection on or off."""
    def run_fusion(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, q0: np.ndarray, gain: float) -> np.ndarray:
        import imufusion
        if rejection:   # the C library's README settings (the Python binding's defaults are all 0 = off)
            settings = imufusion.AhrsSettings(sample_rate=100.0, gain=float(gain), gyroscope_range=2000.0,
                                              acceleration_rejection=10.0, magnetic_rejection=10.0,
                                              rejection_timeout=5.0)       # seconds in 1.3.3
        else:
            settings = imufusion.AhrsSettings(sample_rate=100.0, gain=float(gain))
        # imufusion 1.3.3 ignores the constructor's convention= keyword; the property setter works
        settings.convention = imufusion.CONVENTION_NWU
        f = imufusion.Ahrs()
        f.set_settings(settings)
        f.set_quaternion(np.asarray(q0, dtype=float))
        f.skip_startup()          # same start attitude as the others, no start-up gain ramp
        gdeg = np.ascontiguousarray(np.degrees(gyro))
        ag = np.ascontiguousarray(accel / G)
        dt = np.diff(t)
        q = np.empty((t.size, 4))
        q[0] = f.get_quaternion()
        for k in range(1, t.size):
            f.set_sample_period(float(dt[k - 1]))
            f.update_no_magnetometer(gdeg[k], ag[k])
            q[k] = f.get_quaternion()
        return q
    return run_fusion


@dataclass
class Baseline:
    name: str
    param: str
    grid: np.ndarray
    run: Callable
    note: str = ""
    conjugate: bool = False      # set by the convention check


def baselines() -> list[Baseline]:
    """The baselines with their gain grids."""
    return [
        Baseline("ahrs Madgwick", "beta", np.logspace(-3, 1, 17), run_madgwick),
        Baseline("ahrs Mahony", "k_P (k_I=0)", np.logspace(-2, 2.5, 19), make_mahony(0.0)),
        Baseline("ahrs EKF", "accel noise std", np.logspace(-1.5, 2.0, 15), make_ekf("NED"),
                 note="frame='NED' (see convention check)"),
        Baseline("imufusion Ahrs", "gain", np.logspace(-2.5, 2.0, 19), make_fusion(False),
                 note="rejection off"),
        Baseline("imufusion Ahrs + rejection", "gain", np.logspace(-2.5, 2.0, 19), make_fusion(True),
                 note="accel rejection 10 deg, timeout 5 s"),
        Baseline("ahrs Mahony + bias (k_I=0.3)", "k_P (k_I=0.3)", np.logspace(-2, 2.5, 19), make_mahony(0.3),
                 note="extra: gyro-bias integral at the library default k_I"),
    ]


def run_ours(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, q0: np.ndarray,
             config: FilterConfig) -> np.ndarray:
    """Ours (``run_filter``; it finds its own start attitude, ``q0`` is unused)."""
    out = run_filter(t, gyro, accel, config)
    return out.q


def run_gyro_only(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, q0: np.ndarray,
                  _gain: float | None = None) -> np.ndarray:
    """Reference: integrate the gyro from q0 (body rates, right-multiplied); no accelerometer."""
    q = np.empty((t.size, 4))
    q[0] = q0
    rot = quat.exp(gyro[1:] * np.diff(t)[:, None])
    for k in range(1, t.size):
        q[k] = quat.multiply(q[k - 1], rot[k - 1])
    return q


def ablations(config: FilterConfig) -> list[tuple[str, dict]]:
    """Ours with one robustness feature of the shipped configuration switched off at a time
    (only features that the shipped configuration switches on)."""
    items: list[tuple[str, dict]] = []
    fields_ = set(config.as_parameters())
    if getattr(config, "frozen_gyro_samples", 0):
        items.append(("ours, frozen-gyro detector off", {"frozen_gyro_samples": 0}))
    if getattr(config, "startup_bias_seconds", 0.0):
        items.append(("ours, start-up gyro bias off", {"startup_bias_seconds": 0.0}))
    if getattr(config, "accel_norm_gate", float("inf")) != float("inf"):
        items.append(("ours, accelerometer norm gate off", {"accel_norm_gate": float("inf")}))
    if getattr(config, "accel_mahalanobis_gate", float("inf")) != float("inf"):
        items.append(("ours, Mahalanobis gate off", {"accel_mahalanobis_gate": float("inf")}))
    off = {k: v for k, v in (("frozen_gyro_samples", 0), ("startup_bias_seconds", 0.0),
                             ("accel_norm_gate", float("inf")), ("accel_mahalanobis_gate", float("inf")))
           if k in fields_}
    if len(items) > 1:
        items.append(("ours, all of these off", off))
    return items


def run_ours_no_gravity_axis(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                             config: FilterConfig) -> np.ndarray:
    """Diagnostic: ours with the component of every measurement update's orientation correction
    about the gravity axis (world z, i.e. pure heading) removed; what an accelerometer cannot
    observe directly. Wraps ``kernels._update`` (first argument and first result: the quaternion),
    which only takes effect with numba off (compiled code calls the compiled kernel): run it via
    :func:`no_heading_in_subprocess`."""
    import numba

    from ukf_orientation_node.core import kernels
    if not numba.config.DISABLE_JIT:
        raise RuntimeError("the _update wrapper needs NUMBA_DISABLE_JIT=1")
    original = kernels._update
    calls = [0]

    def update(q, *args):
        calls[0] += 1
        res = original(q, *args)
        dq = quat.log(quat.multiply(quat.conjugate(q), res[0]))      # body-frame correction
        up = quat.to_matrix(q)[2, :]                                # world z in body axes
        dq = dq - np.dot(dq, up) * up
        return (quat.multiply(q, quat.exp(dq)),) + tuple(res[1:])

    kernels._update = update
    try:
        q = run_filter(t, gyro, accel, config).q
    finally:
        kernels._update = original
    if calls[0] != len(t):
        raise RuntimeError(f"the _update wrapper ran {calls[0]} times for {len(t)} samples")
    return q


def no_heading_worker(data_dir: str, dataset: str, out: str) -> None:
    """Subprocess body (NUMBA_DISABLE_JIT=1): :func:`run_ours_no_gravity_axis` on one log, q to ``out``."""
    t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    np.save(out, run_ours_no_gravity_axis(t, gyro, accel, load_filter_config()))


def no_heading_in_subprocess(data_dir: str, dataset: str) -> np.ndarray:
    """:func:`no_heading_worker` in a subprocess with NUMBA_DISABLE_JIT=1; its q."""
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "q.npy")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--data-dir", str(data_dir),
               "--no-heading-worker", str(dataset), out]
        subprocess.run(cmd, env=dict(os.environ, NUMBA_DISABLE_JIT="1"), capture_output=True, text=True,
                       timeout=900, check=True)
        return np.load(out)


# ---------------------------------------------------------------------------------------------
# Convention check on synthetic data
# ---------------------------------------------------------------------------------------------
def _synthetic(kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, gyro, accel, q_true (T, 4), q0): 'static' = tilted board at rest (start level);
    'rotating' = constant body rate from a known attitude (start at the truth)."""
    dt, n = 0.01, 2000 if kind == "static" else 300
    t = np.arange(n) * dt
    q_start = quat.from_euler_zyx(np.array([0.4, -0.3, 0.0]))
    if kind == "static":
        q_true = np.tile(q_start, (n, 1))
        # Madgwick/Mahony skip the whole update when |gyro| == 0 exactly: a tiny rate keeps them honest
        gyro = np.tile([1e-9, 0.0, 0.0], (n, 1))
        q0 = np.array([1.0, 0.0, 0.0, 0.0])
    else:
        w = np.array([0.6, 0.25, -0.4])
        q_true = quat.multiply(q_start, quat.exp(t[:, None] * w))
        gyro = np.tile(w, (n, 1))
        q0 = q_start
    accel = np.einsum("nji,j->ni", quat.to_matrix(q_true), np.array([0.0, 0.0, G]))   # R^T [0 0 g]
    return t, gyro, accel, q_true, q0


def _tilt_error(q_est: np.ndarray, q_true: np.ndarray) -> float:
    """Angle between the estimated and true world-z axis seen in the body, deg (yaw-free)."""
    zb_est = quat.to_matrix(q_est)[..., 2, :]
    zb_true = quat.to_matrix(q_true)[..., 2, :]
    return float(np.degrees(np.arccos(np.clip(np.sum(zb_est * zb_true, axis=-1), -1, 1))).max())


CHECK_GAINS = {"ahrs Madgwick": 0.1, "ahrs Mahony": 1.0, "ahrs EKF": 0.5, "imufusion Ahrs": 0.5,
               "imufusion Ahrs + rejection": 0.5, "ahrs Mahony + bias (k_I=0.3)": 1.0}
SMALL_GAINS = {"ahrs Madgwick": 1e-6, "ahrs Mahony": 1e-6, "ahrs EKF": 1e3, "imufusion Ahrs": 1e-6,
               "imufusion Ahrs + rejection": 1e-6, "ahrs Mahony + bias (k_I=0.3)": 1e-6}


def convention_check(items: list[Baseline]) -> list[dict]:
    """Static tilt (converged tilt error, from level) and rotation (max rotation error, gyro only)
    for each baseline as is and conjugated; sets ``Baseline.conjugate``. Also records the EKF's
    other frame option for the report."""
    rows = []
    static = _synthetic("static")
    rot = _synthetic("rotating")
    extra = [Baseline("ahrs EKF frame='ENU'", "", np.array([]), make_ekf("ENU"))]
    for b in items + extra:
        key = b.name if b.name in CHECK_GAINS else "ahrs EKF"
        t, gy, ac, qt, q0 = static
        qs = b.run(t, gy, ac, q0, CHECK_GAINS[key])
        tilt = _tilt_error(qs[-200:], qt[-200:])
        tilt_c = _tilt_error(quat.conjugate(qs[-200:]), qt[-200:])
        t, gy, ac, qt, q0 = rot
        qr = b.run(t, gy, ac, q0, SMALL_GAINS[key])
        e_rot = float(np.degrees(quat.angle(quat.multiply(quat.conjugate(qt), qr)).max()))
        e_rot_c = float(np.degrees(quat.angle(quat.multiply(quat.conjugate(qt), quat.conjugate(qr))).max()))
        # conjugating the start attitude too, for the conjugated hypothesis of the rotation test
        qr_c = b.run(t, gy, ac, quat.conjugate(q0), SMALL_GAINS[key])
        e_rot_c = min(e_rot_c, float(np.degrees(quat.angle(
            quat.multiply(quat.conjugate(qt), quat.conjugate(qr_c))).max())))
        as_is = tilt < 1.0 and e_rot < 1.0
        conj = tilt_c < 1.0 and e_rot_c < 1.0
        verdict = "as is" if as_is else ("conjugate" if conj else "NO MATCH")
        if b in items:
            if verdict == "NO MATCH":
                raise RuntimeError(f"{b.name}: output matches neither our convention nor its conjugate "
                                   f"(tilt {tilt:.2f}/{tilt_c:.2f} deg, rotation {e_rot:.2f}/{e_rot_c:.2f} deg)")
            b.conjugate = verdict == "conjugate"
        rows.append({"filter": b.name, "tilt_err": tilt, "tilt_err_conj": tilt_c, "rot_err": e_rot,
                     "rot_err_conj": e_rot_c, "verdict": verdict, "used": b in items})
    return rows


# ---------------------------------------------------------------------------------------------
# Speed
# ---------------------------------------------------------------------------------------------
def best_rate(fn: Callable[[], object], n: int, repeats: int = SPEED_REPEATS) -> tuple[float, list[float]]:
    """``n`` / the best of ``repeats`` timed calls of ``fn``, and all the times (s)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n / min(times), times


def numpy_worker(data_dir: str, dataset: str, samples: int) -> None:
    """Subprocess body: ours with NUMBA_DISABLE_JIT=1 on the first ``samples`` samples."""
    t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    n = min(samples, t.size)
    config = load_filter_config()
    import numba

    from ukf_orientation_node.core import ukf as ukf_mod
    jit_disabled = bool(numba.config.DISABLE_JIT)
    run_filter(t[:20], gyro[:20], accel[:20], config)
    rate, times = best_rate(lambda: ukf_mod.run_filter(t[:n], gyro[:n], accel[:n], config), n, 3)
    print(json.dumps({"samples_per_s": rate, "samples": n, "times": times, "jit_disabled": jit_disabled}))


FILTER_COUNTS = (1, 4, 16)


def _worker_json(args: list[str], env: dict[str, str], timeout: float) -> dict:
    """Run this script with ``args`` (a worker flag) and extra ``env``; its last stdout line as
    json, or ``{"error": ...}`` if it failed."""
    cmd = [sys.executable, str(Path(__file__).resolve()), *args]
    try:
        res = subprocess.run(cmd, env={**os.environ, **env}, capture_output=True, text=True, timeout=timeout,
                             check=True)
        return json.loads(res.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def filters_worker(data_dir: str, dataset: str, k: int) -> None:
    """Subprocess body: ``run_filters`` with ``k`` configurations of one log (the shipped one with
    the accelerometer noise scaled 0.1 .. 10, log-spaced), best of 3; prints json."""
    import numba

    from ukf_orientation_node.core.ukf import run_filters
    t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    config = load_filter_config()
    noise = np.asarray(config.measurement_noise)
    configs = [config.replace(measurement_noise=tuple(np.r_[noise[:3] * s, noise[3:]]))
               for s in (np.logspace(-1, 1, k) if k > 1 else [1.0])]
    run_filters(t[:50], gyro[:50], accel[:50], configs)        # compile or load from cache
    rate, times = best_rate(lambda: run_filters(t, gyro, accel, configs), t.size * k, 3)
    print(json.dumps({"filters": k, "threads": numba.get_num_threads(), "filter_samples_per_s": rate, "times": times}))


def filters_speed(data_dir: str, dataset: str) -> list[dict]:
    """``run_filters`` throughput for :data:`FILTER_COUNTS` filters on 1 and all numba threads."""
    rows = []
    for threads in sorted({1, os.cpu_count() or 1}):
        for k in FILTER_COUNTS:
            rows.append({"filters": k, "threads": threads, **_worker_json(
                ["--data-dir", str(data_dir), "--filters-worker", str(dataset), str(k)],
                {"UKF_BENCH_NUMBA_THREADS": str(threads)}, timeout=600)})
    return rows


def numpy_speed(data_dir: str, dataset: str) -> dict:
    """Ours with NUMBA_DISABLE_JIT=1 on :data:`NUMPY_SAMPLES` samples, in a subprocess."""
    return _worker_json(["--data-dir", str(data_dir), "--numpy-worker", str(dataset), str(NUMPY_SAMPLES)],
                        {"NUMBA_DISABLE_JIT": "1"}, timeout=300)


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------
def leave_one_out(table: dict[tuple[float, str], Accuracy], grid: np.ndarray,
                  datasets: list[str]) -> dict[str, tuple[float, Accuracy, bool]]:
    """Per held-out log: (chosen gain, its Accuracy, in_sample flag)."""
    chosen = {}
    for d in datasets:
        train = [x for x in datasets if x != d] or [d]
        scores = [np.mean([table[(g, x)].rotation_rmse for x in train]) for g in grid]
        g = float(grid[int(np.nanargmin(scores))])
        chosen[d] = (g, table[(g, d)], train == [d])
    return chosen


def fmt_gain(g: float) -> str:
    """A gain as printed in the output: 3 significant digits."""
    return f"{g:.3g}"


@dataclass
class Measurements:
    """Everything :func:`measure` found; the report is made from this alone."""

    datasets: list[str]
    data: dict[str, dict]                            # dataset -> t, gyro, accel, vicon, q0
    config: FilterConfig
    params_sha: str                                  # sha256 (first 12 hex digits) of config/ukf.yaml
    items: list[Baseline]
    conv: list[dict]                                 # convention_check rows
    ours: dict[str, Accuracy]
    ours_status: dict[str, FilterStatus]
    diagnostics: dict[str, dict[str, Accuracy]]      # dataset -> label -> Accuracy
    results: dict[str, dict]                         # baseline name -> baseline, table, chosen, edge
    speed: dict[str, tuple[float, list[float]]]      # label -> (samples/s, run times)
    numpy_res: dict
    many_res: list[dict]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line options (the worker flags are hidden: they are for this script's subprocesses)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ and vicon/ (hw2_p2)")
    ap.add_argument("--datasets", nargs="+", default=["1", "2", "3"], help="dataset numbers (default 1 2 3)")
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="output folder (default benchmarks/)")
    ap.add_argument("--numpy-worker", nargs=2, metavar=("DATASET", "SAMPLES"), help=argparse.SUPPRESS)
    ap.add_argument("--no-heading-worker", nargs=2, metavar=("DATASET", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--filters-worker", nargs=2, metavar=("DATASET", "K"), help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def run_worker(args: argparse.Namespace) -> bool:
    """Run the subprocess worker that ``args`` asks for, if any; True if one ran."""
    if args.filters_worker:
        filters_worker(str(args.data_dir), args.filters_worker[0], int(args.filters_worker[1]))
        return True
    if args.no_heading_worker:
        no_heading_worker(str(args.data_dir), *args.no_heading_worker)
        return True
    if args.numpy_worker:
        numpy_worker(str(args.data_dir), args.numpy_worker[0], int(args.numpy_worker[1]))
        return True
    return False


def check_baseline_packages() -> None:
    """Exit with the install command if a baseline library is missing."""
    missing = [m for m in ("ahrs", "imufusion") if importlib.util.find_spec(m) is None]
    if missing:
        raise SystemExit(f"accuracy_speed: missing baseline package(s) {missing}: "
                         f"{sys.executable} -m pip install -r requirements-bench.txt")


def params_digest() -> str:
    """First 12 hex digits of the sha256 of the shipped ``config/ukf.yaml``."""
    return hashlib.sha256(default_params_file().read_bytes()).hexdigest()[:12]


def load_data(data_dir: Path, datasets: list[str]) -> dict[str, dict]:
    """Calibrated signals, Vicon and start attitude of every dataset; exits if one has no Vicon file."""
    data = {}
    for d in datasets:
        t, gyro, accel, _imu, vicon = _common.load_signals(data_dir, d)
        if vicon is None:
            raise SystemExit(f"dataset {d}: no Vicon file under {data_dir}/vicon")
        data[d] = {"t": t, "gyro": gyro, "accel": accel, "vicon": vicon, "q0": attitude_from_accel(accel[0])}
    return data


def score(q: np.ndarray, dd: dict) -> Accuracy:
    """Accuracy of the orientations ``q`` on the dataset ``dd`` (yaw aligned)."""
    return accuracy(q, dd["t"], dd["vicon"], yaw_aligned=True)


def score_ours(data: dict[str, dict], config: FilterConfig) -> dict[str, Accuracy]:
    """Ours with the shipped parameters, on every dataset."""
    return {d: score(run_ours(dd["t"], dd["gyro"], dd["accel"], dd["q0"], config), dd) for d, dd in data.items()}


def ours_statuses(data: dict[str, dict], config: FilterConfig) -> dict[str, FilterStatus]:
    """The filter's counters (frozen-gyro episodes etc.) at the end of every dataset, shipped parameters."""
    return {d: run_filter(dd["t"], dd["gyro"], dd["accel"], config).status for d, dd in data.items()}


def diagnostics_of(data_dir: str, d: str, dd: dict, config: FilterConfig) -> dict[str, Accuracy]:
    """Diagnostic runs on one dataset: the ablations, ours without the heading part of the updates,
    and gyro integration only; a run that fails is reported and left out."""
    row = {}
    for label, change in ablations(config):
        try:
            row[label] = score(run_filter(dd["t"], dd["gyro"], dd["accel"], config.replace(**change)).q, dd)
        except Exception as exc:  # noqa: BLE001 - the source may have renamed a parameter
            print(f"diagnostic '{label}' skipped: {type(exc).__name__}: {exc}", flush=True)
    try:
        row["ours, heading part of every update removed"] = score(no_heading_in_subprocess(data_dir, d), dd)
    except (Exception, subprocess.SubprocessError) as exc:  # noqa: BLE001 - e.g. kernels' signature changed
        print(f"diagnostic skipped: {type(exc).__name__}: {exc}", flush=True)
    row["gyro integration only (no accelerometer)"] = score(
        run_gyro_only(dd["t"], dd["gyro"], dd["accel"], dd["q0"]), dd)
    return row


def tune_baseline(b: Baseline, data: dict[str, dict]) -> dict:
    """One baseline over its whole gain grid on every dataset, then the leave-one-out choice:
    ``{baseline, table: {(gain, dataset): Accuracy}, chosen, edge}`` (``edge``: the held-out logs
    whose chosen gain is at an end of the grid)."""
    datasets = list(data)
    table = {}
    for g in b.grid:
        for d in datasets:
            dd = data[d]
            q = b.run(dd["t"], dd["gyro"], dd["accel"], dd["q0"], g)
            if b.conjugate:
                q = quat.conjugate(q)
            try:
                table[(float(g), d)] = score(q, dd)
            except (ValueError, FloatingPointError):
                table[(float(g), d)] = Accuracy(math.nan, math.nan, math.nan, math.nan, 0, True, 0.0)
    chosen = leave_one_out(table, b.grid.astype(float), datasets)
    edge = sorted({d for d, (g, _a, _i) in chosen.items() if g in (float(b.grid[0]), float(b.grid[-1]))})
    return {"baseline": b, "table": table, "chosen": chosen, "edge": edge}


def measure_speed(dd: dict, config: FilterConfig, items: list[Baseline], results: dict[str, dict],
                  d0: str) -> dict[str, tuple[float, list[float]]]:
    """Best-of-:data:`SPEED_REPEATS` rates on dataset ``d0`` (``dd``): ours (whole-log and per-sample
    calls) and every baseline at the gain it chose for ``d0``."""
    n0 = dd["t"].size
    speed = {}
    speed["ours (numba, run_filter)"] = best_rate(lambda: run_filter(dd["t"], dd["gyro"], dd["accel"], config), n0)

    def per_sample_loop() -> None:
        ukf = QuaternionUKF(config)
        for k in range(n0):
            ukf.step(dd["t"][k], dd["gyro"][k], dd["accel"][k])
    speed["ours, QuaternionUKF.step per sample (the node's call)"] = best_rate(per_sample_loop, n0)
    for b in items:
        g = results[b.name]["chosen"][d0][0]
        speed[b.name] = best_rate(lambda b=b, g=g: b.run(dd["t"], dd["gyro"], dd["accel"], dd["q0"], g), n0)
    return speed


# ---------------------------------------------------------------------------------------------
# Progress output
# ---------------------------------------------------------------------------------------------
def print_datasets(data: dict[str, dict]) -> None:
    """The datasets and their lengths."""
    datasets = list(data)
    print(f"datasets {datasets}: " + ", ".join(f"{d}: {data[d]['t'].size} samples" for d in datasets), flush=True)


def print_convention(conv: list[dict]) -> None:
    """One line per filter of the convention check."""
    for r in conv:
        print(f"  {r['filter']:28s} tilt {r['tilt_err']:.3f} (conj {r['tilt_err_conj']:.1f}) deg, "
              f"rotation {r['rot_err']:.3f} (conj {r['rot_err_conj']:.1f}) deg -> {r['verdict']}", flush=True)


def print_ours(ours: dict[str, Accuracy]) -> None:
    """Ours' rotation-angle RMSE per dataset."""
    print("ours: " + ", ".join(f"{d}: {a.rotation_rmse:.2f} deg" for d, a in ours.items()), flush=True)


def print_tuning(b: Baseline, res: dict, seconds: float) -> None:
    """A baseline's leave-one-out result per dataset and the time its grid took."""
    print(f"{b.name}: " + ", ".join(f"{d}: {a.rotation_rmse:.2f} deg ({b.param}={fmt_gain(g)})"
                                    for d, (g, a, _i) in res["chosen"].items())
          + f"  [{seconds:.1f} s]", flush=True)


def print_speed(speed: dict[str, tuple[float, list[float]]]) -> None:
    """The in-process rates."""
    for k, (r, _) in speed.items():
        print(f"speed {k}: {r:,.0f} samples/s", flush=True)


def print_numpy_speed(numpy_res: dict) -> None:
    """The NUMBA_DISABLE_JIT subprocess' result."""
    print(f"speed ours (NUMBA_DISABLE_JIT=1): {numpy_res}", flush=True)


def print_filters_speed(many_res: list[dict]) -> None:
    """The run_filters subprocesses' results."""
    for r in many_res:
        print(f"speed run_filters: {r}", flush=True)


# ---------------------------------------------------------------------------------------------
# The run: every measurement in order, each followed by its progress line
# ---------------------------------------------------------------------------------------------
def measure(args: argparse.Namespace) -> Measurements:
    """All measurements, in order, with a progress line after each."""
    datasets = [str(d) for d in args.datasets]
    config = load_filter_config()
    params_sha = params_digest()
    warm_up()
    data = load_data(args.data_dir, datasets)
    print_datasets(data)

    items = baselines()
    print("convention check ...", flush=True)
    conv = convention_check(items)
    print_convention(conv)

    ours = score_ours(data, config)
    print_ours(ours)
    ours_status = ours_statuses(data, config)
    diagnostics = {d: diagnostics_of(str(args.data_dir), d, dd, config) for d, dd in data.items()}

    results = {}
    for b in items:
        t0 = time.monotonic()
        results[b.name] = tune_baseline(b, data)
        print_tuning(b, results[b.name], time.monotonic() - t0)

    d0 = datasets[0]
    speed = measure_speed(data[d0], config, items, results, d0)
    print_speed(speed)
    numpy_res = numpy_speed(str(args.data_dir), d0)
    print_numpy_speed(numpy_res)
    many_res = filters_speed(str(args.data_dir), d0)
    print_filters_speed(many_res)
    return Measurements(datasets=datasets, data=data, config=config, params_sha=params_sha, items=items, conv=conv,
                        ours=ours, ours_status=ours_status, diagnostics=diagnostics, results=results, speed=speed,
                        numpy_res=numpy_res, many_res=many_res)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
OURS_NAME = "ours (UKF, shipped config/ukf.yaml)"


def filter_names(m: Measurements) -> list[str]:
    """Ours, then the baselines, in the order of every table."""
    return [OURS_NAME] + [b.name for b in m.items]


def accuracy_of(m: Measurements, name: str, d: str) -> Accuracy:
    """The accuracy of filter ``name`` on held-out dataset ``d`` (ours: shipped parameters)."""
    return m.ours[d] if name.startswith("ours") else m.results[name]["chosen"][d][1]


def gain_of(m: Measurements, name: str, d: str) -> str:
    """The 'gain used' cell of filter ``name`` on dataset ``d``."""
    if name.startswith("ours"):
        return "shipped"
    b = m.results[name]["baseline"]
    g, _a, ins = m.results[name]["chosen"][d]
    return f"{b.param} = {fmt_gain(g)}" + (" (in-sample)" if ins else "")


def per_dataset_rows(m: Measurements, names: list[str]) -> list[list[str]]:
    """Rows of the per-dataset accuracy table."""
    per_rows = []
    for d in m.datasets:
        for name in names:
            a = accuracy_of(m, name, d)
            per_rows.append([d, name, f"{a.rotation_rmse:.2f}", f"{a.roll_rmse:.2f}", f"{a.pitch_rmse:.2f}",
                             f"{a.yaw_rmse:.2f}", gain_of(m, name, d)])
    return per_rows


def mean_accuracy(m: Measurements, names: list[str]) -> dict[str, list[float]]:
    """Per filter: mean over datasets of the rotation-angle, roll, pitch and yaw RMSE."""
    means = {}
    for name in names:
        accs = [accuracy_of(m, name, d) for d in m.datasets]
        means[name] = [float(np.mean([getattr(a, f) for a in accs]))
                       for f in ("rotation_rmse", "roll_rmse", "pitch_rmse", "yaw_rmse")]
    return means


def mean_rows(means: dict[str, list[float]]) -> list[list[str]]:
    """Rows of the mean accuracy table."""
    return [[name] + [f"{x:.2f}" for x in m] for name, m in means.items()]


def best_baseline(names: list[str], means: dict[str, list[float]]) -> str:
    """The baseline with the lowest mean rotation-angle RMSE."""
    return min((n for n in names[1:]), key=lambda n: means[n][0])


def speed_rows(m: Measurements) -> list[list[str]]:
    """Rows of the speed table: the in-process rates, then the NUMBA_DISABLE_JIT one (or its failure)."""
    sp_rows = [[k, f"{r:,.0f}", f"{1e6 / r:.1f}", f"{min(times) * 1e3:.1f}"] for k, (r, times) in m.speed.items()]
    if "samples_per_s" in m.numpy_res:
        r = m.numpy_res["samples_per_s"]
        sp_rows.append([(f"ours, NUMBA_DISABLE_JIT=1 (plain numpy; alternative tried, first "
                         f"{m.numpy_res['samples']} samples, best of 3, subprocess)"),
                        f"{r:,.0f}", f"{1e6 / r:.1f}", f"{min(m.numpy_res['times']) * 1e3:.1f}"])
    else:
        sp_rows.append(["ours, NUMBA_DISABLE_JIT=1 (alternative tried)", "failed: " + m.numpy_res.get("error", "?"),
                        "", ""])
    return sp_rows


def chart_speeds(m: Measurements) -> dict[str, float]:
    """Samples/s per bar of the speed chart (ours' run_filter under ours' table name)."""
    chart_speed = {(OURS_NAME if k == "ours (numba, run_filter)" else k): r for k, (r, _t) in m.speed.items()}
    if "samples_per_s" in m.numpy_res:
        chart_speed["ours, numpy (JIT off)"] = m.numpy_res["samples_per_s"]
    return chart_speed


def run_filters_rows(m: Measurements) -> list[list[str]]:
    """Rows of the run_filters table (rates relative to one run_filter)."""
    single = m.speed["ours (numba, run_filter)"][0]
    return [[str(r["filters"]), str(r["threads"]), "failed: " + r["error"], "", ""] if "error" in r else
            [str(r["filters"]), str(r["threads"]), f"{r['filter_samples_per_s']:,.0f}",
             f"{1e6 / r['filter_samples_per_s']:.1f}", f"{r['filter_samples_per_s'] / single:.2f}"]
            for r in m.many_res]


def convention_rows(conv: list[dict]) -> list[list[str]]:
    """Rows of the frame-convention table."""
    return [[r["filter"], f"{r['tilt_err']:.3f}", f"{r['tilt_err_conj']:.1f}", f"{r['rot_err']:.3f}",
             f"{r['rot_err_conj']:.1f}", r["verdict"] + ("" if r["used"] else " (not used)")] for r in conv]


def tuning_rows(m: Measurements) -> list[list[str]]:
    """Rows of the baselines' tuning table: grid, chosen gains, whether at a grid edge."""
    grid_rows = []
    for b in m.items:
        res = m.results[b.name]
        grid = f"{fmt_gain(b.grid[0])} .. {fmt_gain(b.grid[-1])} ({b.grid.size} log-spaced)"
        grid_rows.append([b.name, b.param, grid,
                          ", ".join(f"{d}: {fmt_gain(g)}" for d, (g, _a, _i) in res["chosen"].items()),
                          ("at grid edge for " + ", ".join(res["edge"])) if res["edge"] else "interior",
                          b.note])
    return grid_rows


def diagnostic_rows(m: Measurements, best_base: str) -> list[list[str]]:
    """Rows of the diagnostic table (a run missing on some dataset is left out)."""
    diag_rows = []
    diag_labels = ["ours (shipped)"] + list(m.diagnostics[m.datasets[0]]) + [f"best baseline ({best_base})"]
    for label in diag_labels:
        vals: list[Accuracy | None] = []
        for d in m.datasets:
            a: Accuracy | None
            if label == "ours (shipped)":
                a = m.ours[d]
            elif label.startswith("best baseline"):
                a = m.results[best_base]["chosen"][d][1]
            else:
                a = m.diagnostics[d].get(label)
            vals.append(a)
        accs = [a for a in vals if a is not None]
        if len(accs) < len(vals):
            continue
        mean = float(np.mean([a.rotation_rmse for a in accs]))
        diag_rows.append([label] + [f"{a.rotation_rmse:.2f}" for a in accs]
                         + [f"{mean:.2f}", f"{np.mean([a.yaw_rmse for a in accs]):.2f}"])
    return diag_rows


def frozen_note(m: Measurements) -> str:
    """Frozen-gyro detections of ours per dataset."""
    return ", ".join(f"{d}: {getattr(m.ours_status[d], 'frozen_episodes', 0)} episode(s), "
                     f"{getattr(m.ours_status[d], 'gyro_frozen_samples', 0)} samples" for d in m.datasets)


def cross_check_note(results: dict[str, dict]) -> str:
    """Mahony (k_I = 0) and Fusion without rejection implement the same update: their largest RMSE
    difference at the gain/log pairs both grids share ("" if either is missing)."""
    if "ahrs Mahony" not in results or "imufusion Ahrs" not in results:
        return ""
    tm, tf = results["ahrs Mahony"]["table"], results["imufusion Ahrs"]["table"]
    common = [k for k in tm if any(abs(k[0] - g) < 1e-9 * k[0] and k[1] == d for (g, d) in tf)]
    diffs = []
    for (g, d) in common:
        kf = next(k for k in tf if abs(k[0] - g) < 1e-9 * g and k[1] == d)
        if np.isfinite(tm[(g, d)].rotation_rmse) and np.isfinite(tf[kf].rotation_rmse):
            diffs.append(abs(tm[(g, d)].rotation_rmse - tf[kf].rotation_rmse))
    if not diffs:
        return ""
    return (f"Cross-check: `ahrs` Mahony with k_I = 0 and `imufusion` without rejection are the same "
            f"complementary update (gyro + gain * (a x g_est)); at the {len(diffs)} gain/log pairs "
            f"both grids share, their RMSEs differ by at most {max(diffs):.3f} deg (float32 vs "
            f"float64), two independent implementations agreeing.")


def results_section(m: Measurements, elapsed: float) -> str:
    """The ``accuracy_speed`` section of results.md (markdown)."""
    datasets = m.datasets
    params_sha = m.params_sha
    names = filter_names(m)
    per_rows = per_dataset_rows(m, names)
    means = mean_accuracy(m, names)
    best_base = best_baseline(names, means)
    d0 = datasets[0]
    n0 = m.data[d0]["t"].size
    loo_note = ("leave-one-out over datasets " + ", ".join(datasets) if len(datasets) > 1
                else "only one dataset: baselines tuned IN-SAMPLE")
    mean_table = _common.md_table(['filter', 'rotation angle', 'roll', 'pitch', 'yaw'], mean_rows(means))
    per_table = _common.md_table(['dataset', 'filter', 'rotation angle', 'roll', 'pitch', 'yaw', 'gain used'],
                                 per_rows)
    tuning_table = _common.md_table(['filter', 'parameter', 'grid', 'chosen per held-out log', 'optimum',
                                     'settings'], tuning_rows(m))
    speed_table = _common.md_table(['filter', 'samples/s', 'us/sample', 'best run [ms]'], speed_rows(m))
    many_table = _common.md_table(['filters', 'numba threads', 'filter-samples/s', 'us per filter-sample',
                                   'vs. one run_filter above'], run_filters_rows(m))
    diag_table = _common.md_table(['run'] + [f'dataset {d}' for d in datasets] + ['mean', 'mean yaw RMSE'],
                                  diagnostic_rows(m, best_base))
    conv_table = _common.md_table(['filter', 'static tilt err [deg]', 'conj', 'rotation err [deg]', 'conj',
                                   'verdict'], convention_rows(m.conv))
    return f"""## Accuracy and speed against baselines (`benchmarks/accuracy_speed.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s).

Same calibrated input for every filter (shipped `config/calibration.yaml`, sample times through ROS
stamps, the real per-sample dt), same start attitude (roll/pitch from the first accelerometer
sample, yaw 0), no magnetometer. Errors are `evaluation.accuracy(..., yaw_aligned=True)`: RMSE in
degrees of the rotation angle of `R_vicon^T R_est` and of ZYX roll/pitch/yaw, after removing the
initial yaw offset (mean over the first second). Roll and yaw RMSE are inflated on logs that pass
near pitch = +-90 deg (Euler singularity); the rotation angle is the metric to compare.

* **ours**: `config/ukf.yaml` as shipped (sha256 `{params_sha}`), tuned elsewhere (`tools/tune`),
  not re-tuned here. The shipped tuning (and `config/calibration.yaml`, which every filter here
  uses) is fitted on these same logs, so ours is an **in-sample** figure while the baselines' are
  held-out; `tools/tune` reports ours' own leave-one-out figure (`tools/tuning.md`).
* **baselines**: gain chosen by {loo_note} (1-D grid; criterion: mean rotation-angle RMSE on the
  training logs), scored on the held-out log.

### Accuracy, mean over datasets {', '.join(datasets)} [deg]

{mean_table}

Best baseline: **{best_base}** ({means[best_base][0]:.2f} deg); ours {means[names[0]][0]:.2f} deg.

### Accuracy per dataset [deg]

{per_table}

### Tuning of the baselines

{tuning_table}

{cross_check_note(m.results)}

Other settings at the libraries' defaults: Madgwick/Mahony/EKF `ahrs` 0.4.0 (EKF `P0 = I`, gyro
noise variance 0.3^2, `frame='NED'`), Mahony `k_I = 0` (set after construction: the constructor
refuses 0), Fusion `imufusion` 1.3.3 convention NWU, `skip_startup()` after `set_quaternion(q0)`,
`set_sample_period(dt)` before every update (gyro in deg/s, accelerometer in g).

### Speed (dataset {d0}, {n0} samples, best of {SPEED_REPEATS}, one process, one BLAS/numba thread)

{speed_table}

Ours: `ukf.run_filter` loops the compiled filter step (`kernels._step`: input checks, predict,
update) over the log in compiled code; "QuaternionUKF.step per sample" calls that same step once
per sample from Python, as the ROS node does. Kernels compiled/loaded from cache before timing.
Baselines: a per-sample Python loop over the libraries' update methods (`ahrs` is pure numpy;
`imufusion` is C).

### Many filters at once (`ukf.run_filters`, dataset {d0}, best of 3, one subprocess per row)

{many_table}

`run_filters(t, gyro, accel, configs)` runs K configurations of one log (here the shipped one with
the accelerometer noise scaled 0.1 .. 10) in one compiled call, the filters spread over numba's
threads (`NUMBA_NUM_THREADS`); each result equals `run_filter` with that configuration (tested).
It is what a tuner needs. Per filter the work is the same as `run_filter`'s, so the gain comes
from the threads (this machine: {os.cpu_count()} cores), not from sharing work between filters.

### Where the difference comes from (diagnostic): rotation-angle RMSE [deg]

{diag_table}

Rows: ours with one feature of the shipped configuration switched off at a time
(`FilterConfig.replace`); ours with the component of every measurement update's correction about
the gravity axis removed (the heading part, which an accelerometer cannot observe directly; a
wrapper around `kernels._update`, run with `NUMBA_DISABLE_JIT=1` in a subprocess so that the wrapper
is what the step calls); plain integration of the calibrated gyro from the start attitude.
The baselines have none of ours' input checks: a frozen gyro (see `shared/data/README.md`) is
integrated as if it were real. Frozen-gyro detections by ours with the shipped configuration:
{frozen_note(m)}.

### Frame-convention check (synthetic data, before scoring)

Static: board held at roll 0.4, pitch -0.3 rad for 20 s, filter started level; error = angle
between estimated and true gravity direction over the last 2 s. Rotation: constant body rate
(0.6, 0.25, -0.4) rad/s for 3 s from the true start attitude with a negligible accelerometer gain;
error = max rotation angle to the truth. "conj" columns score the conjugated output. A filter
passes with < 1 deg in both tests.

{conv_table}

Verdicts above are computed, not assumed; as measured, all baselines return body-to-world
(w, x, y, z), the same as ours: no conjugation needed. `ahrs`
EKF's `frame='ENU'` uses `a_ref = [0, 0, -1]` and flips upside down on specific-force input
(+g on z when level); `frame='NED'` (`a_ref = [0, 0, 1]`) matches this data and, without a
magnetometer, nothing else depends on the frame. `ahrs` Madgwick and Mahony return the prior
unchanged (no accelerometer correction at all) for a sample whose gyro reads exactly zero.
`imufusion` 1.3.3: `AhrsSettings(convention=...)` ignores the keyword (it stays NWU; the property
setter works, used here), `rejection_timeout` is in seconds, and the binding's default settings
are all 0 (= gyroscope range, acceleration and magnetic rejection off), unlike the C library's.

![accuracy and speed](accuracy_speed.png)

### Machine

{_common.machine_table()}
"""


def write_results(out: Path, body: str) -> None:
    """Rewrite the ``accuracy_speed`` section of ``<out>/results.md``."""
    _common.update_section(out / "results.md", "accuracy_speed", body)


def write_json(path: Path, m: Measurements, elapsed: float) -> None:
    """All numbers of the run as json."""
    means = mean_accuracy(m, filter_names(m))
    dump = {
        "command": _common.command_line(), "datasets": m.datasets, "params_sha256": m.params_sha,
        "ours": {d: asdict(a) for d, a in m.ours.items()},
        "baselines": {n: {"param": r["baseline"].param, "grid": [float(g) for g in r["baseline"].grid],
                          "chosen": {d: {"gain": g, "accuracy": asdict(a), "in_sample": i}
                                     for d, (g, a, i) in r["chosen"].items()},
                          "grid_rotation_rmse": {f"{g:.6g}@{d}": a.rotation_rmse
                                                 for (g, d), a in r["table"].items()}}
                      for n, r in m.results.items()},
        "means": means, "speed": {k: {"samples_per_s": r, "times": t} for k, (r, t) in m.speed.items()},
        "numpy_speed": m.numpy_res, "run_filters_speed": m.many_res, "convention": m.conv,
        "machine": _common.machine_info(), "elapsed_s": elapsed,
        "diagnostics": {d: {k: asdict(a) for k, a in row.items()} for d, row in m.diagnostics.items()},
    }
    path.write_text(json.dumps(dump, indent=1))


def write_report(out: Path, m: Measurements, started: float) -> None:
    """The plot, the results.md section and the json; prints what was written."""
    out.mkdir(parents=True, exist_ok=True)
    names = filter_names(m)
    png = out / "accuracy_speed.png"
    plot(png, names, mean_accuracy(m, names), chart_speeds(m))
    elapsed = time.monotonic() - started
    write_results(out, results_section(m, elapsed))
    write_json(out / "accuracy_speed.json", m, elapsed)
    print(f"wrote {out / 'results.md'}, {png}, {out / 'accuracy_speed.json'} ({elapsed:.0f} s)")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark (or, with a hidden worker flag, one subprocess worker); returns the exit code."""
    args = parse_args(argv)
    if run_worker(args):
        return 0
    check_baseline_packages()
    started = time.monotonic()
    write_report(args.out, measure(args), started)
    return 0


def plot(path: Path, names: list[str], means: dict, speed: dict) -> None:
    """Bar charts: mean rotation-angle RMSE per filter, samples/s per filter (log scale)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    short = {n: n.replace("ours (UKF, shipped config/ukf.yaml)", "ours (UKF)").replace("imufusion Ahrs", "Fusion")
             .replace("ahrs ", "") for n in list(names) + list(speed)}
    colors = ["tab:red" if n.startswith("ours") else "tab:blue" for n in names]
    vals = [means[n][0] for n in names]
    ax1.bar(range(len(names)), vals, color=colors)
    ax1.set_xticks(range(len(names)), [short[n] for n in names], rotation=30, ha="right")
    ax1.set_ylabel("mean rotation-angle RMSE [deg]")
    ax1.set_title("Accuracy (yaw aligned; baselines leave-one-out tuned)")
    for i, v in enumerate(vals):
        ax1.text(i, v, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
    keys = list(speed)
    sv = [speed[k] for k in keys]
    ax2.bar(range(len(keys)), sv, color=["tab:red" if k.startswith("ours") else "tab:blue" for k in keys])
    ax2.set_yscale("log")
    ax2.set_xticks(range(len(keys)), [short[k] for k in keys], rotation=30, ha="right")
    ax2.set_ylabel("samples / s (log scale)")
    ax2.set_title("Speed (best of 5, one thread)")
    for i, v in enumerate(sv):
        ax2.text(i, v, f"{v:,.0f}", ha="center", va="bottom", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
