"""``imu_replay_node``: replays an ``imuRaw*.mat`` log (and its Vicon file) as ROS 2 topics, or
a foreign IMU's BROAD-layout ``.mat`` (``imu_file:=``; SI units already, its ``opt_quat`` truth on
``vicon/orientation`` at the IMU's stamps, sample k at k / sampling_rate s).

Publishes

* ``imu/data_raw`` (sensor_msgs/Imu): calibrated with the ``accel_*``/``gyro_*`` parameters
  (``config/calibration.yaml``); specific force in m/s^2 (+g on z when level), body rate in rad/s,
  ``orientation_covariance[0] = -1`` (no orientation), diagonal covariances from
  ``accel_variance``/``gyro_variance``, frame ``frame_id``;
* ``imu/mag`` (sensor_msgs/MagneticField, frame ``frame_id``), only for a log with a magnetometer
  (a BROAD-layout file's ``imu_mag``, converted from uT to tesla): the same stamps and QoS as
  ``imu/data_raw``, each sample published right after its IMU message; covariance all zeros
  (unknown). The course rig has no magnetometer: its replay creates no ``imu/mag`` publisher;
* ``vicon/orientation`` (geometry_msgs/QuaternionStamped, frame ``fixed_frame``, world ENU): Vicon's
  body-to-world rotation at Vicon's own stamps, where the Vicon file exists (dropout frames are
  skipped);
* ``/clock`` (rosgraph_msgs/Clock) with the log time, when ``publish_clock`` is true.

Stamps are the log's unix times, or shifted so the first sample is "now" (``stamp_now``).
``rate`` is the playback speed (1.0 real time, 0 as fast as possible). Before the first message
it waits up to ``wait_timeout`` s for ``wait_for_subscribers`` subscribers on ``imu/data_raw``, then
``start_delay`` s more (the subscriber side of discovery completes a little later; a volatile
reader would miss what was sent before).
At the end of the log (unless ``loop``) it logs a summary and the process exits 0.
"""
from __future__ import annotations

import heapq
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from geometry_msgs.msg import QuaternionStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, MagneticField

from imu_replay_node.common.errors import ParameterError
from imu_replay_node.common.parameter_table import ParameterSpec, ParameterTable
from imu_replay_node.ros import topics
from imu_replay_node.ros.parameters import declare_table
from imu_replay_node.sensor.calibration import CALIBRATION_NODE as REPLAY_NODE
from imu_replay_node.sensor.calibration import PARAMETER_NAMES, ImuCalibration, load_calibration
from imu_replay_node.ros.publishing import (DEFAULT_PUBLISH_TIMEOUT, PublishAborted, PublishTimeoutError,
                                        publish_with_retry)
from imu_replay_node.sensor.logs import (imu_path, is_broad_layout, load_broad_log, load_imu_log, load_mat,
                                         load_vicon_log, vicon_path)
from imu_replay_node.ros.messages import magnetic_field_message, raw_imu_message, stamp, vicon_message
from imu_replay_node.sensor.quaternion import from_matrix
from imu_replay_node.ros.qos import make_qos
from imu_replay_node.ros.runtime import run_node

#: Messages published per timer tick at most when replaying as fast as possible.
BURST = 200
#: Event kinds of the replay schedule; at equal times they go out in this order.
_IMU, _MAG, _VICON = 0, 1, 2


def _vector3(name: str, description: str, unit: str, low: float, high: float) -> ParameterSpec:
    return ParameterSpec(name, (0.0, 0.0, 0.0), unit, description, low, high, runtime=False,
                         default_doc="config/calibration.yaml")


#: The parameters of ``imu_replay_node`` (docs/nodes.md shows this table).
PARAMETERS = ParameterTable(REPLAY_NODE, (
    ParameterSpec("data_dir", "", "", "the course rig's log folder, with imu/ (and vicon/)", runtime=False),
    ParameterSpec("dataset", "", "", "dataset number N of data_dir/imu/imuRawN.mat (a string or an integer)",
                  runtime=False, integer_text=True),
    ParameterSpec("imu_file", "", "", "the log to replay (instead of data_dir and dataset): the rig's imuRaw*.mat "
                  "or a foreign IMU's BROAD-layout .mat", runtime=False),
    ParameterSpec("vicon_file", "", "", "the rig's Vicon log for imu_file (optional)", runtime=False),
    _vector3("accel_bias", "calibration: accelerometer bias per body axis x y z", "counts", -1e5, 1e5),
    _vector3("accel_sensitivity", "calibration: accelerometer sensitivity per body axis x y z, negative where "
             "the axis reads flipped (non-zero)", "mV/g", -1e5, 1e5),
    _vector3("gyro_bias", "calibration: gyroscope bias per body axis x y z", "counts", -1e5, 1e5),
    _vector3("gyro_sensitivity", "calibration: gyroscope sensitivity per body axis x y z, signed (non-zero)",
             "mV/(rad/s)", -1e5, 1e5),
    ParameterSpec("accel_variance", (0.01, 0.01, 0.01), "(m/s^2)^2",
                  "published linear_acceleration_covariance diagonal", 0.0, 1e6, runtime=False),
    ParameterSpec("gyro_variance", (1e-4, 1e-4, 1e-4), "(rad/s)^2", "published angular_velocity_covariance diagonal",
                  0.0, 1e6, runtime=False),
    ParameterSpec("frame_id", "imu_link", "", "frame_id of the IMU messages (the body frame)", runtime=False),
    ParameterSpec("fixed_frame", "odom", "", "frame_id of the truth on vicon/orientation (an ENU world; the filter "
                  "node's default fixed_frame too)", runtime=False, required=True),
    ParameterSpec("rate", 1.0, "", "playback speed: 1 real time, 0 as fast as possible", 0.0, 1e6, runtime=False),
    ParameterSpec("loop", False, "", "start over at the end of the log", runtime=False),
    ParameterSpec("stamp_now", False, "", "shift the stamps so that the first sample is stamped now", runtime=False),
    ParameterSpec("publish_clock", False, "", "publish /clock with the log time", runtime=False),
    ParameterSpec("wait_for_subscribers", 0, "", "subscribers on imu/data_raw to wait for before the first message",
                  0, 1000, runtime=False),
    ParameterSpec("wait_timeout", 300.0, "s", "longest wait for wait_for_subscribers (a cold filter compiles its "
                  "kernels first)", 0.0, 86400.0, runtime=False),
    ParameterSpec("start_delay", 1.0, "s", "wait after the subscribers appeared: discovery completes on the "
                  "subscriber's side a little later, and a volatile reader misses what was sent before",
                  0.0, 3600.0, runtime=False),
    ParameterSpec("qos_depth", 1000, "messages", "publisher history depth", 1, 100000, runtime=False),
    ParameterSpec("publish_timeout", DEFAULT_PUBLISH_TIMEOUT, "s", "a message is retried this long while a reliable "
                  "subscriber back-pressures (history full) before the replay gives up and exits 1", 0.0, 86400.0,
                  low_inclusive=False, runtime=False),
    ParameterSpec("qos_history", "keep_all", "", "keep_all (reliable back-pressure, lossless) or keep_last "
                  "(qos_depth)", runtime=False, choices=("keep_all", "keep_last")),
))


class ImuReplayNode(Node):
    """Log replay (see module docstring); ``parameter_overrides`` as for any rclpy Node;
    ``params_files``: the parameter files the process was started with (for the unknown-key rule).

    Raises the package's user errors (LogFormatError, ParameterError) from the constructor when
    the log or the parameters are unusable.
    """

    def __init__(self, params_files: Sequence[str] = (), **kwargs):
        super().__init__(REPLAY_NODE, **kwargs)
        p = declare_table(self, PARAMETERS, load_calibration().as_parameters(), params_files)
        self.calibration = ImuCalibration.from_parameters({n: p[n] for n in PARAMETER_NAMES},
                                                          source="imu_replay_node parameters")
        if p["imu_file"]:
            imu_file = Path(p["imu_file"])
            vicon_file = Path(p["vicon_file"]) if p["vicon_file"] else None
        elif p["data_dir"] and str(p["dataset"]) != "":
            imu_file = imu_path(p["data_dir"], p["dataset"])
            vp = vicon_path(p["data_dir"], p["dataset"])
            vicon_file = vp if vp.exists() else None
        else:
            raise ParameterError("parameters: expected 'imu_file', or 'data_dir' and 'dataset'")
        data = load_mat(imu_file)
        truth_t = truth_q = None
        self.mag: np.ndarray | None = None      # (T, 3) tesla where the log has a magnetometer
        if is_broad_layout(data):       # a foreign IMU already in SI units (BROAD layout), truth inside
            log = load_broad_log(imu_file, data)
            self.imu_t, self.accel, self.gyro, self.mag = log.t, log.accel, log.gyro, log.mag
            if log.truth is not None:
                ok = np.all(np.isfinite(log.truth), axis=1)            # normalised; NaN = no truth
                truth_t, truth_q = log.t[ok], log.truth[ok]
            self.vicon_log = None
        else:                           # the course rig: raw counts through the calibration, Vicon apart
            imu_log = load_imu_log(imu_file)
            self.imu_t = imu_log.t
            self.accel = self.calibration.accel(imu_log.counts)
            self.gyro = self.calibration.gyro(imu_log.counts)
            self.vicon_log = load_vicon_log(vicon_file) if vicon_file else None
        self.accel_variance = np.asarray(p["accel_variance"], float)
        self.gyro_variance = np.asarray(p["gyro_variance"], float)
        self.frame_id, self.fixed_frame = p["frame_id"], p["fixed_frame"]
        self.rate, self.loop = float(p["rate"]), bool(p["loop"])
        self.stamp_now, self.publish_clock = bool(p["stamp_now"]), bool(p["publish_clock"])
        self.wait_for, self.wait_timeout = int(p["wait_for_subscribers"]), float(p["wait_timeout"])
        self.start_delay = float(p["start_delay"])
        self.publish_timeout = float(p["publish_timeout"])
        self.publish_waits = 0          # failed publish attempts under back-pressure (retried)
        self.failed: str | None = None  # why the replay gave up, if it did
        self.stop_requested = lambda: False   # run_node sets this to its signal flag
        self._matched_at: float | None = None

        qos = lambda: make_qos(p["qos_history"], int(p["qos_depth"]))
        # qos_overrides./imu/data_raw...; a profile of its own for each (overrides change it in place)
        overridable = QoSOverridingOptions.with_default_policies()
        self.pub_imu = self.create_publisher(Imu, topics.IMU_RAW, qos(), qos_overriding_options=overridable)
        # only a log with a magnetometer gets an imu/mag publisher (no empty topic for the rig)
        self.pub_mag = (self.create_publisher(MagneticField, topics.IMU_MAG, qos(),
                                              qos_overriding_options=overridable) if self.mag is not None else None)
        self.pub_vicon = self.create_publisher(QuaternionStamped, topics.VICON, qos(),
                                               qos_overriding_options=overridable)
        self.pub_clock = self.create_publisher(Clock, topics.CLOCK, 10) if self.publish_clock else None
        if truth_t is not None:
            self.vicon_t, self.vicon_q = truth_t, truth_q
        elif self.vicon_log is not None:
            ok = self.vicon_log.valid
            self.vicon_t = self.vicon_log.t[ok]
            self.vicon_q = from_matrix(self.vicon_log.rotations[ok])
        else:
            self.vicon_t = np.zeros(0)
            self.vicon_q = np.zeros((0, 4))
        self.published = {topics.IMU_RAW: 0, topics.VICON: 0}
        if self.mag is not None:
            self.published[topics.IMU_MAG] = 0
        self.loops = 0
        self.done = False
        self._created = time.monotonic()
        self._start_wall: float | None = None
        self._events = self._schedule()
        self.timer = self.create_timer(0.001, self._tick)
        self.get_logger().info(f"replaying {imu_file} ({len(self.imu_t)} IMU samples"
                               + (", magnetometer" if self.mag is not None else "")
                               + (f", {len(self.vicon_t)} truth frames" if len(self.vicon_t) else ", no truth")
                               + f") at rate {self.rate:g}")

    def _schedule(self):
        """Merged, time-ordered (t, kind, index) events of one pass over the log."""
        imu = ((float(t), _IMU, i) for i, t in enumerate(self.imu_t))
        vic = ((float(t), _VICON, i) for i, t in enumerate(self.vicon_t))
        if self.mag is None:
            return iter(heapq.merge(imu, vic))
        mag = ((float(t), _MAG, i) for i, t in enumerate(self.imu_t))
        return iter(heapq.merge(imu, mag, vic))

    def _t0(self) -> float:
        return float(self.imu_t[0] if not len(self.vicon_t) else min(self.imu_t[0], self.vicon_t[0]))

    def _tick(self) -> None:
        if self.done:
            return
        if self._start_wall is None:
            now = time.monotonic()
            waited = now - self._created
            if self.pub_imu.get_subscription_count() < self.wait_for and waited < self.wait_timeout:
                return
            if self.wait_for > 0:
                self._matched_at = self._matched_at or now
                if now - self._matched_at < self.start_delay:
                    return
            if self.pub_imu.get_subscription_count() < self.wait_for:
                self.get_logger().warning(f"starting after {waited:.1f} s with "
                                          f"{self.pub_imu.get_subscription_count()} of {self.wait_for} subscribers")
            if self.wait_for > 0:
                readers = sorted({(e.node_namespace.rstrip("/") + "/" + e.node_name)
                                  for e in self.get_subscriptions_info_by_topic(self.pub_imu.topic_name)})
                self.get_logger().info(f"starting: {self.pub_imu.get_subscription_count()} subscriber(s) on "
                                       f"{self.pub_imu.topic_name} ({', '.join(readers) or 'none in the graph yet'})")
            self._start_wall = time.monotonic()
            self._shift = (time.time() - self._t0()) if self.stamp_now else 0.0
            self._pending = next(self._events, None)
        sent = 0
        while self._pending is not None and sent < BURST:
            t, kind, i = self._pending
            if self.rate > 0 and (t - self._t0()) / self.rate > time.monotonic() - self._start_wall:
                return
            try:
                self._publish(t + self._shift, kind, i)
            except PublishAborted:
                return
            except PublishTimeoutError as exc:
                self.failed = f"{exc}; published {self.published} before that"
                self.done = True
                return
            sent += 1
            self._pending = next(self._events, None)
        if self._pending is None:
            if self.loop:
                self.loops += 1
                self._events = self._schedule()
                self._start_wall = time.monotonic()
                self._pending = next(self._events, None)
            else:
                self.done = True
                self.get_logger().info(f"log finished: published {self.published}; waited "
                                       f"{self.publish_waits} times for slow subscribers (back-pressure)")

    def wait_for_delivery(self, timeout: float = 10.0) -> bool:
        """Block until every subscriber acknowledged everything published (reliable QoS), so the
        tail of the log is not lost when the process exits."""
        from rclpy.duration import Duration
        pubs = [p for p in (self.pub_imu, self.pub_mag, self.pub_vicon) if p is not None]
        return all(pub.wait_for_all_acked(Duration(seconds=timeout)) for pub in pubs)

    def _on_wait(self, attempt: int, waited: float) -> None:
        self.publish_waits += 1
        if attempt == 1 or attempt % 50 == 0:
            self.get_logger().info(f"subscriber back-pressure: waiting to publish ({waited:.1f} s, "
                                   f"{self.publish_waits} waits so far; gives up after {self.publish_timeout:g} s)")

    def _send(self, publisher, msg) -> None:
        publish_with_retry(publisher, msg, timeout=self.publish_timeout, on_wait=self._on_wait,
                           should_stop=self.stop_requested)

    def _publish(self, t: float, kind: int, i: int) -> None:
        if self.pub_clock is not None and kind != _MAG:      # a magnetometer sample shares its IMU's time
            self._send(self.pub_clock, Clock(clock=stamp(t)))
        if kind == _IMU:
            self._send(self.pub_imu, raw_imu_message(t, self.frame_id, self.accel[i], self.gyro[i],
                                                     self.accel_variance, self.gyro_variance))
            self.published[topics.IMU_RAW] += 1
        elif kind == _MAG:
            assert self.pub_mag is not None and self.mag is not None
            self._send(self.pub_mag, magnetic_field_message(t, self.frame_id, self.mag[i]))
            self.published[topics.IMU_MAG] += 1
        else:
            self._send(self.pub_vicon, vicon_message(t, self.fixed_frame, self.vicon_q[i]))
            self.published[topics.VICON] += 1


def main(args: list[str] | None = None) -> int:
    """Console script ``imu_replay_node`` (``ros2 run ukf_orientation imu_replay_node``)."""
    failed = []

    def finish(node: ImuReplayNode) -> None:
        if node.failed:
            failed.append(node.failed)
            return
        # a slow subscriber may still hold back thousands of messages: wait as long as for one publish
        if node.done and not node.wait_for_delivery(timeout=node.publish_timeout):
            node.get_logger().warning(f"not every subscriber acknowledged the last messages within "
                                      f"{node.publish_timeout:g} s (publish_timeout)")
    code = run_node("imu_replay_node", lambda files: ImuReplayNode(files), args, done=lambda node: node.done,
                    drain_seconds=0.2, finish=finish)
    if failed and code == 0:
        print(f"imu_replay_node: error: {failed[0]}", file=sys.stderr)
        return 1
    return code

if __name__ == "__main__":
    sys.exit(main())
