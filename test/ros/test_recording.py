"""rosbag2 recording: the lossless pipeline (replay -> filter -> recorder), independent readers, the
batch-to-bag writer, signals, SIGKILL, never overwriting."""
from __future__ import annotations
import os
import signal
import subprocess
import time
from pathlib import Path
import numpy as np
import pytest
from helpers import DEMO_DATA, REAL_DATA, REPO, console_script, spin_until
rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402
from imu_replay_node.sensor.logs import load_dataset  # noqa: E402
from ukf_orientation_node.io.bag_reader import bag_info  # noqa: E402
from ukf_orientation_node.io.bags import write_batch_bag  # noqa: E402
from ukf_orientation_node.offline.bag_tool import evaluate_bag  # noqa: E402
from ukf_orientation_node.offline.batch import evaluate, run_log  # noqa: E402
from imu_replay_node.sensor.calibration import load_calibration
from ukf_orientation_node.core.profiles import load_filter_config  # noqa: E402
from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402


TOPICS = ["/imu/data_raw", "/orientation", "/imu/data", "/pose", "/vicon/orientation"]


DATA_DIR, DATASET = (REAL_DATA, "1") if REAL_DATA.exists() else (DEMO_DATA, "0")


def _proc(name, *ros_args):
    return subprocess.Popen(console_script(name) + ["--ros-args", *ros_args], env=os.environ.copy(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc, sig=signal.SIGINT, timeout=30):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


def _read(bag: Path):
    """{topic: [(bag_time_ns, rosbags message)]} via rosbags' AnyReader."""
    from rosbags.highlevel import AnyReader
    out = {}
    with AnyReader([bag]) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
    return out


def _stamp(m) -> float:
    return m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec


@pytest.fixture(scope="module")
def pipeline_bag(tmp_path_factory):
    """A whole log replayed at 20x real time through filter and recorder (separate processes), the
    lossless pipeline's QoS (config/replay_pipeline.yaml) on replay and filter."""
    bag = tmp_path_factory.mktemp("pipeline") / "bag"
    pipeline = str(REPO / "config/replay_pipeline.yaml")
    recorder = _proc("orientation_recorder", "-p", f"output:={bag}", "-p", "stop_after_idle:=3.0")
    filt = _proc("ukf_orientation_node", "--params-file", str(REPO / "config/ukf.yaml"),
                 "--params-file", pipeline)
    try:
        # wait until the recorder has subscribed to the filter's outputs
        import rclpy as r
        from rclpy.context import Context
        ctx = Context()
        r.init(context=ctx)
        probe = Node("graph_probe", context=ctx)
        deadline = time.monotonic() + 600       # a safety net: the nodes log 'ready' long before
        while time.monotonic() < deadline and min(probe.count_subscribers(t) for t in TOPICS[1:4]) < 1:
            if filt.poll() is not None or recorder.poll() is not None:
                break
            time.sleep(0.1)
        ready = min(probe.count_subscribers(t) for t in TOPICS[1:4]) >= 1
        probe.destroy_node()
        r.try_shutdown(context=ctx)
        if not ready:
            pytest.fail("filter and recorder did not become ready: " + _finish(filt) + _finish(recorder))
        replay = _proc("imu_replay_node", "--params-file", str(REPO / "config/calibration.yaml"),
                       "--params-file", pipeline, "-p", f"data_dir:={DATA_DIR}", "-p", f"dataset:={DATASET}",
                       "-p", "rate:=20.0", "-p", "wait_for_subscribers:=2")
        replay_out = replay.communicate(timeout=600)[0]
        recorder_out = recorder.communicate(timeout=300)[0]
    finally:
        filt_out = _finish(filt)
        for p in (recorder, filt):
            if p.poll() is None:
                p.kill()
    return bag, replay_out, recorder_out, filt_out, recorder.returncode


def _recorder_with_feed(ros_context, executor_with, bag: Path, n: int, storage: str = "mcap"):
    rec = _proc("orientation_recorder", "-p", f"output:={bag}", "-p", "topics:=['imu/data_raw']",
                "-p", f"storage:={storage}")
    probe = Node("feeder", context=ros_context)
    # transient_local: the recorder (which copies the offered durability) also gets what was sent
    # before its side of discovery completed, so no wait for that is needed
    pub = probe.create_publisher(Imu, "imu/data_raw", QoSProfile(depth=n, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    ex = executor_with(probe)
    assert spin_until(ex, lambda: pub.get_subscription_count() >= 1, timeout=300), "recorder did not subscribe"
    sent = []
    for k in range(n):
        msg = raw_imu_message(1000.0 + 0.001 * k, "imu_link", np.array([0.0, 0.0, 9.81]),
                              np.array([k * 1e-3, 0.0, 0.0]), np.ones(3), np.ones(3))
        pub.publish(msg)
        sent.append(msg)
    return rec, ex, sent, pub


def _delivered(pub) -> bool:
    """True once every subscriber acknowledged everything published (reliable QoS), within minutes."""
    from rclpy.duration import Duration
    return pub.wait_for_all_acked(Duration(seconds=300))


@pytest.mark.timeout(900)
def test_pipeline_bag_is_lossless_and_in_order(pipeline_bag):
    bag, replay_out, recorder_out, filt_out, code = pipeline_bag
    assert code == 0, recorder_out
    imu, vicon = load_dataset(DATA_DIR, DATASET)
    msgs = _read(bag)
    n_imu, n_vicon = len(imu), int(vicon.valid.sum())
    assert f"'imu/data_raw': {n_imu}" in replay_out and f"'vicon/orientation': {n_vicon}" in replay_out
    assert f"'published': {n_imu}" in filt_out
    counts = {t: len(msgs.get(t, [])) for t in TOPICS}
    assert counts == {"/imu/data_raw": n_imu, "/orientation": n_imu, "/imu/data": n_imu, "/pose": n_imu,
                      "/vicon/orientation": n_vicon}
    for topic in TOPICS:
        stamps = np.array([_stamp(m) for _, m in msgs[topic]])
        assert np.all(np.diff(stamps) > 0), topic                       # in publication order
        assert np.all(np.diff([t for t, _ in msgs[topic]]) >= 0), topic  # bag times = receive times
    assert f"/orientation {n_imu}" in recorder_out


@pytest.mark.timeout(900)
def test_bag_values_equal_batch_with_rosbags_and_mcap_readers(pipeline_bag, tmp_path):
    bag = pipeline_bag[0]
    imu, vicon = load_dataset(DATA_DIR, DATASET)
    batch = run_log(imu, load_calibration(), load_filter_config())
    msgs = _read(bag)
    q_bag = np.array([[m.quaternion.w, m.quaternion.x, m.quaternion.y, m.quaternion.z]
                      for _, m in msgs["/orientation"]])
    assert np.abs(q_bag - batch.output.q).max() < 1e-9
    # the independent reader (mcap + mcap-ros2-support) decodes the same values
    make_reader = pytest.importorskip("mcap.reader", reason="the mcap package (pip) is not installed").make_reader
    DecoderFactory = pytest.importorskip("mcap_ros2.decoder", reason="no mcap-ros2-support").DecoderFactory
    mcap_files = list(bag.glob("*.mcap"))
    assert len(mcap_files) == 1
    with mcap_files[0].open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        q_mcap = np.array([[m.quaternion.w, m.quaternion.x, m.quaternion.y, m.quaternion.z]
                           for _, _, _, m in reader.iter_decoded_messages(topics=["/orientation"])])
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
    assert np.array_equal(q_mcap, q_bag)
    assert "offered_qos_profiles" in channels["/orientation"].metadata
    # ukf_batch --bag writes the same topics with the same message contents, no DDS
    batch_bag = tmp_path / "batch_bag"
    counts = write_batch_bag(batch_bag, batch.output, batch.accel, batch.gyro, vicon=vicon)
    bmsgs = _read(batch_bag)
    assert counts == {t: len(msgs[t]) for t in TOPICS}
    for topic, field in (("/imu/data", "orientation_covariance"), ("/pose", None), ("/imu/data_raw", None)):
        for (_, a), (_, b) in zip(msgs[topic][::97], bmsgs[topic][::97]):
            if field:
                assert np.allclose(getattr(a, field), getattr(b, field), rtol=1e-9, atol=1e-15)
            if topic == "/pose":
                assert np.allclose(a.pose.covariance, b.pose.covariance, rtol=1e-9, atol=1e-15)
            if topic == "/imu/data_raw":
                assert a.linear_acceleration.z == b.linear_acceleration.z
            assert a.header.frame_id == b.header.frame_id and _stamp(a) == _stamp(b)
    # grading from either bag equals grading the batch result directly
    direct = evaluate(batch, vicon)[0]
    from_bag = evaluate_bag(bag)[0]
    assert from_bag.rotation_rmse == pytest.approx(direct.rotation_rmse, abs=0.05)
    assert evaluate_bag(batch_bag)[0].rotation_rmse == pytest.approx(direct.rotation_rmse, abs=0.05)
    info = bag_info(bag)
    assert "/orientation" in info and str(len(imu)) in info and "geometry_msgs/msg/QuaternionStamped" in info


@pytest.mark.timeout(360)
@pytest.mark.parametrize("sig,storage", [(signal.SIGINT, "mcap"), (signal.SIGTERM, "mcap"),
                                         (signal.SIGTERM, "sqlite3")])
def test_recorder_closes_bag_cleanly_on_signals(ros_context, executor_with, tmp_path, sig, storage):
    bag = tmp_path / "bag"
    rec, ex, sent, pub = _recorder_with_feed(ros_context, executor_with, bag, 500, storage)
    assert _delivered(pub)
    out = _finish(rec, sig)
    assert rec.returncode == 0, out
    assert (bag / "metadata.yaml").is_file()
    msgs = _read(bag)["/imu/data_raw"]
    assert len(msgs) == 500 and "/imu/data_raw 500" in out
    assert [m.angular_velocity.x for _, m in msgs] == [s.angular_velocity.x for s in sent]
    import yaml
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == storage
    qos = meta["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"]
    assert qos and qos[0]["reliability"] == "reliable"


@pytest.mark.timeout(360)
def test_sigkill_with_mcap_keeps_the_completed_chunks(ros_context, executor_with, tmp_path):
    """Documented behaviour: SIGKILL leaves no metadata.yaml; the .mcap is truncated and its
    completed chunks (a prefix of the recording) are readable with mcap's StreamReader."""
    bag = tmp_path / "bag"
    n = 20000
    rec, ex, sent, pub = _recorder_with_feed(ros_context, executor_with, bag, n)
    assert _delivered(pub)
    rec.kill()
    rec.communicate(timeout=120)
    assert not (bag / "metadata.yaml").exists()
    Message = pytest.importorskip("mcap.records", reason="the mcap package (pip) is not installed").Message
    StreamReader = pytest.importorskip("mcap.stream_reader").StreamReader
    (mcap_file,) = bag.glob("*.mcap")
    recovered = []
    try:
        with mcap_file.open("rb") as f:
            for record in StreamReader(f).records:
                if isinstance(record, Message):
                    recovered.append(deserialize_message(record.data, Imu))
    except Exception:  # noqa: BLE001 - the truncated tail ends the stream
        pass
    assert 0 < len(recovered) <= n      # the recorder flushes its open chunk every 0.5 s: usually all of them
    assert [m.angular_velocity.x for m in recovered] == [s.angular_velocity.x for s in sent[:len(recovered)]]


@pytest.mark.timeout(300)
def test_recorder_never_overwrites(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "keep.txt").write_text("recorded earlier")
    proc = subprocess.run(console_script("orientation_recorder") + ["--ros-args", "-p", f"output:={bag}"],
                          env=os.environ.copy(), capture_output=True, text=True, timeout=45)
    assert proc.returncode == 2 and "already exists" in proc.stderr
    assert (bag / "keep.txt").read_text() == "recorded earlier" and len(list(bag.iterdir())) == 1
