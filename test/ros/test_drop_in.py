"""The filter node as a drop-in behind a robot's IMU driver (in place of imu_filter_madgwick): world
conventions and REP 105 frames, tf, debug topics, shared and imu_tools parameter files, drivers with
zero stamps, live QoS with ``qos_overrides``, and a visible wait for data."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from helpers import spin_until

rclpy = pytest.importorskip("rclpy")
from ros_helpers import DEEP, Probe, msg_quaternion  # noqa: E402
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from imu_replay_node.common.errors import ParameterError  # noqa: E402
from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402
from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from ukf_orientation_node.ros.filter_node import UkfOrientationNode  # noqa: E402

LEVEL = (np.array([0.0, 0.0, 9.81]), np.zeros(3), np.ones(3), np.ones(3))

#: imu_filter_madgwick's shipped config/imu_filter.yaml, its section renamed to this node.
MADGWICK = """ukf_orientation_node:
  ros__parameters:
    stateless: false
    use_mag: true
    publish_tf: true
    reverse_tf: false
    fixed_frame: "odom"
    constant_dt: 0.0
    publish_debug_topics: false
    world_frame: "enu"
    gain: 0.1
    zeta: 0.0
    mag_bias_x: 0.0
    mag_bias_y: 0.0
    mag_bias_z: 0.0
    orientation_stddev: 0.0
"""


def _filter(ctx, params_file=None, **overrides):
    kwargs = {"cli_args": ["--ros-args", "--params-file", str(params_file)]} if params_file else {}
    return UkfOrientationNode([str(params_file)] if params_file else [], context=ctx,
                              parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()], **kwargs)


def _level_until(ex, probe, answered, t0: float = 10.0, dt: float = 0.005, pause: float = 0.0, tries: int = 4000):
    """Publish level samples until ``answered()`` (discovery completes a little after ours)."""
    for k in range(tries):
        probe.raw_pub.publish(raw_imu_message(t0 + dt * k, "imu_link", *LEVEL))
        if pause:
            time.sleep(pause)
        if spin_until(ex, answered, timeout=0.05):
            return True
    return False


@pytest.mark.parametrize("world, up", [("enu", 1.0), ("ned", -1.0), ("nwu", 1.0)])
def test_a_level_board_reads_world_z_up_in_enu_and_down_in_ned(ros_context, executor_with, world, up):
    ukf, probe = _filter(ros_context, world_frame=world), Probe(ros_context)
    ex = executor_with(ukf, probe)
    assert _level_until(ex, probe, lambda: len(probe.got["imu/data"]) >= 20)
    for msg_q in (probe.got["orientation"][-1].quaternion, probe.got["imu/data"][-1].orientation,
                  probe.got["pose"][-1].pose.pose.orientation):
        body_z = quat.to_matrix(msg_quaternion(msg_q))[:, 2]
        np.testing.assert_allclose(body_z, [0.0, 0.0, up], atol=0.02)
    cov = np.array(probe.got["imu/data"][-1].orientation_covariance).reshape(3, 3)
    q = msg_quaternion(probe.got["imu/data"][-1].orientation)      # about the convention's own axes
    r = quat.to_matrix(q)
    np.testing.assert_allclose(cov, r @ ukf.ukf.covariance[:3, :3] @ r.T, rtol=1e-9, atol=1e-15)
    assert probe.got["orientation"][-1].header.frame_id == "odom"       # REP 105, as imu_tools


def test_a_frame_id_given_to_world_frame_is_refused_naming_fixed_frame(ros_context):
    with pytest.raises(ParameterError, match=r"world_frame.*\['enu', 'ned', 'nwu'\].*'map'.*fixed_frame"):
        _filter(ros_context, world_frame="map")


def test_publish_tf_without_tf2_says_so_and_goes_on(ros_context, executor_with, capfd):
    try:
        import tf2_ros  # noqa: F401
        pytest.skip("tf2_ros is installed here: the broadcast test covers it")
    except ImportError:
        pass
    ukf, probe = _filter(ros_context, publish_tf=True), Probe(ros_context)
    assert ukf.tf is None
    ex = executor_with(ukf, probe)
    assert _level_until(ex, probe, lambda: len(probe.got["orientation"]) >= 5)
    err = capfd.readouterr().err
    assert err.count("publish_tf needs tf2_ros") == 1


def test_publish_tf_broadcasts_fixed_to_imu_and_the_reverse(ros_context, executor_with):
    pytest.importorskip("tf2_ros", reason="tf2_ros is not installed (the pip wheels have none; every ROS machine has)")
    from tf2_msgs.msg import TFMessage
    for reverse in (False, True):
        ukf, probe = _filter(ros_context, publish_tf=True, reverse_tf=reverse), Probe(ros_context)
        got: list = []
        probe.create_subscription(TFMessage, "/tf", got.append, DEEP)
        ex = executor_with(ukf, probe)
        assert _level_until(ex, probe, lambda got=got: len(got) >= 5)
        tf = got[-1].transforms[0]
        frames = ("imu_link", "odom") if reverse else ("odom", "imu_link")
        assert (tf.header.frame_id, tf.child_frame_id) == frames


def test_an_input_without_a_frame_id_sends_no_tf_and_says_so(ros_context, capfd):
    """tf2 refuses a transform to an unnamed frame: such inputs get their orientation, no tf."""
    from imu_replay_node.ros.messages import raw_imu_message
    ukf = _filter(ros_context)
    sent: list = []
    ukf.tf = type("Broadcaster", (), {"sendTransform": lambda self, msg: sent.append(msg)})()   # no tf2_ros here
    var = np.full(3, 1e-3)
    for k, frame in enumerate(["imu_link", "", "", "imu_link"]):
        ukf._on_imu(raw_imu_message(10.0 + 0.01 * k, frame, np.array([0.0, 0.0, 9.81]), np.zeros(3), var, var))
    assert [m.child_frame_id for m in sent] == ["imu_link", "imu_link"]
    assert ukf.counters["published"] == 4
    assert capfd.readouterr().err.count("frame_id is empty: no tf is sent") == 1
    ukf.destroy_node()


def test_debug_topics_are_imu_tools_roll_pitch_yaw(ros_context, executor_with):
    ukf, probe = _filter(ros_context, publish_debug_topics=True), Probe(ros_context)
    rpy, raw = [], []
    probe.create_subscription(Vector3Stamped, "imu/rpy/filtered", rpy.append, DEEP)
    probe.create_subscription(Vector3Stamped, "imu/rpy/raw", raw.append, DEEP)
    ex = executor_with(ukf, probe)
    assert _level_until(ex, probe, lambda: len(rpy) >= 5 and len(raw) >= 5)
    v = rpy[-1].vector
    np.testing.assert_allclose([v.x, v.y, v.z], quat.to_euler_zyx(msg_quaternion(probe.got["orientation"][-1]
                                                                                .quaternion)), atol=1e-9)
    assert abs(raw[-1].vector.x) < 1e-9 and abs(raw[-1].vector.y) < 1e-9 and rpy[-1].header.frame_id == "imu_link"


def test_a_shared_parameters_file_with_keys_for_the_driver(ros_context, tmp_path, capfd):
    """The usual one file for driver and filter: the ``/**`` keys that are not this node's are
    ignored with one info line naming them; an unknown key in its own section stays an error."""
    shared = tmp_path / "robot.yaml"
    shared.write_text("/**:\n  ros__parameters:\n    frame_id: imu_link\n    rate_hz: 200\n    use_mag: false\n"
                      "ukf_orientation_node:\n  ros__parameters:\n    fixed_frame: base_odom\n")
    ukf = _filter(ros_context, shared)
    try:
        assert ukf.fixed_frame == "base_odom"
        err = capfd.readouterr().err
        assert "ignoring frame_id, rate_hz: not parameters of ukf_orientation_node" in err
    finally:
        ukf.destroy_node()
    typo = tmp_path / "typo.yaml"
    typo.write_text("/**:\n  ros__parameters:\n    frame_id: imu_link\nukf_orientation_node:\n  ros__parameters:\n"
                    "    proces_noise: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\n")
    with pytest.raises(ParameterError, match="unknown parameter 'proces_noise' of ukf_orientation_node; "
                                             "did you mean 'process_noise'"):
        _filter(ros_context, typo)


def test_imu_filter_madgwick_file_refuses_the_keys_without_a_meaning_here(ros_context, tmp_path):
    f = tmp_path / "imu_filter.yaml"
    f.write_text(MADGWICK)
    with pytest.raises(ParameterError) as info:
        _filter(ros_context, f)
    line = str(info.value)
    assert "\n" not in line
    for key, instead in (("gain", "measurement_noise"), ("zeta", "gyro_bias_noise"), ("stateless", "integrates"),
                         ("orientation_stddev", "covariance")):
        assert f"parameter '{key}' has no meaning in ukf_orientation_node: " in line and instead in line, key


def test_imu_filter_madgwick_file_keys_with_a_meaning_are_taken(ros_context, tmp_path):
    text = "".join(ln + "\n" for ln in MADGWICK.splitlines()
                   if not any(k in ln for k in ("gain", "zeta", "stateless", "orientation_stddev")))
    f = tmp_path / "imu_filter.yaml"
    f.write_text(text.replace("mag_bias_x: 0.0", "mag_bias_x: 2.0e-6").replace("constant_dt: 0.0",
                                                                              "constant_dt: 0.005"))
    ukf = _filter(ros_context, f)
    try:
        cfg = ukf.ukf.config
        assert ukf._use_mag and ukf.fixed_frame == "odom" and ukf.world_frame == "enu"
        assert cfg.constant_dt == 0.005 and cfg.mag_hard_iron == (2.0e-6, 0.0, 0.0)
        assert ukf.get_parameter("publish_tf").value is True
    finally:
        ukf.destroy_node()
    with pytest.raises(ParameterError, match="mag_bias_x/y/z' and 'mag_hard_iron' both given"):
        _filter(ros_context, mag_bias_y=1e-6, mag_hard_iron=[1e-6, 0.0, 0.0])


def test_a_driver_with_all_zero_stamps_gets_an_orientation_for_every_message(ros_context, executor_with, capfd):
    """A driver that stamps every message 0 at 200 Hz: (nearly) every message filtered, placed by
    its receive time, with one warning line and the count on /diagnostics."""
    ukf, probe = _filter(ros_context), Probe(ros_context)
    ex = executor_with(ukf, probe)
    assert _level_until(ex, probe, lambda: len(probe.got["orientation"]) >= 1, t0=0.0, dt=0.0, pause=0.005)
    start = ukf.counters["received"]
    gyro = np.array([0.0, 0.0, 0.5])
    for _ in range(400):
        probe.raw_pub.publish(raw_imu_message(0.0, "imu_link", LEVEL[0], gyro, np.ones(3), np.ones(3)))
        time.sleep(0.005)
        ex.spin_once(timeout_sec=0)
    assert spin_until(ex, lambda: ukf.counters["received"] >= start + 400, timeout=60)
    used = ukf.counters["published"]
    assert used >= 0.95 * ukf.counters["received"], ukf.counters
    assert ukf.ukf.status.stamps_not_advancing >= 0.95 * (ukf.counters["received"] - 1)
    err = capfd.readouterr().err
    assert err.count("stamps not advancing") == 1, err
    assert 0.5 < quat.to_euler_zyx(ukf.ukf.q)[2] < 1.5          # 0.5 rad/s for about 2 s: integrated


def test_ned_style_axes_get_one_warning(ros_context, capfd):
    """A level IMU reading z = -g (NED-style body axes): one warning that names REP 145 and the fix;
    the node goes on filtering (issue 27, item 13)."""
    ukf = _filter(ros_context)
    try:
        for k in range(5):
            ukf._on_imu(raw_imu_message(1.0 + 0.01 * k, "imu_link", -LEVEL[0], np.zeros(3), np.ones(3), np.ones(3)))
        assert ukf.counters["published"] == 5
        err = capfd.readouterr().err
        assert err.count("NED-style") == 1 and "REP 145" in err, err
    finally:
        ukf.destroy_node()


def test_outputs_are_live_by_default_and_qos_overrides_apply(ros_context):
    ukf = _filter(ros_context)
    try:
        qos = ukf.pub_orientation.qos_profile
        assert (qos.history, qos.depth, qos.reliability) == (HistoryPolicy.KEEP_LAST, 100, ReliabilityPolicy.RELIABLE)
        assert ukf.sub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    finally:
        ukf.destroy_node()
    ukf = _filter(ros_context, **{"qos_overrides./orientation.publisher.reliability": "best_effort",
                                  "qos_overrides./imu/data_raw.subscription.depth": 7})
    try:
        assert ukf.pub_orientation.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        (info,) = ukf.get_publishers_info_by_topic("/orientation")       # what DDS offers
        assert info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert ukf.sub.qos_profile.depth == 7
        assert ukf.pub_imu.qos_profile.reliability == ReliabilityPolicy.RELIABLE      # only the one overridden
    finally:
        ukf.destroy_node()


def test_no_input_is_one_warning_naming_the_topic_and_its_qos(ros_context, executor_with, capfd):
    ukf = _filter(ros_context, no_input_warning=0.3, use_mag=True)
    other = Node("quiet", context=ros_context)
    ex = executor_with(ukf, other)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    err = capfd.readouterr().err
    assert err.count("no message on /imu/data_raw yet (subscribed best_effort keep_last depth 100)") == 1, err
    assert err.count("no message on /imu/mag yet") == 1 and "-r imu/data_raw:=" in err


def test_the_no_input_warning_of_a_remapped_node_gives_the_rule_that_remaps_it(ros_context, executor_with, capfd):
    """Remapped to a driver topic that stays silent, the warning names the topic it listens on and
    the remap rule of the node's own name (a rule of the resolved name would match nothing)."""
    ukf = UkfOrientationNode(context=ros_context, cli_args=["--ros-args", "-r", "imu/data_raw:=/my_driver/imu/data"],
                             parameter_overrides=[Parameter("no_input_warning", value=0.3)])
    ex = executor_with(ukf)
    err = []

    def warned() -> bool:
        err.append(capfd.readouterr().err)
        return "no message on" in "".join(err)
    assert spin_until(ex, warned, timeout=120)
    line = next(ln for ln in "".join(err).splitlines() if "no message on" in ln)
    assert "no message on /my_driver/imu/data yet" in line, line
    assert "-r imu/data_raw:=<driver topic>" in line and "-r my_driver" not in line, line


def test_a_slow_keep_all_subscriber_does_not_starve_a_healthy_one(ros_context, executor_with):
    """The measurement of the issue, scaled down (a 20 s run at 1 kHz is benchmarks/slow_subscriber.py):
    with the default keep_last outputs a reliable keep_all subscriber that takes 50 ms per message
    loses only its own old messages; the healthy subscriber and the input lose nothing here."""
    ukf, probe = _filter(ros_context), Probe(ros_context)
    slow_node = Node("slow", context=ros_context)
    slow = []

    def crawl(msg):
        slow.append(msg)
        time.sleep(0.05)
    slow_qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    slow_node.create_subscription(QuaternionStamped, "orientation", crawl, slow_qos)
    ex = executor_with(ukf, probe)
    slow_ex = SingleThreadedExecutor(context=ros_context)
    slow_ex.add_node(slow_node)
    stop = threading.Event()

    def spin_slow() -> None:
        while not stop.is_set():
            slow_ex.spin_once(timeout_sec=0.05)
    thread = threading.Thread(target=spin_slow)
    thread.start()
    try:
        assert _level_until(ex, probe, lambda: len(probe.got["imu/data"]) >= 1 and len(slow) >= 1, pause=0.001)
        base = len(probe.got["imu/data"])
        for k in range(1000):
            probe.raw_pub.publish(raw_imu_message(100.0 + 0.002 * k, "imu_link", *LEVEL))
            ex.spin_once(timeout_sec=0)
            time.sleep(0.002)
        assert spin_until(ex, lambda: len(probe.got["imu/data"]) >= base + 1000, timeout=60)
    finally:
        stop.set()
        thread.join(10)
        slow_ex.shutdown()
        slow_node.destroy_node()
    assert len(slow) < 200 and ukf.counters["publish_waits"] == 0
