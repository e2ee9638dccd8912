"""The filter node with a magnetometer (``use_mag``): samples matched by stamp exactly as the batch
does (node == batch), 6-D without them, /diagnostics saying which; and the batch's --mag."""
from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import assert_one_line_error, run_module
from helpers import simulated_motion

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from imu_replay_node.ros.messages import magnetic_field_message, raw_imu_message  # noqa: E402
from imu_replay_node.sensor.magnetometer import match_to_imu  # noqa: E402
from imu_replay_node.sensor.stamps import quantize_to_stamps  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config  # noqa: E402
from ukf_orientation_node.core.ukf import run_filter  # noqa: E402
from ukf_orientation_node.ros.filter_node import UkfOrientationNode  # noqa: E402

VAR = np.full(3, 1e-3)


def _node(ctx, **params):
    params = {"use_mag": True, **params}
    return UkfOrientationNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def _feed(node, t, gyro, accel, mag_t=None, mag=None):
    """Messages in stamp order, a magnetometer sample before the IMU sample of the same stamp;
    returns the filter's quaternion after each IMU sample."""
    out = []
    j = 0
    for i in range(t.shape[0]):
        while mag_t is not None and j < mag_t.shape[0] and mag_t[j] <= t[i]:
            node._on_mag(magnetic_field_message(float(mag_t[j]), "imu_link", mag[j]))
            j += 1
        node._on_imu(raw_imu_message(float(t[i]), "imu_link", accel[i], gyro[i], VAR, VAR))
        out.append(node.ukf.q)
    return np.array(out)


@pytest.mark.timeout(300)
def test_node_with_magnetometer_equals_the_batch_sample_for_sample(ros_context):
    """A magnetometer at 1/3 of the IMU rate with its own stamps, stopping after 15 s: the node's
    estimate equals run_filter with the same samples matched by match_to_imu, bit for bit."""
    t, gyro, accel, mag, _ = simulated_motion(seconds=25.0)
    t = quantize_to_stamps(t + 1000.0)
    mag_t = quantize_to_stamps(t[::3] - 0.003)
    field = mag[::3]
    keep = mag_t < t[0] + 15.0
    mag_t, field = mag_t[keep], field[keep]
    node = _node(ros_context)
    q_node = _feed(node, t, gyro, accel, mag_t, field)
    batch = run_filter(t, gyro, accel, load_filter_config(), mag=match_to_imu(t, mag_t, field, 0.1))
    np.testing.assert_array_equal(q_node, batch.q)
    st = node.ukf.status
    assert st.mag_samples == keep.sum() and node.counters["mag_received"] == keep.sum()
    # the magnetometer has stopped: /diagnostics says the filter carries on 6-D
    assert node.magnetometer_state(node._last_mag + 5.0, 1.0).startswith("stale")
    assert node.magnetometer_state(node._last_mag, 1.0) == "ok: 9-D"
    node.destroy_node()


@pytest.mark.timeout(300)
def test_node_without_magnetometer_messages_is_the_6d_filter(ros_context):
    t, gyro, accel, _, _ = simulated_motion(seconds=10.0)
    t = quantize_to_stamps(t + 1000.0)
    node = _node(ros_context)
    q_node = _feed(node, t, gyro, accel)
    np.testing.assert_array_equal(q_node, run_filter(t, gyro, accel, load_filter_config()).q)
    assert node.magnetometer_state(0.0, 1.0) == "no samples: 6-D"
    off = _node(ros_context, use_mag=False)
    assert off.mag_sub is None and off.magnetometer_state(0.0, 1.0) == "off"
    for n in (node, off):
        n.destroy_node()


@pytest.mark.timeout(300)
def test_bad_and_late_magnetometer_samples_are_dropped_and_counted(ros_context):
    node = _node(ros_context, mag_max_age=0.05)
    node._on_mag(magnetic_field_message(10.0, "imu_link", np.array([math.nan, 0.0, 0.0])))
    node._on_mag(magnetic_field_message(10.0, "imu_link", np.array([0.0, 2e-5, -4e-5])))
    node._on_imu(raw_imu_message(10.2, "imu_link", np.array([0.0, 0.0, 9.81]), np.zeros(3), VAR, VAR))
    assert node.counters["mag_dropped_nonfinite"] == 1 and node.counters["mag_dropped_late"] == 1
    assert node.ukf.status.mag_samples == 0 and np.all(np.isfinite(node.ukf.q))
    node.destroy_node()


@pytest.mark.timeout(300)
@pytest.mark.parametrize("bad", ["invalid nanosec", "an hour ahead", "before a restart"])
def test_a_badly_stamped_magnetometer_sample_is_dropped_and_fusion_goes_on(ros_context, bad):
    """One sample whose stamp is invalid, far ahead, or from before both drivers restarted must not
    wait in front of every later one (it did: fusion stopped while /diagnostics said 'ok: 9-D')."""
    node = _node(ros_context)
    field = np.array([2e-5, 0.0, -4e-5])
    assert node.magnetometer_state(0.0, 1.0) == "no samples: 6-D"
    if bad == "invalid nanosec":
        msg = magnetic_field_message(10.0, "imu_link", field)
        msg.header.stamp.nanosec = 1_500_000_000
        node._on_mag(msg)
    else:
        node._on_mag(magnetic_field_message(10.0 + 3600.0 if bad == "an hour ahead" else 5000.0, "imu_link", field))
    assert node.magnetometer_state(0.0, 1.0) in ("no samples: 6-D", "none usable (see mag_dropped_*): 6-D")
    for k in range(50):
        t = 10.0 + 0.01 * k
        node._on_mag(magnetic_field_message(t - 0.003, "imu_link", field))
        node._on_imu(raw_imu_message(t, "imu_link", np.array([0.0, 0.0, 9.81]), np.zeros(3), VAR, VAR))
    assert node.counters["mag_dropped_stamp"] == 1
    assert node.ukf.status.mag_samples == 50
    assert node.magnetometer_state(node._last_mag, 1.0) == "ok: 9-D"
    node.destroy_node()


@pytest.mark.timeout(300)
def test_received_but_unusable_samples_are_not_reported_as_9d(ros_context):
    node = _node(ros_context, mag_max_age=0.05)
    for k in range(20):     # every sample far older than its IMU sample: dropped as late
        node._on_mag(magnetic_field_message(1.0 + 0.01 * k, "imu_link", np.array([2e-5, 0.0, -4e-5])))
    node._on_imu(raw_imu_message(10.0, "imu_link", np.array([0.0, 0.0, 9.81]), np.zeros(3), VAR, VAR))
    assert node.counters["mag_dropped_late"] == 20
    assert node.magnetometer_state(0.0, 1.0) == "none usable (see mag_dropped_*): 6-D"
    node.destroy_node()


def test_a_singular_soft_iron_matrix_is_refused(ros_context):
    from imu_replay_node.common.errors import ParameterError
    from ukf_orientation_node.core.parameters import FilterConfig
    with pytest.raises(ParameterError, match="parameter 'mag_soft_iron': expected an invertible"):
        FilterConfig(mag_soft_iron=(0.0,) * 9)
    node = _node(ros_context)
    result = node.set_parameters([Parameter("mag_soft_iron", value=[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0])])[0]
    assert not result.successful and "mag_soft_iron" in result.reason
    assert node._config.mag_soft_iron == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    node.destroy_node()


def test_ukf_batch_input_mag(tmp_path):
    """``--mag`` on a BROAD-layout file gives the 9-D estimate and scores its heading; a file
    without a magnetometer is one clear error."""
    from scipy import io
    from helpers import broad_trial_file

    from imu_replay_node.sensor import quaternion as quat
    path = broad_trial_file(tmp_path / "nine.mat", seconds=15.0)
    data = {k: v for k, v in io.loadmat(str(path)).items() if not k.startswith("__")}
    # a field consistent with the file's truth: 20 uT north, 40 uT down (ENU world), in uT as BROAD
    data["imu_mag"] = np.einsum("nji,j->ni", quat.to_matrix(data["opt_quat"]), np.array([0.0, 20.0, -40.0]))
    io.savemat(str(path), data)
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(path), "--mag", "--out", str(tmp_path / "o"),
                     timeout=300)
    assert res.returncode == 0, res.stderr
    line = next(s for s in res.stdout.splitlines() if "heading" in s)
    heading = float(line.split("heading ")[1].split(" deg")[0])
    assert "9-D" in line and heading < 5.0, line
    bare = tmp_path / "bare.mat"
    io.savemat(str(bare), {k: v for k, v in data.items() if k != "imu_mag"})
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(bare), "--mag", "--out", str(tmp_path / "p"),
                     timeout=300)
    assert res.returncode == 2
    assert_one_line_error(res.stderr, "bare.mat", "imu_mag", "--mag")


def test_ukf_batch_input_bag_mag_fuses_the_magnetic_field_topic(tmp_path):
    """``--input BAG --mag``: the bag's sensor_msgs/MagneticField topic, matched to the IMU by
    stamp, gives the heading relative to magnetic north (the truth's here); without --mag the
    heading is the 6-D filter's arbitrary one."""
    from helpers import IMU_TYPE, MAG_TYPE, imu_cdr, mag_cdr, write_bag

    from imu_replay_node.sensor import quaternion as quat
    from ukf_orientation_node.offline.evaluation import benchmark_error_angles
    t, gyro, accel, mag, q_true = simulated_motion(seconds=10.0, yaw_offset=math.radians(60.0))
    t = t + 1000.0
    msgs = []
    for k in range(t.size):
        ns = int(round(t[k] * 1e9))
        msgs += [("/imu/mag", MAG_TYPE, ns, mag_cdr(t[k], mag[k])),
                 ("/imu/data_raw", IMU_TYPE, ns + 1, imu_cdr(t[k], gyro[k], accel[k]))]
    bag = write_bag(tmp_path / "bag", msgs)
    heading = {}
    for extra in ([], ["--mag"]):
        out = tmp_path / f"out{len(extra)}"
        res = run_module("ukf_orientation_node.offline.batch", "--input", str(bag), *extra, "--out", str(out),
                         timeout=300)
        assert res.returncode == 0, res.stderr
        q = np.loadtxt(out / "bag.csv", delimiter=",", skiprows=1)[:, 1:5]
        heading[bool(extra)] = np.degrees(benchmark_error_angles(quat.normalize(q), q_true)[1])
    assert heading[True][t > t[0] + 1.0].max() < 4.0 and heading[False].mean() > 40.0
