"""ROS stamps: log times never wrap past int32 seconds; times a stamp cannot hold are one LogFormatError."""
from __future__ import annotations
import numpy as np
import pytest
from helpers import good_imu_fields, write_imu_mat
from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor.logs import load_imu_log
from imu_replay_node.sensor.stamps import STAMP_MAX_SECONDS, stamp_from_seconds
rclpy = pytest.importorskip("rclpy")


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
