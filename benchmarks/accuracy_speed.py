#!/usr/bin/env python3
"""Accuracy and speed of our quaternion UKF against open-source orientation filters.

Command (from the project root)::

    .venv/bin/python benchmarks/accuracy_speed.py --data-dir ../shared/data/hw2_p2 [--datasets 1 2 3] [--out benchmarks]
        [--in-sample]

**Protocol: the same for every filter, and written on the figure and in every table.**

* default, **leave-one-out** (about 6-7 min on 2 cores: ours' nine tunings about 1 min, the
  baselines' 648 grid runs about 3.5 min on 2 processes, ``--jobs``): for every scored log L, ours is
  calibrated and tuned on the *other* logs with the project's own procedure, ``tools/tune.py``
  imported as a module (step 1: ``calibrate_imu``'s fit on the other logs; step 2: coordinate
  descent from ``RIG_START``; step 3: the covariance level from nested out-of-sample NEES), i.e.
  what ``tools/tuning.md`` reports (there 3.06 deg online). Every baseline gets, for L, the very
  same input: all logs calibrated with that fold's calibration (fitted without L); its gain is
  chosen on the other logs and L is scored with it.
* ``--in-sample`` (quicker, about 4 min): ours runs the shipped rig profile ``config/penn_rig.yaml``
  with the shipped ``config/calibration.yaml``, both fitted on these same logs; the baselines get
  that calibration too and the gain with the lowest mean over *all* logs, the scored one
  included. Nothing is held out, for any filter; labelled so.
* with a single dataset there is nothing to leave out: both are in-sample (flagged).

All filters get the same calibrated input for a scored log (above), sample times as the node sees
them (through ROS stamps), the real, non-uniform time step of every sample, and the same start
attitude (roll and pitch from the first accelerometer sample, yaw 0: ``ukf.attitude_from_accel``).
No magnetometer (the rig has none).

Filters:

* ours: ``ukf.run_filter`` with the configuration above;
* ``ahrs`` 0.4.0 Madgwick (gain beta), Mahony (k_P, k_I = 0), EKF (accelerometer noise std, gyro
  noise std left at the library's 0.3 rad/s), ``imufusion`` 1.3.3 ``Ahrs`` (gain; acceleration
  rejection off as in the binding's defaults, plus a variant with the C library's recommended
  10 deg rejection / 5 s recovery); each with a 1-D log-spaced grid over its gain.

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
from imu_replay_node.sensor.calibration import (ImuCalibration, calibrated_samples,  # noqa: E402
                                                default_calibration_file, load_calibration)
from imu_replay_node.sensor.logs import ImuLog, ViconLog, load_dataset  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file  # noqa: E402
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


# ---------------------------------------------------------------------------------------------
# What ours runs with, and the calibrated input of every filter
# ---------------------------------------------------------------------------------------------
LOO = "leave-one-out"
IN_SAMPLE_OURS = "in-sample (shipped profile; not held out)"
IN_SAMPLE_BASE = "in-sample (gain tuned on all logs; not held out)"


@dataclass
class OursSetup:
    """What ours runs with on one scored log, and where it comes from."""

    config: FilterConfig
    calibration: ImuCalibration
    protocol: str                       # LOO or IN_SAMPLE_OURS
    source: str                         # e.g. "tools/tune.py on logs 2, 3" or "config/penn_rig.yaml"
    train_logs: list[str]
    train_rmse: float | None = None     # tools/tune.py's training objective (deg)
    level: float | None = None          # step 3's covariance level (None: not done)
    seconds: float = 0.0

    def as_json(self) -> dict:
        return {"config": self.config.as_parameters(), "calibration": self.calibration.as_parameters(),
                "protocol": self.protocol, "source": self.source, "train_logs": self.train_logs,
                "train_rmse": self.train_rmse, "level": self.level, "seconds": self.seconds}


def shipped_setup(datasets: list[str]) -> OursSetup:
    """The shipped rig profile and calibration (both fitted on all of ``datasets``: in-sample)."""
    return OursSetup(load_filter_config(rig_params_file()), load_calibration(), IN_SAMPLE_OURS,
                     "config/penn_rig.yaml + config/calibration.yaml", list(datasets))


def import_tune_tool():
    """``tools/tune.py`` as a module (the tools folder put on ``sys.path``)."""
    tools = str(_common.REPO / "tools")
    if tools not in sys.path:
        sys.path.insert(0, tools)
    import tune
    if Path(tune.__file__).resolve() != _common.REPO / "tools" / "tune.py":
        raise RuntimeError(f"'import tune' found {tune.__file__}, not tools/tune.py")
    return tune


def leave_one_out_setups(raw: dict[str, tuple[ImuLog, ViconLog]]) -> dict[str, OursSetup]:
    """Per scored log, ours calibrated and tuned without it by ``tools/tune.py``'s rig procedure
    (its ``main``: steps 1-3; the smoother and the all-log tuning are not needed here). tune.py's
    ``tuned_without`` is a closure inside its ``main``, so its three lines are repeated below with
    the module's own functions (``calibrate_on``, ``tune``, ``rig_objective``, ``RIG_START``,
    ``calibrate_levels``, ``unseen_nees``)."""
    tt = import_tune_tool()
    datasets = list(raw)
    logs = {n: tt.Log(f"dataset {n}", imu, vicon) for n, (imu, vicon) in raw.items()}
    aligned = {n: tt.align_log(imu, vicon, name=f"dataset {n}") for n, (imu, vicon) in raw.items()}

    def tuned_without(names: list[str], held: str):
        """Steps 1-2 on ``names`` (calibration, tuning) for a run on the log ``held``; and the
        training objective (as ``tools/tune.py``'s ``main``)."""
        cal = tt.calibrate_on(logs, names, aligned)
        cfg, score_ = tt.tune(tt.RIG_START, tt.rig_objective(cal, [logs[n] for n in names], False))
        return (cfg, cal, logs[held]), score_

    setups = {}
    for held in datasets:
        t0 = time.monotonic()
        train = [n for n in datasets if n != held]
        (cfg, cal, _log), train_rmse = tuned_without(train, held)
        level = None
        if len(train) >= 2:     # step 3 from the training logs' out-of-sample errors (nested)
            inner = [tuned_without([n for n in train if n != t], t)[0] for t in train]
            cfg, level = tt.calibrate_levels(cfg, tt.unseen_nees(inner), tt.NEES_EXPECTED_RIG)
        setups[held] = OursSetup(cfg, cal, LOO, f"tools/tune.py on logs {', '.join(train)}", train,
                                 float(train_rmse), level, time.monotonic() - t0)
        print(f"ours without log {held}: train {train_rmse:.2f} deg, level "
              f"{'-' if level is None else f'{level:.2g}'}; {tt.describe(cfg)}  "
              f"[{setups[held].seconds:.0f} s]", flush=True)
    return setups


def signals(imu: ImuLog, vicon: ViconLog | None, cal: ImuCalibration) -> dict:
    """One log's input as every filter gets it: calibrated with ``cal``, times through ROS stamps
    (``calibrated_samples``, as ``batch.run_log`` and tools/tune.py), Vicon, start attitude."""
    s = calibrated_samples(imu.t, imu.counts, cal)
    return {"t": s.t, "gyro": s.gyro, "accel": s.accel, "vicon": vicon, "q0": attitude_from_accel(s.accel[0])}


def write_setup(path: Path, setup: OursSetup) -> None:
    """A setup for a subprocess worker (json: configuration and calibration parameters)."""
    path.write_text(json.dumps({"config": setup.config.as_parameters(),
                                "calibration": setup.calibration.as_parameters()}))


def read_setup(path: str | None) -> tuple[FilterConfig, ImuCalibration]:
    """A worker's configuration and calibration: from :func:`write_setup`'s file, or (no file) the
    shipped rig profile and calibration."""
    if not path:
        return load_filter_config(rig_params_file()), load_calibration()
    d = json.loads(Path(path).read_text())
    return FilterConfig.from_parameters(d["config"]), ImuCalibration.from_parameters(d["calibration"])


def worker_signals(data_dir: str, dataset: str, cal: ImuCalibration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, gyro, accel) of a dataset calibrated with ``cal`` (the workers' input)."""
    imu, vicon = load_dataset(data_dir, dataset)
    s = signals(imu, vicon, cal)
    return s["t"], s["gyro"], s["accel"]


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


def no_heading_worker(data_dir: str, dataset: str, out: str, setup: str | None) -> None:
    """Subprocess body (NUMBA_DISABLE_JIT=1): :func:`run_ours_no_gravity_axis` on one log, q to ``out``."""
    config, cal = read_setup(setup)
    t, gyro, accel = worker_signals(data_dir, dataset, cal)
    np.save(out, run_ours_no_gravity_axis(t, gyro, accel, config))


def no_heading_in_subprocess(data_dir: str, dataset: str, setup: OursSetup) -> np.ndarray:
    """:func:`no_heading_worker` in a subprocess with NUMBA_DISABLE_JIT=1; its q."""
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "q.npy")
        write_setup(Path(tmp) / "setup.json", setup)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--data-dir", str(data_dir),
               "--no-heading-worker", str(dataset), out, "--setup", str(Path(tmp) / "setup.json")]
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


def numpy_worker(data_dir: str, dataset: str, samples: int, setup: str | None) -> None:
    """Subprocess body: ours with NUMBA_DISABLE_JIT=1 on the first ``samples`` samples."""
    config, cal = read_setup(setup)
    t, gyro, accel = worker_signals(data_dir, dataset, cal)
    n = min(samples, t.size)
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


def filters_worker(data_dir: str, dataset: str, k: int, setup: str | None) -> None:
    """Subprocess body: ``run_filters`` with ``k`` configurations of one log (ours' with the
    accelerometer noise scaled 0.1 .. 10, log-spaced) on ``UKF_BENCH_NUMBA_THREADS`` threads
    (numba's and ``run_filters``' Python threads alike), best of 3; prints json."""
    import numba

    from ukf_orientation_node.core.ukf import run_filters
    config, cal = read_setup(setup)
    t, gyro, accel = worker_signals(data_dir, dataset, cal)
    threads = int(os.environ.get("UKF_BENCH_NUMBA_THREADS", "1"))
    noise = np.asarray(config.measurement_noise)
    configs = [config.replace(measurement_noise=tuple(np.r_[noise[:3] * s, noise[3:]]))
               for s in (np.logspace(-1, 1, k) if k > 1 else [1.0])]
    run_filters(t[:50], gyro[:50], accel[:50], configs, threads=threads)        # compile or load from cache
    rate, times = best_rate(lambda: run_filters(t, gyro, accel, configs, threads=threads), t.size * k, 3)
    print(json.dumps({"filters": k, "threads": threads, "numba_threads": numba.get_num_threads(),
                      "filter_samples_per_s": rate, "times": times}))


def filters_speed(data_dir: str, dataset: str, setup: OursSetup) -> list[dict]:
    """``run_filters`` throughput for :data:`FILTER_COUNTS` filters on 1 and all threads."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "setup.json"
        write_setup(path, setup)
        for threads in sorted({1, os.cpu_count() or 1}):
            for k in FILTER_COUNTS:
                rows.append({"filters": k, "threads": threads, **_worker_json(
                    ["--data-dir", str(data_dir), "--filters-worker", str(dataset), str(k), "--setup", str(path)],
                    {"UKF_BENCH_NUMBA_THREADS": str(threads)}, timeout=600)})
    return rows


def numpy_speed(data_dir: str, dataset: str, setup: OursSetup) -> dict:
    """Ours with NUMBA_DISABLE_JIT=1 on :data:`NUMPY_SAMPLES` samples, in a subprocess."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "setup.json"
        write_setup(path, setup)
        return _worker_json(["--data-dir", str(data_dir), "--numpy-worker", str(dataset), str(NUMPY_SAMPLES),
                             "--setup", str(path)], {"NUMBA_DISABLE_JIT": "1"}, timeout=300)


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------
def choose_gains(acc_of: Callable[[float, str, str], Accuracy], grid: np.ndarray, folds: dict[str, str],
                 datasets: list[str], in_sample: bool) -> dict[str, tuple[float, Accuracy, bool]]:
    """Per scored log ``d``: (chosen gain, its Accuracy on ``d``, in_sample flag). ``acc_of(gain,
    key, log)`` scores a gain on a log calibrated with calibration ``key``; ``folds[d]`` is the key
    of ``d``'s calibration, used for its training logs too. The gain is the one with the lowest mean
    rotation-angle RMSE over the other logs (leave-one-out) or, ``in_sample``, over all of them."""
    chosen = {}
    for d in datasets:
        train = list(datasets) if in_sample else ([x for x in datasets if x != d] or [d])
        key = folds[d]
        scores = [np.mean([acc_of(float(g), key, x).rotation_rmse for x in train]) for g in grid]
        g = float(grid[int(np.nanargmin(scores))])
        chosen[d] = (g, acc_of(g, key, d), d in train)
    return chosen


def fmt_gain(g: float) -> str:
    """A gain as printed in the output: 3 significant digits."""
    return f"{g:.3g}"


@dataclass
class Measurements:
    """Everything :func:`measure` found; the report is made from this alone."""

    datasets: list[str]
    in_sample: bool                                  # True: nothing held out (--in-sample or one dataset)
    why_in_sample: str                               # "--in-sample" / "one dataset" / ""
    setups: dict[str, OursSetup]                     # scored log -> what ours ran with
    inputs: dict[str, dict[str, dict]]               # calibration key -> dataset -> t, gyro, accel, vicon, q0
    folds: dict[str, str]                            # scored log -> calibration key of its input
    shas: dict[str, str]                             # file -> sha256 (first 12 hex digits)
    items: list[Baseline]
    conv: list[dict]                                 # convention_check rows
    ours: dict[str, Accuracy]
    ours_status: dict[str, FilterStatus]
    in_sample_reference: dict[str, Accuracy]         # LOO mode: the shipped profile, in-sample (json only)
    diagnostics: dict[str, dict[str, Accuracy]]      # dataset -> label -> Accuracy
    results: dict[str, dict]                         # baseline name -> baseline, table, chosen, edge
    speed: dict[str, tuple[float, list[float]]]      # label -> (samples/s, run times)
    numpy_res: dict
    many_res: list[dict]
    seconds: dict[str, float]                        # phase -> wall time

    def data(self, d: str) -> dict:
        """Scored log ``d``'s input (with its own fold's calibration)."""
        return self.inputs[self.folds[d]][d]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line options (the worker flags are hidden: they are for this script's subprocesses)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ and vicon/ (hw2_p2)")
    ap.add_argument("--datasets", nargs="+", default=["1", "2", "3"], help="dataset numbers (default 1 2 3)")
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="output folder (default benchmarks/)")
    ap.add_argument("--in-sample", action="store_true",
                    help="quick run: ours with the shipped rig profile and calibration (fitted on these logs), "
                         "baselines with the best gain on all logs; nothing held out (labelled so)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="processes for the baselines' gain grids (default: one per CPU)")
    ap.add_argument("--numpy-worker", nargs=2, metavar=("DATASET", "SAMPLES"), help=argparse.SUPPRESS)
    ap.add_argument("--no-heading-worker", nargs=2, metavar=("DATASET", "OUT"), help=argparse.SUPPRESS)
    ap.add_argument("--filters-worker", nargs=2, metavar=("DATASET", "K"), help=argparse.SUPPRESS)
    ap.add_argument("--setup", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def run_worker(args: argparse.Namespace) -> bool:
    """Run the subprocess worker that ``args`` asks for, if any; True if one ran."""
    if args.filters_worker:
        filters_worker(str(args.data_dir), args.filters_worker[0], int(args.filters_worker[1]), args.setup)
        return True
    if args.no_heading_worker:
        no_heading_worker(str(args.data_dir), args.no_heading_worker[0], args.no_heading_worker[1], args.setup)
        return True
    if args.numpy_worker:
        numpy_worker(str(args.data_dir), args.numpy_worker[0], int(args.numpy_worker[1]), args.setup)
        return True
    return False


def check_baseline_packages() -> None:
    """Exit with the install command if a baseline library is missing."""
    missing = [m for m in ("ahrs", "imufusion") if importlib.util.find_spec(m) is None]
    if missing:
        raise SystemExit(f"accuracy_speed: missing baseline package(s) {missing}: "
                         f"{sys.executable} -m pip install -r requirements-bench.txt")


def file_digests() -> dict[str, str]:
    """First 12 hex digits of the sha256 of the files that set ours (profile, calibration, tuner)."""
    files = {"config/penn_rig.yaml": rig_params_file(), "config/calibration.yaml": default_calibration_file(),
             "tools/tune.py": _common.REPO / "tools" / "tune.py"}
    return {k: hashlib.sha256(p.read_bytes()).hexdigest()[:12] for k, p in files.items() if p.exists()}


def load_raw(data_dir: Path, datasets: list[str]) -> dict[str, tuple[ImuLog, ViconLog]]:
    """Raw IMU log and Vicon of every dataset; exits if one has no Vicon file."""
    raw = {}
    for d in datasets:
        imu, vicon = load_dataset(data_dir, d)
        if vicon is None:
            raise SystemExit(f"dataset {d}: no Vicon file under {data_dir}/vicon")
        raw[d] = (imu, vicon)
    return raw


def calibrated_inputs(raw: dict[str, tuple[ImuLog, ViconLog]], setups: dict[str, OursSetup],
                      in_sample: bool) -> tuple[dict[str, dict[str, dict]], dict[str, str]]:
    """Every filter's input: per calibration key, every dataset calibrated with it; and per scored
    log the key of its calibration. Leave-one-out: one key per scored log (its fold's calibration,
    fitted without it, applied to all logs: the baselines choose their gain on the training logs
    calibrated exactly as ours was tuned on them). In-sample: one key, the shipped calibration."""
    if in_sample:
        cal = next(iter(setups.values())).calibration
        return {"shipped": {d: signals(*raw[d], cal) for d in raw}}, {d: "shipped" for d in raw}
    inputs = {f"without {d}": {x: signals(*raw[x], setups[d].calibration) for x in raw} for d in raw}
    return inputs, {d: f"without {d}" for d in raw}


def score(q: np.ndarray, dd: dict) -> Accuracy:
    """Accuracy of the orientations ``q`` on the dataset ``dd`` (yaw aligned)."""
    return accuracy(q, dd["t"], dd["vicon"], yaw_aligned=True)


def score_ours(m_data: Callable[[str], dict], setups: dict[str, OursSetup]) -> dict[str, Accuracy]:
    """Ours on every scored log, with that log's setup and input."""
    return {d: score(run_ours(m_data(d)["t"], m_data(d)["gyro"], m_data(d)["accel"], m_data(d)["q0"], s.config),
                     m_data(d)) for d, s in setups.items()}


def ours_statuses(m_data: Callable[[str], dict], setups: dict[str, OursSetup]) -> dict[str, FilterStatus]:
    """The filter's counters (frozen-gyro episodes etc.) at the end of every scored log."""
    return {d: run_filter(m_data(d)["t"], m_data(d)["gyro"], m_data(d)["accel"], s.config).status
            for d, s in setups.items()}


def in_sample_reference(raw: dict[str, tuple[ImuLog, ViconLog]]) -> dict[str, Accuracy]:
    """The shipped rig profile with the shipped calibration on every log (in-sample; json only)."""
    setup = shipped_setup(list(raw))
    out = {}
    for d, (imu, vicon) in raw.items():
        dd = signals(imu, vicon, setup.calibration)
        out[d] = score(run_ours(dd["t"], dd["gyro"], dd["accel"], dd["q0"], setup.config), dd)
    return out


def diagnostics_of(data_dir: str, d: str, dd: dict, setup: OursSetup) -> dict[str, Accuracy]:
    """Diagnostic runs on one dataset: the ablations, ours without the heading part of the updates,
    and gyro integration only; a run that fails is reported and left out."""
    config = setup.config
    row = {}
    for label, change in ablations(config):
        try:
            row[label] = score(run_filter(dd["t"], dd["gyro"], dd["accel"], config.replace(**change)).q, dd)
        except Exception as exc:  # noqa: BLE001 - the source may have renamed a parameter
            print(f"diagnostic '{label}' skipped: {type(exc).__name__}: {exc}", flush=True)
    try:
        row["ours, heading part of every update removed"] = score(no_heading_in_subprocess(data_dir, d, setup), dd)
    except (Exception, subprocess.SubprocessError) as exc:  # noqa: BLE001 - e.g. kernels' signature changed
        print(f"diagnostic skipped: {type(exc).__name__}: {exc}", flush=True)
    row["gyro integration only (no accelerometer)"] = score(
        run_gyro_only(dd["t"], dd["gyro"], dd["accel"], dd["q0"]), dd)
    return row


def baseline_accuracy(b: Baseline, g: float, dd: dict) -> Accuracy:
    """Baseline ``b`` at gain ``g`` on the input ``dd``, scored (NaN if it blew up)."""
    q = b.run(dd["t"], dd["gyro"], dd["accel"], dd["q0"], g)
    if b.conjugate:
        q = quat.conjugate(q)
    try:
        return score(q, dd)
    except (ValueError, FloatingPointError):
        return Accuracy(math.nan, math.nan, math.nan, math.nan, 0, True, 0.0)


#: The inputs of the grid runs, set before the worker processes are forked (they inherit it).
_GRID_INPUTS: dict[str, dict[str, dict]] = {}


def _grid_job(job: tuple[int, bool, float, str, str]) -> Accuracy:
    """Worker process: (index into :func:`baselines`, conjugate, gain, calibration key, log)."""
    i, conjugate, g, key, d = job
    b = baselines()[i]
    b.conjugate = conjugate
    return baseline_accuracy(b, g, _GRID_INPUTS[key][d])


def grid_runs(items: list[Baseline], inputs: dict[str, dict[str, dict]], folds: dict[str, str], in_sample: bool,
              jobs: int) -> dict[str, dict[tuple[float, str, str], Accuracy]]:
    """Per baseline, every (gain, calibration key, training log) run the gain choice needs, on
    ``jobs`` forked processes (the per-sample Python loops of ``ahrs`` use one core each); the
    scored log's own run at the chosen gain is left to :func:`tune_baseline`."""
    names = [b.name for b in baselines()]
    todo = []
    for b in items:
        for d, key in folds.items():
            train = list(folds) if in_sample else ([x for x in folds if x != d] or [d])
            todo += [(names.index(b.name), b.conjugate, float(g), key, x) for g in b.grid for x in train]
    todo = list(dict.fromkeys(todo))
    _GRID_INPUTS.clear()
    _GRID_INPUTS.update(inputs)
    if jobs > 1:
        import multiprocessing
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            accs = pool.map(_grid_job, todo, chunksize=1)
    else:
        accs = [_grid_job(j) for j in todo]
    tables: dict[str, dict[tuple[float, str, str], Accuracy]] = {b.name: {} for b in items}
    for (i, _c, g, key, x), a in zip(todo, accs):
        tables[names[i]][(g, key, x)] = a
    return tables


def tune_baseline(b: Baseline, inputs: dict[str, dict[str, dict]], folds: dict[str, str], in_sample: bool,
                  table: dict[tuple[float, str, str], Accuracy] | None = None) -> dict:
    """One baseline's gain choice for every scored log (:func:`choose_gains`) from the runs in
    ``table`` (:func:`grid_runs`), running any (gain, calibration, log) triple still missing (the
    scored log at its chosen gain): ``{baseline, table: {(gain, key, dataset): Accuracy}, chosen,
    edge}`` (``edge``: the scored logs whose chosen gain is at an end of the grid)."""
    table = {} if table is None else table

    def acc_of(g: float, key: str, d: str) -> Accuracy:
        if (g, key, d) not in table:
            table[(g, key, d)] = baseline_accuracy(b, g, inputs[key][d])
        return table[(g, key, d)]

    chosen = choose_gains(acc_of, b.grid.astype(float), folds, list(folds), in_sample)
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
def print_datasets(raw: dict[str, tuple[ImuLog, ViconLog]]) -> None:
    """The datasets and their lengths."""
    print(f"datasets {list(raw)}: " + ", ".join(f"{d}: {imu.t.size} samples" for d, (imu, _v) in raw.items()),
          flush=True)


def print_convention(conv: list[dict]) -> None:
    """One line per filter of the convention check."""
    for r in conv:
        print(f"  {r['filter']:28s} tilt {r['tilt_err']:.3f} (conj {r['tilt_err_conj']:.1f}) deg, "
              f"rotation {r['rot_err']:.3f} (conj {r['rot_err_conj']:.1f}) deg -> {r['verdict']}", flush=True)


def print_ours(ours: dict[str, Accuracy], protocol: str) -> None:
    """Ours' rotation-angle RMSE per dataset."""
    print(f"ours ({protocol}): " + ", ".join(f"{d}: {a.rotation_rmse:.2f} deg" for d, a in ours.items())
          + f"; mean {np.mean([a.rotation_rmse for a in ours.values()]):.2f} deg", flush=True)


def print_tuning(b: Baseline, res: dict, seconds: float) -> None:
    """A baseline's result per scored log and the time its grid took."""
    print(f"{b.name}: " + ", ".join(f"{d}: {a.rotation_rmse:.2f} deg ({b.param}={fmt_gain(g)})"
                                    for d, (g, a, _i) in res["chosen"].items())
          + f"  [{len(res['table'])} runs, {seconds:.1f} s]", flush=True)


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
    in_sample = bool(args.in_sample) or len(datasets) < 2
    why = "--in-sample" if args.in_sample else ("one dataset: nothing to leave out" if in_sample else "")
    seconds: dict[str, float] = {}
    shas = file_digests()
    warm_up()
    raw = load_raw(args.data_dir, datasets)
    print_datasets(raw)
    print(f"protocol: {'in-sample (' + why + ')' if in_sample else LOO}", flush=True)

    items = baselines()
    print("convention check ...", flush=True)
    conv = convention_check(items)
    print_convention(conv)

    t0 = time.monotonic()
    if in_sample:
        setups = {d: shipped_setup(datasets) for d in datasets}
        reference: dict[str, Accuracy] = {}
    else:
        print("ours: leave-one-out calibration and tuning (tools/tune.py) ...", flush=True)
        setups = leave_one_out_setups(raw)
        reference = in_sample_reference(raw)
    seconds["ours: calibration and tuning"] = time.monotonic() - t0
    inputs, folds = calibrated_inputs(raw, setups, in_sample)

    def data(d: str) -> dict:
        return inputs[folds[d]][d]


    ours = score_ours(data, setups)
    print_ours(ours, setups[datasets[0]].protocol)
    if reference:
        print_ours(reference, "for reference only: shipped profile, " + IN_SAMPLE_OURS)
    ours_status = ours_statuses(data, setups)
    t0 = time.monotonic()
    diagnostics = {d: diagnostics_of(str(args.data_dir), d, data(d), setups[d]) for d in datasets}
    seconds["diagnostics"] = time.monotonic() - t0

    results = {}
    t0 = time.monotonic()
    tables = grid_runs(items, inputs, folds, in_sample, args.jobs)
    print(f"baselines: {sum(len(t) for t in tables.values())} grid runs on {args.jobs} process(es) "
          f"[{time.monotonic() - t0:.0f} s]", flush=True)
    for b in items:
        t1 = time.monotonic()
        results[b.name] = tune_baseline(b, inputs, folds, in_sample, tables[b.name])
        print_tuning(b, results[b.name], time.monotonic() - t1)
    seconds[f"baselines: gain grids on {args.jobs} process(es)"] = time.monotonic() - t0

    d0 = datasets[0]
    t0 = time.monotonic()
    speed = measure_speed(data(d0), setups[d0].config, items, results, d0)
    print_speed(speed)
    numpy_res = numpy_speed(str(args.data_dir), d0, setups[d0])
    print_numpy_speed(numpy_res)
    many_res = filters_speed(str(args.data_dir), d0, setups[d0])
    print_filters_speed(many_res)
    seconds["speed"] = time.monotonic() - t0
    return Measurements(datasets=datasets, in_sample=in_sample, why_in_sample=why, setups=setups, inputs=inputs,
                        folds=folds, shas=shas, items=items, conv=conv, ours=ours, ours_status=ours_status,
                        in_sample_reference=reference, diagnostics=diagnostics, results=results, speed=speed,
                        numpy_res=numpy_res, many_res=many_res, seconds=seconds)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
OURS_LOO_NAME = "ours (UKF, leave-one-out: tools/tune.py)"
OURS_SHIPPED_NAME = "ours (UKF, shipped config/penn_rig.yaml)"


def ours_name(m: Measurements) -> str:
    """Ours' name in every table: says which configuration it ran."""
    return OURS_SHIPPED_NAME if m.in_sample else OURS_LOO_NAME


def filter_names(m: Measurements) -> list[str]:
    """Ours, then the baselines, in the order of every table."""
    return [ours_name(m)] + [b.name for b in m.items]


def protocol_of(m: Measurements, name: str) -> str:
    """The protocol of filter ``name``'s accuracy, from what was run (not assumed)."""
    if name.startswith("ours"):
        protocols = {s.protocol for s in m.setups.values()}
        return protocols.pop() if len(protocols) == 1 else " / ".join(sorted(protocols))
    flags = {ins for (_g, _a, ins) in m.results[name]["chosen"].values()}
    return IN_SAMPLE_BASE if any(flags) else LOO


def protocol_kind(protocol: str) -> str:
    """"leave-one-out" or "in-sample" (ours' and the baselines' in-sample labels differ in detail)."""
    return LOO if protocol == LOO else "in-sample"


def protocol_summary(m: Measurements) -> str:
    """One phrase: the protocol of every entry (for the figure and the section's headings)."""
    kinds = {protocol_kind(protocol_of(m, n)) for n in filter_names(m)}
    if kinds == {LOO}:
        return "every filter leave-one-out"
    if kinds == {"in-sample"}:
        return "every filter IN-SAMPLE, not held out"
    return "MIXED protocols: " + "; ".join(f"{n}: {protocol_of(m, n)}" for n in filter_names(m))


def same_protocol_phrase(m: Measurements, a: str, b: str) -> str:
    """"leave-one-out" / "in-sample" if filters ``a`` and ``b`` share the protocol, else a warning."""
    ka, kb = protocol_kind(protocol_of(m, a)), protocol_kind(protocol_of(m, b))
    return ka if ka == kb else f"NOT the same protocol ({ka} vs {kb})"


def accuracy_of(m: Measurements, name: str, d: str) -> Accuracy:
    """The accuracy of filter ``name`` on scored dataset ``d``."""
    return m.ours[d] if name.startswith("ours") else m.results[name]["chosen"][d][1]


def calibration_of(m: Measurements, d: str) -> str:
    """Which calibration every filter's input for scored log ``d`` had."""
    s = m.setups[d]
    if s.protocol == LOO:
        return f"calibrate_imu on logs {', '.join(s.train_logs)}"
    return "shipped config/calibration.yaml (all logs)"


def gain_of(m: Measurements, name: str, d: str) -> str:
    """The 'gain / tuning used' cell of filter ``name`` on dataset ``d``."""
    if name.startswith("ours"):
        s = m.setups[d]
        if s.protocol == LOO:
            return (f"tools/tune.py on logs {', '.join(s.train_logs)} (train {s.train_rmse:.2f} deg"
                    + ("" if s.level is None else f", level {s.level:.2g}") + ")")
        return "shipped config/penn_rig.yaml (tuned on all logs)"
    b = m.results[name]["baseline"]
    g, _a, ins = m.results[name]["chosen"][d]
    return f"{b.param} = {fmt_gain(g)}" + (" (in-sample)" if ins else "")


def per_dataset_rows(m: Measurements, names: list[str]) -> list[list[str]]:
    """Rows of the per-dataset accuracy table."""
    per_rows = []
    for d in m.datasets:
        for name in names:
            a = accuracy_of(m, name, d)
            per_rows.append([d, name, protocol_of(m, name), f"{a.rotation_rmse:.2f}", f"{a.roll_rmse:.2f}",
                             f"{a.pitch_rmse:.2f}", f"{a.yaw_rmse:.2f}", calibration_of(m, d), gain_of(m, name, d)])
    return per_rows


def mean_accuracy(m: Measurements, names: list[str]) -> dict[str, list[float]]:
    """Per filter: mean over datasets of the rotation-angle, roll, pitch and yaw RMSE."""
    means = {}
    for name in names:
        accs = [accuracy_of(m, name, d) for d in m.datasets]
        means[name] = [float(np.mean([getattr(a, f) for a in accs]))
                       for f in ("rotation_rmse", "roll_rmse", "pitch_rmse", "yaw_rmse")]
    return means


def mean_rows(m: Measurements, means: dict[str, list[float]]) -> list[list[str]]:
    """Rows of the mean accuracy table."""
    return [[name, protocol_of(m, name)] + [f"{x:.2f}" for x in v] for name, v in means.items()]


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
    chart_speed = {(ours_name(m) if k == "ours (numba, run_filter)" else k): r for k, (r, _t) in m.speed.items()}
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
    """Rows of the baselines' tuning table: grid, protocol, chosen gains, whether at a grid edge."""
    grid_rows = []
    for b in m.items:
        res = m.results[b.name]
        grid = f"{fmt_gain(b.grid[0])} .. {fmt_gain(b.grid[-1])} ({b.grid.size} log-spaced)"
        grid_rows.append([b.name, b.param, grid, protocol_of(m, b.name),
                          ", ".join(f"{d}: {fmt_gain(g)}" for d, (g, _a, _i) in res["chosen"].items()),
                          ("at grid edge for " + ", ".join(res["edge"])) if res["edge"] else "interior",
                          b.note])
    return grid_rows


def ours_setup_rows(m: Measurements) -> list[list[str]]:
    """Rows of ours' leave-one-out table: per scored log, what tools/tune.py chose without it."""
    describe = import_tune_tool().describe
    return [[d, ", ".join(s.train_logs), f"{s.train_rmse:.2f}", f"{m.ours[d].rotation_rmse:.2f}",
             "-" if s.level is None else f"{s.level:.2g}", describe(s.config), f"{s.seconds:.0f}"]
            for d, s in m.setups.items()]


def diagnostic_rows(m: Measurements, best_base: str) -> list[list[str]]:
    """Rows of the diagnostic table (a run missing on some dataset is left out)."""
    diag_rows = []
    ours_label = "ours (as scored above)"
    diag_labels = [ours_label] + list(m.diagnostics[m.datasets[0]]) + [f"best baseline ({best_base})"]
    for label in diag_labels:
        vals: list[Accuracy | None] = []
        for d in m.datasets:
            a: Accuracy | None
            if label == ours_label:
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
    difference at the (gain, calibration, log) runs both grids share ("" if either is missing)."""
    if "ahrs Mahony" not in results or "imufusion Ahrs" not in results:
        return ""
    tm, tf = results["ahrs Mahony"]["table"], results["imufusion Ahrs"]["table"]
    diffs = []
    for (g, key, d), am in tm.items():
        kf = next((k for k in tf if abs(k[0] - g) < 1e-9 * g and k[1:] == (key, d)), None)
        if kf is not None and np.isfinite(am.rotation_rmse) and np.isfinite(tf[kf].rotation_rmse):
            diffs.append(abs(am.rotation_rmse - tf[kf].rotation_rmse))
    if not diffs:
        return ""
    return (f"Cross-check: `ahrs` Mahony with k_I = 0 and `imufusion` without rejection are the same "
            f"complementary update (gyro + gain * (a x g_est)); at the {len(diffs)} gain/input runs "
            f"both grids share, their RMSEs differ by at most {max(diffs):.3f} deg (float32 vs "
            f"float64), two independent implementations agreeing.")


def protocol_text(m: Measurements) -> str:
    """The section's protocol paragraph."""
    datasets = ", ".join(m.datasets)
    if not m.in_sample:
        level_step = ("" if any(s.level is None for s in m.setups.values()) else
                      ",\n  then the covariance level from nested out-of-sample NEES (step 3)")
        return f"""**Protocol: leave-one-out for every filter** (datasets {datasets}). For each scored log L:

* **calibration**: `calibrate_imu`'s fit (`tools/tune.py` `calibrate_on`) on the *other* logs only.
  Every filter, ours and each baseline, gets the logs calibrated with that fold's calibration, for
  training and for scoring L (the shipped `config/calibration.yaml` is fitted on all three logs,
  L included, so no filter uses it here).
* **ours**: `tools/tune.py`'s rig procedure, the module imported, on the other logs: coordinate
  descent from `RIG_START` (mean rotation-angle RMSE, online filter){level_step}; the shipped
  `config/penn_rig.yaml` (tuned on all logs) is not used. This is what `tools/tuning.md` reports
  (held-out online mean 3.06 deg there; this section's metric and scoring times are the same
  `evaluation.accuracy`, yaw aligned, on the ROS-stamp sample times).
* **baselines**: the gain of the 1-D grid with the lowest mean rotation-angle RMSE on the other
  logs (same calibrated input as ours), then L scored with it.

Files: `tools/tune.py` sha256 `{m.shas.get('tools/tune.py', '?')}`."""
    return f"""**Protocol: in-sample for every filter; nothing is held out** ({m.why_in_sample}; the
default run is leave-one-out). Every filter gets the logs calibrated with the shipped
`config/calibration.yaml` (fitted on datasets {datasets}, the scored ones).

* **ours**: {IN_SAMPLE_OURS}: `config/penn_rig.yaml` as shipped (sha256
  `{m.shas.get('config/penn_rig.yaml', '?')}`), tuned by `tools/tune.py` on all of these logs.
* **baselines**: {IN_SAMPLE_BASE}: the gain of the 1-D grid with the lowest mean rotation-angle
  RMSE over all datasets {datasets}, the scored one included."""


def results_section(m: Measurements, elapsed: float) -> str:
    """The ``accuracy_speed`` section of results.md (markdown)."""
    datasets = m.datasets
    names = filter_names(m)
    per_rows = per_dataset_rows(m, names)
    means = mean_accuracy(m, names)
    best_base = best_baseline(names, means)
    d0 = datasets[0]
    n0 = m.data(d0)["t"].size
    summary = protocol_summary(m)
    mean_table = _common.md_table(['filter', 'protocol', 'rotation angle', 'roll', 'pitch', 'yaw'],
                                  mean_rows(m, means))
    per_table = _common.md_table(['dataset', 'filter', 'protocol', 'rotation angle', 'roll', 'pitch', 'yaw',
                                  'input calibration', 'gain / tuning used'], per_rows)
    tuning_table = _common.md_table(['filter', 'parameter', 'grid', 'protocol', 'chosen per scored log',
                                     'optimum', 'settings'], tuning_rows(m))
    speed_table = _common.md_table(['filter', 'samples/s', 'us/sample', 'best run [ms]'], speed_rows(m))
    many_table = _common.md_table(['filters', 'threads', 'filter-samples/s', 'us per filter-sample',
                                   'vs. one run_filter above'], run_filters_rows(m))
    diag_table = _common.md_table(['run'] + [f'dataset {d}' for d in datasets] + ['mean', 'mean yaw RMSE'],
                                  diagnostic_rows(m, best_base))
    conv_table = _common.md_table(['filter', 'static tilt err [deg]', 'conj', 'rotation err [deg]', 'conj',
                                   'verdict'], convention_rows(m.conv))
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in m.seconds.items())
    ours_block = ""
    if not m.in_sample:
        ours_table = _common.md_table(['scored log', 'calibrated and tuned on', 'train RMSE [deg]',
                                       'scored RMSE [deg]', 'covariance level', 'tuned values', 'time [s]'],
                                      ours_setup_rows(m))
        ref = np.mean([a.rotation_rmse for a in m.in_sample_reference.values()]) if m.in_sample_reference else None
        ours_block = f"""### Ours, leave-one-out (`tools/tune.py` imported; one tuning per fold plus the nested ones of step 3)

{ours_table}
""" + ("" if ref is None else f"""
For reference only, *not comparable with the peers above*: the shipped profile with the shipped
calibration, both fitted on these same logs, scores {ref:.2f} deg in-sample (`--in-sample` runs
that mode, for every filter).
""")
    return f"""## Accuracy and speed against baselines (`benchmarks/accuracy_speed.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s: {timing}).

{protocol_text(m)}

Same input for every filter on a scored log (the calibration above, sample times through ROS
stamps, the real per-sample dt), same start attitude (roll/pitch from the first accelerometer
sample, yaw 0), no magnetometer. Errors are `evaluation.accuracy(..., yaw_aligned=True)`: RMSE in
degrees of the rotation angle of `R_vicon^T R_est` and of ZYX roll/pitch/yaw, after removing the
initial yaw offset (mean over the first second). Roll and yaw RMSE are inflated on logs that pass
near pitch = +-90 deg (Euler singularity); the rotation angle is the metric to compare.

### Accuracy, mean over datasets {', '.join(datasets)} [deg] ({summary})

{mean_table}

Best baseline: **{best_base}** ({means[best_base][0]:.2f} deg); ours {means[names[0]][0]:.2f} deg; both
{same_protocol_phrase(m, names[0], best_base)}.

### Accuracy per dataset [deg]

{per_table}

{ours_block}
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
update) over the log in compiled code, with the configuration scored on dataset {d0} above;
"QuaternionUKF.step per sample" calls that same step once per sample from Python, as the ROS node
does. Kernels compiled/loaded from cache before timing. Baselines: a per-sample Python loop over
the libraries' update methods (`ahrs` is pure numpy; `imufusion` is C), at the gain chosen for
dataset {d0}. Speed does not depend on the accuracy protocol.

### Many filters at once (`ukf.run_filters`, dataset {d0}, best of 3, one subprocess per row)

{many_table}

`run_filters(t, gyro, accel, configs, threads=N)` runs K configurations of one log (here ours'
with the accelerometer noise scaled 0.1 .. 10) on N Python threads (the compiled loop releases the
GIL; `NUMBA_NUM_THREADS` = N too); each result equals `run_filter` with that configuration
(tested). It is what a tuner needs. Per filter the work is the same as `run_filter`'s, so the gain
comes from the threads (this machine: {os.cpu_count()} cores), not from sharing work between filters.

### Where the difference comes from (diagnostic): rotation-angle RMSE [deg] (ours and the best baseline as scored above: {summary})

{diag_table}

Rows: ours with one feature of its configuration switched off at a time
(`FilterConfig.replace`, same configuration and input as scored above, not re-tuned); ours with
the component of every measurement update's correction about the gravity axis removed (the heading
part, which an accelerometer cannot observe directly; a wrapper around `kernels._update`, run with
`NUMBA_DISABLE_JIT=1` in a subprocess so that the wrapper is what the step calls); plain
integration of the calibrated gyro from the start attitude (nothing tuned).
The baselines have none of ours' input checks: a frozen gyro (see `shared/data/README.md`) is
integrated as if it were real. Frozen-gyro detections by ours as scored: {frozen_note(m)}.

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
    names = filter_names(m)
    means = mean_accuracy(m, names)
    dump = {
        "command": _common.command_line(), "datasets": m.datasets,
        "protocol": {"in_sample": m.in_sample, "why": m.why_in_sample, "summary": protocol_summary(m),
                     "per_filter": {n: protocol_of(m, n) for n in names}},
        "sha256": m.shas,
        "ours": {d: asdict(a) for d, a in m.ours.items()},
        "ours_setup": {d: s.as_json() for d, s in m.setups.items()},
        "ours_in_sample_reference_not_comparable": {d: asdict(a) for d, a in m.in_sample_reference.items()},
        "input_calibration": {d: calibration_of(m, d) for d in m.datasets},
        "baselines": {n: {"param": r["baseline"].param, "grid": [float(g) for g in r["baseline"].grid],
                          "chosen": {d: {"gain": g, "accuracy": asdict(a), "in_sample": i}
                                     for d, (g, a, i) in r["chosen"].items()},
                          "grid_rotation_rmse": {f"{g:.6g}@{key}@{d}": a.rotation_rmse
                                                 for (g, key, d), a in r["table"].items()}}
                      for n, r in m.results.items()},
        "means": means, "speed": {k: {"samples_per_s": r, "times": t} for k, (r, t) in m.speed.items()},
        "numpy_speed": m.numpy_res, "run_filters_speed": m.many_res, "convention": m.conv,
        "machine": _common.machine_info(), "elapsed_s": elapsed, "phase_seconds": m.seconds,
        "diagnostics": {d: {k: asdict(a) for k, a in row.items()} for d, row in m.diagnostics.items()},
    }
    path.write_text(json.dumps(dump, indent=1))


def write_report(out: Path, m: Measurements, started: float) -> None:
    """The plot, the results.md section and the json; prints what was written."""
    out.mkdir(parents=True, exist_ok=True)
    names = filter_names(m)
    png = out / "accuracy_speed.png"
    plot(png, m, names, mean_accuracy(m, names), chart_speeds(m))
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


def short_name(n: str) -> str:
    """A filter's name on the figure."""
    for long in (OURS_LOO_NAME, OURS_SHIPPED_NAME):
        n = n.replace(long, "ours (UKF)")
    n = n.replace("QuaternionUKF.step per sample (the node's call)", "step() per sample (node)")
    return n.replace("imufusion Ahrs", "Fusion").replace("ahrs ", "")


def plot(path: Path, m: Measurements, names: list[str], means: dict, speed: dict) -> None:
    """Bar charts: mean rotation-angle RMSE per filter (each bar's protocol in the legend and the
    title), samples/s per filter (log scale)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5.6))
    protocols = {n: protocol_of(m, n) for n in names}
    all_loo = {protocol_kind(p) for p in protocols.values()} == {LOO}
    all_in = {protocol_kind(p) for p in protocols.values()} == {"in-sample"}
    colors = ["tab:red" if n.startswith("ours") else "tab:blue" for n in names]
    hatches = ["" if protocols[n] == LOO else "//" for n in names]
    vals = [means[n][0] for n in names]
    ax1.bar(range(len(names)), vals, color=colors, hatch=hatches, edgecolor="white")
    ax1.set_xticks(range(len(names)), [short_name(n) for n in names], rotation=30, ha="right")
    ax1.set_ylabel("mean rotation-angle RMSE [deg]")
    ax1.set_title("Accuracy, all filters leave-one-out (held-out log)" if all_loo
                  else "Accuracy, all filters IN-SAMPLE (not held out)" if all_in
                  else "Accuracy, MIXED protocols (see legend)", fontsize=11)
    for i, v in enumerate(vals):
        ax1.text(i, v, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
    ours_p, base_p = protocols[names[0]], sorted({protocols[n] for n in names[1:]})
    legend = [Patch(facecolor="tab:red", hatch="" if ours_p == LOO else "//", edgecolor="white",
                    label=f"ours: {ours_p}" + (" (tools/tune.py: calibration, tuning,\n  covariance level on the "
                                               "other logs)" if ours_p == LOO else ""))]
    legend += [Patch(facecolor="tab:blue", hatch="" if p == LOO else "//", edgecolor="white",
                     label=f"baselines: {p}" + (" (gain chosen on the other\n  logs, same calibrated input as ours)"
                                                if p == LOO else "")) for p in base_p]
    ax1.legend(handles=legend, loc="upper left", fontsize=8, framealpha=0.9)
    ax1.set_ylim(0, max(vals) * 1.35)
    keys = list(speed)
    sv = [speed[k] for k in keys]
    ax2.bar(range(len(keys)), sv, color=["tab:red" if k.startswith("ours") else "tab:blue" for k in keys])
    ax2.set_yscale("log")
    ax2.set_xticks(range(len(keys)), [short_name(k) for k in keys], rotation=30, ha="right")
    ax2.set_ylabel("samples / s (log scale)")
    ax2.set_title("Speed (best of 5, one thread)", fontsize=11)
    for i, v in enumerate(sv):
        ax2.text(i, v, f"{v:,.0f}", ha="center", va="bottom", fontsize=8)
    if not (all_loo or all_in):
        note = "Protocols differ between entries: " + "; ".join(f"{short_name(n)}: {p}" for n, p in protocols.items())
    elif all_loo:
        note = (f"Protocol: leave-one-out over datasets {', '.join(m.datasets)} for every filter: each log is scored "
                "with a calibration and a tuning/gain fitted on the other logs only.")
    else:
        note = (f"Protocol: in-sample for every filter ({m.why_in_sample}): calibration (config/calibration.yaml), "
                "ours' profile (config/penn_rig.yaml) and the baselines' gains are all fitted on the scored logs; "
                "not held out.")
    fig.text(0.01, 0.01, note, fontsize=8, ha="left", va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
