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
import _common  # noqa: E402  (sets nothing on import)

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
from dataclasses import asdict, dataclass  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node import quaternion as quat  # noqa: E402
from ukf_orientation_node.config import default_params_file, load_filter_config  # noqa: E402
from ukf_orientation_node.evaluation import Accuracy, accuracy  # noqa: E402
from ukf_orientation_node.ukf import QuaternionUKF, attitude_from_accel, run_filter, warm_up  # noqa: E402

G = 9.81
SPEED_REPEATS = 5
NUMPY_SAMPLES = 400


# ---------------------------------------------------------------------------------------------
# Baselines: each is run(t, gyro rad/s, accel m/s^2, q0 (w,x,y,z) body-to-world, gain) -> (T, 4)
# ---------------------------------------------------------------------------------------------
def _ahrs_loop(update, t, gyro, accel, q0):
    """Run an ahrs filter's ``update(q_prev, gyro, accel, dt=...)`` over a log from ``q0``."""
    dt = np.diff(t)
    q = np.empty((t.size, 4))
    q[0] = q0
    for k in range(1, t.size):
        q[k] = update(q[k - 1], gyro[k], accel[k], dt=dt[k - 1])
    return q


def run_madgwick(t, gyro, accel, q0, gain):
    from ahrs.filters import Madgwick
    f = Madgwick(gain=float(gain))
    return _ahrs_loop(f.updateIMU, t, gyro, accel, q0)


def make_mahony(k_i: float):
    def run_mahony(t, gyro, accel, q0, gain):
        from ahrs.filters import Mahony
        f = Mahony(k_P=float(gain))
        # the constructor rejects k_I = 0 ("must be a non-zero number"); the update itself allows it
        f.k_I = float(k_i)
        f.b = np.zeros(3)
        return _ahrs_loop(f.updateIMU, t, gyro, accel, q0)
    return run_mahony


def make_ekf(frame: str):
    def run_ekf(t, gyro, accel, q0, gain):
        from ahrs.filters import EKF
        # gain = accelerometer noise std (of the normalised accelerometer); gyro std stays 0.3 rad/s
        f = EKF(frame=frame, var_acc=float(gain) ** 2)
        return _ahrs_loop(f.update, t, gyro, accel, q0)
    return run_ekf


def make_fusion(rejection: bool):
    def run_fusion(t, gyro, accel, q0, gain):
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


def run_ours(t, gyro, accel, q0, config):
    out = run_filter(t, gyro, accel, config)
    return out.q


def run_gyro_only(t, gyro, accel, q0, _gain=None):
    """Reference: integrate the gyro from q0 (body rates, right-multiplied); no accelerometer."""
    q = np.empty((t.size, 4))
    q[0] = q0
    rot = quat.exp(gyro[1:] * np.diff(t)[:, None])
    for k in range(1, t.size):
        q[k] = quat.multiply(q[k - 1], rot[k - 1])
    return q


def ablations(config) -> list[tuple[str, dict]]:
    """Ours with one robustness feature of the shipped configuration switched off at a time
    (only features that the shipped configuration switches on)."""
    items = []
    fields_ = set(config.as_parameters())
    if getattr(config, "frozen_gyro_samples", 0):
        items.append(("ours, frozen-gyro detector off", dict(frozen_gyro_samples=0)))
    if getattr(config, "startup_bias_seconds", 0.0):
        items.append(("ours, start-up gyro bias off", dict(startup_bias_seconds=0.0)))
    if getattr(config, "accel_norm_gate", float("inf")) != float("inf"):
        items.append(("ours, accelerometer norm gate off", dict(accel_norm_gate=float("inf"))))
    if getattr(config, "accel_mahalanobis_gate", float("inf")) != float("inf"):
        items.append(("ours, Mahalanobis gate off", dict(accel_mahalanobis_gate=float("inf"))))
    off = {k: v for k, v in (("frozen_gyro_samples", 0), ("startup_bias_seconds", 0.0),
                             ("accel_norm_gate", float("inf")), ("accel_mahalanobis_gate", float("inf")))
           if k in fields_}
    if len(items) > 1:
        items.append(("ours, all of these off", off))
    return items


def run_ours_no_gravity_axis(t, gyro, accel, config):
    """Diagnostic: ours with the component of every measurement update's orientation correction
    about the gravity axis (world z, i.e. pure heading) removed; what an accelerometer cannot
    observe directly. Wraps ``ukf._update`` (first argument and first result: the quaternion),
    which only takes effect with numba off (compiled code calls the compiled kernel): run it via
    :func:`no_heading_in_subprocess`."""
    import numba
    from ukf_orientation_node import ukf as ukf_mod
    if not numba.config.DISABLE_JIT:
        raise RuntimeError("the _update wrapper needs NUMBA_DISABLE_JIT=1")
    original = ukf_mod._update
    calls = [0]

    def update(q, *args):
        calls[0] += 1
        res = original(q, *args)
        dq = quat.log(quat.multiply(quat.conjugate(q), res[0]))      # body-frame correction
        up = quat.to_matrix(q)[2, :]                                # world z in body axes
        dq = dq - np.dot(dq, up) * up
        return (quat.multiply(q, quat.exp(dq)),) + tuple(res[1:])

    ukf_mod._update = update
    try:
        q = run_filter(t, gyro, accel, config).q
    finally:
        ukf_mod._update = original
    if calls[0] != len(t):
        raise RuntimeError(f"the _update wrapper ran {calls[0]} times for {len(t)} samples")
    return q


def no_heading_worker(data_dir: str, dataset: str, out: str) -> None:
    """Subprocess body (NUMBA_DISABLE_JIT=1): :func:`run_ours_no_gravity_axis` on one log, q to ``out``."""
    t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    np.save(out, run_ours_no_gravity_axis(t, gyro, accel, load_filter_config()))


def no_heading_in_subprocess(data_dir: str, dataset: str) -> np.ndarray:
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
def _synthetic(kind: str):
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


def _tilt_error(q_est, q_true):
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
        rows.append(dict(filter=b.name, tilt_err=tilt, tilt_err_conj=tilt_c, rot_err=e_rot,
                         rot_err_conj=e_rot_c, verdict=verdict, used=b in items))
    return rows


# ---------------------------------------------------------------------------------------------
# Speed
# ---------------------------------------------------------------------------------------------
def best_rate(fn: Callable[[], object], n: int, repeats: int = SPEED_REPEATS) -> tuple[float, list[float]]:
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
    from ukf_orientation_node import ukf as ukf_mod
    import numba
    jit_disabled = bool(numba.config.DISABLE_JIT)
    run_filter(t[:20], gyro[:20], accel[:20], config)
    rate, times = best_rate(lambda: ukf_mod.run_filter(t[:n], gyro[:n], accel[:n], config), n, 3)
    print(json.dumps(dict(samples_per_s=rate, samples=n, times=times, jit_disabled=jit_disabled)))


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
        return dict(error=f"{type(exc).__name__}: {exc}")


def filters_worker(data_dir: str, dataset: str, k: int) -> None:
    """Subprocess body: ``run_filters`` with ``k`` configurations of one log (the shipped one with
    the accelerometer noise scaled 0.1 .. 10, log-spaced), best of 3; prints json."""
    import numba
    from ukf_orientation_node.ukf import run_filters
    t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    config = load_filter_config()
    noise = np.asarray(config.measurement_noise)
    configs = [config.replace(measurement_noise=tuple(np.r_[noise[:3] * s, noise[3:]]))
               for s in (np.logspace(-1, 1, k) if k > 1 else [1.0])]
    run_filters(t[:50], gyro[:50], accel[:50], configs)        # compile or load from cache
    rate, times = best_rate(lambda: run_filters(t, gyro, accel, configs), t.size * k, 3)
    print(json.dumps(dict(filters=k, threads=numba.get_num_threads(), filter_samples_per_s=rate, times=times)))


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
    return _worker_json(["--data-dir", str(data_dir), "--numpy-worker", str(dataset), str(NUMPY_SAMPLES)],
                        {"NUMBA_DISABLE_JIT": "1"}, timeout=300)


# ---------------------------------------------------------------------------------------------
def leave_one_out(table: dict[tuple[float, str], Accuracy], grid: np.ndarray, datasets: list[str]):
    """Per held-out log: (chosen gain, its Accuracy, in_sample flag)."""
    chosen = {}
    for d in datasets:
        train = [x for x in datasets if x != d] or [d]
        scores = [np.mean([table[(g, x)].rotation_rmse for x in train]) for g in grid]
        g = float(grid[int(np.nanargmin(scores))])
        chosen[d] = (g, table[(g, d)], train == [d])
    return chosen


def fmt_gain(g: float) -> str:
    return f"{g:.3g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ and vicon/ (hw2_p2)")
    ap.add_argument("--datasets", nargs="+", default=["1", "2", "3"], help="dataset numbers (default 1 2 3)")
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="output folder (default benchmarks/)")
    ap.add_argument("--numpy-worker", nargs=2, metavar=("DATASET", "SAMPLES"), help=argparse.SUPPRESS)
    ap.add_argument("--no-heading-worker", nargs=2, metavar=("DATASET", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--filters-worker", nargs=2, metavar=("DATASET", "K"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.filters_worker:
        filters_worker(str(args.data_dir), args.filters_worker[0], int(args.filters_worker[1]))
        return 0
    if args.no_heading_worker:
        no_heading_worker(str(args.data_dir), *args.no_heading_worker)
        return 0
    if args.numpy_worker:
        numpy_worker(str(args.data_dir), args.numpy_worker[0], int(args.numpy_worker[1]))
        return 0

    missing = [m for m in ("ahrs", "imufusion") if importlib.util.find_spec(m) is None]
    if missing:
        raise SystemExit(f"accuracy_speed: missing baseline package(s) {missing}: "
                         f"{sys.executable} -m pip install -r requirements-bench.txt")
    started = time.monotonic()
    datasets = [str(d) for d in args.datasets]
    config = load_filter_config()
    params_file = default_params_file()
    params_sha = hashlib.sha256(params_file.read_bytes()).hexdigest()[:12]
    warm_up()

    data = {}
    for d in datasets:
        t, gyro, accel, imu, vicon = _common.load_signals(args.data_dir, d)
        if vicon is None:
            raise SystemExit(f"dataset {d}: no Vicon file under {args.data_dir}/vicon")
        data[d] = dict(t=t, gyro=gyro, accel=accel, vicon=vicon, q0=attitude_from_accel(accel[0]))
    print(f"datasets {datasets}: " + ", ".join(f"{d}: {data[d]['t'].size} samples" for d in datasets), flush=True)

    items = baselines()
    print("convention check ...", flush=True)
    conv = convention_check(items)
    for r in conv:
        print(f"  {r['filter']:28s} tilt {r['tilt_err']:.3f} (conj {r['tilt_err_conj']:.1f}) deg, "
              f"rotation {r['rot_err']:.3f} (conj {r['rot_err_conj']:.1f}) deg -> {r['verdict']}", flush=True)

    def score(q, d):
        return accuracy(q, data[d]["t"], data[d]["vicon"], yaw_aligned=True)

    # ours: shipped parameters, every dataset
    ours = {}
    for d in datasets:
        dd = data[d]
        q = run_ours(dd["t"], dd["gyro"], dd["accel"], dd["q0"], config)
        ours[d] = score(q, d)
    print("ours: " + ", ".join(f"{d}: {ours[d].rotation_rmse:.2f} deg" for d in datasets), flush=True)
    diagnostics = {}
    ours_status = {}
    for d in datasets:
        dd = data[d]
        out_d = run_filter(dd["t"], dd["gyro"], dd["accel"], config)
        ours_status[d] = out_d.status
        row = {}
        for label, change in ablations(config):
            try:
                row[label] = score(run_filter(dd["t"], dd["gyro"], dd["accel"], config.replace(**change)).q, d)
            except Exception as exc:  # noqa: BLE001 - the source may have renamed a parameter
                print(f"diagnostic '{label}' skipped: {type(exc).__name__}: {exc}", flush=True)
        try:
            row["ours, heading part of every update removed"] = score(
                no_heading_in_subprocess(str(args.data_dir), d), d)
        except (Exception, subprocess.SubprocessError) as exc:  # noqa: BLE001 - e.g. kernels' signature changed
            print(f"diagnostic skipped: {type(exc).__name__}: {exc}", flush=True)
        row["gyro integration only (no accelerometer)"] = score(
            run_gyro_only(dd["t"], dd["gyro"], dd["accel"], dd["q0"]), d)
        diagnostics[d] = row

    # baselines: full grid once, then leave-one-out selection
    results = {}
    for b in items:
        t0 = time.monotonic()
        table = {}
        for g in b.grid:
            for d in datasets:
                dd = data[d]
                q = b.run(dd["t"], dd["gyro"], dd["accel"], dd["q0"], g)
                if b.conjugate:
                    q = quat.conjugate(q)
                try:
                    table[(float(g), d)] = score(q, d)
                except (ValueError, FloatingPointError):
                    table[(float(g), d)] = Accuracy(math.nan, math.nan, math.nan, math.nan, 0, True, 0.0)
        chosen = leave_one_out(table, b.grid.astype(float), datasets)
        edge = sorted({d for d, (g, _a, _i) in chosen.items() if g in (float(b.grid[0]), float(b.grid[-1]))})
        results[b.name] = dict(baseline=b, table=table, chosen=chosen, edge=edge)
        print(f"{b.name}: " + ", ".join(f"{d}: {a.rotation_rmse:.2f} deg ({b.param}={fmt_gain(g)})"
                                        for d, (g, a, _i) in chosen.items())
              + f"  [{time.monotonic() - t0:.1f} s]", flush=True)

    # speed on the first dataset
    d0 = datasets[0]
    dd = data[d0]
    n0 = dd["t"].size
    speed = {}
    speed["ours (numba, run_filter)"] = best_rate(lambda: run_filter(dd["t"], dd["gyro"], dd["accel"], config), n0)

    def per_sample_loop():
        ukf = QuaternionUKF(config)
        for k in range(n0):
            ukf.step(dd["t"][k], dd["gyro"][k], dd["accel"][k])
    speed["ours, QuaternionUKF.step per sample (the node's call)"] = best_rate(per_sample_loop, n0)
    for b in items:
        g = results[b.name]["chosen"][d0][0]
        speed[b.name] = best_rate(lambda b=b, g=g: b.run(dd["t"], dd["gyro"], dd["accel"], dd["q0"], g), n0)
    for k, (r, _) in speed.items():
        print(f"speed {k}: {r:,.0f} samples/s", flush=True)
    numpy_res = numpy_speed(str(args.data_dir), d0)
    print(f"speed ours (NUMBA_DISABLE_JIT=1): {numpy_res}", flush=True)
    many_res = filters_speed(str(args.data_dir), d0)
    for r in many_res:
        print(f"speed run_filters: {r}", flush=True)

    # ------------------------------------------------------------------ report
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    names = ["ours (UKF, shipped config/ukf.yaml)"] + [b.name for b in items]

    def acc_of(name, d):
        return ours[d] if name.startswith("ours") else results[name]["chosen"][d][1]

    def gain_of(name, d):
        if name.startswith("ours"):
            return "shipped"
        b = results[name]["baseline"]
        g, _a, ins = results[name]["chosen"][d]
        return f"{b.param} = {fmt_gain(g)}" + (" (in-sample)" if ins else "")

    per_rows = []
    for d in datasets:
        for name in names:
            a = acc_of(name, d)
            per_rows.append([d, name, f"{a.rotation_rmse:.2f}", f"{a.roll_rmse:.2f}", f"{a.pitch_rmse:.2f}",
                             f"{a.yaw_rmse:.2f}", gain_of(name, d)])
    mean_rows = []
    means = {}
    for name in names:
        accs = [acc_of(name, d) for d in datasets]
        m = [float(np.mean([getattr(a, f) for a in accs])) for f in ("rotation_rmse", "roll_rmse", "pitch_rmse",
                                                                       "yaw_rmse")]
        means[name] = m
        mean_rows.append([name] + [f"{x:.2f}" for x in m])
    best_base = min((n for n in names[1:]), key=lambda n: means[n][0])

    sp_rows = []
    chart_speed = {}
    for k, (r, times) in speed.items():
        label = names[0] if k == "ours (numba, run_filter)" else k
        chart_speed[label] = r
        sp_rows.append([k, f"{r:,.0f}", f"{1e6 / r:.1f}", f"{min(times) * 1e3:.1f}"])
    if "samples_per_s" in numpy_res:
        r = numpy_res["samples_per_s"]
        sp_rows.append([f"ours, NUMBA_DISABLE_JIT=1 (plain numpy; alternative tried, first {numpy_res['samples']} "
                        f"samples, best of 3, subprocess)", f"{r:,.0f}", f"{1e6 / r:.1f}",
                        f"{min(numpy_res['times']) * 1e3:.1f}"])
        chart_speed["ours, numpy (JIT off)"] = r
    else:
        sp_rows.append(["ours, NUMBA_DISABLE_JIT=1 (alternative tried)", "failed: " + numpy_res.get("error", "?"),
                        "", ""])

    single = speed["ours (numba, run_filter)"][0]
    many_rows = [[str(r["filters"]), str(r["threads"]), "failed: " + r["error"], "", ""] if "error" in r else
                 [str(r["filters"]), str(r["threads"]), f"{r['filter_samples_per_s']:,.0f}",
                  f"{1e6 / r['filter_samples_per_s']:.1f}", f"{r['filter_samples_per_s'] / single:.2f}"]
                 for r in many_res]

    conv_rows = [[r["filter"], f"{r['tilt_err']:.3f}", f"{r['tilt_err_conj']:.1f}", f"{r['rot_err']:.3f}",
                  f"{r['rot_err_conj']:.1f}", r["verdict"] + ("" if r["used"] else " (not used)")] for r in conv]

    grid_rows = []
    for b in items:
        res = results[b.name]
        grid_rows.append([b.name, b.param, f"{fmt_gain(b.grid[0])} .. {fmt_gain(b.grid[-1])} ({b.grid.size} log-spaced)",
                          ", ".join(f"{d}: {fmt_gain(g)}" for d, (g, _a, _i) in res["chosen"].items()),
                          ("at grid edge for " + ", ".join(res["edge"])) if res["edge"] else "interior",
                          b.note])

    diag_rows = []
    diag_labels = ["ours (shipped)"] + list(diagnostics[datasets[0]]) + [f"best baseline ({best_base})"]
    diag_mean = {}
    for label in diag_labels:
        vals = []
        for d in datasets:
            if label == "ours (shipped)":
                a = ours[d]
            elif label.startswith("best baseline"):
                a = results[best_base]["chosen"][d][1]
            else:
                a = diagnostics[d].get(label)
            vals.append(a)
        if any(a is None for a in vals):
            continue
        diag_mean[label] = float(np.mean([a.rotation_rmse for a in vals]))
        diag_rows.append([label] + [f"{a.rotation_rmse:.2f}" for a in vals]
                         + [f"{diag_mean[label]:.2f}", f"{np.mean([a.yaw_rmse for a in vals]):.2f}"])
    frozen_note = ", ".join(f"{d}: {getattr(ours_status[d], 'frozen_episodes', 0)} episode(s), "
                            f"{getattr(ours_status[d], 'gyro_frozen_samples', 0)} samples" for d in datasets)

    # cross-check: Mahony (k_I = 0) and Fusion without rejection implement the same update
    same_note = ""
    if "ahrs Mahony" in results and "imufusion Ahrs" in results:
        tm, tf = results["ahrs Mahony"]["table"], results["imufusion Ahrs"]["table"]
        common = [k for k in tm if any(abs(k[0] - g) < 1e-9 * k[0] and k[1] == d for (g, d) in tf)]
        diffs = []
        for (g, d) in common:
            kf = next(k for k in tf if abs(k[0] - g) < 1e-9 * g and k[1] == d)
            if np.isfinite(tm[(g, d)].rotation_rmse) and np.isfinite(tf[kf].rotation_rmse):
                diffs.append(abs(tm[(g, d)].rotation_rmse - tf[kf].rotation_rmse))
        if diffs:
            same_note = (f"Cross-check: `ahrs` Mahony with k_I = 0 and `imufusion` without rejection are the same "
                         f"complementary update (gyro + gain * (a x g_est)); at the {len(diffs)} gain/log pairs "
                         f"both grids share, their RMSEs differ by at most {max(diffs):.3f} deg (float32 vs "
                         f"float64), two independent implementations agreeing.")

    png = out / "accuracy_speed.png"
    plot(png, names, means, chart_speed)

    elapsed = time.monotonic() - started
    loo_note = ("leave-one-out over datasets " + ", ".join(datasets) if len(datasets) > 1
                else "only one dataset: baselines tuned IN-SAMPLE")
    body = f"""## Accuracy and speed against baselines (`benchmarks/accuracy_speed.py`)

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

{_common.md_table(['filter', 'rotation angle', 'roll', 'pitch', 'yaw'], mean_rows)}

Best baseline: **{best_base}** ({means[best_base][0]:.2f} deg); ours {means[names[0]][0]:.2f} deg.

### Accuracy per dataset [deg]

{_common.md_table(['dataset', 'filter', 'rotation angle', 'roll', 'pitch', 'yaw', 'gain used'], per_rows)}

### Tuning of the baselines

{_common.md_table(['filter', 'parameter', 'grid', 'chosen per held-out log', 'optimum', 'settings'], grid_rows)}

{same_note}

Other settings at the libraries' defaults: Madgwick/Mahony/EKF `ahrs` 0.4.0 (EKF `P0 = I`, gyro
noise variance 0.3^2, `frame='NED'`), Mahony `k_I = 0` (set after construction: the constructor
refuses 0), Fusion `imufusion` 1.3.3 convention NWU, `skip_startup()` after `set_quaternion(q0)`,
`set_sample_period(dt)` before every update (gyro in deg/s, accelerometer in g).

### Speed (dataset {d0}, {n0} samples, best of {SPEED_REPEATS}, one process, one BLAS/numba thread)

{_common.md_table(['filter', 'samples/s', 'us/sample', 'best run [ms]'], sp_rows)}

Ours: `ukf.run_filter` loops the compiled filter step (`ukf._step`: input checks, predict,
update) over the log in compiled code; "QuaternionUKF.step per sample" calls that same step once
per sample from Python, as the ROS node does. Kernels compiled/loaded from cache before timing.
Baselines: a per-sample Python loop over the libraries' update methods (`ahrs` is pure numpy;
`imufusion` is C).

### Many filters at once (`ukf.run_filters`, dataset {d0}, best of 3, one subprocess per row)

{_common.md_table(['filters', 'numba threads', 'filter-samples/s', 'us per filter-sample', 'vs. one run_filter above'], many_rows)}

`run_filters(t, gyro, accel, configs)` runs K configurations of one log (here the shipped one with
the accelerometer noise scaled 0.1 .. 10) in one compiled call, the filters spread over numba's
threads (`NUMBA_NUM_THREADS`); each result equals `run_filter` with that configuration (tested).
It is what a tuner needs. Per filter the work is the same as `run_filter`'s, so the gain comes
from the threads (this machine: {os.cpu_count()} cores), not from sharing work between filters.

### Where the difference comes from (diagnostic): rotation-angle RMSE [deg]

{_common.md_table(['run'] + [f'dataset {d}' for d in datasets] + ['mean', 'mean yaw RMSE'], diag_rows)}

Rows: ours with one feature of the shipped configuration switched off at a time
(`FilterConfig.replace`); ours with the component of every measurement update's correction about
the gravity axis removed (the heading part, which an accelerometer cannot observe directly; a
wrapper around `ukf._update`, run with `NUMBA_DISABLE_JIT=1` in a subprocess so that the wrapper
is what the step calls); plain integration of the calibrated gyro from the start attitude.
The baselines have none of ours' input checks: a frozen gyro (see `shared/data/README.md`) is
integrated as if it were real. Frozen-gyro detections by ours with the shipped configuration:
{frozen_note}.

### Frame-convention check (synthetic data, before scoring)

Static: board held at roll 0.4, pitch -0.3 rad for 20 s, filter started level; error = angle
between estimated and true gravity direction over the last 2 s. Rotation: constant body rate
(0.6, 0.25, -0.4) rad/s for 3 s from the true start attitude with a negligible accelerometer gain;
error = max rotation angle to the truth. "conj" columns score the conjugated output. A filter
passes with < 1 deg in both tests.

{_common.md_table(['filter', 'static tilt err [deg]', 'conj', 'rotation err [deg]', 'conj', 'verdict'], conv_rows)}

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
    _common.update_section(out / "results.md", "accuracy_speed", body)

    dump = dict(
        command=_common.command_line(), datasets=datasets, params_sha256=params_sha,
        ours={d: asdict(a) for d, a in ours.items()},
        baselines={n: dict(param=r["baseline"].param, grid=[float(g) for g in r["baseline"].grid],
                           chosen={d: dict(gain=g, accuracy=asdict(a), in_sample=i)
                                   for d, (g, a, i) in r["chosen"].items()},
                           grid_rotation_rmse={f"{g:.6g}@{d}": a.rotation_rmse for (g, d), a in r["table"].items()})
                   for n, r in results.items()},
        means=means, speed={k: dict(samples_per_s=r, times=t) for k, (r, t) in speed.items()},
        numpy_speed=numpy_res, run_filters_speed=many_res, convention=conv, machine=_common.machine_info(), elapsed_s=elapsed,
        diagnostics={d: {k: asdict(a) for k, a in row.items()} for d, row in diagnostics.items()})
    (out / "accuracy_speed.json").write_text(json.dumps(dump, indent=1))
    print(f"wrote {out / 'results.md'}, {png}, {out / 'accuracy_speed.json'} ({elapsed:.0f} s)")
    return 0


def plot(path: Path, names: list[str], means: dict, speed: dict) -> None:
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
