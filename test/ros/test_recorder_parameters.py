"""The recorder's parameters: an integer idle time accepted, bad depths refused with a reason."""
from __future__ import annotations
import pytest
from imu_replay_node.common.errors import ParameterError
rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402


def test_recorder_accepts_an_integer_idle_time_and_rejects_bad_depths(ros_context, tmp_path):
    from ukf_orientation_node.ros.recorder import OrientationRecorder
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
