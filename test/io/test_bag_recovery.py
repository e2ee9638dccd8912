"""Recording faults: a SIGKILLed recorder loses at most the last second, ``ukf_bag reindex`` makes
the rest a readable bag again; a full disk stops the recording with one line and no metadata
claiming messages that never reached the disk."""
from __future__ import annotations

import contextlib
import errno
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import console_script, good_imu_fields, spin_until, write_imu_mat

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402

N = 30000


def _run(*args, timeout=60):
    return subprocess.run(console_script("ukf_bag") + list(args), capture_output=True, text=True, timeout=timeout)


def _read_anyreader(bag: Path) -> list[tuple[int, float]]:
    from rosbags.highlevel import AnyReader
    out = []
    with AnyReader([bag]) as r:
        for conn, t, raw in r.messages():
            m = r.deserialize(raw, conn.msgtype)
            out.append((t, m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec))
    return out


def _on_disk(storage_file: Path) -> int:
    """Messages a kill could not take back: an mcap file's size over ~330 bytes per message (its
    completed chunks), an sqlite3 file's committed rows (a reader sees only committed data; while the
    writer commits it is busy: 0 then, ask again). The size of an sqlite3 file is no such measure: an
    open transaction spills its pages into it and a kill rolls them back."""
    if not storage_file.exists():
        return 0
    if storage_file.suffix == ".mcap":
        return storage_file.stat().st_size // 330
    try:
        with contextlib.closing(sqlite3.connect(f"file:{storage_file}?mode=ro", uri=True, timeout=0.1)) as conn:
            return int(conn.execute("select count(*) from messages").fetchone()[0])
    except sqlite3.Error:
        return 0


def _read_mcap(bag: Path) -> list[tuple[int, float]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    (f,) = bag.glob("*.mcap")
    with f.open("rb") as stream:
        return [(msg.log_time, m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec)
                for _, _, msg, m in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]


@pytest.mark.timeout(300)
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkill_at_full_replay_speed_loses_at_most_the_last_second(tmp_path, storage):
    log = write_imu_mat(tmp_path / "imuRaw1.mat", **good_imu_fields(N, t0=1.4e9))
    sent_t = np.round(1.4e9 + np.cumsum(np.full(N, 0.01)), 6)
    bag = tmp_path / "bag"
    rec = subprocess.Popen(console_script("orientation_recorder") + [
        "--ros-args", "-p", f"output:={bag}", "-p", "topics:=[recovery_test/imu]", "-p", f"storage:={storage}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    replay = subprocess.Popen(console_script("imu_replay_node") + [
        "--ros-args", "-p", f"imu_file:={log}", "-p", "rate:=0", "-p", "wait_for_subscribers:=1",
        "-r", "imu/data_raw:=recovery_test/imu"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        mcap_file = bag / ("bag.mcap" if storage == "mcap" else "bag.db3")
        deadline = time.monotonic() + 120          # mid-recording: a third of the log is on disk
        while time.monotonic() < deadline and _on_disk(mcap_file) < N // 3:
            assert rec.poll() is None and replay.poll() in (None, 0)
            time.sleep(0.01)
        assert replay.poll() is None, "the replay finished before the kill: not mid-recording"
        killed_ns = time.time_ns()
        rec.kill()
        rec.communicate(timeout=30)
    finally:
        for p in (rec, replay):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            try:
                p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    assert not (bag / "metadata.yaml").exists()

    info = _run("info", str(bag))
    assert info.returncode == 2 and "Traceback" not in info.stderr
    assert info.stderr.count("\n") == 1 and mcap_file.name in info.stderr and f"ukf_bag reindex {bag}" in info.stderr

    re = _run("reindex", str(bag))
    assert re.returncode == 0, re.stderr
    assert (bag / "metadata.yaml").is_file() and (bag / (mcap_file.name + ".orig")).is_file()
    a = _read_anyreader(bag)
    assert len(a) > 0
    if storage == "mcap":
        assert "cut off" in re.stdout and _read_mcap(bag) == a
    stamps = np.round([s for _, s in a], 6)
    np.testing.assert_array_equal(stamps, sent_t[:len(stamps)])        # a gap-free prefix, in order
    last_received_ns = a[-1][0]
    assert last_received_ns >= killed_ns - 1_000_000_000, (killed_ns - last_received_ns) * 1e-9
    info = _run("info", str(bag))
    assert info.returncode == 0 and f"{len(a):8d} msgs" in info.stdout


class _FullDisk:
    """A file object whose writes fail with ENOSPC (the rest goes to the real file)."""

    def __init__(self, f):
        self.f = f

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self.f, name)


class _FullDatabase:
    """An sqlite3 cursor whose inserts fail as on a full disk."""

    def __init__(self, cursor):
        self.cursor = cursor

    def execute(self, *args):
        raise sqlite3.OperationalError("database or disk is full")

    def __getattr__(self, name):
        return getattr(self.cursor, name)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_full_disk_stops_recording_with_one_line_and_no_false_metadata(ros_context, executor_with, tmp_path,
                                                                       storage):
    from rclpy.parameter import Parameter

    from ukf_orientation_node.ros.recorder import OrientationRecorder
    bag = tmp_path / "bag"
    rec = OrientationRecorder(context=ros_context, parameter_overrides=[
        Parameter("output", value=str(bag)), Parameter("storage", value=storage),
        Parameter("topics", value=["full_disk/imu"])])
    feeder = Node("full_disk_feeder", context=ros_context)
    pub = feeder.create_publisher(Imu, "full_disk/imu", QoSProfile(depth=1000, history=HistoryPolicy.KEEP_ALL))
    ex = executor_with(rec, feeder)

    def send(k0, n):
        for k in range(k0, k0 + n):
            pub.publish(raw_imu_message(1000.0 + 0.01 * k, "imu", np.zeros(3), np.array([k, 0.0, 0.0]),
                                        np.ones(3), np.ones(3)))
    assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, timeout=30)
    spin_until(ex, lambda: False, timeout=1.0)
    send(0, 100)
    assert spin_until(ex, lambda: rec.counts["/full_disk/imu"] == 100, timeout=30)
    rec.flush()                                    # these 100 are on disk
    if storage == "mcap":
        rec.writer.storage.bio = _FullDisk(rec.writer.storage.bio)
    else:
        rec.writer.storage.cursor = _FullDatabase(rec.writer.storage.cursor)
    send(100, 100)
    assert spin_until(ex, lambda: rec.failed is not None, timeout=30)
    rec.close()
    assert rec.done and "\n" not in rec.failed, rec.failed
    assert ("No space left on device" if storage == "mcap" else "disk is full") in rec.failed, rec.failed
    assert f"ukf_bag reindex {bag}" in rec.failed
    assert not (bag / "metadata.yaml").exists()            # nothing claims messages that are not there
    if storage == "mcap":
        from ukf_orientation_node.io.bags import reindex_bag
        done = reindex_bag(bag)
        assert not done.complete and done.counts == {"/full_disk/imu": 100} and done.damaged_chunks == 0
        got = [deserialize_message(raw, Imu).angular_velocity.x for raw in _raw_messages(bag)]
        assert got == [float(k) for k in range(100)]
    else:
        (db,) = bag.glob("*.db3")
        with sqlite3.connect(db) as conn:
            assert conn.execute("select count(*) from messages").fetchone()[0] == 100
        from ukf_orientation_node.io.bags import reindex_bag
        done = reindex_bag(bag)
        assert (done.counts, done.complete, done.kept_as.name) == ({"/full_disk/imu": 100}, True, db.name + ".orig")
        assert not db.with_name(db.name + "-journal").exists()
        got = [deserialize_message(raw, Imu).angular_velocity.x for raw in _raw_messages(bag)]
        assert got == [float(k) for k in range(100)]


def _raw_messages(bag: Path):
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as r:
        return [raw for _, _, raw in r.messages()]
