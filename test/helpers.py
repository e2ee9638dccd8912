"""Shared helpers of the ukf_orientation tests (not a conftest: plain functions, imported explicitly).

``pytest`` puts this folder on ``sys.path`` (rootdir-relative "prepend" import mode), so test
modules use ``from helpers import ...``.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import io
from scipy.spatial.transform import Rotation

from imu_replay_node.calibration import calibrated_samples

#: The project root (``/work/main``).
REPO = Path(__file__).resolve().parents[1]
#: The real rig logs (outside the repo; tests that need them skip when absent) and their dataset numbers.
REAL_DATA = REPO.parent / "shared" / "data" / "hw2_p2"
REAL_DATASETS = (1, 2, 3)
#: Marks tests that need the real logs (skipped with a reason where ../shared is absent).
needs_real_data = pytest.mark.skipif(
    not all((REAL_DATA / "imu" / f"imuRaw{n}.mat").is_file() and (REAL_DATA / "vicon" / f"viconRot{n}.mat").is_file()
            for n in REAL_DATASETS), reason=f"real logs not found in {REAL_DATA}")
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
    from ukf_orientation_node.demo import executable
    return executable(name)


def knock_until_answered(executor, publisher, answered, tries: int = 1500) -> bool:
    """Publish level IMU samples (stamps 4.0 s + 0.1 ms steps) on ``publisher`` until ``answered()``:
    discovery completes on the node's side a little after ours, and a volatile (or best-effort)
    reader misses what was sent before it matched. Up to ``tries`` x 0.2 s (a safety net: nodes
    answer within a second or two)."""
    from imu_replay_node.messages import raw_imu_message
    level = (np.array([0.0, 0.0, 9.81]), np.zeros(3), np.ones(3), np.ones(3))
    for k in range(tries):
        publisher.publish(raw_imu_message(4.0 + 0.0001 * k, "imu_link", *level))
        if spin_until(executor, answered, timeout=0.2):
            return True
    return False
