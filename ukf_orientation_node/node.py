"""``ukf_orientation_node``: the quaternion UKF as a ROS 2 node.

Subscribes ``imu/data_raw`` (sensor_msgs/Imu: specific force in m/s^2, body rate in rad/s, body
frame ``header.frame_id``) and, per message, runs :meth:`QuaternionUKF.step` (the same code as
the batch mode) with the time of ``header.stamp``. Publishes, with the input's stamp:

* ``orientation`` (geometry_msgs/QuaternionStamped, frame ``world_frame``): body-to-world;
* ``imu/data`` (sensor_msgs/Imu): the input plus orientation, ``orientation_covariance`` (about the
  world axes), the filter's angular velocity and its covariance;
* ``pose`` (geometry_msgs/PoseWithCovarianceStamped): zero position with variance
  ``position_variance`` (unknown position), orientation and its covariance.

Service ``~/reset`` (std_srvs/Trigger) re-initialises the filter from the next message.

Input handling (every case counted, see ``/diagnostics``): a message with a non-finite field, or
a component beyond ``max_angular_rate``/``max_acceleration``, is dropped; a stamp equal to the
previous one is dropped; an older stamp (a looped replay, a restarted source) resets the filter
when ``reset_on_time_jump`` is true and is dropped otherwise; a gap longer than ``max_dt`` is
bridged with a step of ``max_dt`` (counted as ``clamped_steps``). ``/diagnostics`` reports the
input stale after ``stale_timeout`` s without messages.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import fields

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from imu_replay_node.errors import ParameterError
from imu_replay_node.stamps import seconds_from_stamp
from ukf_orientation_node.config import load_filter_config
from ukf_orientation_node.ros_main import run_node
from ukf_orientation_node.messages import filter_messages
from ukf_orientation_node.ukf import FLOAT_RANGES, INT_RANGES, FilterConfig, QuaternionUKF, warm_up

_DESCRIPTIONS = {
    "initial_covariance": "diagonal of the initial covariance: rad^2 (rot x y z), (rad/s)^2 (omega x y z)",
    "process_noise": "diagonal of the continuous-time process noise R (times dt): rad^2/s, (rad/s)^2/s",
    "measurement_noise": "diagonal of the measurement noise Q: (m/s^2)^2 accel x y z, (rad/s)^2 gyro x y z",
    "gravity": "gravity magnitude of the accelerometer model, m/s^2",
    "mean_tolerance": "gradient-descent quaternion mean: stop when the mean error is below this, rad",
    "mean_max_iterations": "gradient-descent quaternion mean: iteration cap",
    "accel_norm_gate": "skip the accelerometer update when ||a| - gravity| exceeds this, m/s^2 (.inf: off)",
    "accel_mahalanobis_gate": "skip it when the innovation's squared Mahalanobis distance exceeds this (.inf: off)",
    "frozen_gyro_samples": "consecutive identical gyro readings that mark it frozen and unused (0: off)",
    "startup_bias_seconds": "initial stretch over which a static board's gyro bias is averaged, s (0: off)",
    "static_gyro_threshold": "static if |gyro| below this, rad/s (start-up bias)",
    "static_accel_threshold": "static if ||a| - gravity| below this, m/s^2 (start-up bias)",
    "max_dt": "longer time steps are clamped to this, s",
    "frozen_gyro_tolerance": "peak-to-peak gyro spread that counts as stuck, rad/s",
    "frozen_accel_motion": "peak-to-peak accelerometer change that shows motion (frozen-gyro detector), m/s^2",
    "frozen_gyro_pseudo_std": "std of the zero-rate pseudo measurement replacing a frozen gyro, rad/s (.inf: skip)",
    "gyro_saturation": "gyro samples with a component this large are saturated and not used, rad/s (.inf: off)",
}


def make_qos(history: str, depth: int, reliability: str = "reliable") -> QoSProfile:
    """QoS of the data topics. ``keep_all`` + ``reliable`` gives back-pressure instead of loss: a
    publisher waits for a slow subscriber rather than overwriting unread messages."""
    qos = QoSProfile(depth=depth)
    qos.history = HistoryPolicy.KEEP_ALL if history == "keep_all" else HistoryPolicy.KEEP_LAST
    qos.reliability = ReliabilityPolicy.BEST_EFFORT if reliability == "best_effort" else ReliabilityPolicy.RELIABLE
    return qos


class Diagnostics:
    """``/diagnostics`` (diagnostic_msgs/DiagnosticArray) of the filter node, every ``period`` s:
    input rate, drop and reject counters, frozen-gyro episodes, resets, covariance trace, processing
    time per sample (mean and max since the last report); WARN when no input arrived for
    ``stale_timeout`` s (stale), ERROR when the filter state is not finite."""

    def __init__(self, node: "UkfOrientationNode", period: float):
        self.node = node
        self.pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.timer = node.create_timer(period, self.publish)
        self._window_start = time.monotonic()
        self._inputs = 0
        self._proc_sum = 0.0
        self._proc_max = 0.0
        self._processed = 0
        self.last_input: float | None = None
        self.last_status: DiagnosticStatus | None = None

    def on_input(self) -> None:
        self._inputs += 1
        self.last_input = time.monotonic()

    def on_processed(self, seconds: float) -> None:
        self._processed += 1
        self._proc_sum += seconds
        self._proc_max = max(self._proc_max, seconds)

    def publish(self) -> None:
        node = self.node
        now = time.monotonic()
        span = max(now - self._window_start, 1e-9)
        stale_after = float(node.get_parameter("stale_timeout").value)
        ukf = node.ukf
        status = DiagnosticStatus(name="ukf_orientation_node: filter", hardware_id="imu")
        finite = bool(np.all(np.isfinite(ukf.q)) and np.all(np.isfinite(ukf.covariance)))
        if not finite:
            status.level, status.message = DiagnosticStatus.ERROR, "filter state not finite"
        elif self.last_input is None:
            status.level, status.message = DiagnosticStatus.WARN, "no input yet"
        elif now - self.last_input > stale_after:
            status.level, status.message = DiagnosticStatus.WARN, f"stale input: none for {now - self.last_input:.1f} s"
        else:
            status.level, status.message = DiagnosticStatus.OK, "ok"
        st = ukf.status
        values = {"input_rate_hz": f"{self._inputs / span:.1f}",
                  "seconds_since_input": "inf" if self.last_input is None else f"{now - self.last_input:.3f}",
                  **{k: str(v) for k, v in node.counters.items()},
                  "accel_rejected": str(st.accel_rejected), "frozen_gyro_episodes": str(st.frozen_episodes),
                  "frozen_gyro_samples": str(st.gyro_frozen_samples),
                  "saturated_gyro_samples": str(st.gyro_saturated_samples), "clamped_steps": str(st.clamped_steps),
                  "covariance_trace": f"{float(np.trace(ukf.covariance)):.6g}",
                  "processing_time_mean_ms": f"{1e3 * self._proc_sum / max(self._processed, 1):.4f}",
                  "processing_time_max_ms": f"{1e3 * self._proc_max:.4f}"}
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = node.get_clock().now().to_msg()
        self.pub.publish(msg)
        self.last_status = status
        self._window_start, self._inputs, self._proc_sum, self._proc_max, self._processed = now, 0, 0.0, 0.0, 0


class UkfOrientationNode(Node):
    """The filter node (see module docstring); ``parameter_overrides`` as for any rclpy Node."""

    def __init__(self, **kwargs):
        super().__init__("ukf_orientation_node", **kwargs)
        defaults = load_filter_config()
        # Registered before the declarations so that overrides from files and -p are validated too.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._config = defaults
        for f in fields(FilterConfig):
            value = getattr(defaults, f.name)
            value = list(value) if isinstance(value, tuple) else value
            desc = ParameterDescriptor(description=_DESCRIPTIONS.get(f.name, f.name))
            # the ranges FilterConfig checks; a descriptor range cannot also allow inf, so the
            # gates that may be inf, and the exclusive lower ends, are left to FilterConfig
            if f.name in FLOAT_RANGES and not FLOAT_RANGES[f.name][3]:
                lo, hi, _, _ = FLOAT_RANGES[f.name]
                desc.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi)]
            if f.name in INT_RANGES:
                lo, hi = INT_RANGES[f.name]
                desc.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
            self.declare_parameter(f.name, value, desc)
        ro = dict(read_only=True)
        self.declare_parameter("world_frame", "world", ParameterDescriptor(
            description="frame_id of orientation and pose (the fixed ENU world)", **ro))
        self.declare_parameter("qos_depth", 1000, ParameterDescriptor(
            description="history depth of the subscription and publishers", **ro,
            integer_range=[IntegerRange(from_value=1, to_value=100000, step=1)]))
        self.declare_parameter("qos_reliability", "reliable", ParameterDescriptor(
            description="'reliable' or 'best_effort'", **ro))
        self.declare_parameter("qos_history", "keep_all", ParameterDescriptor(
            description="'keep_all' (reliable back-pressure: nothing dropped) or 'keep_last' (qos_depth)", **ro))
        self.declare_parameter("position_variance", 1.0e6, ParameterDescriptor(
            description="variance of the (unknown, zero) position in pose, m^2", **ro,
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1e12)]))
        self.declare_parameter("reset_on_time_jump", True, ParameterDescriptor(
            description="reset the filter when a stamp goes backwards (looped replay)"))
        self.declare_parameter("max_angular_rate", 20.0, ParameterDescriptor(
            description="messages with a |gyro| component above this are rejected, rad/s (sensor range ~11)",
            floating_point_range=[FloatingPointRange(from_value=0.1, to_value=1000.0)]))
        self.declare_parameter("max_acceleration", 80.0, ParameterDescriptor(
            description="messages with an |accel| component above this are rejected, m/s^2 (sensor range ~50)",
            floating_point_range=[FloatingPointRange(from_value=1.0, to_value=10000.0)]))
        self.declare_parameter("diagnostics_period", 1.0, ParameterDescriptor(
            description="period of /diagnostics, s", floating_point_range=[FloatingPointRange(
                from_value=0.05, to_value=3600.0)], **ro))
        self.declare_parameter("stale_timeout", 1.0, ParameterDescriptor(
            description="input older than this is reported stale on /diagnostics, s",
            floating_point_range=[FloatingPointRange(from_value=0.01, to_value=3600.0)]))

        self._config = FilterConfig.from_parameters(
            {f.name: self.get_parameter(f.name).value for f in fields(FilterConfig)})
        self.ukf = QuaternionUKF(self._config)
        warm_up()   # compile before subscribing, so that no early message waits for numba
        self.world_frame = self.get_parameter("world_frame").value
        self.position_variance = float(self.get_parameter("position_variance").value)
        qos = make_qos(self.get_parameter("qos_history").value, int(self.get_parameter("qos_depth").value),
                       self.get_parameter("qos_reliability").value)
        self.pub_orientation = self.create_publisher(QuaternionStamped, "orientation", qos)
        self.pub_imu = self.create_publisher(Imu, "imu/data", qos)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, "pose", qos)
        self.sub = self.create_subscription(Imu, "imu/data_raw", self._on_imu, qos)
        self.reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.counters = {"received": 0, "published": 0, "dropped_nonfinite": 0, "dropped_out_of_range": 0,
                         "dropped_duplicate_stamp": 0, "dropped_old_stamp": 0, "resets": 0, "time_jump_resets": 0}
        self._last_t: float | None = None
        self._out = None      # the three output messages, filled in again for every input
        self.diagnostics = Diagnostics(self, float(self.get_parameter("diagnostics_period").value))

    # -- parameters -------------------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        names = {f.name for f in fields(FilterConfig)}
        changes = {}
        for p in params:
            for name, allowed in (("qos_reliability", ("reliable", "best_effort")),
                                  ("qos_history", ("keep_all", "keep_last"))):
                if p.name == name and p.value not in allowed:
                    return SetParametersResult(successful=False,
                                               reason=f"{name}: expected one of {allowed}, got {p.value!r}")
            if p.name in names:
                value = p.value
                changes[p.name] = tuple(value) if isinstance(value, (list, tuple, np.ndarray)) else value
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = self._config.replace(**changes)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._config = new
        if hasattr(self, "ukf"):
            self.ukf.set_config(new)   # applies from the next sample
        return SetParametersResult(successful=True)

    # -- service ------------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        self.reset_filter()
        response.success = True
        response.message = "filter reset; it initialises from the next IMU message"
        return response

    def reset_filter(self) -> None:
        self.ukf.reset()
        self._last_t = None
        self.counters["resets"] += 1

    # -- data -----------------------------------------------------------------------------------------
    def _on_imu(self, msg: Imu) -> None:
        self.counters["received"] += 1
        a = msg.linear_acceleration
        w = msg.angular_velocity
        accel = (a.x, a.y, a.z)
        gyro = (w.x, w.y, w.z)
        self.diagnostics.on_input()
        if not all(math.isfinite(v) for v in accel + gyro):
            self.counters["dropped_nonfinite"] += 1
            return
        if (max(abs(v) for v in gyro) > self.get_parameter("max_angular_rate").value
                or max(abs(v) for v in accel) > self.get_parameter("max_acceleration").value):
            self.counters["dropped_out_of_range"] += 1
            return
        t = seconds_from_stamp(msg.header.stamp.sec, msg.header.stamp.nanosec)
        if self._last_t is not None:
            if t == self._last_t:
                self.counters["dropped_duplicate_stamp"] += 1
                return
            if t < self._last_t:
                if not self.get_parameter("reset_on_time_jump").value:
                    self.counters["dropped_old_stamp"] += 1
                    return
                self.get_logger().warning(f"stamp went back by {self._last_t - t:.3f} s: filter reset")
                self.reset_filter()
                self.counters["time_jump_resets"] += 1
        self._last_t = t
        started = time.perf_counter()
        self.ukf.step(t, gyro, accel)
        self._out = orientation, imu, pose = filter_messages(
            msg.header, self.ukf.q, self.ukf.omega, self.ukf.covariance, msg, self.world_frame,
            self.position_variance, out=self._out)
        self.pub_orientation.publish(orientation)
        self.pub_imu.publish(imu)
        self.pub_pose.publish(pose)
        self.counters["published"] += 1
        self.diagnostics.on_processed(time.perf_counter() - started)


def main(args: list[str] | None = None) -> int:
    """Console script ``ukf_orientation_node`` (``ros2 run ukf_orientation ukf_orientation_node``)."""
    def finish(node: UkfOrientationNode) -> None:
        print(f"ukf_orientation_node: shutting down: {node.counters}", file=sys.stderr, flush=True)
    return run_node("ukf_orientation_node", UkfOrientationNode, args, finish=finish)

if __name__ == "__main__":
    sys.exit(main())
