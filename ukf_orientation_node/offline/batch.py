"""Offline batch and grading mode: ``estimate_rot`` and the ``ukf_batch`` console script.

``estimate_rot(data_num, data_dir)`` is the seed's autograder contract: it reads only
``<data_dir>/imu/imuRaw<data_num>.mat`` (no Vicon needed), applies the shipped calibration
(``config/calibration.yaml``) and the rig profile (``config/penn_rig.yaml``), runs the same
:class:`~ukf_orientation_node.core.ukf.QuaternionUKF` as the ROS node, RTS-smooths it and returns roll,
pitch, yaw.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from functools import partial
from pathlib import Path

import numpy as np

from imu_replay_node.common.config_files import config_dir
from imu_replay_node.common.errors import (LogFormatError, ParameterError, check_new_path, one_line_errors,
                                           replace_text)
from imu_replay_node.ros import topics
from imu_replay_node.sensor.calibration import CALIBRATION_NODE, ImuCalibration, calibrated_samples, load_calibration
from imu_replay_node.sensor.logs import (ImuLog, SiLog, ViconLog, imu_path, is_bag_path, load_broad_log, load_dataset,
                                         load_imu_log, load_mat, require_broad_layout)
from imu_replay_node.sensor.magnetometer import match_to_imu
from imu_replay_node.sensor.stamps import quantize_to_stamps
from ukf_orientation_node.core.faults import axes_hint
from ukf_orientation_node.core.parameters import FILTER_NODE, FILTER_PARAMETER_NAMES, PARAMETERS
from ukf_orientation_node.core.profiles import (default_params_file, load_filter_config, load_filter_parameters,
                                                rig_params_file)
from ukf_orientation_node.core.ukf import FilterConfig, FilterStatus, run_filter
from ukf_orientation_node.io.streaming import CHUNK, Chunk, CsvStream, TooFewRows
from ukf_orientation_node.offline import evaluation
from ukf_orientation_node.offline.evaluation import Accuracy, accuracy, consistency, markdown_table
from ukf_orientation_node.offline.results import BatchResult


def run_log(imu: ImuLog, calibration: ImuCalibration, config: FilterConfig, smooth: bool = False,
            self_calibrate: bool = False) -> BatchResult:
    """Calibrate a raw log and filter it sample by sample (``smooth``: then RTS-smooth it;
    ``self_calibrate``: first adapt the gyro sensitivities to this log, see
    :func:`self_calibrate_gyro_scale`)."""
    if self_calibrate:
        calibration = self_calibrate_gyro_scale(imu, calibration, config)
    s = calibrated_samples(imu.t, imu.counts, calibration)
    return BatchResult(imu=imu, accel=s.accel, gyro=s.gyro,
                       output=run_filter(s.t, s.gyro, s.accel, config, smooth=smooth))


#: Relative gyro sensitivity factors tried per axis by :func:`self_calibrate_gyro_scale`.
SCALE_FACTORS = tuple(np.round(np.arange(0.94, 1.0601, 0.02), 2))
#: Relative drop of the mean innovation distance needed to change an axis' sensitivity.
MIN_GAIN = 0.01


def self_calibrate_gyro_scale(imu: ImuLog, calibration: ImuCalibration, config: FilterConfig,
                              factors: Sequence[float] = SCALE_FACTORS, min_gain: float = MIN_GAIN
                              ) -> ImuCalibration:
    """Per-log gyro sensitivities by maximum likelihood of the accelerometer innovations (no Vicon).

    The rig's logs differ in gyro sensitivity by a few per cent. A scale error turns into
    orientation error that the accelerometer sees whenever the turn is not about gravity, so the
    mean squared Mahalanobis distance of the accelerometer innovations (the innovation likelihood
    with Q fixed) is smallest near the true scale. Per body axis (z, x, y), each factor of
    ``factors`` times the current sensitivity is tried with the others fixed; the best one is taken
    only if it lowers the mean distance by at least ``min_gain`` (relative), and then refined by a
    parabola through its neighbours. On an axis the log hardly turns about, the cost is flat and
    the calibration is kept.
    """
    samples = calibrated_samples(imu.t, imu.counts, calibration)
    t, gyro_base, accel = samples.t, samples.gyro, samples.accel
    base = np.array(calibration.gyro_sensitivity)
    sens = base.copy()

    def cost(s: np.ndarray) -> float:
        return float(np.nanmean(run_filter(t, gyro_base * (base / s), accel, config).accel_mahalanobis2))

    factors = np.asarray(factors, dtype=float)
    for axis in (2, 0, 1):
        costs = []
        for f in factors:
            s = sens.copy()
            s[axis] *= f
            costs.append(cost(s))
        costs = np.asarray(costs)
        k = int(np.argmin(costs))
        reference = costs[int(np.argmin(np.abs(factors - 1.0)))]
        if costs[k] > (1.0 - min_gain) * reference:
            continue
        f = factors[k]
        if 0 < k < len(factors) - 1:
            y0, y1, y2 = costs[k - 1:k + 2]
            curvature = y0 - 2 * y1 + y2
            if curvature > 0:
                f = factors[k] + 0.5 * (factors[k + 1] - factors[k]) * (y0 - y2) / curvature
        sens[axis] *= f
    return ImuCalibration(accel_bias=calibration.accel_bias, accel_sensitivity=calibration.accel_sensitivity,
                          gyro_bias=calibration.gyro_bias, gyro_sensitivity=sens)


#: Grading is offline, so ``estimate_rot`` returns the RTS smoother's estimate. It does not
#: self-calibrate the gyro scale: that won on three logs in leave-one-out but lost on unseen logs
#: of the rig and is much slower (docs/accuracy.md, docs/estimator.md: the measurements).
ESTIMATE_ROT_SMOOTHS = True
ESTIMATE_ROT_SELF_CALIBRATES = False


def estimate_rot(data_num: int | str, data_dir: str | Path = ".") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch, yaw (rad, ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)), each a (T,) array, one per IMU sample
    of ``<data_dir>/imu/imuRaw<data_num>.mat``, with the shipped calibration and rig profile."""
    result = run_log(load_imu_log(imu_path(data_dir, data_num)), load_calibration(),
                     load_filter_config(rig_params_file()),
                     smooth=ESTIMATE_ROT_SMOOTHS, self_calibrate=ESTIMATE_ROT_SELF_CALIBRATES)
    rpy = result.rpy
    return rpy[:, 0].copy(), rpy[:, 1].copy(), rpy[:, 2].copy()


CSV_COLUMNS = (["t", "qw", "qx", "qy", "qz", "wx", "wy", "wz"]
               + [f"P{i}{i}" for i in range(6)] + ["roll", "pitch", "yaw", "accel_used", "gyro_used"])


def write_csv(path: Path, result: BatchResult) -> None:
    """Per used sample: t (s), quaternion (w, x, y, z), omega (rad/s), covariance diagonal,
    roll/pitch/yaw (rad), the accelerometer and gyro flags: the streamed CSV's text
    (:class:`~ukf_orientation_node.io.streaming.CsvStream`: 17 significant digits, written under a
    temporary name and renamed when complete)."""
    out = result.output
    used = out.used
    rpy = result.rpy
    with CsvStream(Path(path), list(CSV_COLUMNS)) as w:
        for a in range(0, len(out.t), CHUNK):
            rows = np.flatnonzero(used[a:a + CHUNK]) + a
            w.write(out.t[rows], out.q[rows], out.omega[rows],
                    np.diagonal(out.covariance[rows], axis1=1, axis2=2)[:, :6], rpy[rows], out.accel_used[rows],
                    out.gyro_used[rows])


def check_output_dir(path: Path, what: str = "--out") -> None:
    """Fail early, with one line, if ``path`` cannot be (or be made) a writable folder: an existing
    file, a path under a file, a read-only file system or no permission. Creates the folder."""
    import errno
    import os
    import tempfile
    path = Path(path)
    for parent in [path, *path.parents]:
        if parent.exists() and not parent.is_dir():
            where = "is an existing file" if parent == path else f"lies under {parent}, which is a file"
            raise ParameterError(f"{what} {path}: {where}; expected a folder (existing or to be created)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        reason = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise ParameterError(f"{what} {path}: cannot write there ({reason}); expected a writable folder") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ParameterError(f"{what} {path}: cannot write there (permission denied); expected a writable folder")


def check_bag_path(path: Path, what: str = "--bag") -> None:
    """Fail early if a bag cannot be created at ``path`` (exists, or its folder is not writable);
    creates nothing."""
    check_new_path(path, what, "folder")


def output_stem(path: Path) -> str:
    """The name ``--input path`` writes its CSV under (``<out>/<stem>.csv``)."""
    path = Path(path)
    return path.stem or path.name


def check_distinct_outputs(inputs: Sequence[Path], datasets: Sequence[str] = ()) -> None:
    """Refuse, before anything is written, two ``--input`` paths that would write the same CSV (same
    file stem: ``a/good.mat`` and ``b/good.mat``, a bag folder and its own ``.mcap``), an input
    whose CSV is a rig dataset's (``estimate1.mat`` and ``--dataset 1``) and a dataset given twice."""
    seen: dict[str, str] = {}
    for n in datasets:
        stem = f"estimate{n}"
        if stem in seen:
            raise ParameterError(f"--dataset {n}: given twice; expected each dataset once")
        seen[stem] = f"--dataset {n}"
    for path in inputs:
        stem = output_stem(path)
        if stem in seen:
            raise ParameterError(f"--input {path}: writes {stem}.csv, as {seen[stem]} does; expected inputs "
                                 "with different names (run them into different --out folders)")
        seen[stem] = f"--input {path}"


#: The node's own parameters (not :class:`FilterConfig` fields) that the batch follows too.
BATCH_NODE_PARAMETERS = ("mag_max_age",)


def mag_max_age_of(given: dict) -> float:
    """``mag_max_age`` (s) in the parameters ``given`` (:func:`load_filter_parameters`; the node's
    parameter, already checked by :meth:`FilterConfig.from_parameters`; its default without it)."""
    spec = PARAMETERS["mag_max_age"]
    return float(spec.validate(given.get("mag_max_age", spec.default)))


def ignored_node_parameters(given: dict) -> list[str]:
    """The node's own parameters that ``given`` (:func:`load_filter_parameters`) sets away from
    their defaults and the batch does not follow (outputs, frames, QoS, ``use_mag``: its CSV is
    ENU, ``--mag`` fuses a magnetometer), for a note."""
    return [name for name, value in given.items()
            if name in PARAMETERS and name not in FILTER_PARAMETER_NAMES and name not in BATCH_NODE_PARAMETERS
            and PARAMETERS[name].validate(value) != PARAMETERS[name].validate(PARAMETERS[name].default)]


def load_input(path: Path, imu_topic: str) -> SiLog:
    """A foreign log for ``ukf_batch --input``: a BROAD-layout ``.mat`` (SI units, ``imu_gyr``,
    ``imu_acc``, ``sampling_rate``) or a rosbag2 bag (folder or ``.mcap``) with ``sensor_msgs/Imu``
    on ``imu_topic``. Times go through ROS stamps as the node would read them. Raises
    :class:`LogFormatError` naming the file for anything else."""
    path = Path(path)
    if is_bag_path(path):
        from ukf_orientation_node.io.bag_reader import read_imu
        log = read_imu(path, imu_topic)
    elif path.suffix == ".mat" or path.is_file():
        data = load_mat(path)
        require_broad_layout(path, data, "a BROAD-layout .mat (imu_gyr, imu_acc, sampling_rate) or a rosbag2 bag",
                             "; it looks like the course rig's raw-count log: use --data-dir/--dataset")
        log = load_broad_log(path, data)
    else:
        raise LogFormatError(path, None, "not found: expected a BROAD-layout .mat file or a rosbag2 bag")
    return SiLog(path=log.path, t=quantize_to_stamps(log.t), gyro=log.gyro, accel=log.accel, truth=log.truth,
                 movement=log.movement, mag=log.mag, received=log.received)


def input_mag(log: SiLog, path: Path, max_age: float) -> np.ndarray:
    """The magnetometer sample each IMU sample of a foreign log fuses (T, 3, tesla, NaN where none),
    for ``--mag``: a BROAD-layout file's ``imu_mag`` row k has the stamp of IMU sample k, so the
    node, which gets it right after that sample, fuses it with the next (``match_to_imu``, the
    node's rule); a log without one is an error naming the file."""
    if log.mag is None:
        raise LogFormatError(path, "imu_mag", "--mag: expected a magnetometer in the log (BROAD's imu_mag, or "
                                              "sensor_msgs/MagneticField on --mag-topic), found none")
    return match_to_imu(log.t, log.t, log.mag, max_age)


def with_mag(chunks: Iterator[Chunk], t_mag: np.ndarray, field: np.ndarray,
             max_age: float | None = None) -> Iterator[Chunk]:
    """IMU chunks with the magnetometer sample each IMU sample fuses (T, 3, tesla, NaN where none),
    matched by stamp as the node matches them (``match_to_imu``; ``max_age``: the node's
    ``mag_max_age``): the magnetometer samples stamped after the previous chunk's last IMU stamp
    and before this chunk's last go with this chunk."""
    max_age = PARAMETERS["mag_max_age"].default if max_age is None else max_age
    last = -np.inf
    for c in chunks:
        end = max(last, float(np.nanmax(c.t))) if np.isfinite(c.t).any() else last    # NaN: an invalid stamp
        sel = (t_mag >= last) & (t_mag < end)
        yield c._replace(mag=match_to_imu(c.t, t_mag[sel], field[sel], max_age))
        last = end


def with_axes_hint(chunks: Iterator[Chunk], path: Path) -> Iterator[Chunk]:
    """``chunks`` unchanged; the node's hint for NED-style axes (:func:`~ukf_orientation_node.core.faults.axes_hint`
    on the first finite sample) printed once to stderr."""
    checked = False
    for c in chunks:
        if not checked:
            finite = np.flatnonzero(np.all(np.isfinite(c.accel), axis=1) & np.all(np.isfinite(c.gyro), axis=1))
            if finite.size:
                checked = True
                if (hint := axes_hint(c.accel[finite[0]])) is not None:
                    print(f"{path}: note: {hint}", file=sys.stderr)
        yield c


def run_with_mag(chunks, run, mag: tuple[np.ndarray, np.ndarray], max_age: float):
    """``run`` (a streamed filter or smoother) over IMU ``chunks`` with the magnetometer samples
    ``mag`` = (t, field) matched to them (:func:`with_mag`)."""
    return run(with_mag(chunks, *mag, max_age=max_age))


def run_input(log: SiLog, config: FilterConfig, smooth: bool = False, mag: np.ndarray | None = None) -> BatchResult:
    """Filter (and with ``smooth`` RTS-smooth) a foreign log already in SI units; ``mag``: the
    magnetometer row each sample fuses (:func:`input_mag`), or None for 6-D."""
    return BatchResult(imu=log, accel=log.accel, gyro=log.gyro,
                       output=run_filter(log.t, log.gyro, log.accel, config, smooth=smooth, received=log.received,
                                         mag=mag))


def dropped_text(status: FilterStatus) -> str:
    """The input rules' drops and stamp fixes of a run, for the summary line ("" when none)."""
    parts = [f"{n} {what}" for n, what in (
        (status.dropped_nonfinite, "non-finite"), (status.dropped_out_of_range, "beyond max_angular_rate or "
                                                   "max_acceleration"),
        (status.dropped_out_of_order, "out of stamp order"), (status.dropped_repeated_stamp, "repeated stamp"),
        (status.stamps_not_advancing, "placed by receive time (stamp not advancing)"),
        (status.time_jump_resets, "filter restarts (stamp jumps)"),
        (status.state_resets, "filter restarts (state not finite)")) if n]
    return f" ({'; '.join(parts)})" if parts else ""


@contextmanager
def _usable(path: Path, field: str) -> Iterator[None]:
    """Around a streamed run with ``min_rows=2``: a run that used fewer than 2 samples is no
    estimate; nothing is written (a CSV of an earlier run stays) and the one line says what the
    input rules dropped."""
    try:
        yield
    except TooFewRows as exc:
        raise LogFormatError(path, field, f"expected at least 2 usable IMU messages, got {exc.summary.rows}"
                                          f"{dropped_text(exc.summary.status)}") from None


def consistency_text(name: str, inside: float, nees: float) -> str:
    """The summary line of a log's covariance consistency against its truth."""
    return (f"{name}: {100 * inside:.1f} % of samples inside the 3-sigma orientation bound (chi-square, 3 dof), "
            f"mean NEES {nees:.2f} (3 = calibrated)")


@contextmanager
def _option_hint(option: str, other: str, other_node: str) -> Iterator[None]:
    """A file given to ``option`` that has only ``other_node``'s section (the two kinds of parameters
    files mixed up): its error says which option takes it."""
    try:
        yield
    except ParameterError as exc:
        if "no '" in str(exc) and f"top-level keys: ['{other_node}']" in str(exc):
            raise ParameterError(f"{exc}: it is {other_node}'s file, for {other} (not {option})") from None
        raise


def is_bundled_demo_data(data_dir: Path) -> bool:
    """Whether ``data_dir`` is the package's own ``data/`` (the simulator's demo log, beside ``config/``)."""
    return Path(data_dir).resolve() == (config_dir().parent / "data").resolve()


def checked_dataset(data_dir: Path, n: str, float_counts: bool) -> tuple[ImuLog, ViconLog | None]:
    """A rig dataset's IMU log and its Vicon log (None when absent, :func:`load_dataset`), checked
    before anything is written: at least 2 samples, and Vicon frames that overlap the log."""
    imu, vicon = load_dataset(data_dir, n, float_counts=float_counts)
    if len(imu) < 2:
        raise LogFormatError(imu.path, "ts", f"expected at least 2 samples to filter (the first one only "
                                             f"initialises the filter), got {len(imu)}")
    if vicon is not None:
        frames = vicon.t[vicon.valid]
        if not np.any((frames >= imu.t[0]) & (frames <= imu.t[-1])):
            raise LogFormatError(vicon.path, "ts", "expected Vicon frames overlapping the IMU log in time, found none")
    return imu, vicon


def check_input(path: Path, imu_topic: str, mag_topic: str | None, mag_max_age: float) -> None:
    """Read and check one ``--input`` before anything is written: a ``.mat`` loaded (with
    ``mag_topic``, i.e. ``--mag``, its magnetometer too), a bag opened and its topics found."""
    if is_bag_path(path):
        from ukf_orientation_node.io.bag_reader import open_reader, topic_connections
        with open_reader(path) as reader:
            for topic in (imu_topic, mag_topic) if mag_topic else (imu_topic,):
                topic_connections(reader, path, topic)
        return
    log = load_input(path, imu_topic)
    if mag_topic:
        input_mag(log, path, mag_max_age)


def evaluate(result: BatchResult, vicon: ViconLog) -> tuple[Accuracy, Accuracy]:
    """(yaw aligned, raw) accuracy of a batch result's used samples against Vicon."""
    used = result.output.used
    q, t = result.output.q[used], result.output.t[used]
    return accuracy(q, t, vicon, yaw_aligned=True), accuracy(q, t, vicon, yaw_aligned=False)


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ukf_batch", description="Run the quaternion UKF over logged IMU data "
                                     "and grade it against Vicon where available.")
    parser.add_argument("--data-dir", type=Path, help="the course rig's logs: folder with imu/ (and optionally vicon/)")
    parser.add_argument("--dataset", action="append", default=[], help="rig dataset number (repeatable)")
    parser.add_argument("--input", action="append", type=Path, default=[], help="a foreign log (repeatable): a "
                        "BROAD-layout .mat or a rosbag2 bag (folder or .mcap); writes <out>/<stem>.csv")
    parser.add_argument("--imu-topic", default="/" + topics.IMU_RAW, help="sensor_msgs/Imu topic of --input bags "
                        "(default: the filter node's input, /imu/data_raw)")
    parser.add_argument("--mag", action="store_true", help="9-D: also fuse the magnetometer of --input (imu_mag of "
                        "BROAD-layout files, sensor_msgs/MagneticField on --mag-topic of bags)")
    parser.add_argument("--mag-topic", help="sensor_msgs/MagneticField topic of --input bags with --mag (default: "
                        "/imu/mag)")
    parser.add_argument("--calibration", type=Path, help="calibration parameters file (default: shipped)")
    parser.add_argument("--params", type=Path, action="append", default=[], help="filter parameters file "
                        "(repeatable: merged in order, a later file's key overriding, as the node's --params-file; "
                        "default: the generic config/ukf.yaml for --input, the rig profile config/penn_rig.yaml "
                        "for --data-dir)")
    parser.add_argument("--out", type=Path, default=Path("out/batch"), help="output folder (default: out/batch)")
    parser.add_argument("--plots", action="store_true", help="write the analysis plots (PNG) of the rig datasets")
    parser.add_argument("--smooth", action="store_true", help="offline: RTS-smooth the filter's estimate "
                        "(uses future samples; what estimate_rot returns)")
    parser.add_argument("--self-calibrate", action="store_true", help="offline: first fit the gyro "
                        "sensitivities to each rig dataset by innovation likelihood (no Vicon)")
    parser.add_argument("--bag", type=Path, help="also write the nodes' topics of the rig datasets to this "
                        "rosbag2 bag (mcap); with several datasets, one bag per dataset under PATH/datasetN")
    args = parser.parse_args(argv)
    if not args.input and not (args.data_dir and args.dataset):
        parser.error("give --input FILE, or --data-dir DIR with --dataset N")
    if bool(args.data_dir) != bool(args.dataset):
        parser.error("--data-dir and --dataset go together")
    if args.mag_topic is not None and not args.mag:
        raise ParameterError(f"--mag-topic {args.mag_topic}: names the magnetometer that --mag fuses; expected "
                             "--mag with it (or leave --mag-topic out)")
    if args.mag and not args.input:
        raise ParameterError("--mag: fuses the magnetometer of --input logs (the course rig has none); expected "
                             "--input with it")
    for flag, given in (("--plots", args.plots), ("--bag", args.bag), ("--self-calibrate", args.self_calibrate)):
        if given and not args.dataset:
            raise ParameterError(f"{flag}: applies to the rig's logs only; expected --data-dir with --dataset "
                                 "(foreign --input logs are streamed to their CSV)")
    mag_topic = args.mag_topic or "/" + topics.IMU_MAG
    check_distinct_outputs(args.input, args.dataset)

    with _option_hint("--calibration", "--params", FILTER_NODE):
        calibration = load_calibration(args.calibration)
    # without --params: the rig profile for the rig's logs, the generic defaults for foreign ones
    with _option_hint("--params", "--calibration", CALIBRATION_NODE):
        config = load_filter_config(args.params or rig_params_file())
    generic = config if args.params else load_filter_config(default_params_file())
    given = load_filter_parameters(args.params) if args.params else {}      # checked by load_filter_config
    mag_max_age = mag_max_age_of(given)
    if ignored := ignored_node_parameters(given):
        print(f"ukf_batch: note: {', '.join(ignored)}: the node's own parameters (outputs, frames, QoS, use_mag), "
              f"which the batch does not follow (its CSV is ENU and body frame; --mag fuses a magnetometer)",
              file=sys.stderr)
    # every output path and every input is checked before the first output is written (no half-done
    # result; each .mat is read again when its turn comes, so memory stays that of one log)
    if args.bag:
        bags = [args.bag] if len(args.dataset) == 1 else [args.bag / f"dataset{n}" for n in args.dataset]
        if len(args.dataset) > 1 and args.bag.exists() and not args.bag.is_dir():
            raise ParameterError(f"--bag {args.bag}: is an existing file; expected a folder for one bag per dataset")
        for bag in bags:
            check_bag_path(bag)
    for path in args.input:
        check_input(path, args.imu_topic, mag_topic if args.mag else None, mag_max_age)
    for n in args.dataset:
        checked_dataset(args.data_dir, n, float_counts=False)
    check_output_dir(args.out)      # creates the folder: last
    rows: list[tuple[str, Accuracy]] = []
    honesty: list[str] = []
    bench_lines: list[str] = []
    from ukf_orientation_node.io import streaming
    # filter, CSV and evaluation in chunks (memory independent of the log's length) unless an
    # output needs the whole result in memory (--plots, --bag) or --self-calibrate re-runs the log
    stream = not (args.plots or args.bag or args.self_calibrate)
    run_stream = partial(streaming.stream_smoother if args.smooth else streaming.stream_filter, min_rows=2)
    for path in args.input:
        csv_path = args.out / f"{output_stem(path)}.csv"
        if is_bag_path(path):
            # streamed from the bag in chunks (bag_reader): time and memory linear in the bag
            from ukf_orientation_node.io.bag_reader import (check_same_frame, has_topic, read_magnetic_field,
                                                            read_truth, stream_imu)
            from ukf_orientation_node.io.bags import VICON
            # a bag with the replay's truth topic is scored as the rig's logs are (Vicon at its stamps)
            scores = evaluation.StreamingEvaluation(read_truth(path, VICON)) if has_topic(path, VICON) else None
            run = partial(run_stream, config=generic, csv_path=csv_path, columns=list(CSV_COLUMNS),
                          observers=[scores] if scores else [])
            mag_samples = None
            if args.mag:
                check_same_frame(path, args.imu_topic, mag_topic)
                mag_samples = read_magnetic_field(path, mag_topic)
            consume = run if mag_samples is None else partial(run_with_mag, run=run, mag=mag_samples,
                                                              max_age=mag_max_age)
            with _usable(path, args.imu_topic):
                written = stream_imu(path, args.imu_topic, lambda chunks, path=path, consume=consume:
                                     consume(with_axes_hint(chunks, path)))
            print(f"{path}: {written.samples} samples, {written.rows} used -> {csv_path}{dropped_text(written.status)}")
            if scores is not None:
                ev = scores.result()
                rows += [(f"{Path(path).name}", ev.aligned), (f"{Path(path).name}", ev.raw)]
                honesty.append(consistency_text(Path(path).name, ev.inside, ev.nees))
            continue
        log = load_input(path, args.imu_topic)
        scorer = evaluation.StreamingBenchmark(log.truth, log.movement) if log.truth is not None else None
        mag = input_mag(log, path, mag_max_age) if args.mag else None
        chunks = streaming.si_chunks(log.t, log.gyro, log.accel, mag=mag, received=log.received)
        with _usable(path, "imu_gyr"):
            written = run_stream(with_axes_hint(chunks, path), generic, csv_path, list(CSV_COLUMNS),
                                 observers=[scorer] if scorer else [])
        print(f"{path}: {written.samples} samples, {written.rows} used -> {csv_path}{dropped_text(written.status)}")
        if scorer is not None:
            try:
                e = scorer.result()
            except ValueError as exc:
                raise LogFormatError(path, None, f"no BROAD score: {exc}") from None
            if e.samples == 0:      # the estimate stands; a score over no samples is not written
                why = (f"the input rules dropped all {scorer.dropped} scored samples" if scorer.dropped else
                       "no sample has movement == 1 and a finite opt_quat")
                print(f"{path}: note: no BROAD score: {why}", file=sys.stderr)
                continue
            dropped = f", {scorer.dropped} scored samples dropped by the input rules" if scorer.dropped else ""
            line = (f"{Path(path).name}: inclination {e.inclination_rmse:.2f} deg, heading {e.heading_rmse:.2f} deg, "
                    f"total {e.total_rmse:.2f} deg RMSE over {e.samples} samples{dropped} (BROAD metric; "
                    + ("9-D: heading relative to magnetic north)" if args.mag else "6-D: heading is not observable)"))
            bench_lines.append(line)
            print("  " + line)
    for n in args.dataset:
        imu, vicon = checked_dataset(args.data_dir, n, float_counts=not stream)
        csv_path = args.out / f"estimate{n}.csv"
        if stream:
            scores = evaluation.StreamingEvaluation(vicon) if vicon is not None else None
            written = run_stream(streaming.imu_chunks(imu.t, imu.counts, calibration), config, csv_path,
                                 list(CSV_COLUMNS), observers=[scores] if scores else [])
            status = written.status
        else:
            result = run_log(imu, calibration, config, smooth=args.smooth, self_calibrate=args.self_calibrate)
            write_csv(csv_path, result)
            status = result.output.status
        print(f"dataset {n}: {len(imu)} samples -> {csv_path}{dropped_text(status)}")
        if vicon is not None:
            if stream:
                assert scores is not None
                ev = scores.result()
                aligned, raw, inside, nees = ev.aligned, ev.raw, ev.inside, ev.nees
            else:
                aligned, raw = evaluate(result, vicon)
                inside, nees = consistency(result.output.q, result.output.covariance, result.output.t, vicon)
            rows += [(f"dataset {n}", aligned), (f"dataset {n}", raw)]
            honesty.append(consistency_text(f"dataset {n}", inside, nees))
        if args.bag:
            from ukf_orientation_node.io.bags import write_batch_bag
            bag = args.bag if len(args.dataset) == 1 else args.bag / f"dataset{n}"
            counts = write_batch_bag(bag, result.output, result.accel, result.gyro, vicon=vicon)
            print(f"  bag {bag}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        if args.plots:
            from ukf_orientation_node.offline.plots import plot_result
            for png in plot_result(result, vicon, args.out, name=f"dataset{n}"):
                print(f"  plot {png}")
    if bench_lines:
        replace_text(args.out / "benchmark.md", "\n".join(bench_lines) + "\n")
    if rows:
        table = markdown_table(rows)
        aligned_rows = [acc for _, acc in rows if acc.yaw_aligned]
        mean = float(np.mean([a.rotation_rmse for a in aligned_rows]))
        text = ("Errors against Vicon (samples matched by time, Vicon slerped at IMU stamps).\n\n"
                + table + f"\n\nmean rotation-angle RMSE (yaw aligned): {mean:.2f} deg\n\n"
                + "\n".join(honesty) + "\n")
        replace_text(args.out / "evaluation.md", text)
        print(text)
    if args.dataset and args.calibration is None and is_bundled_demo_data(args.data_dir):
        print(f"ukf_batch: note: {args.data_dir} holds the bundled demo log, simulated with its own sensor "
              "constants, and the shipped calibration is the real rig's: calibrate it first (calibrate_imu "
              f"--data-dir {args.data_dir} --dataset N --out cal.yaml, as make demo does) and pass --calibration",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
