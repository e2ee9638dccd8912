"""The outputs' world conventions (ENU, NED, NWU: converted at the edges, the filter runs in ENU),
the tf transforms (imu_tools' publish_tf / reverse_tf) and the debug roll/pitch/yaw messages."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_same_rotation, random_quaternions

pytest.importorskip("geometry_msgs")
from std_msgs.msg import Header  # noqa: E402

from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from ukf_orientation_node.io.messages import WORLD_FROM_ENU, in_world, rpy_message, transform_message  # noqa: E402

#: Each convention's axes in ENU coordinates (rows: its x, y, z): NED = north, east, down; NWU = north, west, up.
AXES = {"enu": np.eye(3), "ned": np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]),
        "nwu": np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])}


@pytest.mark.parametrize("world", ["enu", "ned", "nwu"])
def test_a_level_board_at_rest_reads_z_up_in_enu_and_nwu_and_down_in_ned(world):
    body_z_in_world = quat.to_matrix(in_world(np.array([1.0, 0.0, 0.0, 0.0]), world))[:, 2]
    np.testing.assert_allclose(body_z_in_world, [0.0, 0.0, -1.0 if world == "ned" else 1.0], atol=1e-15)


@pytest.mark.parametrize("world", ["enu", "ned", "nwu"])
def test_the_conversion_re_expresses_the_same_attitude_in_the_conventions_axes(world):
    """Any attitude: the body axes, expressed in the convention's world axes, are the ENU ones
    projected on those axes; the conversion is a proper rotation (no reflection)."""
    q = random_quaternions(np.random.default_rng(3), (50,))
    r_enu = quat.to_matrix(q)
    r_world = quat.to_matrix(in_world(q, world))
    np.testing.assert_allclose(r_world, AXES[world] @ r_enu, atol=1e-12)
    assert np.allclose(np.linalg.det(quat.to_matrix(WORLD_FROM_ENU[world])), 1.0)


def test_heading_north_is_yaw_zero_in_ned_and_nwu():
    """A body whose x axis points north (ENU yaw +90 deg) has yaw 0 in NED and NWU, both of which
    measure heading from north."""
    north = quat.from_euler_zyx([0.0, 0.0, np.pi / 2])
    for world in ("ned", "nwu"):
        assert quat.to_euler_zyx(in_world(north, world))[2] == pytest.approx(0.0, abs=1e-12)


def _header(sec: int = 12, nanosec: int = 345, frame: str = "imu_link") -> Header:
    h = Header()
    h.stamp.sec, h.stamp.nanosec, h.frame_id = sec, nanosec, frame
    return h


def test_transform_is_fixed_to_imu_with_the_input_stamp_and_reverse_is_its_inverse():
    q = quat.from_euler_zyx([0.3, -0.2, 1.1])
    tf = transform_message(_header(), "odom", "imu_link", q)
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "imu_link")
    assert (tf.header.stamp.sec, tf.header.stamp.nanosec) == (12, 345)
    r = tf.transform.rotation
    assert_same_rotation(np.array([r.w, r.x, r.y, r.z]), q)
    t = tf.transform.translation
    assert (t.x, t.y, t.z) == (0.0, 0.0, 0.0)
    inv = transform_message(_header(), "odom", "imu_link", q, reverse=True)
    assert (inv.header.frame_id, inv.child_frame_id) == ("imu_link", "odom")
    ri = inv.transform.rotation
    assert_same_rotation(quat.multiply(np.array([ri.w, ri.x, ri.y, ri.z]), q), np.array([1.0, 0.0, 0.0, 0.0]))
    again = transform_message(_header(1, 2), "map", "base", q, out=tf)         # filled in again: nothing left over
    assert again is tf and (tf.header.frame_id, tf.child_frame_id, tf.header.stamp.sec) == ("map", "base", 1)


def test_rpy_message_is_roll_pitch_yaw_zyx_in_radians():
    rpy = np.array([0.1, -0.4, 2.5])
    msg = rpy_message(_header(), "imu_link", quat.from_euler_zyx(rpy))
    np.testing.assert_allclose([msg.vector.x, msg.vector.y, msg.vector.z], rpy, atol=1e-12)
    assert msg.header.frame_id == "imu_link" and msg.header.stamp.sec == 12
