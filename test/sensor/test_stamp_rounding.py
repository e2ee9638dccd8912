"""ROS stamp rounding, vectorised: ``quantize_to_stamps`` equals the per-sample conversion the node reads."""
from __future__ import annotations
import numpy as np
import pytest


RATE = 285.714285714


def test_quantize_to_stamps_equals_the_per_sample_conversion():
    """The vectorised rounding through ROS stamps is the scalar one, bit for bit, ties included."""
    from imu_replay_node.sensor.stamps import quantize_to_stamps, seconds_from_stamp, stamp_from_seconds
    rng = np.random.default_rng(5)
    t = np.concatenate([rng.uniform(0, 2 ** 31 - 1, 2000), 1.3e9 + np.cumsum(rng.uniform(0.005, 0.015, 2000)),
                        np.arange(2000) / RATE, [0.0, 2.5e-9, 3.5e-9, 1.0000000005, 2 ** 31 - 1.0]])
    expected = np.array([seconds_from_stamp(*stamp_from_seconds(x)) for x in t])
    np.testing.assert_array_equal(quantize_to_stamps(t), expected)
    for bad in (-1.0, 2.0 ** 31, np.inf, np.nan, 2 ** 31 - 1e-10):
        with pytest.raises(ValueError, match="ROS stamp"):
            quantize_to_stamps(np.array([1.0, bad]))
