"""In-process node tests (no launch): replay -> filter -> probe in one executor, fresh context per test."""
from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import DEMO_DATA, spin_until

rclpy = pytest.importorskip("rclpy")
from ros_helpers import DEEP, Probe, msg_quaternion  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from imu_replay_node.common.errors import ParameterError  # noqa: E402
from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402
from imu_replay_node.ros.replay_node import ImuReplayNode  # noqa: E402
from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from imu_replay_node.sensor.calibration import load_calibration
from imu_replay_node.sensor.logs import load_dataset  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config  # noqa: E402
from ukf_orientation_node.offline.batch import run_log  # noqa: E402
from ukf_orientation_node.ros.filter_node import UkfOrientationNode  # noqa: E402



def _replay(ctx, **overrides):
    params = {"data_dir": str(DEMO_DATA), "dataset": "0", "rate": 0.0, "qos_depth": 10000,
              "wait_for_subscribers": 1, **overrides}
    return ImuReplayNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def _filter(ctx, **overrides):
    params = {"qos_depth": 10000, "input_reliability": "reliable", **overrides}
    return UkfOrientationNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])






def _t(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


@pytest.mark.timeout(360)
def test_replay_through_filter_equals_batch_sample_for_sample(ros_context, executor_with):
    replay, ukf, probe = _replay(ros_context), _filter(ros_context), Probe(ros_context)
    ex = executor_with(replay, ukf, probe)
    n = len(replay.imu_t)
    assert spin_until(ex, lambda: replay.done and len(probe.got["orientation"]) == n, timeout=120)
    imu, vicon = load_dataset(DEMO_DATA, 0)
    batch = run_log(imu, load_calibration(), load_filter_config())
    q_node = np.array([msg_quaternion(m.quaternion) for m in probe.got["orientation"]])
    assert np.abs(q_node - batch.output.q).max() < 1e-9
    # stamps are the log's times, in order
    t_node = np.array([_t(m.header) for m in probe.got["orientation"]])
    assert np.allclose(t_node, imu.t, atol=1e-6, rtol=0) and np.all(np.diff(t_node) > 0)
    # Vicon ground truth at Vicon's own stamps, dropouts skipped
    assert len(probe.got["vicon/orientation"]) == int(vicon.valid.sum()) == replay.published["vicon/orientation"]
    t_vic = np.array([_t(m.header) for m in probe.got["vicon/orientation"]])
    assert np.allclose(t_vic, vicon.t[vicon.valid], atol=1e-6, rtol=0)
    assert replay.published["imu/data_raw"] == n and ukf.counters["published"] == n


@pytest.mark.timeout(300)
def test_message_contents_frames_and_conventions(ros_context, executor_with):
    replay, ukf, probe = _replay(ros_context, frame_id="imu_test"), _filter(ros_context, position_variance=42.0), \
        Probe(ros_context)
    ex = executor_with(replay, ukf, probe)
    n = len(replay.imu_t)
    assert spin_until(ex, lambda: replay.done and min(len(probe.got[k]) for k in ("pose", "imu/data")) == n,
                      timeout=60)
    raw = probe.got["imu/data_raw"][0]
    assert raw.header.frame_id == "imu_test" and raw.orientation_covariance[0] == -1.0
    # specific force: about +g on z while the board starts level and static
    assert 9.3 < raw.linear_acceleration.z < 10.3 and abs(raw.linear_acceleration.x) < 1.0
    assert list(raw.angular_velocity_covariance) == pytest.approx(list(np.diag([1e-4] * 3).ravel()))
    out_imu, pose, ori = probe.got["imu/data"][10], probe.got["pose"][10], probe.got["orientation"][10]
    assert ori.header.frame_id == "odom" and pose.header.frame_id == "odom"
    assert out_imu.header.frame_id == "imu_test"
    assert _t(out_imu.header) == _t(ori.header) == _t(pose.header)
    q = msg_quaternion(out_imu.orientation)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and np.allclose(q, msg_quaternion(ori.quaternion))
    cov_world = np.array(out_imu.orientation_covariance).reshape(3, 3)
    assert np.allclose(cov_world, cov_world.T) and np.all(np.linalg.eigvalsh(cov_world) > 0)
    cov6 = np.array(pose.pose.covariance).reshape(6, 6)
    assert np.allclose(cov6[:3, :3], 42.0 * np.eye(3)) and np.allclose(cov6[3:, 3:], cov_world)
    assert np.allclose(cov6[:3, 3:], 0.0)
    assert pose.pose.pose.position.x == pose.pose.pose.position.y == pose.pose.pose.position.z == 0.0
    # covariance about world axes = R P_body R^T of the filter's (body-frame) covariance
    last = probe.got["imu/data"][-1]
    expected = quat.to_matrix(ukf.ukf.q) @ ukf.ukf.covariance[:3, :3] @ quat.to_matrix(ukf.ukf.q).T
    assert _t(last.header) == ukf.ukf.t
    assert np.allclose(np.array(last.orientation_covariance).reshape(3, 3), expected, rtol=1e-12, atol=1e-15)
    omega = np.array([last.angular_velocity.x, last.angular_velocity.y, last.angular_velocity.z])
    assert np.all(np.isfinite(omega))
    assert np.all(np.array(last.angular_velocity_covariance).reshape(3, 3).diagonal() > 0)


def _feed(probe, ex, samples, wait_for: int):
    for t, gyro, accel in samples:
        probe.raw_pub.publish(raw_imu_message(t, "imu_link", np.asarray(accel, float), np.asarray(gyro, float),
                                              np.ones(3), np.ones(3)))
    return spin_until(ex, lambda: len(probe.got["orientation"]) >= wait_for, timeout=120)


def _level(n: int, t0: float = 100.0, dt: float = 0.01):
    return [(t0 + k * dt, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)) for k in range(n)]


@pytest.mark.timeout(300)
def test_bad_messages_are_dropped_counted_and_publishing_goes_on(ros_context, executor_with):
    ukf, probe = _filter(ros_context), Probe(ros_context)
    ex = executor_with(ukf, probe)
    assert spin_until(ex, lambda: probe.raw_pub.get_subscription_count() >= 2, timeout=120)
    good = _level(5)
    bad = [(100.05, (math.nan, 0.0, 0.0), (0.0, 0.0, 9.81)), (100.06, (0.0, 0.0, 0.0), (0.0, math.inf, 9.81)),
           (100.04, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81)),          # the previous stamp again: placed by receive time
           (100.035, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))]         # a little older: dropped
    assert _feed(probe, ex, good + bad + _level(5, t0=100.07), wait_for=11)
    assert spin_until(ex, lambda: ukf.counters["received"] == 14, timeout=120)
    st = ukf.ukf.status
    assert (st.dropped_nonfinite, st.stamps_not_advancing, st.dropped_out_of_order) == (2, 1, 1)
    assert ukf.counters["published"] == 11 and len(probe.got["orientation"]) == 11
    assert np.all(np.isfinite(ukf.ukf.q)) and np.all(np.linalg.eigvalsh(ukf.ukf.covariance) > 0)


@pytest.mark.timeout(300)
def test_backwards_stamp_restarts_the_filter(ros_context, executor_with):
    """A looped replay (stamps 100 s back) restarts the filter at once; stamps a little older than
    the last (neighbours swapped) are dropped, not taken for a restart."""
    ukf, probe = _filter(ros_context), Probe(ros_context)
    ex = executor_with(ukf, probe)
    assert spin_until(ex, lambda: probe.raw_pub.get_subscription_count() >= 2, timeout=120)
    assert _feed(probe, ex, _level(10, t0=200.0) + _level(3, t0=100.0), wait_for=13)
    assert ukf.ukf.status.time_jump_resets == 1
    assert ukf.ukf.t == pytest.approx(100.02)
    assert _feed(probe, ex, _level(2, t0=100.0), wait_for=13)
    assert spin_until(ex, lambda: ukf.counters["received"] == 15, timeout=120)
    assert ukf.ukf.status.dropped_out_of_order == 2 and ukf.ukf.status.time_jump_resets == 1


@pytest.mark.timeout(300)
def test_parameters_validated_runtime_changes_and_read_only(ros_context, executor_with):
    ukf = _filter(ros_context)
    old = ukf.get_parameter("measurement_noise").value
    bad = ukf.set_parameters([Parameter("measurement_noise", value=[1.0, 1.0, -1.0, 0.1, 0.1, 0.1])])[0]
    assert not bad.successful and "measurement_noise" in bad.reason
    assert list(ukf.get_parameter("measurement_noise").value) == list(old)
    short = ukf.set_parameters([Parameter("process_noise", value=[1.0, 2.0])])[0]
    assert not short.successful and "process_noise" in short.reason
    wrong_type = ukf.set_parameters([Parameter("gravity", value="strong")])[0]
    assert not wrong_type.successful
    out_of_range = ukf.set_parameters([Parameter("mean_max_iterations", value=0)])[0]
    assert not out_of_range.successful
    new = [2.0, 2.0, 2.0, 0.02, 0.02, 0.02]
    assert ukf.set_parameters([Parameter("measurement_noise", value=new)])[0].successful
    assert ukf.ukf.config.measurement_noise == tuple(new)      # applies from the next sample
    ro = ukf.set_parameters([Parameter("world_frame", value="map")])[0]
    assert not ro.successful and ukf.get_parameter("world_frame").value == "enu"
    with pytest.raises(ParameterError, match="parameter 'initial_covariance': element 2"):
        _filter(ros_context, initial_covariance=[0.1, 0.1, 0.0, 0.1, 0.1, 0.1])
    ukf.destroy_node()


def test_parameter_ranges_are_the_tables(ros_context):
    """One table (parameters.PARAMETERS): the descriptors show it and both ends of each range hold."""
    from ukf_orientation_node.core.parameters import PARAMETERS
    ukf = _filter(ros_context)
    try:
        for name, spec in PARAMETERS.items():
            desc = ukf.describe_parameter(name)
            assert spec.description in desc.description and desc.read_only == (not spec.runtime), name
            assert ("restart the node" in desc.additional_constraints) == (not spec.runtime), name
            if spec.low is None or not spec.runtime:
                continue
            kept = ukf.get_parameter(name).value
            if spec.kind == "int":
                assert (desc.integer_range[0].from_value, desc.integer_range[0].to_value) == (spec.low, spec.high)
                assert not ukf.set_parameters([Parameter(name, value=int(spec.high) + 1)])[0].successful
                continue
            for value, ok in ((spec.high, True), (spec.high * 1.5 + 1.0, False), (spec.low, spec.low_inclusive),
                              (math.inf, spec.inf_allowed)):
                value = [float(value)] * len(spec.default) if spec.kind == "diagonal" else float(value)
                if name == "mag_soft_iron":     # a matrix: the end of the range on its diagonal (invertible)
                    value = [v if i % 4 == 0 else 0.0 for i, v in enumerate(value)]
                res = ukf.set_parameters([Parameter(name, value=value)])[0]
                assert res.successful == ok, (name, value, res.reason)
                if not ok:
                    assert name in res.reason and list(np.atleast_1d(ukf.get_parameter(name).value)) == \
                        list(np.atleast_1d(kept))
                ukf.set_parameters([Parameter(name, value=kept)])
    finally:
        ukf.destroy_node()


def test_integers_are_accepted_for_floats_and_unknown_overrides_refused(ros_context):
    ukf = _filter(ros_context, gravity=10, measurement_noise=[5, 5, 5, 1, 1, 1])
    try:
        assert ukf.ukf.config.gravity == 10.0 and ukf.ukf.config.measurement_noise == (5.0, 5.0, 5.0, 1.0, 1.0, 1.0)
        assert ukf.set_parameters([Parameter("max_dt", value=1)])[0].successful and ukf.ukf.config.max_dt == 1.0
    finally:
        ukf.destroy_node()
    with pytest.raises(ParameterError, match="proces_noise"):
        _filter(ros_context, proces_noise=[1.0] * 6)


@pytest.mark.timeout(300)
def test_reset_service(ros_context, executor_with):
    ukf, probe = _filter(ros_context), Probe(ros_context)
    client = probe.create_client(Trigger, "/ukf_orientation_node/reset")
    ex = executor_with(ukf, probe)
    assert spin_until(ex, lambda: probe.raw_pub.get_subscription_count() >= 2, timeout=120)
    tilted = [(10.0 + 0.01 * k, (0.5, 0.0, 0.0), (0.0, 4.0, 9.0)) for k in range(20)]
    assert _feed(probe, ex, tilted, wait_for=20)
    assert ukf.ukf.initialized
    assert client.wait_for_service(timeout_sec=120)
    future = client.call_async(Trigger.Request())
    assert spin_until(ex, future.done, timeout=120)
    assert future.result().success and ukf.counters["resets"] == 1 and not ukf.ukf.initialized
    assert _feed(probe, ex, _level(1, t0=11.0), wait_for=21)
    # re-initialised from the (level) accelerometer of the next message
    assert quat.angle(ukf.ukf.q) < 1e-6


@pytest.mark.timeout(300)
def test_replay_rejects_bad_inputs(ros_context, tmp_path):
    from imu_replay_node.common.errors import LogFormatError, ParameterError
    with pytest.raises(LogFormatError, match="imuRaw7.mat"):
        _replay(ros_context, dataset="7")
    with pytest.raises(ParameterError, match="imu_file"):
        ImuReplayNode(context=ros_context)
    with pytest.raises(ParameterError, match="gyro_sensitivity"):
        _replay(ros_context, gyro_sensitivity=[1.0, 0.0, 1.0])


@pytest.mark.timeout(300)
def test_replay_loop_stamp_now_and_clock(ros_context, executor_with, tmp_path):
    import time as _time

    import scipy.io
    from rosgraph_msgs.msg import Clock
    # a short log: the first 50 samples of the demo log, no Vicon
    imu = scipy.io.loadmat(str(DEMO_DATA / "imu" / "imuRaw0.mat"))
    short = tmp_path / "imuRaw5.mat"
    scipy.io.savemat(short, {"vals": imu["vals"][:, :50], "ts": imu["ts"][:, :50]})
    wall_start = _time.time()
    replay = ImuReplayNode(context=ros_context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {"imu_file": str(short), "rate": 0.0, "loop": True, "stamp_now": True,
                                           "publish_clock": True, "wait_for_subscribers": 1}.items()])
    probe = Probe(ros_context)
    clock = []
    probe.create_subscription(Clock, "/clock", clock.append, DEEP)
    ex = executor_with(replay, probe)
    assert spin_until(ex, lambda: len(probe.got["imu/data_raw"]) >= 120 and replay.loops >= 2, timeout=120)
    assert not replay.done and replay.published["vicon/orientation"] == 0
    t = np.array([_t(m.header) for m in probe.got["imu/data_raw"]])
    # stamped from "now" on, and each loop starts the log again (stamps go back once per loop)
    assert abs(t[0] - wall_start) < 5.0
    assert np.count_nonzero(np.diff(t) < 0) >= 1 and np.allclose(t[50] - t[0], 0.0, atol=1e-6)
    # /clock carries the same log time, published before each message
    clock_t = np.array([m.clock.sec + 1e-9 * m.clock.nanosec for m in clock])
    assert len(clock_t) >= 100 and np.isin(np.round(t[:50], 6), np.round(clock_t, 6)).all()


def test_filled_again_output_messages_equal_fresh_ones():
    """The node fills its three output messages again for every input (``out=``): nothing of the
    previous estimate or input may remain, and nothing may be shared with an input message."""
    from ukf_orientation_node.io.messages import filter_messages
    rng = np.random.default_rng(2)
    out = None
    inputs = [raw_imu_message(10.0 + k, "imu_link", rng.normal(size=3), rng.normal(size=3), [0.1] * 3, [0.2] * 3)
              for k in range(3)]
    for k, imu_in in enumerate(inputs + [None]):
        header = (imu_in or inputs[0]).header
        q = quat.normalize(rng.normal(size=4))
        omega, a = rng.normal(size=3), rng.normal(size=(6, 6))
        cov = a @ a.T + np.eye(6)
        fresh = filter_messages(header, q, omega, cov, imu_in, "world", 4.0)
        out = filter_messages(header, q, omega, cov, imu_in, "world", 4.0, out=out)
        assert out == fresh, k
    assert inputs[-1].linear_acceleration.x != 0.0      # the None call did not zero the last input
