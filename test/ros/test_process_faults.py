"""Process faults: the filter killed and restarted mid-replay initialises again and publishes; the
replay killed leaves the filter running and reporting stale input."""
from __future__ import annotations
import os
import signal
import subprocess
import numpy as np
import pytest
from helpers import DEMO_DATA, REPO, console_script, spin_until
rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from ukf_orientation_node.ros.filter_node import UkfOrientationNode  # noqa: E402


def _state_ok(node: UkfOrientationNode) -> bool:
    u = node.ukf
    cov = u.covariance
    return (bool(np.all(np.isfinite(u.q)) and np.all(np.isfinite(cov)) and abs(np.linalg.norm(u.q) - 1) < 1e-9)
            and np.allclose(cov, cov.T) and bool(np.all(np.linalg.eigvalsh(cov) > 0)))


def _proc(name, *ros_args):
    return subprocess.Popen(console_script(name) + ["--ros-args", *ros_args], env=os.environ.copy(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _end(proc, sig=signal.SIGINT):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=120)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


@pytest.mark.timeout(540)
def test_filter_killed_and_restarted_mid_replay_initialises_and_publishes(ros_context, executor_with):
    probe = Node("probe", context=ros_context)
    got = []
    probe.create_subscription(QuaternionStamped, "orientation", got.append, QoSProfile(depth=10000))
    ex = executor_with(probe)
    filt = _proc("ukf_orientation_node", "--params-file", str(REPO / "config/ukf.yaml"),
                 "-p", "input_reliability:=reliable")
    replay = _proc("imu_replay_node", "-p", f"data_dir:={DEMO_DATA}", "-p", "dataset:=0", "-p", "rate:=2.0",
                   "-p", "wait_for_subscribers:=1", "-p", "wait_timeout:=60.0")
    try:
        assert spin_until(ex, lambda: len(got) > 200, timeout=120), "no output before the kill"
        filt.kill()
        filt.communicate(timeout=120)
        n_before = len(got)
        stamps_before = got[-1].header.stamp.sec + 1e-9 * got[-1].header.stamp.nanosec
        filt = _proc("ukf_orientation_node", "--params-file", str(REPO / "config/ukf.yaml"),
                 "-p", "input_reliability:=reliable")
        assert spin_until(ex, lambda: len(got) > n_before + 200, timeout=120), "restarted filter did not publish"
        after = got[n_before:]
        t_after = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in after])
        assert t_after[0] > stamps_before and np.all(np.diff(t_after) > 0)
        q = np.array([[m.quaternion.w, m.quaternion.x, m.quaternion.y, m.quaternion.z] for m in after])
        assert np.all(np.isfinite(q)) and np.allclose(np.linalg.norm(q, axis=1), 1.0)
        assert replay.poll() is None            # the replay never noticed
    finally:
        _end(replay)
        _end(filt)


@pytest.mark.timeout(360)
def test_replay_killed_filter_keeps_running_and_reports_stale(ros_context, executor_with):
    node = UkfOrientationNode(context=ros_context, parameter_overrides=[
        Parameter("diagnostics_period", value=0.2), Parameter("stale_timeout", value=0.5)])
    probe = Node("probe", context=ros_context)
    diags, out = [], []
    probe.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 100)
    probe.create_subscription(QuaternionStamped, "orientation", out.append, QoSProfile(depth=10000))
    ex = executor_with(node, probe)
    replay = _proc("imu_replay_node", "-p", f"data_dir:={DEMO_DATA}", "-p", "dataset:=0", "-p", "rate:=1.0",
                   "-p", "wait_for_subscribers:=1")
    try:
        assert spin_until(ex, lambda: len(out) > 100, timeout=120)
        replay.kill()
        replay.communicate(timeout=120)
        n = len(out)
        diags.clear()
        assert spin_until(ex, lambda: any("stale" in s.message for m in diags for s in m.status), timeout=120)
        assert node.context.ok() and len(out) >= n
        assert _state_ok(node)
    finally:
        _end(replay)
