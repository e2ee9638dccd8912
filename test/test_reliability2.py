"""Reliability, second part: output paths and Ctrl-C in ukf_batch, ROS stamp range, parameter
files, ROS argument errors, publishing under back-pressure, replay/recorder parameter checks."""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from helpers import DEMO_DATA, REPO, console_script

from helpers import good_imu_fields, write_imu_mat
from imu_replay_node.errors import LogFormatError, ParameterError
from imu_replay_node.logs import load_imu_log
from imu_replay_node.stamps import STAMP_MAX_SECONDS, stamp_from_seconds

rclpy = pytest.importorskip("rclpy")
from rclpy._rclpy_pybind11 import RCLError  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from imu_replay_node.publishing import PublishTimeoutError, publish_with_retry  # noqa: E402


# -- 1. ukf_batch outputs -----------------------------------------------------------------------------
def test_csv_interrupted_mid_write_leaves_no_file(tmp_path, monkeypatch):
    from ukf_orientation_node import batch
    from imu_replay_node.config import load_calibration
    from ukf_orientation_node.config import load_filter_config
    imu = load_imu_log(write_imu_mat(tmp_path / "imuRaw1.mat", **good_imu_fields(50)))
    result = batch.run_log(imu, load_calibration(), load_filter_config())
    target = tmp_path / "estimate1.csv"
    rows = []

    class Writer:                      # the csv writer, interrupted (Ctrl-C) after 10 rows
        def __init__(self, f):
            self.f = f

        def writerow(self, row):
            rows.append(row)
            if len(rows) > 10:
                raise KeyboardInterrupt
            self.f.write(",".join(map(str, row)) + "\n")
    monkeypatch.setattr(batch.csv, "writer", Writer)
    with pytest.raises(KeyboardInterrupt):
        batch.write_csv(target, result)
    assert list(tmp_path.iterdir()) == [tmp_path / "imuRaw1.mat"]      # no CSV, no temporary file
    monkeypatch.undo()
    batch.write_csv(target, result)
    assert len(target.read_text().splitlines()) == 51 and [p.name for p in tmp_path.iterdir()
                                                           if p.name.startswith(".")] == []


@pytest.mark.timeout(300)
def test_ctrl_c_during_ukf_batch_filtering_exits_130_with_one_line(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(console_script("ukf_batch") + ["--data-dir", str(DEMO_DATA), "--dataset", "0",
                            "--dataset", "0", "--dataset", "0", "--self-calibrate", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240   # the output folder is made right before filtering starts
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert out.exists(), proc.communicate(timeout=60)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and [ln for ln in stderr.splitlines() if ln.strip()] == ["ukf_batch: interrupted"]
    for csv_file in out.iterdir():                 # what exists is complete (no partial files)
        assert csv_file.suffix == ".csv", csv_file
        assert len(csv_file.read_text().splitlines()) == 4024


# -- 2. ROS stamp range -------------------------------------------------------------------------------
def test_stamps_never_wrap():
    assert stamp_from_seconds(STAMP_MAX_SECONDS - 1.0) == (2 ** 31 - 1, 0)
    for t in (STAMP_MAX_SECONDS, 4102444800.0, 1e300, -1.0):      # 2038, 2100, absurd, before 1970
        with pytest.raises(ValueError, match="ROS stamp"):
            stamp_from_seconds(t)


@pytest.mark.parametrize("t0", [1e300, 4102444800.0, 2.0 ** 31])
def test_log_times_beyond_ros_time_are_a_log_format_error(tmp_path, t0):
    f = good_imu_fields(20)
    f["ts"] = t0 + 0.01 * np.arange(20)[None, :]
    p = write_imu_mat(tmp_path / "imuRaw1.mat", **f)
    with pytest.raises(LogFormatError) as info:
        load_imu_log(p)
    assert info.value.field == "ts" and str(p) in str(info.value) and "2038" in str(info.value)


# -- 3. parameter files ----------------------------------------------------------------------------------
def test_alias_bomb_is_rejected_quickly(tmp_path):
    from imu_replay_node.parameters import read_parameters_document
    from test_error_corpus import BILLION_LAUGHS
    p = tmp_path / "bomb.yaml"
    p.write_text(BILLION_LAUGHS)
    start = time.monotonic()
    with pytest.raises(ParameterError, match="YAML aliases"):
        read_parameters_document(p)
    assert time.monotonic() - start < 1.0


def test_read_parameters_document_reads_the_shipped_files():
    from imu_replay_node.parameters import read_parameters_document
    for name in ("ukf.yaml", "calibration.yaml"):
        doc = read_parameters_document(REPO / "config" / name)
        assert isinstance(doc, dict) and all("ros__parameters" in v for v in doc.values())


@pytest.mark.timeout(60)
def test_fifo_params_file_does_not_block(tmp_path):
    from imu_replay_node.parameters import read_parameters_document
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    with pytest.raises(ParameterError, match="is not a regular file"):
        read_parameters_document(fifo)


# -- 5. ROS argument errors before the node exists --------------------------------------------------------
@pytest.mark.timeout(120)
@pytest.mark.parametrize("script", ["imu_replay_node", "ukf_orientation_node", "orientation_recorder"])
def test_bad_ros_args_are_one_line_exit_2(tmp_path, script):
    for args in (["--params-file", str(tmp_path / "missing.yaml")], ["-p", "name_without_value"]):
        proc = subprocess.run(console_script(script) + ["--ros-args", *args], capture_output=True, text=True,
                              timeout=60, env=os.environ.copy())
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"{script}: error: "), proc.stderr


# -- 6. back-pressure -----------------------------------------------------------------------------------
class _FullHistory:
    """A publisher whose history is full ``busy`` times (rclpy's error), then accepts."""

    topic_name = "/t"

    def __init__(self, busy: int):
        self.busy, self.sent = busy, []

    def publish(self, msg):
        if self.busy:
            self.busy -= 1
            raise RCLError("Failed to publish: cannot publish data, at /project/src/rmw_publish.cpp:66")
        self.sent.append(msg)


def test_publish_with_retry_retries_the_same_message_and_counts():
    pub, waits = _FullHistory(busy=5), []
    assert publish_with_retry(pub, "m1", timeout=10, on_wait=lambda n, s: waits.append(n), retry_pause=0) == 5
    assert pub.sent == ["m1"] and waits == [1, 2, 3, 4, 5]


def test_publish_with_retry_gives_up_after_the_timeout_with_one_line():
    pub = _FullHistory(busy=10 ** 9)
    start = time.monotonic()
    with pytest.raises(PublishTimeoutError) as info:
        publish_with_retry(pub, "m", timeout=0.3, retry_pause=0.01)
    assert 0.3 <= time.monotonic() - start < 5 and pub.sent == []
    assert "/t" in str(info.value) and "0.3 s" in str(info.value) and "\n" not in str(info.value)


def test_publish_with_retry_does_not_hide_other_errors():
    class Broken:
        def publish(self, msg):
            raise RCLError("publisher's context is invalid")
    with pytest.raises(RCLError):
        publish_with_retry(Broken(), "m")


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
    from imu_replay_node.replay_node import ImuReplayNode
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
    ("gyro_variance", [1.0, 2.0], "expected 3 finite numbers"),
    ("accel_variance", [1.0, 2.0, float("nan")], "expected 3 finite numbers"),
    ("accel_variance", [1.0, -2.0, 3.0], ">= 0"),
    ("qos_depth", -1, "expected an integer >= 1"),
    ("qos_depth", 0, "expected an integer >= 1"),
    ("rate", float("nan"), "expected a finite number >= 0"),
    ("rate", float("inf"), "expected a finite number >= 0"),
    ("rate", "fast", "expected a finite number >= 0"),
    ("wait_for_subscribers", -2, "expected an integer >= 0"),
])
def test_replay_rejects_bad_parameters_with_a_reason(ros_context, name, value, phrase):
    from imu_replay_node.replay_node import ImuReplayNode
    with pytest.raises(ParameterError) as info:
        ImuReplayNode(context=ros_context, parameter_overrides=[
            Parameter("data_dir", value=str(DEMO_DATA)), Parameter("dataset", value="0"), Parameter(name, value=value)])
    assert f"parameter '{name}'" in str(info.value) and phrase in str(info.value)


def test_recorder_accepts_an_integer_idle_time_and_rejects_bad_depths(ros_context, tmp_path):
    from ukf_orientation_node.recorder import OrientationRecorder
    rec = OrientationRecorder(context=ros_context, parameter_overrides=[
        Parameter("output", value=str(tmp_path / "bag")), Parameter("stop_after_idle", value=2)])
    try:
        assert rec.idle == 2.0
    finally:
        rec.close()
        rec.destroy_node()
    for name, value in (("queue_depth", -1), ("queue_depth", 0), ("stop_after_idle", float("nan"))):
        with pytest.raises(ParameterError, match=f"parameter '{name}'"):
            OrientationRecorder(context=ros_context, parameter_overrides=[
                Parameter("output", value=str(tmp_path / f"bag_{name}_{value}")), Parameter(name, value=value)])
        assert not (tmp_path / f"bag_{name}_{value}").exists()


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
