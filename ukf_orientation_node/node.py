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

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from imu_replay_node import topics
from imu_replay_node.errors import ParameterError
from imu_replay_node.stamps import seconds_from_stamp
from ukf_orientation_node.compile import TYPICAL_COMPILE_SECONDS, kernels_cached
from ukf_orientation_node.config import load_filter_config
from imu_replay_node.ros_main import make_qos, run_node
from ukf_orientation_node.messages import filter_messages
from ukf_orientation_node.parameters import FILTER_PARAMETER_NAMES, PARAMETERS, ParameterSpec, check_known
from ukf_orientation_node.ukf import FilterConfig, QuaternionUKF, warm_up

def _ros_value(value):
    """A table value as rclpy declares it (lists for diagonals, floats for inf)."""
    return list(value) if isinstance(value, tuple) else value


def _python_value(value):
    """A ROS parameter value as the table validates it (diagonals as tuples)."""
    return tuple(value) if isinstance(value, (list, tuple, np.ndarray)) else value


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The ROS descriptor of a table row: description with unit and valid range, read-only flag,
    and the range where a descriptor can hold it (it cannot also allow inf, nor exclude its lower
    end: those stay with :meth:`ParameterSpec.validate`, which the set-parameters callback runs)."""
    text = spec.description + (f" [{spec.unit}]" if spec.unit else "") + (
        f"; valid: {spec.range_text()}" if spec.range_text() else "")
    # float parameters accept integers too (``gravity:=10``): dynamic typing lets them through to
    # the callback, which validates and converts
    desc = ParameterDescriptor(description=text, read_only=not spec.runtime,
                               dynamic_typing=spec.kind in ("float", "diagonal"))
    if spec.kind == "int" and spec.low is not None:
        desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif spec.kind == "float" and spec.low is not None and not spec.inf_allowed and spec.low_inclusive:
        desc.floating_point_range = [FloatingPointRange(from_value=spec.low, to_value=spec.high)]
    return desc


class Diagnostics:
    """``/diagnostics`` (diagnostic_msgs/DiagnosticArray) of the filter node, every ``period`` s:
    input rate, drop and reject counters, frozen-gyro episodes, resets, covariance trace, processing
    time per sample (mean and max since the last report); WARN when no input arrived for
    ``stale_timeout`` s (stale), ERROR when the filter state is not finite."""

    def __init__(self, node: UkfOrientationNode, period: float):
        self.node = node
        self.pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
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
        self._started = time.monotonic()
        defaults = {**{name: spec.default for name, spec in PARAMETERS.items()},
                    **load_filter_config().as_parameters()}
        # Registered before the declarations so that overrides from files and -p are validated too.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._config: FilterConfig | None = None
        for name, spec in PARAMETERS.items():
            self.declare_parameter(name, _ros_value(defaults[name]), _descriptor(spec))
        # a typo in a parameters file or -p (``proces_noise``) must not leave the default in place
        check_known([n for n in self._parameter_overrides
                     if n != "use_sim_time" and not n.startswith("qos_overrides.")], "ukf_orientation_node")
        self._config = FilterConfig.from_parameters(
            {name: self.get_parameter(name).value for name in FILTER_PARAMETER_NAMES})
        self.ukf = QuaternionUKF(self._config)
        # Ready before subscribing: the subscription (and so this node, for the replay and any
        # driver waiting for subscribers) appears only once the filter can take messages at full
        # speed, so nothing published to it waits for the compiler.
        if not kernels_cached(batch=False):
            self.get_logger().warning(
                "filter kernels are not compiled on this machine yet: compiling them now (about "
                f"{TYPICAL_COMPILE_SECONDS} s on 2 cores; `ukf_compile` does it once at set-up)")
        warm_up(batch=False)
        self.world_frame = self.get_parameter("world_frame").value
        self.position_variance = float(self.get_parameter("position_variance").value)
        qos = make_qos(self.get_parameter("qos_history").value, int(self.get_parameter("qos_depth").value),
                       self.get_parameter("qos_reliability").value)
        self.pub_orientation = self.create_publisher(QuaternionStamped, topics.ORIENTATION, qos)
        self.pub_imu = self.create_publisher(Imu, topics.IMU_FILTERED, qos)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, topics.POSE, qos)
        self.sub = self.create_subscription(Imu, topics.IMU_RAW, self._on_imu, qos)
        self.reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.counters = {"received": 0, "published": 0, "dropped_nonfinite": 0, "dropped_out_of_range": 0,
                         "dropped_duplicate_stamp": 0, "dropped_old_stamp": 0, "resets": 0, "time_jump_resets": 0}
        self._last_t: float | None = None
        self._out = None      # the three output messages, filled in again for every input
        self.diagnostics = Diagnostics(self, float(self.get_parameter("diagnostics_period").value))
        self.get_logger().info(f"ready: {self.sub.topic_name} -> {self.pub_orientation.topic_name}, "
                               f"{self.pub_imu.topic_name}, {self.pub_pose.topic_name} "
                               f"({time.monotonic() - self._started:.1f} s after start)")

    # -- parameters -------------------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        try:
            for p in params:
                spec = PARAMETERS.get(p.name)
                if spec is None:
                    continue
                value = spec.validate(_python_value(p.value))
                if spec.in_filter:
                    changes[p.name] = value
            new = self._config.replace(**changes) if (changes and self._config is not None) else None
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if new is not None:
            self._config = new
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
