"""``ukf_orientation_node``: the quaternion UKF as a ROS 2 node.

Subscribes ``imu/data_raw`` (sensor_msgs/Imu: specific force in m/s^2, body rate in rad/s, body
frame ``header.frame_id``) and, per message, runs :meth:`QuaternionUKF.step` (the same code as
the batch mode) with the time of ``header.stamp``. With ``use_mag`` it also subscribes ``imu/mag``
(sensor_msgs/MagneticField, tesla): a sample is fused at the first IMU sample at or after its
stamp, within ``mag_max_age`` (``imu_replay_node.sensor.magnetometer.match_to_imu`` is the batch's copy
of the rule). Publishes, with the input's stamp:

* ``orientation`` (geometry_msgs/QuaternionStamped, frame ``world_frame``): body-to-world;
* ``imu/data`` (sensor_msgs/Imu): the input plus orientation, ``orientation_covariance`` (about the
  world axes), the filter's angular velocity and its covariance;
* ``pose`` (geometry_msgs/PoseWithCovarianceStamped): zero position with variance
  ``position_variance`` (unknown position), orientation and its covariance.

``imu_data_every`` / ``pose_every`` publish those two for every N-th input only (0: off);
``orientation`` is published for every filtered input. The data path works on the serialized
messages (``raw=True`` subscription, outputs published as bytes: :mod:`ukf_orientation_node.io.cdr`).

Service ``~/reset`` (std_srvs/Trigger) re-initialises the filter from the next message.

Input handling (every case counted, see ``/diagnostics``): a message with a non-finite field, or
a component beyond ``max_angular_rate``/``max_acceleration``, is dropped; a stamp equal to the
previous one is dropped; an older stamp (a looped replay, a restarted source) resets the filter
when ``reset_on_time_jump`` is true and is dropped otherwise; a gap longer than ``max_dt`` is
bridged with a step of ``max_dt`` (counted as ``clamped_steps``). ``/diagnostics`` reports the
input stale after ``stale_timeout`` s without messages.

Overload: each callback takes every input already waiting and filters them in order (batched). With
``input_queue_size`` 0 (default) nothing is dropped: the queue is the subscription's, bounded by
its QoS (Fast DDS keeps at most 5000 samples with keep_all, then the reliable publisher is
back-pressured; keep_last keeps ``qos_depth``). With ``input_queue_size`` N > 0 the node keeps the
N newest waiting inputs and drops older ones (``dropped_queue_full``), bounding its lag.
``/diagnostics`` shows ``input_queue`` (most inputs waiting at once) and ``lag_ms``.
"""
from __future__ import annotations

import gc
import math
import sys
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from rcl_interfaces.msg import SetParametersResult

from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped
from sensor_msgs.msg import Imu, MagneticField
from std_srvs.srv import Trigger

from imu_replay_node.ros import topics
from imu_replay_node.common.errors import ParameterError
from imu_replay_node.sensor.stamps import seconds_from_stamp
from ukf_orientation_node.io.cdr import OutputWriter, parse_imu
from ukf_orientation_node.core.compile import TYPICAL_COMPILE_SECONDS, compile_kernels, kernels_cached
from ukf_orientation_node.core.profiles import load_filter_config
from imu_replay_node.ros.publishing import PublishAborted, PublishTimeoutError, publish_with_retry
from imu_replay_node.ros.qos import make_qos
from imu_replay_node.ros.parameters import declare_table, python_value
from imu_replay_node.ros.runtime import RCLError, run_node
from ukf_orientation_node.core.parameters import FILTER_NODE, FILTER_PARAMETER_NAMES, PARAMETERS
from ukf_orientation_node.core.ukf import FilterConfig, QuaternionUKF, warm_up, world_covariance

#: Inputs filtered per callback at most when none are dropped (``input_queue_size`` 0): the rest
#: wait in the subscription's queue for the next callback, so timers and services run in between.
MAX_BATCH = 1000
#: Inputs taken per callback at most when the oldest are dropped (``input_queue_size`` > 0): more
#: than the subscription's queue can hold (Fast DDS keeps 5000 with keep_all, qos_depth with keep_last).
MAX_TAKE = 100000
#: Node parameters the data path reads per message: cached as attributes ``_<name>``, updated by
#: the set-parameters callback (``get_parameter`` per message costs microseconds each).
_CACHED = ("max_angular_rate", "max_acceleration", "reset_on_time_jump", "imu_data_every", "pose_every",
           "input_queue_size", "mag_max_age")


class Diagnostics:
    """``/diagnostics`` (diagnostic_msgs/DiagnosticArray) of the filter node, every ``period`` s:
    input rate, drop and reject counters, frozen-gyro episodes, resets, covariance trace, processing
    time per sample (mean and max since the last report); WARN when no input arrived for
    ``stale_timeout`` s (stale), ERROR when the filter state is not finite.

    Overload (input faster than the node filters): ``input_queue`` is the most inputs found waiting
    at once since the last report (each callback takes every waiting input and filters them in
    order; 1 = no queue), ``input_queue_size`` the bound beyond which the oldest are dropped
    (``dropped_queue_full``; 0 = no bound in the node: the queue is the subscription's, bounded by
    its QoS), ``lag_ms`` / ``lag_mean_ms`` the largest / mean time from an input's publication
    (DDS source timestamp) to the start of its filtering, over the inputs that waited behind another
    (0: none did; the first input of each batch comes from the executor without that timestamp)."""

    def __init__(self, node: UkfOrientationNode, period: float):
        self.node = node
        self.pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        self.timer = node.create_timer(period, self.publish)
        self._window_start = time.monotonic()
        self._inputs = 0
        self._proc_sum = 0.0
        self._proc_max = 0.0
        self._processed = 0
        self._queue_max = 0
        self._lag_sum = 0
        self._lag_max = 0
        self._lagged = 0
        self.last_input: float | None = None
        self.last_status: DiagnosticStatus | None = None

    def on_input(self) -> None:
        self._inputs += 1
        self.last_input = time.monotonic()

    def on_processed(self, seconds: float) -> None:
        self._processed += 1
        self._proc_sum += seconds
        if seconds > self._proc_max:
            self._proc_max = seconds

    def on_batch(self, waiting: int) -> None:
        if waiting > self._queue_max:
            self._queue_max = waiting

    def on_lag(self, lag_ns: int) -> None:
        self._lagged += 1
        self._lag_sum += lag_ns
        if lag_ns > self._lag_max:
            self._lag_max = lag_ns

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
                  "unknown_accel_covariances": str(node._writer.unknown_covariances),
                  "gyro_bias_rad_s": " ".join(f"{b:.6g}" for b in ukf.gyro_bias),
                  "gyro_bias_estimated": str(ukf.config.gyro_bias_estimation).lower(),
                  "at_rest": str(st.at_rest).lower(), "rest_samples": str(st.rest_samples),
                  "magnetometer": node.magnetometer_state(now, stale_after),
                  "mag_samples_fused": str(st.mag_samples - st.mag_rejected), "mag_disturbed": str(st.mag_rejected),
                  "mag_recoveries": str(st.mag_recoveries),
                  "covariance_trace": f"{float(np.trace(ukf.covariance)):.6g}",
                  "processing_time_mean_ms": f"{1e3 * self._proc_sum / max(self._processed, 1):.4f}",
                  "processing_time_max_ms": f"{1e3 * self._proc_max:.4f}",
                  "input_queue": str(self._queue_max), "input_queue_size": str(node._input_queue_size),
                  "lag_ms": f"{1e-6 * self._lag_max:.3f}",
                  "lag_mean_ms": f"{1e-6 * self._lag_sum / max(self._lagged, 1):.3f}"}
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = node.get_clock().now().to_msg()
        self.pub.publish(msg)
        self.last_status = status
        self._window_start, self._inputs, self._proc_sum, self._proc_max, self._processed = now, 0, 0.0, 0.0, 0
        self._queue_max = self._lag_sum = self._lag_max = self._lagged = 0


class UkfOrientationNode(Node):
    """The filter node (see module docstring); ``parameter_overrides`` as for any rclpy Node."""

    def __init__(self, params_files: Sequence[str] = (), **kwargs):
        super().__init__(FILTER_NODE, **kwargs)
        self._started = time.monotonic()
        # Registered before the declarations so that overrides from files and -p are validated too.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._config: FilterConfig | None = None
        values = declare_table(self, PARAMETERS, load_filter_config().as_parameters(), params_files)
        for name in _CACHED:
            setattr(self, "_" + name, values[name])
        self._config = FilterConfig.from_parameters({name: values[name] for name in FILTER_PARAMETER_NAMES})
        self.ukf = QuaternionUKF(self._config)
        # Ready before subscribing: the subscription (and so this node, for the replay and any
        # driver waiting for subscribers) appears only once the filter can take messages at full
        # speed, so nothing published to it waits for the compiler.
        if kernels_cached(batch=False):
            warm_up(batch=False)
        else:
            self.get_logger().warning(
                "filter kernels are not compiled on this machine yet: compiling them now (about "
                f"{TYPICAL_COMPILE_SECONDS} s on 2 cores; `ukf_compile` does it once at set-up)")
            compile_kernels(batch=False)
        self.world_frame = self.get_parameter("world_frame").value
        self.position_variance = float(self.get_parameter("position_variance").value)
        history, depth = self.get_parameter("qos_history").value, int(self.get_parameter("qos_depth").value)
        out_qos = make_qos(history, depth, self.get_parameter("output_reliability").value)
        in_qos = make_qos(history, depth, self.get_parameter("input_reliability").value)
        self.pub_orientation = self.create_publisher(QuaternionStamped, topics.ORIENTATION, out_qos)
        self.pub_imu = self.create_publisher(Imu, topics.IMU_FILTERED, out_qos)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, topics.POSE, out_qos)
        # raw: the callback gets the CDR bytes and writes the outputs' bytes (ukf_orientation_node.io.cdr)
        self.sub = self.create_subscription(Imu, topics.IMU_RAW, self._on_raw, in_qos, raw=True)
        # magnetometer samples wait here (stamp, x, y, z; tesla) for the IMU sample at or after their stamp
        self._use_mag = bool(self.get_parameter("use_mag").value)
        self._mag_queue: deque = deque(maxlen=10000)
        self._mag = np.full(3, np.nan)
        self._last_mag: float | None = None
        self.mag_sub = (self.create_subscription(MagneticField, topics.IMU_MAG, self._on_mag, in_qos)
                        if self._use_mag else None)
        self.reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.counters = {"received": 0, "published": 0, "dropped_nonfinite": 0, "dropped_out_of_range": 0,
                         "dropped_duplicate_stamp": 0, "dropped_old_stamp": 0, "dropped_queue_full": 0,
                         "resets": 0, "time_jump_resets": 0, "publish_waits": 0, "dropped_outputs": 0,
                         "mag_received": 0, "mag_dropped_nonfinite": 0, "mag_dropped_late": 0}
        self._publish_timeout = float(self.get_parameter("publish_timeout").value)
        self.stop_requested = lambda: False   # run_node sets this to its signal flag
        self._last_t: float | None = None
        self._writer = OutputWriter(self.world_frame, self.position_variance)
        self.diagnostics = Diagnostics(self, float(self.get_parameter("diagnostics_period").value))
        self.get_logger().info(f"ready: {self.sub.topic_name} -> {self.pub_orientation.topic_name}, "
                               f"{self.pub_imu.topic_name}, {self.pub_pose.topic_name} "
                               f"({time.monotonic() - self._started:.1f} s after start)")

    # -- parameters -------------------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        cached = {}
        try:
            for p in params:
                spec = PARAMETERS.get(p.name)
                if spec is None:
                    continue
                value = spec.validate(python_value(p.value))
                if spec.in_filter:
                    changes[p.name] = value
                elif p.name in _CACHED:
                    cached[p.name] = value
            new = self._config.replace(**changes) if (changes and self._config is not None) else None
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if new is not None:
            self._config = new
            self.ukf.set_config(new)   # applies from the next sample
        for name, value in cached.items():
            setattr(self, "_" + name, value)     # read by the data path from the next message
        return SetParametersResult(successful=True)

    # -- service ------------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        self.reset_filter()
        response.success = True
        response.message = "filter reset; it initialises from the next IMU message"
        return response

    def magnetometer_state(self, now: float, stale_after: float) -> str:
        """``off`` (use_mag false), ``no samples`` / ``stale`` (the filter carries on 6-D), ``ok``."""
        if not self._use_mag:
            return "off"
        if self._last_mag is None:
            return "no samples: 6-D"
        if now - self._last_mag > stale_after:
            return f"stale: none for {now - self._last_mag:.1f} s, 6-D"
        return "ok: 9-D"

    def reset_filter(self) -> None:
        self.ukf.reset()
        self._last_t = None
        self.counters["resets"] += 1

    # -- data -----------------------------------------------------------------------------------------
    def _on_raw(self, raw: bytes) -> None:
        """Subscription callback (a serialized Imu): filters this input and every other one already
        waiting, in order of arrival (see :class:`Diagnostics`: overload). rclpy's EventsExecutor
        (7.1.6) cannot pass the DDS message info to a callback, so only the inputs taken here have it."""
        handle = self.sub.handle
        limit = self._input_queue_size
        if limit:
            batch: deque | list = deque(((raw, None),), maxlen=limit)     # the newest ``limit``
            cap = MAX_TAKE
        else:
            batch = [(raw, None)]
            cap = MAX_BATCH
        taken = 1
        with handle:
            while taken < cap:
                item = handle.take_message(Imu, True)
                if item is None:
                    break
                batch.append(item)
                taken += 1
        self.diagnostics.on_batch(taken)
        dropped = taken - len(batch)
        if dropped:
            self.counters["received"] += dropped
            self.counters["dropped_queue_full"] += dropped
        for raw, info in batch:
            if info is not None:
                self.diagnostics.on_lag(time.time_ns() - info["source_timestamp"])
            self._process(raw)

    def _publish(self, publisher, data: bytes) -> None:
        """Publish one output; under back-pressure (a reliable keep_all subscriber that does not keep
        up: the history is full and ``publish`` raises) wait and retry the same message, counting
        the waits, and drop it with one error line only after ``publish_timeout`` s (that
        subscriber is gone or stuck). The node never dies of it."""
        try:
            publisher.publish(data)
        except RCLError:
            try:
                self.counters["publish_waits"] += 1 + publish_with_retry(
                    publisher, data, timeout=self._publish_timeout, should_stop=self.stop_requested)
            except PublishTimeoutError as exc:
                self.counters["dropped_outputs"] += 1
                self.get_logger().error(f"{exc}; this output message is dropped, the node goes on")
            except PublishAborted:
                self.counters["dropped_outputs"] += 1

    def _on_mag(self, msg: MagneticField) -> None:
        """A magnetometer sample (tesla): queued for the IMU sample at or after its stamp."""
        self.counters["mag_received"] += 1
        f = msg.magnetic_field
        if not (math.isfinite(f.x) and math.isfinite(f.y) and math.isfinite(f.z)):
            self.counters["mag_dropped_nonfinite"] += 1
            return
        self._last_mag = time.monotonic()
        self._mag_queue.append((seconds_from_stamp(msg.header.stamp.sec, msg.header.stamp.nanosec), f.x, f.y, f.z))

    def _mag_for(self, t: float) -> np.ndarray:
        """The magnetometer sample of the IMU sample at ``t`` (NaN: none): those waiting are taken
        first, then the latest with a stamp at or before ``t`` and at most ``mag_max_age`` older is
        used (``imu_replay_node.sensor.magnetometer.match_to_imu`` is the same rule for the batch)."""
        handle = self.mag_sub.handle
        with handle:
            while (item := handle.take_message(MagneticField, False)) is not None:
                self._on_mag(item[0])
        m, queue = self._mag, self._mag_queue
        m[0] = m[1] = m[2] = math.nan
        while queue and queue[0][0] <= t:
            stamp, x, y, z = queue.popleft()
            if t - stamp <= self._mag_max_age:
                m[0], m[1], m[2] = x, y, z
            else:
                self.counters["mag_dropped_late"] += 1
        return m

    def _on_imu(self, msg: Imu) -> None:
        """One input as a message object (in-process callers, tests): the subscription's path."""
        self._process(serialize_message(msg))

    def _process(self, raw: bytes) -> None:
        self.counters["received"] += 1
        self.diagnostics.on_input()
        try:
            sample = parse_imu(raw)
        except ValueError:          # not plain CDR (another encoding): rclpy decodes, we re-encode
            sample = parse_imu(serialize_message(deserialize_message(raw, Imu)))
        gyro, accel = sample.gyro, sample.accel
        # one sum is finite iff every component is (or one is beyond any range: checked next)
        if not math.isfinite(gyro[0] + gyro[1] + gyro[2] + accel[0] + accel[1] + accel[2]) \
                and not all(math.isfinite(v) for v in accel + gyro):
            self.counters["dropped_nonfinite"] += 1
            return
        if (max(abs(gyro[0]), abs(gyro[1]), abs(gyro[2])) > self._max_angular_rate
                or max(abs(accel[0]), abs(accel[1]), abs(accel[2])) > self._max_acceleration):
            self.counters["dropped_out_of_range"] += 1
            return
        t = seconds_from_stamp(sample.sec, sample.nanosec)
        if self._last_t is not None:
            if t == self._last_t:
                self.counters["dropped_duplicate_stamp"] += 1
                return
            if t < self._last_t:
                if not self._reset_on_time_jump:
                    self.counters["dropped_old_stamp"] += 1
                    return
                self.get_logger().warning(f"stamp went back by {self._last_t - t:.3f} s: filter reset")
                self.reset_filter()
                self.counters["time_jump_resets"] += 1
        self._last_t = t
        started = time.perf_counter()
        self.ukf.advance(t, gyro, accel, self._mag_for(t) if self._use_mag else None)
        q, omega, cov = self.ukf.views()
        writer = self._writer
        self._publish(self.pub_orientation, writer.orientation(sample.sec, sample.nanosec, q))
        n = self.counters["published"]
        imu_every, pose_every = self._imu_data_every, self._pose_every
        imu = imu_every and n % imu_every == 0
        pose = pose_every and n % pose_every == 0
        if imu or pose:
            cov_world = world_covariance(q, cov)
            if imu:
                self._publish(self.pub_imu, writer.imu(sample, q, omega, cov_world, cov[3:6, 3:6]))
            if pose:
                self._publish(self.pub_pose, writer.pose(sample.sec, sample.nanosec, q, cov_world))
        self.counters["published"] = n + 1
        self.diagnostics.on_processed(time.perf_counter() - started)


def main(args: list[str] | None = None) -> int:
    """Console script ``ukf_orientation_node`` (``ros2 run ukf_orientation ukf_orientation_node``)."""
    def finish(node: UkfOrientationNode) -> None:
        print(f"ukf_orientation_node: shutting down: {node.counters}", file=sys.stderr, flush=True)

    def make(params_files: list[str]) -> UkfOrientationNode:
        node = UkfOrientationNode(params_files)
        # The ~130,000 objects of start-up (rclpy, numpy, numba) out of the cyclic collector: a full
        # collection over them stops the node for ~50 ms (a latency spike and a queue at 1 kHz); the
        # data path itself creates no cycles.
        gc.freeze()
        return node
    return run_node("ukf_orientation_node", make, args, finish=finish,
                    progress=lambda node: node.counters["received"])

if __name__ == "__main__":
    sys.exit(main())
