"""Shared helpers of the ukf_orientation tests (not a conftest: plain functions, imported explicitly).

``pytest`` puts this folder on ``sys.path`` (rootdir-relative "prepend" import mode), so test
modules use ``from helpers import ...``.
"""
from __future__ import annotations

import functools
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import io
from scipy.spatial.transform import Rotation

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.calibration import calibrated_samples

#: The project root (``/work/main``).
REPO = Path(__file__).resolve().parents[1]
#: The real rig logs (outside the repo; tests that need them skip when absent) and their dataset numbers.
REAL_DATA = REPO.parent / "shared" / "data" / "hw2_p2"
REAL_DATASETS = (1, 2, 3)
#: Marks tests that need the real logs (skipped with a reason where ../shared is absent).
needs_real_data = pytest.mark.skipif(
    not all((REAL_DATA / "imu" / f"imuRaw{n}.mat").is_file() and (REAL_DATA / "vicon" / f"viconRot{n}.mat").is_file()
            for n in REAL_DATASETS), reason=f"real logs not found in {REAL_DATA}")
#: The real BROAD trials (outside the repo; tests that need them skip when absent).
REAL_BROAD = REPO.parent / "shared" / "data" / "broad"
needs_real_broad = pytest.mark.skipif(not any(REAL_BROAD.glob("01_*.mat")),
                                      reason=f"BROAD trials not found in {REAL_BROAD}")


def real_broad_excerpt(path: Path, trial: str = "01", seconds: float = 30.0) -> Path:
    """The first ``seconds`` of real BROAD trial ``trial`` (every field, cut), written to ``path``."""
    from scipy import io
    (source,) = REAL_BROAD.glob(f"{trial}_*.mat")
    data = {k: v for k, v in io.loadmat(str(source)).items() if not k.startswith("__")}
    n = int(seconds * float(np.ravel(data["sampling_rate"])[0]))
    io.savemat(str(path), {k: (v[:n] if k != "sampling_rate" else v) for k, v in data.items()})
    return path


#: Demo data shipped with the package (simulated log 0).
DEMO_DATA = REPO / "data"


# -- quaternion layout conversions (ours: w, x, y, z; scipy: x, y, z, w) ----------------------------------
def to_scipy(q: np.ndarray) -> Rotation:
    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])


def from_scipy(r: Rotation) -> np.ndarray:
    return np.asarray(r.as_quat())[..., [3, 0, 1, 2]]


def random_quaternions(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Uniform random unit quaternions of shape ``shape + (4,)``, both signs of w."""
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def assert_same_rotation(q1: np.ndarray, q2: np.ndarray, atol: float = 1e-12) -> None:
    """``q1 == +-q2`` sample by sample."""
    q1, q2 = np.broadcast_arrays(np.asarray(q1, float), np.asarray(q2, float))
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    np.testing.assert_allclose(dot, 1.0, rtol=0, atol=atol)


# -- raw log files ----------------------------------------------------------------------------------------
def write_imu_mat(path: Path, **fields) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    io.savemat(str(path), fields)
    return path


def good_imu_fields(n: int = 20, t0: float = 1.3e9) -> dict:
    rng = np.random.default_rng(0)
    vals = rng.integers(360, 520, size=(6, n)).astype(np.uint16)
    ts = (t0 + np.cumsum(np.full(n, 0.01)))[None, :]
    return {"vals": vals, "ts": ts}


def good_vicon_fields(n: int = 20, t0: float = 1.3e9) -> dict:
    rots = np.moveaxis(Rotation.random(n, random_state=1).as_matrix(), 0, 2).copy()
    ts = (t0 + np.cumsum(np.full(n, 0.01)))[None, :]
    return {"rots": rots, "ts": ts}


#: Bad imuRaw*.mat contents, by name: (fields, the field named in the error, expected fragments).
def imu_log_case(name: str) -> tuple[dict, str, list[str]]:
    f = good_imu_fields(20)
    vals, ts = f["vals"], f["ts"]
    t_nan, t_inf, t_rep, t_dec = ts.copy(), ts.copy(), ts.copy(), ts.copy()
    t_nan[0, 5] = np.nan
    t_inf[0, 7] = np.inf
    t_rep[0, 4] = t_rep[0, 3]
    t_dec[0, 9] = t_dec[0, 8] - 0.005
    v_nan = vals.astype(float)
    v_nan[2, 3] = np.nan
    v_neg = vals.astype(float)
    v_neg[0, 0] = -3.0
    return {
        # name: (fields, field, expected fragments)
        "missing vals": ({"ts": ts}, "vals", ["missing", "'ts'"]),
        "missing ts": ({"vals": vals}, "ts", ["missing", "'vals'"]),
        "vals 5 rows": ({"vals": vals[:5], "ts": ts}, "vals", ["expected shape (6, T)", "(5, 20)"]),
        "vals transposed": ({"vals": vals.T.copy(), "ts": ts}, "vals", ["expected shape (6, T)", "(20, 6)"]),
        "vals 3-d": ({"vals": np.zeros((6, 20, 2)), "ts": ts}, "vals", ["expected shape (6, T)"]),
        "vals strings": ({"vals": np.array([list("abcdefghijklmnopqrst")] * 6), "ts": ts}, "vals",
                         ["expected integer ADC counts", "<U1"]),
        "vals complex": ({"vals": vals.astype(complex), "ts": ts}, "vals", ["expected integer ADC counts", "complex"]),
        "vals cell": ({"vals": np.array([vals, vals[:3]], dtype=object), "ts": ts}, "vals",
                      ["expected a numeric array"]),
        "vals NaN": ({"vals": v_nan, "ts": ts}, "vals", ["expected finite counts"]),
        "vals negative": ({"vals": v_neg, "ts": ts}, "vals", ["expected counts in [0, 65535]"]),
        "ts column": ({"vals": vals, "ts": ts.T.copy()}, "ts", ["expected shape (1, N)", "(20, 1)"]),
        "ts string": ({"vals": vals, "ts": "yesterday"}, "ts", ["expected shape (1, N)"]),
        "ts integer": ({"vals": vals, "ts": ts.astype(np.int64)}, "ts", ["expected float64 unix seconds", "int64"]),
        "ts complex": ({"vals": vals, "ts": ts.astype(complex)}, "ts", ["expected float64 unix seconds", "complex"]),
        "empty": ({"vals": np.zeros((6, 0), np.uint16), "ts": np.zeros((1, 0))}, "ts",
                  ["expected at least one sample", "empty"]),
        "empty vals": ({"vals": np.zeros((0, 0), np.uint16), "ts": ts}, "vals", ["expected shape (6, T)", "(0, 0)"]),
        "ts NaN": ({"vals": vals, "ts": t_nan}, "ts", ["expected finite times", "nan", "index 5"]),
        "ts Inf": ({"vals": vals, "ts": t_inf}, "ts", ["expected finite times", "inf", "index 7"]),
        "ts repeated": ({"vals": vals, "ts": t_rep}, "ts", ["expected strictly increasing times", "index 4"]),
        "ts decreasing": ({"vals": vals, "ts": t_dec}, "ts", ["expected strictly increasing times", "index 9"]),
        "length mismatch": ({"vals": vals[:, :19], "ts": ts}, "vals", ["expected 20 columns to match 'ts'", "19"]),
        "length mismatch longer": ({"vals": np.hstack([vals, vals[:, :1]]), "ts": ts}, "vals",
                                   ["expected 20 columns", "21"]),
    }[name]


# -- BROAD-layout files (Laidig et al. 2021: SI units, sample k at k / sampling_rate) -------------------------
#: BROAD's sampling rate, Hz.
BROAD_RATE = 285.714285714


def broad_fields(n: int, mag_ut: np.ndarray | None) -> dict:
    """The fields of a small BROAD-layout file: n samples, level, small gyro noise, identity truth."""
    rng = np.random.default_rng(5)
    fields = {"imu_gyr": rng.normal(0, 0.1, (n, 3)), "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)),
              "sampling_rate": np.array([[BROAD_RATE]]), "opt_quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
              "movement": np.ones((n, 1), np.uint8)}
    if mag_ut is not None:
        fields["imu_mag"] = mag_ut
    return fields


def broad_mag_file(path, mag_ut: np.ndarray | None, **extra):
    """A BROAD-layout .mat (level and nearly still, BROAD_RATE Hz) whose ``imu_mag`` (uT) is ``mag_ut``
    (None: no magnetometer, 200 samples); ``extra`` fields are added or replace these."""
    n = 200 if mag_ut is None else len(mag_ut)
    io.savemat(str(path), {**broad_fields(n, mag_ut), **extra})
    return path


# -- magnetometer fields with a known distortion ---------------------------------------------------------
uT = 1e-6

#: A known distortion: hard iron (T) and a symmetric soft-iron distortion D (measured = D b + h).
HARD = np.array([21.0, -35.0, 12.5]) * uT
D_SYM = np.array([[1.20, 0.10, -0.05],
                  [0.10, 0.90, 0.08],
                  [-0.05, 0.08, 1.05]])
FIELD = 48.0 * uT
NOISE = 0.5 * uT


def random_directions(rng: np.random.Generator, n: int) -> np.ndarray:
    b = rng.normal(size=(n, 3))
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def distorted_field(rng: np.random.Generator, n: int = 3000, d: np.ndarray = D_SYM, hard: np.ndarray = HARD,
               noise: float = NOISE) -> np.ndarray:
    """Field FIELD in n random orientations (uniform over the sphere), through ``d`` and ``hard``, plus noise."""
    return FIELD * random_directions(rng, n) @ d.T + hard + rng.normal(0.0, noise, (n, 3))


# -- loading ---------------------------------------------------------------------------------------------


# -- simulated logs in SI units ---------------------------------------------------------------------------
def si_signals(log, calibration=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, gyro rad/s, accel m/s^2)`` of a :class:`SimulatedLog` through its (or a given) calibration."""
    s = calibrated_samples(log.t_imu, log.counts, log.calibration if calibration is None else calibration)
    return s.t, s.gyro, s.accel


# -- command-line tools -----------------------------------------------------------------------------------
def run_module(module: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``python -m module args...`` from the project root, text output captured."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", module, *args], cwd=str(REPO), env=env, capture_output=True,
                          text=True, timeout=timeout)


def assert_one_line_error(stderr: str, *must_contain: str) -> str:
    """stderr is exactly one non-empty line, no traceback, mentioning every string given."""
    assert "Traceback" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, stderr
    line = lines[0]
    assert "error:" in line, line
    for s in must_contain:
        assert s in line, (s, line)
    return line


# -- ROS ------------------------------------------------------------------------------------------------
def spin_until(executor, predicate, timeout: float = 10.0) -> bool:
    """Spin ``executor`` until ``predicate()`` or ``timeout`` seconds; never hangs."""
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
    return bool(predicate())


def console_script(name: str) -> list[str]:
    """Command of a console script (the package's own resolver, as the demo uses it)."""
    from ukf_orientation_node.offline.demo import executable
    return executable(name)


def knock_until_answered(executor, publisher, answered, tries: int = 1500) -> bool:
    """Publish level IMU samples (stamps 4.0 s + 0.1 ms steps) on ``publisher`` until ``answered()``:
    discovery completes on the node's side a little after ours, and a volatile (or best-effort)
    reader misses what was sent before it matched. Up to ``tries`` x 0.2 s (a safety net: nodes
    answer within a second or two)."""
    from imu_replay_node.ros.messages import raw_imu_message
    level = (np.array([0.0, 0.0, 9.81]), np.zeros(3), np.ones(3), np.ones(3))
    for k in range(tries):
        publisher.publish(raw_imu_message(4.0 + 0.0001 * k, "imu_link", *level))
        if spin_until(executor, answered, timeout=0.2):
            return True
    return False


# -- simulated motion with a magnetometer, BROAD-layout trial files ---------------------------------------------
#: The Earth's field in the ENU world of the tests, tesla: 20 uT north, 40 uT down (dip 63 deg).
FIELD_WORLD = np.array([0.0, 20e-6, -40e-6])
#: The gyro bias of :func:`simulated_motion`, rad/s.
GYRO_BIAS = np.array([0.03, -0.02, 0.015])        # rad/s


def simulated_motion(seed: int = 4, seconds: float = 60.0, static: float = 3.0, yaw_offset: float = 0.0,
            bias: np.ndarray = GYRO_BIAS, mag_offset=None):
    """Simulated SI signals: (t, gyro with ``bias``, accel, mag (tesla), q_true) of the simulator's
    hand-held motion; the truth turned by ``yaw_offset`` rad about the world vertical (the filter
    starts at yaw 0); ``mag_offset(t)`` (T, 3) adds a body-frame disturbance (a magnet)."""
    log = sim.simulate(seed=seed, duration=seconds, static_seconds=static, frozen_gyro_episodes=0)
    t = log.t_imu - log.t_imu[0]
    turn = np.array([math.cos(yaw_offset / 2), 0.0, 0.0, math.sin(yaw_offset / 2)])
    q_true = quat.multiply(turn[None, :], log.q_true)
    rng = np.random.default_rng(seed)
    gyro = log.omega_true + bias + rng.normal(0.0, 0.005, log.omega_true.shape)
    accel = log.specific_force_true + rng.normal(0.0, 0.05, log.specific_force_true.shape)
    r = quat.to_matrix(q_true)
    mag = np.einsum("nji,j->ni", r, FIELD_WORLD) + rng.normal(0.0, 0.2e-6, (t.shape[0], 3))
    if mag_offset is not None:
        mag = mag + mag_offset(t)
    return t, gyro, accel, mag, q_true


def broad_trial_file(path, seconds: float = 20.0, seed: int = 3, rate: float = BROAD_RATE):
    """A BROAD-layout file of simulated motion in SI units at ``rate`` Hz (truth = the simulator's)."""
    log = sim.simulate(seed=seed, duration=seconds, frozen_gyro_episodes=0)
    t_sim = log.t_imu - log.t_imu[0]
    n = int(t_sim[-1] * rate)
    t = np.arange(n) / rate
    q_true = quat.interpolate(t_sim, log.q_true, t)[0]
    omega = np.column_stack([np.interp(t, t_sim, log.omega_true[:, k]) for k in range(3)])
    force = np.column_stack([np.interp(t, t_sim, log.specific_force_true[:, k]) for k in range(3)])
    rng = np.random.default_rng(seed)
    io.savemat(str(path), {"imu_gyr": omega + rng.normal(0, 0.01, omega.shape) + [0.01, -0.005, 0.003],
                           "imu_acc": force + rng.normal(0, 0.05, force.shape), "opt_quat": q_true,
                           "movement": np.ones((n, 1), np.uint8), "sampling_rate": np.array([[rate]]),
                           "imu_mag": np.tile([20.0, 0.0, -40.0], (n, 1))})
    return path


# -- bags -------------------------------------------------------------------------------------------------
#: Message types of the bags the tests write.
IMU_TYPE, MAG_TYPE = "sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField"


@functools.cache
def bag_typestore():
    """The ROS 2 Jazzy types of rosbags (cached)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def imu_cdr(t: float, gyro, accel, frame: str = "imu_link", little_endian: bool = True,
            stamp: tuple[int, int] | None = None) -> bytes:
    """A serialized sensor_msgs/Imu (rosbags' serializer; big-endian CDR if asked); ``stamp``
    (sec, nanosec) as given instead of ``t``'s (e.g. an invalid nanosec)."""
    ts = bag_typestore()
    Imu = ts.types[IMU_TYPE]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Quaternion, Vector3 = ts.types["geometry_msgs/msg/Quaternion"], ts.types["geometry_msgs/msg/Vector3"]
    ns = int(round(t * 1e9))
    sec, nanosec = stamp if stamp is not None else (ns // 10 ** 9, ns % 10 ** 9)
    msg = Imu(header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame),
              orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.r_[-1.0, np.zeros(8)],
              angular_velocity=Vector3(x=gyro[0], y=gyro[1], z=gyro[2]), angular_velocity_covariance=np.eye(3).ravel(),
              linear_acceleration=Vector3(x=accel[0], y=accel[1], z=accel[2]),
              linear_acceleration_covariance=np.eye(3).ravel())
    if little_endian:
        return bytes(ts.serialize_cdr(msg, IMU_TYPE))
    return bytes(ts.serialize_cdr(msg, IMU_TYPE, little_endian=False))


def mag_cdr(t: float, field, frame: str = "imu_link") -> bytes:
    """A serialized sensor_msgs/MagneticField (tesla), rosbags' serializer."""
    ts = bag_typestore()
    M = ts.types[MAG_TYPE]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    ns = int(round(t * 1e9))
    msg = M(header=Header(stamp=Time(sec=ns // 10 ** 9, nanosec=ns % 10 ** 9), frame_id=frame),
            magnetic_field=Vector3(x=field[0], y=field[1], z=field[2]), magnetic_field_covariance=np.zeros(9))
    return bytes(ts.serialize_cdr(msg, MAG_TYPE))


def write_bag(path: Path, messages: list[tuple[str, str, int, bytes]], storage: str = "mcap") -> Path:
    """A rosbag2 bag (rosbags Writer, as orientation_recorder writes them) of (topic, type, log time
    ns, serialized bytes), written in the order given."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    ts = bag_typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns: dict[str, object] = {}
        for topic, msgtype, log_ns, raw in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], log_ns, raw)
    return path


# -- parameter files ------------------------------------------------------------------------------------
#: A YAML alias bomb ("billion laughs"): a few hundred bytes that expand to 10^9 items.
BILLION_LAUGHS = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
    f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n" for i in range(8))
