"""The parameter table of ``ukf_orientation_node`` and :class:`FilterConfig` (no rclpy needed).

One table, :data:`PARAMETERS` (a :class:`~imu_replay_node.common.parameter_table.ParameterTable`),
holds each parameter's name, default, unit, valid range, description and whether it may change
while the node runs. It is read by :class:`FilterConfig` (validation), by the node (its
``ParameterDescriptor``\\ s), by the parameter-file reader (unknown keys are errors) and by the
parameter table of ``docs/nodes.md`` (checked by a test).

Diagonals (6 values) are ordered (rot x, y, z, omega x, y, z) or (accel x, y, z, gyro x, y, z),
body frame (REP 103: x forward, y left, z up).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

from imu_replay_node.common.errors import ParameterError
from imu_replay_node.common.parameter_table import ParameterSpec, ParameterTable, Value

#: The filter node's name: its section in parameter files.
FILTER_NODE = "ukf_orientation_node"
#: The world conventions of the outputs (``world_frame``): ENU (REP 103), NED, NWU (imu_tools' names).
WORLD_FRAMES = ("enu", "ned", "nwu")


def _diag(rot: float, rate: float) -> tuple[float, ...]:
    return (rot,) * 3 + (rate,) * 3


_FILTER = (
    ParameterSpec("initial_covariance", (0.01479, 0.01479, 2.958e-7, 0.02958, 0.02958, 0.02958), "rad^2, (rad/s)^2",
                  "diagonal of P0: orientation about the world x, y (tilt), z (heading) axes; body rate",
                  1e-12, 100.0),
    ParameterSpec("process_noise", _diag(2.367e-5, 2.958), "rad^2/s, (rad/s)^2/s",
                  "diagonal of the continuous-time process noise R (times each step's dt)", 1e-12, 1e4),
    ParameterSpec("measurement_noise", _diag(0.1479, 2.367e-6), "(m/s^2)^2 s, (rad/s)^2 s",
                  "noise densities of accelerometer x y z, gyroscope x y z: a sample's variance is this / dt, "
                  "so any rate gets the same weight per second", 1e-10, 1e3),
    ParameterSpec("gravity", 9.81, "m/s^2", "gravity magnitude of the accelerometer model R^T [0, 0, g]",
                  9.0, 10.5),
    ParameterSpec("mean_tolerance", 1e-6, "rad", "gradient-descent quaternion mean: stop below this mean error",
                  1e-12, 0.1),
    ParameterSpec("mean_max_iterations", 20, "", "gradient-descent quaternion mean: iteration cap", 1, 1000),
    ParameterSpec("accel_norm_gate", math.inf, "m/s^2",
                  "skip the accelerometer update when | |a| - gravity | exceeds this (inf: off)",
                  0.0, 1000.0, low_inclusive=False, inf_allowed=True),
    ParameterSpec("accel_mahalanobis_gate", math.inf, "",
                  "skip it when the innovation's squared Mahalanobis distance exceeds this (chi^2, 3 dof; inf: off)",
                  0.1, 1e6, inf_allowed=True),
    ParameterSpec("frozen_gyro_samples", 0, "samples",
                  "window of the frozen-gyro detector (0: off; sensor-specific, see config/penn_rig.yaml)", 0, 100000),
    ParameterSpec("frozen_gyro_tolerance", 0.025, "rad/s",
                  "peak-to-peak gyro spread that counts as stuck (about one ADC count)", 0.0, 10.0),
    ParameterSpec("frozen_accel_motion", 0.3, "m/s^2",
                  "peak-to-peak accelerometer change that shows the board moves (frozen-gyro detector)", 0.0, 100.0),
    ParameterSpec("frozen_gyro_still_samples", 0, "samples",
                  "frozen-gyro detector: a gyro stuck (within frozen_gyro_tolerance) this long at a reading of at "
                  "least static_gyro_threshold is frozen even while the accelerometer is still: a board at rest "
                  "reads its bias, a turning one does not hold one count that long (0: only with accelerometer "
                  "motion)", 0, 100000),
    ParameterSpec("frozen_gyro_pseudo_std", 0.1633, "rad/s",
                  "std of the zero-rate pseudo measurement replacing a frozen gyro (inf: drop the gyro update)",
                  1e-4, 100.0, inf_allowed=True),
    ParameterSpec("gyro_saturation", math.inf, "rad/s",
                  "a gyro sample with a component this large is saturated and not used (inf: off; the sensor's range)",
                  0.1, 1000.0, inf_allowed=True),
    ParameterSpec("startup_bias_seconds", 1.0, "s",
                  "initial stretch over which a static board's gyro bias is averaged (0: off)", 0.0, 600.0),
    ParameterSpec("static_gyro_threshold", 0.1, "rad/s", "static (start-up bias) if |gyro| is below this",
                  1e-4, 100.0),
    ParameterSpec("static_accel_threshold", 0.5, "m/s^2",
                  "static (start-up bias) if | |a| - gravity | is below this", 1e-3, 100.0),
    ParameterSpec("max_dt", 0.1, "s", "a step longer than this and than 5 typical steps is a gap in the input, "
                  "bridged with the longer of the two", 1e-4, 10.0),
    ParameterSpec("gyro_bias_estimation", True, "",
                  "estimate the gyro bias as a state (n = 9: orientation, rate, bias; false: the seed's 6-state UKF "
                  "with the start-up bias held fixed)", runtime=False),
    ParameterSpec("gyro_bias_noise", 2.958e-9, "(rad/s)^2/s", "random-walk density of the gyro bias state", 1e-16, 1.0),
    ParameterSpec("initial_gyro_bias_std", 0.005436, "rad/s",
                  "std of the initial gyro bias (the start-up mean when the board rests, else zero)", 1e-6, 1.0),
    ParameterSpec("accel_lowpass_seconds", 2.0, "s",
                  "low-pass the accelerometer with this time constant in an almost inertial frame (VQF's "
                  "tauAcc: gravity passes, the body's own accelerations average out; 0: raw accelerometer)",
                  0.0, 100.0),
    ParameterSpec("accel_lowpass_noise", 0.01183, "(m/s^2)^2 s",
                  "noise density of the low-passed accelerometer (used instead of measurement_noise's accelerometer "
                  "part while accel_lowpass_seconds > 0)", 1e-10, 1e3),
    ParameterSpec("accel_lowpass_estimate_frame", True, "",
                  "6-D: low-pass in the world frame of the filter's own estimate (moved by the gyro over each step), "
                  "which the filter holds to gravity, instead of VQF's gyro-integrated frame, which drifts with the "
                  "gyro's scale errors (9-D, once a magnetometer heading is fused: the gyro-integrated frame)"),
    ParameterSpec("accel_decouple_heading", True, "",
                  "6-D too: the accelerometer update corrects inclination only (its gain's rotation projected off the "
                  "world vertical, as always once a magnetometer heading is fused). Gravity holds no heading; "
                  "without this the filter's tilt-heading correlations let it turn the heading (false: the full gain)"),
    ParameterSpec("rest_seconds", 1.5, "s",
                  "the board is at rest after this long quiet (0: no rest detection)", 0.0, 600.0),
    ParameterSpec("rest_gyro_threshold", 0.035, "rad/s",
                  "quiet: the gyro deviates from its 0.5 s low-pass by less than this (and the low-passed gyro is "
                  "below static_gyro_threshold)", 1e-4, 10.0),
    ParameterSpec("rest_accel_threshold", 0.5, "m/s^2",
                  "quiet: the accelerometer deviates from its 0.5 s low-pass by less than this", 1e-3, 100.0),
    ParameterSpec("rest_rate_std", 0.005436, "rad/s",
                  "std of the zero-rate pseudo measurement at rest (inf: rest only reported)",
                  1e-5, 100.0, inf_allowed=True),
    ParameterSpec("smoother_noise_scale", 0.58, "",
                  "the RTS smoother (batch only; the node ignores it) runs with every noise variance of this table "
                  "multiplied by this: it sets the level of the smoothed covariance and leaves the smoothed estimate "
                  "as it is (FilterConfig.noise_scaled)", 1e-3, 1e3),
    ParameterSpec("mag_heading_noise", 0.008874, "rad^2 s",
                  "noise density of the magnetometer's heading (a sample's variance is this / dt)", 1e-8, 1e4),
    ParameterSpec("mag_norm_tolerance", 0.1, "",
                  "magnetic disturbance: the field's norm differs from the learned reference by more than this "
                  "fraction", 0.001, 10.0),
    ParameterSpec("mag_dip_tolerance", 0.175, "rad",
                  "magnetic disturbance: the field's dip differs from the learned reference by more than this "
                  "(0.175 rad = 10 deg)", 0.001, 3.2),
    ParameterSpec("mag_heading_gate", 0.26, "rad",
                  "magnetic disturbance: the field's heading disagrees with the prediction by more than 3 sigma plus "
                  "this (0.26 rad = 15 deg)", 0.0, 3.2),
    ParameterSpec("mag_rejection_seconds", 60.0, "s",
                  "a disturbance lasting this long, whose field has been steady for 5 s, becomes the new reference "
                  "(recovery)", 0.0, 3600.0),
    ParameterSpec("mag_reference_seconds", 20.0, "s",
                  "time constant of the reference field's norm and dip, learned while undisturbed", 0.01, 3600.0),
    ParameterSpec("declination", 0.0, "rad",
                  "magnetic declination, east positive: 0 gives heading relative to magnetic north; the local "
                  "value gives true north", -3.15, 3.15),
    ParameterSpec("mag_hard_iron", (0.0, 0.0, 0.0), "T",
                  "hard-iron offset subtracted from the magnetometer (calibrate_mag writes it)", -1.0, 1.0),
    ParameterSpec("mag_soft_iron", (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), "",
                  "soft-iron matrix (row-major 3 x 3) applied after the offset (calibrate_mag writes it)",
                  -100.0, 100.0),
    # estimator round two (benchmarks/estimator_round2.md): the process model grows with the rate and
    # about the heading; the smoother's own accelerometer low-pass and its 9-D gain split about the vertical
    ParameterSpec("rate_orientation_noise", 2.241e-6, "s",
                  "orientation process noise added per (rad/s)^2 of the bias-corrected gyro rate (rad^2/s per "
                  "(rad/s)^2: gyro scale-factor, misalignment and timing errors grow with the rate; 0: off)",
                  0.0, 1.0),
    ParameterSpec("heading_process_noise", 0.0, "rad^2/s",
                  "orientation process noise about the world vertical, added to process_noise's (gyro scale-factor "
                  "errors integrate into the heading; a fused magnetometer then weighs more; 0: off)", 0.0, 1.0),
    ParameterSpec("smoother_accel_lowpass_seconds", 0.5, "s",
                  "the smoother's forward pass low-passes the accelerometer with this time constant (batch only; "
                  "0: the raw accelerometer with measurement_noise)", 0.0, 100.0),
    ParameterSpec("smoother_accel_lowpass_noise", 0.04733, "(m/s^2)^2 s",
                  "noise density of that low-passed accelerometer (while smoother_accel_lowpass_seconds > 0; before "
                  "smoother_noise_scale)", 1e-10, 1e3),
    ParameterSpec("smoother_zero_phase_seconds", 1.0, "s",
                  "6-D smoother (batch only): its forward pass measures the accelerometer low-passed forward and "
                  "backward with this time constant in the world frame of the online estimate (zero phase, as "
                  "offline VQF; one online pass first), instead of smoother_accel_lowpass_seconds' causal low-pass "
                  "(0: off; 9-D runs keep the causal one)", 0.0, 100.0),
    ParameterSpec("smoother_zero_phase_noise", 0.02367, "(m/s^2)^2 s",
                  "noise density of that zero-phase accelerometer (before smoother_noise_scale)", 1e-10, 1e3),
    ParameterSpec("smoother_decouple_heading", True, "",
                  "9-D smoother (batch only): split its gain about the world vertical as the forward pass does (a "
                  "heading difference does not tilt the smoothed estimate, a tilt difference does not turn it)"),
    # the input rules (kernels._admit), the same for the node and the batch
    ParameterSpec("max_angular_rate", 100.0, "rad/s",
                  "a sample with a |gyro| component above this is dropped (default: beyond any MEMS gyro's "
                  "range, 2000-4000 deg/s; set your sensor's; inf: off, up to 1e6)", 0.1, 1000.0, inf_allowed=True),
    ParameterSpec("max_acceleration", 2000.0, "m/s^2",
                  "a sample with an |accel| component above this is dropped (default: beyond any MEMS "
                  "accelerometer's range, 16-200 g; set your sensor's; inf: off, up to 1e6)", 1.0, 10000.0,
                  inf_allowed=True),
    ParameterSpec("constant_dt", 0.0, "s",
                  "> 0: every step is this long and the stamps are ignored (imu_tools' constant_dt); 0: the stamps, "
                  "or the receive times' spacing where the stamps do not advance", 0.0, 10.0),
    ParameterSpec("max_stamp_jump", 10.0, "s",
                  "a stamp this much ahead of the last (a clock set after boot), or behind it by more than a gap "
                  "(a looped replay, a restarted driver), restarts the filter from that sample", 1e-3, 1e9,
                  inf_allowed=True),
)

_NODE = (
    ParameterSpec("use_mag", False, "",
                  "subscribe imu/mag (sensor_msgs/MagneticField, tesla) and fuse it (9-D: heading relative to "
                  "magnetic north); without samples the filter carries on 6-D", runtime=False, in_filter=False),
    ParameterSpec("mag_max_age", 0.1, "s",
                  "a magnetometer sample is used at the first IMU sample at or after its stamp, and only within "
                  "this long of it", 1e-4, 10.0, in_filter=False),
    ParameterSpec("world_frame", "enu", "",
                  "the world convention of the published orientation (REP 103: enu; ned; nwu, as imu_tools); the "
                  "filter runs in ENU and converts at the outputs", runtime=False, in_filter=False,
                  choices=WORLD_FRAMES, hint="world_frame names a convention; the frame id is fixed_frame"),
    ParameterSpec("fixed_frame", "odom", "",
                  "frame_id of orientation, pose and the tf parent (REP 105: odom, as imu_tools)", runtime=False,
                  in_filter=False, required=True),
    ParameterSpec("publish_tf", False, "",
                  "broadcast the orientation on tf: fixed_frame -> the IMU message's frame_id (needs tf2_ros)",
                  runtime=False, in_filter=False),
    ParameterSpec("reverse_tf", False, "",
                  "with publish_tf: broadcast the inverse, the IMU's frame_id -> fixed_frame (imu_tools' reverse_tf)",
                  runtime=False, in_filter=False),
    ParameterSpec("publish_debug_topics", False, "",
                  "also publish imu/rpy/filtered (geometry_msgs/Vector3Stamped: roll, pitch, yaw in rad, ZYX, as "
                  "imu_tools) and imu/rpy/raw (the accelerometer's roll and pitch)", runtime=False, in_filter=False),
    ParameterSpec("mag_bias_x", 0.0, "T", "imu_tools' name for mag_hard_iron[0] (x); give one or the other",
                  -1.0, 1.0, runtime=False, in_filter=False),
    ParameterSpec("mag_bias_y", 0.0, "T", "imu_tools' name for mag_hard_iron[1] (y)", -1.0, 1.0, runtime=False,
                  in_filter=False),
    ParameterSpec("mag_bias_z", 0.0, "T", "imu_tools' name for mag_hard_iron[2] (z)", -1.0, 1.0, runtime=False,
                  in_filter=False),
    ParameterSpec("no_input_warning", 5.0, "s",
                  "no message within this long of ready: one warning naming the topic and its QoS (0: never)",
                  0.0, 3600.0, runtime=False, in_filter=False),
    ParameterSpec("qos_depth", 100, "messages",
                  "history depth of the subscriptions and publishers (with keep_last: what a slow subscriber can "
                  "fall behind before it loses its own oldest messages)", 1, 100000, runtime=False, in_filter=False),
    ParameterSpec("input_reliability", "best_effort", "",
                  "reliability of the imu/data_raw subscription: best_effort takes both sensor-data (best-effort) "
                  "and reliable publishers but may drop under overload; reliable is lossless with reliable "
                  "publishers (back-pressure) and gets nothing from best-effort ones",
                  runtime=False, in_filter=False, choices=("reliable", "best_effort")),
    ParameterSpec("output_reliability", "reliable", "",
                  "reliability of orientation, imu/data and pose: reliable serves every subscriber "
                  "(best-effort ones too); best_effort serves only best-effort subscribers",
                  runtime=False, in_filter=False, choices=("reliable", "best_effort")),
    ParameterSpec("qos_history", "keep_last", "",
                  "keep_last (live: a slow subscriber loses only its own old messages) or keep_all (lossless: a "
                  "slow reliable subscriber back-pressures the node; the replay pipeline's choice)",
                  runtime=False, in_filter=False, choices=("keep_last", "keep_all")),
    ParameterSpec("position_variance", 1.0e6, "m^2", "variance of the (unknown, zero) position in pose",
                  0.0, 1e12, runtime=False, in_filter=False),
    ParameterSpec("imu_data_every", 1, "inputs",
                  "publish imu/data for every N-th filtered input (1: each, 0: off; orientation: always each)",
                  0, 1000000, in_filter=False),
    ParameterSpec("pose_every", 1, "inputs", "publish pose for every N-th filtered input (1: each, 0: off)",
                  0, 1000000, in_filter=False),
    ParameterSpec("publish_timeout", 60.0, "s",
                  "an output blocked by a subscriber that does not keep up is retried this long, then dropped "
                  "with one error line (counted as dropped_outputs)", 0.1, 3600.0, runtime=False, in_filter=False),
    ParameterSpec("input_queue_size", 0, "messages",
                  "inputs kept when more wait than this (node behind): older ones dropped, counted as "
                  "dropped_queue_full; 0: none dropped (reliable QoS back-pressures the publisher)",
                  0, 100000, in_filter=False),
    ParameterSpec("diagnostics_period", 1.0, "s", "period of /diagnostics", 0.05, 3600.0,
                  runtime=False, in_filter=False),
    ParameterSpec("stale_timeout", 1.0, "s", "input older than this is reported stale on /diagnostics",
                  0.01, 3600.0, in_filter=False),
)

#: imu_filter_madgwick's parameters that have no meaning here, and what to use instead (a file
#: moved over from imu_tools gets one line naming each; every other of its keys is accepted).
IMU_TOOLS_REFUSED = {
    "gain": "there is no Madgwick gain: the noise parameters (measurement_noise, process_noise) set the weighting",
    "zeta": "the gyro bias is a filter state: gyro_bias_estimation and gyro_bias_noise",
    "stateless": "the filter always integrates the gyro; for orientation from the accelerometer alone use "
                 "imu_replay_node.sensor.quaternion.roll_pitch_from_accel offline",
    "orientation_stddev": "the published covariance is the filter's own (from its state covariance); "
                          "see noise_scaled in the docs to change its level",
}

#: Every parameter of ``ukf_orientation_node``, by name (filter parameters first).
PARAMETERS = ParameterTable(FILTER_NODE, _FILTER + _NODE, refused=IMU_TOOLS_REFUSED)
#: The names of the :class:`FilterConfig` fields.
FILTER_PARAMETER_NAMES: tuple[str, ...] = tuple(p.name for p in _FILTER)


_D = {p.name: p.default for p in _FILTER}


#: ``mag_soft_iron``'s determinant relative to that of a rotation scaled to its norm: below it, singular.
MIN_SOFT_IRON_DETERMINANT = 1e-6


@dataclass(frozen=True)
class FilterConfig:
    """Tuning and switches of the filter: the filter rows of :data:`PARAMETERS` (units, ranges and
    meaning there). Every field is a ROS parameter of ``ukf_orientation_node`` (``config/ukf.yaml``);
    construction validates every field against the table and raises :class:`ParameterError`.

    The defaults serve any MEMS IMU at any rate (``config/ukf.yaml`` holds the same values; the
    course board's settings are the rig profile ``config/penn_rig.yaml``): a tilt known to a few
    degrees and the heading pinned (it defines the world yaw, until a magnetometer gives north);
    the estimator's extensions on (gyro-bias state, rest detection, accelerometer low-pass in an
    almost inertial frame); no sensor-specific checks (saturation, frozen readings). The noise
    values' ratios were chosen for accuracy: orientation and gyroscope noise by ``tools/tune.py
    --broad`` on BROAD trials (held-out folds); the rate's (a hand's angular accelerations) and the
    magnetometer's heading noise from 9-D folds, the low-pass (2 s) and its noise from 6-D folds,
    the raw accelerometer's density (what the smoother uses) from smoothed folds
    (``benchmarks/broad.py --cv``). Estimator round two (``benchmarks/estimator_round2.md``,
    each choice on two folds by motion type and scored on the third): the smoother's own short
    low-pass (0.5 s, 8x the online density) and its 9-D gain split about the vertical; the
    low-passed accelerometer's density x2 with ``rate_orientation_noise``; the gyro's density x0.1
    and the orientation's process noise x2. Their common level and the smoother's
    ``smoother_noise_scale`` (0.58) were then chosen for an honest covariance, by the NEES on
    folds (``tools/tune.py --broad --levels``, docs/estimator.md). Last, the 6-D smoother's
    zero-phase accelerometer (1 s, half the causal one's density; 6-D folds)."""

    initial_covariance: tuple[float, ...] = _D["initial_covariance"]
    process_noise: tuple[float, ...] = _D["process_noise"]
    measurement_noise: tuple[float, ...] = _D["measurement_noise"]
    gravity: float = _D["gravity"]
    mean_tolerance: float = _D["mean_tolerance"]
    mean_max_iterations: int = _D["mean_max_iterations"]
    accel_norm_gate: float = _D["accel_norm_gate"]
    accel_mahalanobis_gate: float = _D["accel_mahalanobis_gate"]
    frozen_gyro_samples: int = _D["frozen_gyro_samples"]
    frozen_gyro_tolerance: float = _D["frozen_gyro_tolerance"]
    frozen_accel_motion: float = _D["frozen_accel_motion"]
    frozen_gyro_still_samples: int = _D["frozen_gyro_still_samples"]
    frozen_gyro_pseudo_std: float = _D["frozen_gyro_pseudo_std"]
    gyro_saturation: float = _D["gyro_saturation"]
    startup_bias_seconds: float = _D["startup_bias_seconds"]
    static_gyro_threshold: float = _D["static_gyro_threshold"]
    static_accel_threshold: float = _D["static_accel_threshold"]
    max_dt: float = _D["max_dt"]
    gyro_bias_estimation: bool = _D["gyro_bias_estimation"]
    gyro_bias_noise: float = _D["gyro_bias_noise"]
    initial_gyro_bias_std: float = _D["initial_gyro_bias_std"]
    accel_lowpass_seconds: float = _D["accel_lowpass_seconds"]
    accel_lowpass_noise: float = _D["accel_lowpass_noise"]
    accel_lowpass_estimate_frame: bool = _D["accel_lowpass_estimate_frame"]
    accel_decouple_heading: bool = _D["accel_decouple_heading"]
    rest_seconds: float = _D["rest_seconds"]
    rest_gyro_threshold: float = _D["rest_gyro_threshold"]
    rest_accel_threshold: float = _D["rest_accel_threshold"]
    rest_rate_std: float = _D["rest_rate_std"]
    smoother_noise_scale: float = _D["smoother_noise_scale"]
    mag_heading_noise: float = _D["mag_heading_noise"]
    mag_norm_tolerance: float = _D["mag_norm_tolerance"]
    mag_dip_tolerance: float = _D["mag_dip_tolerance"]
    mag_heading_gate: float = _D["mag_heading_gate"]
    mag_rejection_seconds: float = _D["mag_rejection_seconds"]
    mag_reference_seconds: float = _D["mag_reference_seconds"]
    declination: float = _D["declination"]
    mag_hard_iron: tuple[float, ...] = _D["mag_hard_iron"]
    mag_soft_iron: tuple[float, ...] = _D["mag_soft_iron"]
    rate_orientation_noise: float = _D["rate_orientation_noise"]
    heading_process_noise: float = _D["heading_process_noise"]
    smoother_accel_lowpass_seconds: float = _D["smoother_accel_lowpass_seconds"]
    smoother_accel_lowpass_noise: float = _D["smoother_accel_lowpass_noise"]
    smoother_zero_phase_seconds: float = _D["smoother_zero_phase_seconds"]
    smoother_zero_phase_noise: float = _D["smoother_zero_phase_noise"]
    smoother_decouple_heading: bool = _D["smoother_decouple_heading"]
    max_angular_rate: float = _D["max_angular_rate"]
    max_acceleration: float = _D["max_acceleration"]
    constant_dt: float = _D["constant_dt"]
    max_stamp_jump: float = _D["max_stamp_jump"]

    @classmethod
    def appendix(cls, **changes: Value) -> FilterConfig:
        """The seed's plain UKF (Appendix A: state (q, omega), 6 x 6 covariance) with this table's
        noise values: every extension off (no gyro-bias state, start-up bias, rest detection,
        accelerometer low-pass, gates or sensor checks, rate-dependent or heading process noise;
        its smoother the plain RTS smoother on the raw accelerometer; a magnetometer is still used
        if given)."""
        plain = dict(gyro_bias_estimation=False, startup_bias_seconds=0.0, rest_seconds=0.0, accel_lowpass_seconds=0.0,
                     accel_norm_gate=math.inf, accel_mahalanobis_gate=math.inf, frozen_gyro_samples=0,
                     gyro_saturation=math.inf, rate_orientation_noise=0.0, heading_process_noise=0.0,
                     smoother_accel_lowpass_seconds=0.0, smoother_zero_phase_seconds=0.0,
                     smoother_decouple_heading=False)
        return cls(**{**plain, **changes})

    def smoother_zero_phase(self, magnetometer: bool = False) -> bool:
        """Whether the smoother's forward pass measures the zero-phase accelerometer
        (``smoother_zero_phase_seconds`` > 0, 6-D: ``magnetometer`` false)."""
        return self.smoother_zero_phase_seconds > 0.0 and not magnetometer

    def offline(self, magnetometer: bool = False) -> FilterConfig:
        """The configuration the RTS smoother's forward pass runs (``magnetometer``: a 9-D run):
        this one with the smoother's accelerometer, then every noise :meth:`noise_scaled` by
        ``smoother_noise_scale``. In 6-D with ``smoother_zero_phase_seconds`` > 0 that is the
        zero-phase low-pass (``accel_lowpass_seconds = smoother_zero_phase_seconds``, ``accel_lowpass_noise
        = smoother_zero_phase_noise``; the measurement itself comes from ``ukf.zero_phase_accel``);
        otherwise the causal low-pass ``smoother_accel_lowpass_seconds`` (while > 0 with
        ``smoother_accel_lowpass_noise``; 0: the raw accelerometer), in the gyro-integrated frame
        (``accel_lowpass_estimate_frame`` false: the estimate's frame is the online filter's 6-D choice,
        tuned for it). (The online filter's 2 s causal low-pass would count correlated measurements
        twice in the smoother, the raw accelerometer taught the smoothed gyro bias wrong in translation;
        the zero-phase one is the more accurate in 6-D, but in 9-D it let the magnetometer's disturbance
        gate pass more disturbed samples:
        ``benchmarks/estimator_round2.md``.) The result's scale is 1 and its low-pass the
        smoother's, so ``offline()`` of it is itself."""
        if self.smoother_zero_phase(magnetometer):
            lowpass, noise = self.smoother_zero_phase_seconds, self.smoother_zero_phase_noise
        else:
            lowpass, noise = self.smoother_accel_lowpass_seconds, self.smoother_accel_lowpass_noise
        changes: dict[str, Value] = dict(accel_lowpass_seconds=lowpass, accel_lowpass_estimate_frame=False,
                                         smoother_noise_scale=1.0)
        if lowpass > 0.0:
            changes["accel_lowpass_noise"] = noise
        if all(getattr(self, name) == value for name, value in changes.items()):
            return self
        return self.replace(**changes).noise_scaled(self.smoother_noise_scale)

    def noise_scaled(self, factor: float) -> FilterConfig:
        """This configuration with every **variance** of its model multiplied by ``factor``: P0,
        process and measurement noise (with the rate-dependent and heading process noise), the
        gyro-bias random walk, the low-passed accelerometers' (online and the smoother's) and the
        magnetometer's heading density (the stds of the initial bias and of the rest and
        frozen-gyro pseudo measurements by its square root). Every gain, and so the estimate, stays
        as it is (exactly for a linear filter; here the sigma points spread with the covariance:
        within 0.05 deg, tested) while the covariance scales by ``factor``: this sets the
        covariance's level apart from the estimate's tuning (``tools/tune.py``, step 3)."""
        root = math.sqrt(factor)
        return self.replace(initial_covariance=tuple(factor * x for x in self.initial_covariance),
                            initial_gyro_bias_std=root * self.initial_gyro_bias_std,
                            process_noise=tuple(factor * x for x in self.process_noise),
                            measurement_noise=tuple(factor * x for x in self.measurement_noise),
                            gyro_bias_noise=factor * self.gyro_bias_noise,
                            accel_lowpass_noise=factor * self.accel_lowpass_noise,
                            mag_heading_noise=factor * self.mag_heading_noise,
                            rest_rate_std=root * self.rest_rate_std,
                            frozen_gyro_pseudo_std=root * self.frozen_gyro_pseudo_std,
                            rate_orientation_noise=factor * self.rate_orientation_noise,
                            heading_process_noise=factor * self.heading_process_noise,
                            smoother_accel_lowpass_noise=factor * self.smoother_accel_lowpass_noise,
                            smoother_zero_phase_noise=factor * self.smoother_zero_phase_noise)

    @property
    def state_size(self) -> int:
        """Size n of the error state: 6 (orientation, rate) or 9 (and the gyro bias)."""
        return 9 if self.gyro_bias_estimation else 6

    def __post_init__(self) -> None:
        for name in FILTER_PARAMETER_NAMES:
            object.__setattr__(self, name, PARAMETERS[name].validate(getattr(self, name)))
        # a singular soft-iron matrix maps every field onto a plane or line: all samples then look disturbed
        m = self.mag_soft_iron
        det = (m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
               + m[2] * (m[3] * m[7] - m[4] * m[6]))
        size = (sum(x * x for x in m) / 3.0) ** 1.5      # |det| of a rotation of the same Frobenius norm
        if not abs(det) > MIN_SOFT_IRON_DETERMINANT * size:
            raise ParameterError(f"parameter 'mag_soft_iron': expected an invertible 3 x 3 matrix (row-major; "
                                 f"calibrate_mag writes it), got a singular one (determinant {det:.3g})")

    @classmethod
    def from_parameters(cls, params: Mapping[str, Value], source: str = "") -> FilterConfig:
        """Build from a mapping of parameter names: the filter's are used, the node's checked (as
        the node checks them) and ignored, and an unknown name is an error (naming ``source``,
        e.g. the parameters file)."""
        PARAMETERS.validate({k: v for k, v in params.items() if k not in FILTER_PARAMETER_NAMES},
                            source or "parameters")
        kwargs = {k: v for k, v in params.items() if k in FILTER_PARAMETER_NAMES}
        try:
            return cls(**kwargs)
        except ParameterError as exc:
            raise ParameterError(f"{source}: {exc}" if source else str(exc)) from None

    def as_parameters(self) -> dict[str, Value]:
        """Plain ``{name: value}`` mapping (lists for diagonals), the inverse of :meth:`from_parameters`."""
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name)) for f in fields(self)}

    def replace(self, **changes: Value) -> FilterConfig:
        """A copy with some fields changed (validated)."""
        return FilterConfig(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **changes})
