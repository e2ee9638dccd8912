"""``ukf_orientation_node``: the quaternion UKF as a ROS 2 node, a drop-in behind any IMU driver.

Subscribes ``imu/data_raw`` (sensor_msgs/Imu: specific force in m/s^2, body rate in rad/s, body
frame ``header.frame_id``) and, per message, runs :meth:`QuaternionUKF.advance` (the same compiled
code as the batch mode, input rules included) with the stamp of ``header.stamp`` and the message's
receive time. With ``use_mag`` it also subscribes ``imu/mag`` (sensor_msgs/MagneticField, tesla):
a sample is fused at the first IMU sample stamped after it, within ``mag_max_age``
(``imu_replay_node.sensor.magnetometer.match_to_imu`` is the batch's copy of the rule). Publishes,
with the input's stamp, the orientation in the ``world_frame`` convention (``enu``: REP 103,
``ned``, ``nwu``; the filter runs in ENU and converts here) and frame ``fixed_frame`` (REP 105):

* ``orientation`` (geometry_msgs/QuaternionStamped): body-to-world;
* ``imu/data`` (sensor_msgs/Imu): the input plus orientation, ``orientation_covariance`` (about the
  world axes), the filter's angular velocity and its covariance;
* ``pose`` (geometry_msgs/PoseWithCovarianceStamped): zero position with variance
  ``position_variance`` (unknown position), orientation and its covariance;
* with ``publish_tf``: tf ``fixed_frame`` -> the input's frame_id (``reverse_tf``: the inverse),
  through ``tf2_ros.TransformBroadcaster`` (where tf2_ros is installed; elsewhere one line says
  so and the node goes on without tf);
* with ``publish_debug_topics``: ``imu/rpy/filtered`` and ``imu/rpy/raw`` (Vector3Stamped roll,
  pitch, yaw in rad, as imu_tools publishes them; raw: the accelerometer's roll and pitch, yaw 0).

``imu_data_every`` / ``pose_every`` publish those two for every N-th input only (0: off);
``orientation`` is published for every used input. The data path works on the serialized
messages (``raw=True`` subscription, outputs published as bytes: :mod:`ukf_orientation_node.io.cdr`).

QoS: the input is best effort (it takes sensor-data drivers and reliable publishers alike), the
outputs reliable, both ``qos_history`` keep_last with ``qos_depth`` (live: a slow subscriber loses
only its own old messages); the lossless replay pipeline asks for keep_all
(``config/replay_pipeline.yaml``). Every publisher and subscription takes ``qos_overrides`` (rclpy's
QoSOverridingOptions), e.g. ``qos_overrides./orientation.publisher.reliability: best_effort``.

Input rules (``kernels._admit``, counted on ``/diagnostics``, the first of each kind with one
warning line, throttled afterwards): a non-finite message or one beyond ``max_angular_rate`` /
``max_acceleration`` is dropped; with ``constant_dt`` > 0 the stamps are ignored; a stamp that does
not advance (zero or repeated: cheap drivers) is placed by the receive times' spacing; a stamp
a little older than the last is dropped; a jump of more than ``max_stamp_jump`` ahead (or of more
than a gap back: a looped replay) restarts the filter. Service ``~/reset`` (std_srvs/Trigger)
re-initialises the filter from the next message.

Overload: each callback takes every input already waiting and filters them in order (batched).
With ``input_queue_size`` N > 0 the node keeps the N newest waiting inputs and drops older ones
(``dropped_queue_full``), bounding its lag. ``/diagnostics`` shows ``input_queue`` (most inputs
waiting at once) and ``lag_ms``.
"""
from __future__ import annotations

import gc
import math
import sys
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped, Vector3Stamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, MagneticField
from std_srvs.srv import Trigger

from imu_replay_node.common.errors import ParameterError
from imu_replay_node.ros import topics
from imu_replay_node.ros.parameters import declare_table, python_value
from imu_replay_node.ros.publishing import PublishAborted, PublishTimeoutError, publish_with_retry
from imu_replay_node.ros.qos import describe_qos, make_qos
from imu_replay_node.ros.runtime import RCLError, run_node
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.stamps import seconds_from_stamp
from ukf_orientation_node.core.compile import TYPICAL_COMPILE_SECONDS, compile_kernels, kernels_cached
from ukf_orientation_node.core.parameters import FILTER_NODE, FILTER_PARAMETER_NAMES, PARAMETERS, FilterConfig
from ukf_orientation_node.core.faults import axes_hint
from ukf_orientation_node.core.profiles import load_filter_config
from ukf_orientation_node.core.ukf import OUTCOMES, USED, USED_AFTER_RESTART, USED_RECEIVE_SPACING, QuaternionUKF
from ukf_orientation_node.core.ukf import warm_up, world_covariance
from ukf_orientation_node.io.cdr import OutputWriter, parse_imu
from ukf_orientation_node.io.messages import in_world, rpy_message, transform_message

#: Inputs filtered per callback at most when none are dropped (``input_queue_size`` 0): the rest
#: wait in the subscription's queue for the next callback, so timers and services run in between.
MAX_BATCH = 1000
#: Inputs taken per callback at most when the oldest are dropped (``input_queue_size`` > 0): more
#: than the subscription's queue can hold (Fast DDS keeps 5000 with keep_all, qos_depth with keep_last).
MAX_TAKE = 100000
#: Node parameters the data path reads per message: cached as attributes ``_<name>``, updated by
#: the set-parameters callback (``get_parameter`` per message costs microseconds each).
_CACHED = ("imu_data_every", "pose_every", "input_queue_size", "mag_max_age")
#: Seconds between repeats of one kind of input warning (the first is logged at once).
WARNING_PERIOD = 30.0


def _mag_bias(values: dict) -> tuple[float, float, float] | None:
    """imu_tools' ``mag_bias_x/y/z`` as a hard-iron offset (None: not given); giving them and
    ``mag_hard_iron`` both is an error."""
    bias = (values["mag_bias_x"], values["mag_bias_y"], values["mag_bias_z"])
    if not any(bias):
        return None
    if any(values["mag_hard_iron"]):
        raise ParameterError("parameters 'mag_bias_x/y/z' and 'mag_hard_iron' both given: they are one offset "
                             "(imu_tools' name and this package's); give one")
    return bias


class Diagnostics:
    """``/diagnostics`` (diagnostic_msgs/DiagnosticArray) of the filter node, every ``period`` s:
    input rate, the input rules' counters, frozen-gyro episodes, resets, covariance trace,
    processing time per sample (mean and max since the last report); WARN when no input arrived
    for ``stale_timeout`` s (stale) or inputs arrived but none was used (dropped, with the reason),
    or the filter restarted because its state was not finite (``state_resets`` grew since the last
    report; the filter does that by itself), ERROR should the state be not finite at the report.

    Overload (input faster than the node filters): ``input_queue`` is the most inputs found waiting
    at once since the last report (each callback takes every waiting input and filters them in
    order; 1 = no queue), ``input_queue_size`` the bound beyond which the oldest are dropped
    (``dropped_queue_full``; 0 = no bound in the node: the queue is the subscription's, bounded by
    its QoS), ``lag_ms`` / ``lag_mean_ms`` the largest / mean time from an input's publication
    (DDS source timestamp) to the start of its filtering, over the inputs that waited behind another
    (0: none did; the first input of each batch comes from the executor without that timestamp)."""

    def __init__(self, node: UkfOrientationNode, period: float):
        self.node = node
        self.pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10,
                                         qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self.timer = node.create_timer(period, self.publish)
        self._window_start = time.monotonic()
        self._inputs = 0
        self._used = 0
        self._last_drop = USED
        self._proc_sum = 0.0
        self._proc_max = 0.0
        self._processed = 0
        self._queue_max = 0
        self._lag_sum = 0
        self._lag_max = 0
        self._lagged = 0
        self._state_resets = 0
        self.last_input: float | None = None
        self.last_status: DiagnosticStatus | None = None

    def on_input(self) -> None:
        self._inputs += 1
        self.last_input = time.monotonic()

    def on_outcome(self, outcome: int) -> None:
        if outcome <= USED_AFTER_RESTART:
            self._used += 1
        else:
            self._last_drop = outcome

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
        st = ukf.status
        if not finite:
            status.level, status.message = DiagnosticStatus.ERROR, "filter state not finite"
        elif st.state_resets > self._state_resets:
            status.level, status.message = DiagnosticStatus.WARN, (
                f"filter restarted: its state was not finite ({st.state_resets} so far)")
        elif self.last_input is None:
            status.level, status.message = DiagnosticStatus.WARN, "no input yet"
        elif self._inputs and not self._used:
            status.level, status.message = DiagnosticStatus.WARN, f"input {OUTCOMES[self._last_drop]}"
        elif now - self.last_input > stale_after:
            status.level, status.message = DiagnosticStatus.WARN, f"stale input: none for {now - self.last_input:.1f} s"
        else:
            status.level, status.message = DiagnosticStatus.OK, "ok"
        self._state_resets = st.state_resets
        values = {"input_rate_hz": f"{self._inputs / span:.1f}", "used_rate_hz": f"{self._used / span:.1f}",
                  "seconds_since_input": "inf" if self.last_input is None else f"{now - self.last_input:.3f}",
                  **{k: str(v) for k, v in node.counters.items()},
                  "dropped_nonfinite": str(st.dropped_nonfinite), "dropped_out_of_range": str(st.dropped_out_of_range),
                  "dropped_out_of_order": str(st.dropped_out_of_order),
                  "dropped_repeated_stamp": str(st.dropped_repeated_stamp),
                  "stamps_not_advancing": str(st.stamps_not_advancing), "time_jump_resets": str(st.time_jump_resets),
                  "state_resets": str(st.state_resets),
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
        self._window_start, self._inputs, self._used, self._proc_sum, self._proc_max = now, 0, 0, 0.0, 0.0
        self._processed = self._queue_max = self._lag_sum = self._lag_max = self._lagged = 0


class UkfOrientationNode(Node):
    """The filter node (see module docstring); ``parameter_overrides`` as for any rclpy Node;
    ``params_files``: the parameter files the process was started with (their ``/**`` keys meant
    for other nodes are ignored with one info line)."""

    def __init__(self, params_files: Sequence[str] = (), **kwargs):
        super().__init__(FILTER_NODE, **kwargs)
        self._started = time.monotonic()
        # Registered before the declarations so that overrides from files and -p are validated too.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._config: FilterConfig | None = None
        values = declare_table(self, PARAMETERS, load_filter_config().as_parameters(), params_files)
        for name in _CACHED:
            setattr(self, "_" + name, values[name])
        config = FilterConfig.from_parameters({name: values[name] for name in FILTER_PARAMETER_NAMES})
        bias = _mag_bias(values)
        self._config = config.replace(mag_hard_iron=bias) if bias else config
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
        self.world_frame, self.fixed_frame = values["world_frame"], values["fixed_frame"]
        self.position_variance = float(values["position_variance"])
        history, depth = values["qos_history"], int(values["qos_depth"])
        # a profile of its own for each: qos_overrides change the profile they are given in place
        out_qos = lambda: make_qos(history, depth, values["output_reliability"])
        in_qos = lambda: make_qos(history, depth, values["input_reliability"])
        overridable = QoSOverridingOptions.with_default_policies()
        self.pub_orientation = self.create_publisher(QuaternionStamped, topics.ORIENTATION, out_qos(),
                                                     qos_overriding_options=overridable)
        self.pub_imu = self.create_publisher(Imu, topics.IMU_FILTERED, out_qos(), qos_overriding_options=overridable)
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, topics.POSE, out_qos(),
                                              qos_overriding_options=overridable)
        self.debug = bool(values["publish_debug_topics"])
        if self.debug:
            self.pub_rpy = self.create_publisher(Vector3Stamped, topics.RPY_FILTERED, out_qos(),
                                                 qos_overriding_options=overridable)
            self.pub_rpy_raw = self.create_publisher(Vector3Stamped, topics.RPY_RAW, out_qos(),
                                                     qos_overriding_options=overridable)
        self.tf = self._tf_broadcaster() if values["publish_tf"] else None
        self.reverse_tf = bool(values["reverse_tf"])
        # raw: the callback gets the CDR bytes and writes the outputs' bytes (ukf_orientation_node.io.cdr)
        self.sub = self.create_subscription(Imu, topics.IMU_RAW, self._on_raw, in_qos(), raw=True,
                                            qos_overriding_options=overridable)
        # magnetometer samples wait here (stamp, x, y, z; tesla) for the IMU sample stamped after them
        self._use_mag = bool(values["use_mag"])
        self._mag_queue: deque = deque(maxlen=10000)
        self._mag = np.full(3, np.nan)
        self._last_mag: float | None = None
        self.mag_sub = (self.create_subscription(MagneticField, topics.IMU_MAG, self._on_mag, in_qos(),
                                                 qos_overriding_options=overridable) if self._use_mag else None)
        self.reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)
        self.counters = {"received": 0, "published": 0, "dropped_queue_full": 0, "resets": 0, "publish_waits": 0,
                         "dropped_outputs": 0, "mag_received": 0, "mag_dropped_nonfinite": 0, "mag_dropped_late": 0,
                         "mag_dropped_frame": 0, "mag_dropped_stamp": 0}
        self._publish_timeout = float(values["publish_timeout"])
        self.stop_requested = lambda: False   # run_node sets this to its signal flag
        self._warned: dict[int | str, float] = {}
        self._state_resets_warned = 0      # the filter's state_resets already warned of
        self._axes_checked = False      # the first used sample is checked for NED-style axes (faults.axes_hint)
        self._writer = OutputWriter(self.fixed_frame, self.position_variance)
        self.diagnostics = Diagnostics(self, float(values["diagnostics_period"]))
        if values["no_input_warning"] > 0:
            self._waiting = self.create_timer(float(values["no_input_warning"]), self._warn_if_no_input)
        self.get_logger().info(f"ready: {self.sub.topic_name} -> {self.pub_orientation.topic_name}, "
                               f"{self.pub_imu.topic_name}, {self.pub_pose.topic_name} "
                               f"(world {self.world_frame}, frame {self.fixed_frame}; "
                               f"{time.monotonic() - self._started:.1f} s after start)")

    def _tf_broadcaster(self):
        """A ``tf2_ros.TransformBroadcaster``, or None with one line where tf2_ros is not installed."""
        try:
            from tf2_ros import TransformBroadcaster
        except ImportError:
            self.get_logger().warning("publish_tf needs tf2_ros, which is not installed here (the pip wheels "
                                      "have none; every ROS 2 machine has it): going on without tf")
            return None
        return TransformBroadcaster(self)

    def _warn_if_no_input(self) -> None:
        """One warning per topic that has had no message since ready (a remap or QoS mismatch)."""
        self._waiting.cancel()
        for sub, name, received in ((self.sub, topics.IMU_RAW, self.counters["received"]),
                                    (self.mag_sub, topics.IMU_MAG, self.counters["mag_received"])):
            if sub is not None and not received:
                # the remap rule matches the node's own (relative) name, whatever it resolved to
                self.get_logger().warning(
                    f"no message on {sub.topic_name} yet (subscribed {describe_qos(sub.qos_profile)}): check the "
                    f"driver's topic name (remap: -r {name}:=<driver topic>) and that its "
                    f"QoS is compatible (a reliable subscription gets nothing from a best-effort publisher)")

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
        """``off`` (use_mag false), ``no samples`` / ``none usable`` / ``stale`` (the filter carries on
        6-D), ``ok``: by the samples matched to an IMU sample, not those merely received."""
        if not self._use_mag:
            return "off"
        if self._last_mag is None:
            return ("no samples: 6-D" if not self.counters["mag_received"] else
                    "none usable (see mag_dropped_*): 6-D")
        if now - self._last_mag > stale_after:
            return f"stale: none for {now - self._last_mag:.1f} s, 6-D"
        return "ok: 9-D"

    def reset_filter(self) -> None:
        self.ukf.reset(keep_counters=True)
        self.counters["resets"] += 1

    # -- data -----------------------------------------------------------------------------------------
    def _on_raw(self, raw: bytes) -> None:
        """Subscription callback (a serialized Imu): filters this input and every other one already
        waiting, in order of arrival (see :class:`Diagnostics`: overload). rclpy's EventsExecutor
        (7.1.6) cannot pass the DDS message info to a callback, so only the inputs taken here have
        it: their receive time is the DDS one, the first input's the callback's (or, when others
        waited behind it, just before theirs: it arrived first)."""
        handle = self.sub.handle
        limit = self._input_queue_size
        cap = MAX_TAKE if limit else MAX_BATCH
        received = time.time()
        batch: list = [(raw, None)]
        with handle:
            while len(batch) < cap:
                item = handle.take_message(Imu, True)
                if item is None:
                    break
                batch.append(item)
        taken = len(batch)
        self.diagnostics.on_batch(taken)
        if taken > 1:
            received = min(received, batch[1][1]["received_timestamp"] * 1e-9 - 1e-6)
        if limit and taken > limit:          # the node is behind: keep the newest ``limit``
            self.counters["received"] += taken - limit
            self.counters["dropped_queue_full"] += taken - limit
            batch = batch[taken - limit:]
        for raw, info in batch:
            if info is not None:
                self.diagnostics.on_lag(time.time_ns() - info["source_timestamp"])
                received = info["received_timestamp"] * 1e-9
            self._process(raw, received)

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
        """A magnetometer sample (tesla): queued for the IMU sample stamped after it."""
        self.counters["mag_received"] += 1
        f = msg.magnetic_field
        if not (math.isfinite(f.x) and math.isfinite(f.y) and math.isfinite(f.z)):
            self.counters["mag_dropped_nonfinite"] += 1
            return
        stamp = seconds_from_stamp(msg.header.stamp.sec, msg.header.stamp.nanosec)
        if not math.isfinite(stamp):        # an invalid stamp (nanosec >= 1e9) would block the queue
            self.counters["mag_dropped_stamp"] += 1
            self._warn("mag_stamp", f"invalid stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}: this "
                                    "sample is dropped", self.mag_sub.topic_name)
            return
        self._mag_queue.append((stamp, f.x, f.y, f.z, msg.header.frame_id))

    def _mag_for(self, t: float, sample) -> np.ndarray:
        """The magnetometer sample of the IMU sample stamped ``t`` (NaN: none): those waiting are
        taken first, then the latest stamped before ``t`` and at most ``mag_max_age`` older is used
        (``imu_replay_node.sensor.magnetometer.match_to_imu`` is the same rule for the batch: a
        sample published right after its IMU sample has arrived by the next one). A sample whose
        frame_id is not the IMU's (both set) is dropped: the field must be in the IMU's axes."""
        handle = self.mag_sub.handle
        with handle:
            while (item := handle.take_message(MagneticField, False)) is not None:
                self._on_mag(item[0])
        m, queue = self._mag, self._mag_queue
        m[0] = m[1] = m[2] = math.nan
        # a sample stamped further ahead of this IMU sample than a stamp jump (a clock in the future,
        # or from before both drivers restarted) would wait in front of every later one: dropped
        while queue and queue[0][0] > t + self._config.max_stamp_jump:
            queue.popleft()
            self.counters["mag_dropped_stamp"] += 1
            self._warn("mag_stamp", f"a sample stamped more than max_stamp_jump ({self._config.max_stamp_jump:g} s) "
                                    "after its IMU sample is dropped", self.mag_sub.topic_name)
        while queue and queue[0][0] < t:
            stamp, x, y, z, frame = queue.popleft()
            if frame and frame != (imu_frame := sample.frame_id) and imu_frame:
                self.counters["mag_dropped_frame"] += 1
                self._warn("mag_frame", f"frame_id '{frame}' is not the IMU's '{imu_frame}': the field must be "
                                        "given in the IMU's axes; these samples are dropped", self.mag_sub.topic_name)
            elif t - stamp <= self._mag_max_age:
                m[0], m[1], m[2] = x, y, z
                self._last_mag = time.monotonic()
            else:
                self.counters["mag_dropped_late"] += 1
        return m

    def _on_imu(self, msg: Imu, received: float = math.nan) -> None:
        """One input as a message object (in-process callers, tests): the subscription's path."""
        self._process(serialize_message(msg), time.time() if math.isnan(received) else received)

    def _warn(self, outcome: int | str, text: str, topic: str | None = None) -> None:
        """One warning line (on ``topic``, default the IMU's) for the first input of this kind, then
        at most every ``WARNING_PERIOD`` s."""
        now = time.monotonic()
        if now - self._warned.get(outcome, -math.inf) >= WARNING_PERIOD:
            first = outcome not in self._warned
            self._warned[outcome] = now
            self.get_logger().warning(f"{topic or self.sub.topic_name}: {text}" + (
                "" if first else f" (again; repeats throttled to one line per {WARNING_PERIOD:g} s)"))

    def _on_outcome(self, outcome: int, sample) -> None:
        """Say what the input rules did with an input that was not simply used (see ``_warn``)."""
        st = self.ukf.status
        if outcome == USED_RECEIVE_SPACING:
            self._warn(outcome, f"stamps not advancing (this one {sample.sec}.{sample.nanosec:09d} s): placed by "
                                f"the receive times' spacing ({st.stamps_not_advancing} so far; constant_dt sets a "
                                f"fixed step instead)")
        elif outcome == USED_AFTER_RESTART and st.state_resets > self._state_resets_warned:
            self._state_resets_warned = st.state_resets
            self._warn("state_reset", f"the filter state was not finite after the input stamped "
                                      f"{sample.sec}.{sample.nanosec:09d} s: filter restarted from it "
                                      f"({st.state_resets} so far; please report it with the input)")
        elif outcome == USED_AFTER_RESTART:
            self._warn(outcome, f"the stamps jumped (to {sample.sec}.{sample.nanosec:09d} s): filter restarted "
                                f"({st.time_jump_resets} so far; max_stamp_jump {self._config.max_stamp_jump:g} s)")
        else:
            self._warn(outcome, f"input {OUTCOMES[outcome]} (counted on /diagnostics)")

    def _process(self, raw: bytes, received: float) -> None:
        self.counters["received"] += 1
        self.diagnostics.on_input()
        try:
            sample = parse_imu(raw)
        except ValueError:          # not plain CDR (another encoding): rclpy decodes, we re-encode
            sample = parse_imu(serialize_message(deserialize_message(raw, Imu)))
        gyro, accel = sample.gyro, sample.accel
        t = seconds_from_stamp(sample.sec, sample.nanosec)
        started = time.perf_counter()
        outcome = self.ukf.advance(t, gyro, accel, self._mag_for(t, sample) if self._use_mag else None, received)
        self.diagnostics.on_outcome(outcome)
        if outcome != USED:
            self._on_outcome(outcome, sample)
            if outcome > USED_AFTER_RESTART:
                return
        if not self._axes_checked:
            self._axes_checked = True
            if (hint := axes_hint(accel)) is not None:
                self.get_logger().warning(f"{self.sub.topic_name}: {hint}")
        q, omega, cov = self.ukf.views()
        if self.world_frame != "enu":
            q = in_world(q, self.world_frame)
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
        if self.tf is not None or self.debug:
            self._publish_extras(sample, q)
        self.counters["published"] = n + 1
        self.diagnostics.on_processed(time.perf_counter() - started)

    def _publish_extras(self, sample, q: np.ndarray) -> None:
        """tf and the debug topics of one estimate (message objects: these are the optional outputs)."""
        header = deserialize_message(sample.raw, Imu).header
        if self.tf is not None:
            if header.frame_id:
                self.tf.sendTransform(transform_message(header, self.fixed_frame, header.frame_id, q, self.reverse_tf))
            else:       # tf2 refuses a transform to an unnamed frame (and its listeners log it, per message)
                self._warn("tf_frame", "this input's frame_id is empty: no tf is sent for it (tf needs the IMU's "
                                       "frame; set frame_id in the driver)")
        if self.debug:
            self.pub_rpy.publish(rpy_message(header, header.frame_id, q))
            level = quat.roll_pitch_from_accel(np.asarray(sample.accel))
            self.pub_rpy_raw.publish(rpy_message(header, header.frame_id, in_world(
                quat.from_euler_zyx([level[0], level[1], 0.0]), self.world_frame)))


def main(args: list[str] | None = None) -> int:
    """Console script ``ukf_orientation_node`` (``ros2 run ukf_orientation ukf_orientation_node``)."""
    def finish(node: UkfOrientationNode) -> None:
        st = node.ukf.status
        inputs = {k: getattr(st, k) for k in ("dropped_nonfinite", "dropped_out_of_range", "dropped_out_of_order",
                                              "dropped_repeated_stamp", "stamps_not_advancing", "time_jump_resets",
                                              "state_resets")}
        print(f"ukf_orientation_node: shutting down: {node.counters} {inputs}", file=sys.stderr, flush=True)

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
