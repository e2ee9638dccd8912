"""The replay node: every message delivered to a slow subscriber, integers taken for floats, bad
parameters refused with a reason, a stuck subscriber given up on with one line and exit 1."""
from __future__ import annotations
import os
import signal
import subprocess
import threading
import time
import numpy as np
import pytest
from helpers import DEMO_DATA, console_script
from helpers import good_imu_fields, write_imu_mat
from imu_replay_node.common.errors import ParameterError
rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402


SLOW_N = 10500       # more than Fast DDS's keep_all history holds (~10,000 samples, whatever depth says)


@pytest.mark.timeout(400)
def test_replay_against_a_slow_subscriber_delivers_everything(ros_context, executor_with, tmp_path):
    """A reliable keep_all subscriber (depth 10) taking 20 ms per message, and 250 ms on every 50th,
    for its first 600 messages (18 s), then 1 ms. The replay at full speed fills its writer history
    (Fast DDS keeps ~10,000 unacknowledged samples, whatever the depth) and then has to wait for the
    subscriber; a wait beyond the writer's max blocking time (100 ms) made ``publish`` raise
    ``RCLError: Failed to publish: cannot publish data`` and the replay died (before the fix)."""
    imu_file = write_imu_mat(tmp_path / "imuRaw1.mat", **good_imu_fields(SLOW_N, t0=1.4e9))
    probe = Node("slow_probe", context=ros_context)
    got: list[float] = []

    def slow(msg):
        n = len(got)
        time.sleep(0.001 if n >= 600 else 0.25 if n % 50 == 49 else 0.02)
        got.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
    qos = QoSProfile(depth=10, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    probe.create_subscription(Imu, "slow_test/imu", slow, qos)
    ex = executor_with(probe)
    proc = subprocess.Popen(console_script("imu_replay_node") + [
        "--ros-args", "-p", f"imu_file:={imu_file}", "-p", "rate:=0", "-p", "qos_depth:=10",
        "-p", "wait_for_subscribers:=1", "-p", "start_delay:=1", "-r", "imu/data_raw:=slow_test/imu"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy())
    out_lines: list[str] = []
    reader = threading.Thread(target=lambda: out_lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline, exited_at = time.monotonic() + 360, None
        while len(got) < SLOW_N and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
            if proc.poll() is not None:       # exited: what it had acknowledged is still arriving
                exited_at = exited_at or time.monotonic()
                if time.monotonic() - exited_at > 15:
                    break
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
        reader.join(10)
    out = "".join(out_lines)
    assert proc.returncode == 0, out[-3000:]
    assert len(got) == SLOW_N and np.all(np.diff(got) > 0), (len(got), out[-2000:])
    assert f"'imu/data_raw': {SLOW_N}" in out and "back-pressure" in out, out[-2000:]
    waits = int(out.split("waited ")[-1].split(" times")[0])
    assert waits > 0, out[-2000:]


# -- 8. replay / recorder parameters ------------------------------------------------------------------------
def test_replay_accepts_integers_for_floats(ros_context):
    from imu_replay_node.ros.replay_node import ImuReplayNode
    node = ImuReplayNode(context=ros_context, parameter_overrides=[
        Parameter("data_dir", value=str(DEMO_DATA)), Parameter("dataset", value="0"),
        Parameter("rate", value=2), Parameter("wait_timeout", value=5), Parameter("start_delay", value=0),
        Parameter("accel_variance", value=[1, 2, 3]), Parameter("publish_timeout", value=30)])
    try:
        assert node.rate == 2.0 and node.wait_timeout == 5.0 and node.publish_timeout == 30.0
        assert list(node.accel_variance) == [1.0, 2.0, 3.0]
    finally:
        node.destroy_node()


@pytest.mark.parametrize("name, value, phrase", [
    ("gyro_variance", [1.0, 2.0], "expected 3 numbers in [0, 1e+06]"),
    ("accel_variance", [1.0, 2.0, float("nan")], "element 2: expected a number in [0, 1e+06]"),
    ("accel_variance", [1.0, -2.0, 3.0], "element 1: expected a number in [0, 1e+06]"),
    ("qos_depth", -1, "expected an integer in [1, 100000]"),
    ("qos_depth", 0, "expected an integer in [1, 100000]"),
    ("rate", float("nan"), "expected a number in [0, 1e+06]"),
    ("rate", float("inf"), "expected a number in [0, 1e+06]"),
    ("rate", "fast", "expected a number in [0, 1e+06]"),
    ("wait_for_subscribers", -2, "expected an integer in [0, 1000]"),
])
def test_replay_rejects_bad_parameters_with_a_reason(ros_context, name, value, phrase):
    from imu_replay_node.ros.replay_node import ImuReplayNode
    with pytest.raises(ParameterError) as info:
        ImuReplayNode(context=ros_context, parameter_overrides=[
            Parameter("data_dir", value=str(DEMO_DATA)), Parameter("dataset", value="0"), Parameter(name, value=value)])
    assert f"parameter '{name}'" in str(info.value) and phrase in str(info.value)


@pytest.mark.timeout(300)
def test_replay_gives_up_on_a_stuck_subscriber_with_one_line_and_exit_1(ros_context, tmp_path):
    """A subscriber that exists but never takes a message (its node is never spun): once the
    writer history is full the replay retries for publish_timeout (here 2 s), then exits 1."""
    imu_file = write_imu_mat(tmp_path / "imuRaw1.mat", **good_imu_fields(40000, t0=1.4e9))
    stuck = Node("stuck_probe", context=ros_context)
    qos = QoSProfile(depth=10, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    stuck.create_subscription(Imu, "stuck_test/imu", lambda msg: None, qos)
    try:
        proc = subprocess.run(console_script("imu_replay_node") + [
            "--ros-args", "-p", f"imu_file:={imu_file}", "-p", "rate:=0", "-p", "publish_timeout:=2",
            "-p", "wait_for_subscribers:=1", "-r", "imu/data_raw:=stuck_test/imu"],
            capture_output=True, text=True, env=os.environ.copy(), timeout=240)
    finally:
        stuck.destroy_node()
    assert proc.returncode == 1, proc.stdout + proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert errors[0].startswith("imu_replay_node: error: gave up publishing on /stuck_test/imu after 2.")
    assert "publish_timeout 2 s" in errors[0]
