"""ukf_orientation: 3-D orientation from a raw IMU with Kraft's quaternion Unscented Kalman Filter.

The public API (each name loaded on first use; none imports rclpy)::

    from ukf_orientation_node import estimate_rot, run_filter, QuaternionUKF, FilterConfig

* :func:`estimate_rot` (``offline.batch``): the seed's grading entry point, roll, pitch, yaw of a
  rig log (RTS smoother, rig profile);
* :func:`run_filter`, :func:`run_filters`, :class:`QuaternionUKF`, :class:`FilterConfig`,
  :class:`FilterOutput` (``core``): the filter over a whole log or sample by sample, and its
  parameters; :func:`load_filter_config` reads a parameters file, :func:`rig_params_file` /
  :func:`default_params_file` are the shipped profiles.

Layers (each may import only those before it; ``test/architecture`` checks): ``core`` (kernels,
filter API, parameters; no ROS) -> ``io`` (bags, CDR, CSV, streaming; no node) -> ``ros`` (the
filter node, the recorder) and ``offline`` (batch, grading, calibration, plots, demo); ``problem1``
stands alone. The sensor side is the package :mod:`imu_replay_node`.

Conventions: Hamilton quaternions ``(w, x, y, z)``, body-to-world, world ENU (REP 103), SI units.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from imu_replay_node.common.lazy import lazy_names

#: Where each public name lives.
_MODULES = {
    "ukf_orientation_node.offline.batch": ("estimate_rot",),
    "ukf_orientation_node.core.parameters": ("FilterConfig",),
    "ukf_orientation_node.core.ukf": ("QuaternionUKF", "FilterOutput", "FilterStatus", "run_filter", "run_filters"),
    "ukf_orientation_node.core.profiles": ("load_filter_config", "rig_params_file", "default_params_file"),
}
__all__ = ["FilterConfig", "FilterOutput", "FilterStatus", "QuaternionUKF", "default_params_file",
           "estimate_rot", "load_filter_config", "rig_params_file", "run_filter", "run_filters"]
__getattr__, __dir__ = lazy_names(__name__, _MODULES)

if TYPE_CHECKING:  # the same names, for type checkers and IDEs
    from ukf_orientation_node.core.parameters import FilterConfig
    from ukf_orientation_node.core.profiles import default_params_file, load_filter_config, rig_params_file
    from ukf_orientation_node.core.ukf import FilterOutput, FilterStatus, QuaternionUKF, run_filter, run_filters
    from ukf_orientation_node.offline.batch import estimate_rot
