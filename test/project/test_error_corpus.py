"""Error corpus: each bad input is ONE line of ``CASES``; every case must give one line
``<prog>: error: <message>`` (no traceback) containing the phrase, with the expected exit status.

A case is ``(id, build, command, exit code, phrase)``:

* ``build`` names a builder of :data:`BUILD` (``"name"`` or ``"name:arg"``); it creates the bad input
  under the test's tmp dir and returns the path that ``{bad}`` stands for in the command.
* ``command`` is the command line, split on spaces; ``{bad}``, ``{data}`` (a folder whose dataset 1
  is the built IMU log, for ``imu:``/``mat:`` builders, else the demo data as dataset 1),
  ``{tmp}`` (the tmp dir) and ``{demo}`` (the shipped demo data folder) are substituted.
  ``ukf_batch``, ``calibrate_imu`` and ``ukf_bag`` run in-process (fast); the node scripts
  (``imu_replay_node``, ``ukf_orientation_node``, ``orientation_recorder``) run as processes.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO_DATA, REPO, assert_one_line_error, console_script, good_imu_fields, write_imu_mat
from helpers import BILLION_LAUGHS
from helpers import imu_log_case

BATCH = "ukf_batch --data-dir {data} --dataset 1 --out {tmp}/out"
GOOD = "--data-dir {demo} --dataset 0"
INPUT = "ukf_batch --input {bad} --out {tmp}/out"

# fmt: off
CASES = [
    # --- malformed IMU logs (ukf_batch; the same loader serves calibrate_imu and the replay node) ---
    ("imu missing vals",          "imu:missing vals",          BATCH, 2, "field 'vals': missing"),
    ("imu missing ts",            "imu:missing ts",            BATCH, 2, "field 'ts': missing"),
    ("imu vals 5 rows",           "imu:vals 5 rows",           BATCH, 2, "expected shape (6, T)"),
    ("imu vals transposed",       "imu:vals transposed",       BATCH, 2, "expected shape (6, T)"),
    ("imu vals 3-d",              "imu:vals 3-d",              BATCH, 2, "expected shape (6, T)"),
    ("imu vals strings",          "imu:vals strings",          BATCH, 2, "expected integer ADC counts"),
    ("imu vals complex",          "imu:vals complex",          BATCH, 2, "expected integer ADC counts"),
    ("imu vals cell",             "imu:vals cell",             BATCH, 2, "expected a numeric array"),
    ("imu vals NaN",              "imu:vals NaN",              BATCH, 2, "expected finite counts"),
    ("imu vals negative",         "imu:vals negative",         BATCH, 2, "expected counts in [0, 65535]"),
    ("imu ts column",             "imu:ts column",             BATCH, 2, "expected shape (1, N)"),
    ("imu ts string",             "imu:ts string",             BATCH, 2, "expected shape (1, N)"),
    ("imu ts integer",            "imu:ts integer",            BATCH, 2, "expected float64 unix seconds"),
    ("imu ts complex",            "imu:ts complex",            BATCH, 2, "expected float64 unix seconds"),
    ("imu empty",                 "imu:empty",                 BATCH, 2, "expected at least one sample"),
    ("imu empty vals",            "imu:empty vals",            BATCH, 2, "expected shape (6, T)"),
    ("imu ts NaN",                "imu:ts NaN",                BATCH, 2, "expected finite times"),
    ("imu ts Inf",                "imu:ts Inf",                BATCH, 2, "expected finite times"),
    ("imu ts repeated",           "imu:ts repeated",           BATCH, 2, "expected strictly increasing times"),
    ("imu ts decreasing",         "imu:ts decreasing",         BATCH, 2, "expected strictly increasing times"),
    ("imu length mismatch",       "imu:length mismatch",       BATCH, 2, "expected 20 columns to match 'ts'"),
    ("imu length longer",         "imu:length mismatch longer", BATCH, 2, "expected 20 columns"),
    ("imu ts 1e300",              "ts:1e300",                  BATCH, 2, "field 'ts': expected unix seconds a ROS stamp can hold"),
    ("imu ts year 2100",          "ts:4102444800.0",           BATCH, 2, "before 2038-01-19"),
    ("imu ts negative",           "ts:-5.0",                   BATCH, 2, "field 'ts': expected unix seconds a ROS stamp"),
    ("imu one sample",            "samples:1",                 BATCH, 2, "field 'ts': expected at least 2 samples"),
    ("imu random bytes",          "mat:random",                BATCH, 2, "not a readable MATLAB .mat file"),
    ("imu empty file",            "mat:empty",                 BATCH, 2, "not a readable MATLAB .mat file"),
    ("imu truncated",             "mat:truncated",             BATCH, 2, "not a readable MATLAB .mat file"),
    ("imu text file",             "mat:text",                  BATCH, 2, "not a readable MATLAB .mat file"),
    ("imu missing file",          "mat:missing",               BATCH, 2, "file not found"),
    # --- foreign logs (ukf_batch --input; the same loader serves the replay node) ---
    ("broad gyr text",            "broad:gyr text",            INPUT, 2, "field 'imu_gyr': expected floating-point rad/s, got dtype <U"),
    ("broad gyr complex",         "broad:gyr complex",         INPUT, 2, "field 'imu_gyr': expected floating-point rad/s, got dtype complex128"),
    ("broad gyr bool",            "broad:gyr bool",            INPUT, 2, "field 'imu_gyr': expected floating-point rad/s, got dtype uint8"),  # .mat stores bool as uint8
    ("broad gyr int16",           "broad:gyr int16",           INPUT, 2, "got dtype int16 (raw counts? convert to SI units first)"),
    ("broad acc int",             "broad:acc int",             INPUT, 2, "field 'imu_acc': expected floating-point m/s^2"),
    ("broad rate text",           "broad:rate text",           INPUT, 2, "field 'sampling_rate': expected one rate in Hz"),
    ("broad movement NaN",        "broad:movement nan",        INPUT, 2, "field 'movement': expected 0/1 flags, got nan at row 7"),
    ("broad opt_quat text",       "broad:opt_quat text",       INPUT, 2, "field 'opt_quat': expected floating-point unit quaternions"),
    ("two inputs one stem",       "broad:two stems",           "ukf_batch --input {bad}/a/good.mat --input {bad}/b/good.mat --out {tmp}/out", 2, "writes good.csv, as --input"),
    ("--mag-topic without --mag", "broad:ok",                  "ukf_batch --input {bad} --mag-topic /imu/mag --out {tmp}/out", 2, "expected --mag with it"),
    # --- parameter files (--params: filter, --calibration: sensor) ---
    ("params not UTF-8",          "params:latin1",             "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "not UTF-8 text"),
    ("params /dev/zero",          "path:/dev/zero",            "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "is not a regular file (a device)"),
    ("params FIFO",               "params:fifo",               "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "is not a regular file (a FIFO)"),
    ("params directory",          "params:dir",                "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "is a directory"),
    ("params symlink loop",       "params:loop",               "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "symlink loop"),
    ("params alias bomb",         "params:bomb",               "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "YAML aliases"),
    ("params one alias",          "params:alias",              "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "YAML aliases"),
    ("params missing",            "params:missing",            "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "file not found"),
    ("params under a file",       "params:under-file",         "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "not a directory"),
    ("params YAML syntax",        "params:syntax",             "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "not a readable YAML"),
    ("params a list",             "params:list",               "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "expected a mapping"),
    ("params NUL bytes",          "params:nul",                "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "NUL bytes"),
    ("params 2 MB",               "params:huge",               "ukf_batch " + GOOD + " --params {bad} --out {tmp}/out", 2, "of at most 1048576 bytes"),
    ("calibration not UTF-8",     "params:latin1",             "ukf_batch " + GOOD + " --calibration {bad} --out {tmp}/out", 2, "not UTF-8 text"),
    ("calibration FIFO",          "params:fifo",               "ukf_batch " + GOOD + " --calibration {bad} --out {tmp}/out", 2, "is not a regular file"),
    ("calibration directory",     "params:dir",                "ukf_batch " + GOOD + " --calibration {bad} --out {tmp}/out", 2, "is a directory"),
    ("calibration alias bomb",    "params:bomb",               "ukf_batch " + GOOD + " --calibration {bad} --out {tmp}/out", 2, "YAML aliases"),
    # --- output paths (checked before anything is written) ---
    ("out is a file",             "file",                      "ukf_batch " + GOOD + " --out {bad}", 2, "is an existing file"),
    ("out under a file",          "under-file",                "ukf_batch " + GOOD + " --out {bad}", 2, "which is a file"),
    ("out read-only fs",          "readonly:out",              "ukf_batch " + GOOD + " --out {bad}", 2, "read-only file system"),
    ("bag is a file",             "file",                      "ukf_batch " + GOOD + " --out {tmp}/out --bag {bad}", 2, "already exists"),
    ("bag is a folder",           "dir",                       "ukf_batch " + GOOD + " --out {tmp}/out --bag {bad}", 2, "already exists"),
    ("bag under a file",          "under-file",                "ukf_batch " + GOOD + " --out {tmp}/out --bag {bad}", 2, "which is a file"),
    ("bag read-only fs",          "readonly:bag",              "ukf_batch " + GOOD + " --out {tmp}/out --bag {bad}", 2, "read-only file system"),
    ("bags folder is a file",     "file",                      "ukf_batch " + GOOD + " --dataset 1 --out {tmp}/out --bag {bad}", 2, "is an existing file"),
    # --- bag tools ---
    ("info missing",              "missing",                   "ukf_bag info {bad}", 2, "bag not found"),
    ("info plain file",           "file",                      "ukf_bag info {bad}", 2, "is a file, not a rosbag2 bag"),
    ("info empty folder",         "dir",                       "ukf_bag info {bad}", 2, "not a rosbag2 bag: no metadata.yaml"),
    ("info cut-off recording",    "bag:no-metadata",           "ukf_bag info {bad}", 2, "rebuild it with: ukf_bag reindex"),
    ("info garbage .mcap",        "bag:garbage-mcap",          "ukf_bag info {bad}", 2, "not a readable rosbag2 bag"),
    ("info broken metadata",      "bag:bad-metadata",          "ukf_bag info {bad}", 2, "not a readable rosbag2 bag"),
    ("evaluate missing",          "missing",                   "ukf_bag evaluate {bad}", 2, "bag not found"),
    ("evaluate plain file",       "file",                      "ukf_bag evaluate {bad}", 2, "is a file, not a rosbag2 bag"),
    ("evaluate empty folder",     "dir",                       "ukf_bag evaluate {bad}", 2, "not a rosbag2 bag"),
    ("reindex missing",           "missing",                   "ukf_bag reindex {bad}", 2, "bag not found"),
    ("reindex plain file",        "file",                      "ukf_bag reindex {bad}", 2, "is not a folder"),
    ("reindex empty folder",      "dir",                       "ukf_bag reindex {bad}", 2, "expected one .mcap or .db3 file, found 0"),
    ("reindex complete bag",      "bag:complete",              "ukf_bag reindex {bad}", 2, "already has a metadata.yaml"),
    ("evaluate flipped byte",     "bag:flipped",               "ukf_bag evaluate {bad}", 2, "damaged record after"),
    ("evaluate bad record",       "bag:bad-record",            "ukf_bag evaluate {bad}", 2, "ukf_bag reindex --force"),
    # (the batch reads the bag's truth, /vicon/orientation, first: the IMU stream's own damage
    # messages, "damaged mcap chunk at byte ... (CRC mismatch)", are test_bag_integrity's)
    ("batch flipped byte",        "bag:flipped",               INPUT, 2, "damaged record after"),
    ("batch bad record",          "bag:bad-record",            INPUT, 2, "ukf_bag reindex --force"),
    ("reindex cut, metadata kept", "bag:cut-with-metadata",    "ukf_bag reindex {bad}", 2, "ukf_bag reindex --force"),
    ("evaluate cut, metadata kept", "bag:cut-with-metadata",   "ukf_bag evaluate {bad}", 2, "ukf_bag reindex --force"),
    # --- node start-up: ROS arguments and parameters (processes) ---
    ("replay params-file missing", "params:missing",           "imu_replay_node --ros-args --params-file {bad}", 2, "file not found"),
    ("filter params-file missing", "params:missing",           "ukf_orientation_node --ros-args --params-file {bad}", 2, "file not found"),
    ("recorder params-file FIFO", "params:fifo",               "orientation_recorder --ros-args --params-file {bad}", 2, "is not a regular file (a FIFO)"),
    ("filter params-file bomb",   "params:bomb",               "ukf_orientation_node --ros-args --params-file {bad}", 2, "YAML aliases"),
    ("replay params-file syntax", "params:syntax",             "imu_replay_node --ros-args --params-file {bad}", 2, "not a readable YAML"),
    ("filter bad -p rule",        "none",                      "ukf_orientation_node --ros-args -p gyro_noise", 2, "Couldn't parse parameter override rule"),
    ("replay gyro_variance 2",    "none",                      "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p gyro_variance:=[1.0,2.0]", 2, "parameter 'gyro_variance': expected 3 numbers"),
    ("replay accel_variance 1",   "none",                      "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p accel_variance:=[1.0]", 2, "parameter 'accel_variance': expected 3"),
    ("replay qos_depth -1",       "none",                      "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p qos_depth:=-1", 2, "parameter 'qos_depth': expected an integer in [1, 100000]"),
    ("replay rate nan",           "none",                      "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p rate:=.nan", 2, "parameter 'rate': expected a number in [0, 1e+06]"),
    ("replay rate -1",            "none",                      "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p rate:=-1", 2, "parameter 'rate': expected a number in [0, 1e+06]"),
    ("replay publish_timeout 0",  "none",                      "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p publish_timeout:=0", 2, "parameter 'publish_timeout'"),
    ("replay ts 1e300",           "ts:1e300",                  "imu_replay_node --ros-args -p imu_file:={bad}", 2, "field 'ts': expected unix seconds a ROS stamp can hold"),
    ("recorder queue_depth -1",   "none",                      "orientation_recorder --ros-args -p output:={tmp}/bag -p queue_depth:=-1", 2, "parameter 'queue_depth': expected an integer in [1, 1e+06]"),
    ("recorder output read-only", "readonly:bag",              "orientation_recorder --ros-args -p output:={bad}", 2, "cannot create the bag"),
    ("recorder output under file", "under-file",               "orientation_recorder --ros-args -p output:={bad}", 2, "cannot create the bag"),
    ("filter qos_overrides bogus", "none",                     "ukf_orientation_node --ros-args -p qos_overrides./orientation.publisher.reliability:=bogus", 2, "Unexpected QoS override for policy `reliability`"),
    ("replay qos_overrides bogus", "none",                     "imu_replay_node --ros-args -p data_dir:={demo} -p dataset:=0 -p qos_overrides./imu/data_raw.publisher.history:=bogus", 2, "cannot create the node"),
    ("recorder idle nan",         "none",                      "orientation_recorder --ros-args -p output:={tmp}/bag -p stop_after_idle:=.nan", 2, "parameter 'stop_after_idle'"),
]
# fmt: on



def _params(tmp: Path, kind: str) -> Path:
    p = tmp / "params.yaml"
    if kind == "latin1":
        p.write_bytes("ukf_orientation_node:\n  ros__parameters:\n    frame: 'K\xf6ln'\n".encode("latin-1"))
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "dir":
        p.mkdir()
    elif kind == "loop":
        (tmp / "loop_a").symlink_to(tmp / "loop_b")
        (tmp / "loop_b").symlink_to(tmp / "loop_a")
        return tmp / "loop_a"
    elif kind == "bomb":
        p.write_text(BILLION_LAUGHS)
    elif kind == "alias":
        p.write_text("base: &b {ros__parameters: {gyro_noise: 1.0}}\nukf_orientation_node: *b\n")
    elif kind == "missing":
        return tmp / "nope.yaml"
    elif kind == "under-file":
        (tmp / "plain").write_text("x")
        return tmp / "plain" / "params.yaml"
    elif kind == "syntax":
        p.write_text("ukf_orientation_node: [unclosed\n")
    elif kind == "list":
        p.write_text("- just a list\n")
    elif kind == "nul":
        p.write_bytes(b"ukf_orientation_node:\x00\n")
    elif kind == "huge":
        p.write_text("# " + "x" * (2 << 20) + "\n")
    else:
        raise AssertionError(kind)
    return p


def _imu_log(tmp: Path, fields: dict) -> Path:
    return write_imu_mat(tmp / "data" / "imu" / "imuRaw1.mat", **fields)


def _ts(tmp: Path, value: str) -> Path:
    """A 20-sample log whose times start at ``value`` s."""
    f = good_imu_fields(20)
    f["ts"] = float(value) + 0.01 * np.arange(20)[None, :]
    return _imu_log(tmp, f)


def _mat(tmp: Path, kind: str) -> Path:
    p = tmp / "data" / "imu" / "imuRaw1.mat"
    p.parent.mkdir(parents=True)
    if kind == "random":
        p.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "text":
        p.write_text("vals,ts\n1,2\n" * 40)
    elif kind == "truncated":
        data = (DEMO_DATA / "imu" / "imuRaw0.mat").read_bytes()
        p.write_bytes(data[: len(data) // 2])
    elif kind != "missing":
        raise AssertionError(kind)
    return p


def _readonly(tmp: Path, name: str) -> Path:
    """A path inside a read-only tmpfs mounted for the test (skips where mounting is not allowed)."""
    mnt = tmp / "ro"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a read-only tmpfs")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    _MOUNTS.append(mnt)
    return mnt / name


def _graded_bag(tmp: Path, kind: str) -> Path:
    """A bag as the project writes it (chunk CRCs), three chunks of /imu/data_raw, /orientation and
    /vicon/orientation; spoiled by ``kind``: a flipped byte in the second chunk (``flipped``), the
    file cut in its second chunk with metadata.yaml kept (``cut-with-metadata``), or written with
    CRC 0 (as other tools write) and a message record's length spoiled (``bad-record``)."""
    from rclpy.serialization import serialize_message

    from imu_replay_node.ros.messages import raw_imu_message, vicon_message
    from ukf_orientation_node.io.bag_reader import typestore
    from ukf_orientation_node.io.bags import bag_writer
    bag = tmp / "graded"
    if kind == "bad-record":
        from rosbags.rosbag2 import StoragePlugin, Writer
        w = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    else:
        w = bag_writer(bag)
    ts = typestore()
    with w:
        conns = {t: w.add_connection(t, m, typestore=ts) for t, m in (
            ("/imu/data_raw", "sensor_msgs/msg/Imu"), ("/orientation", "geometry_msgs/msg/QuaternionStamped"),
            ("/vicon/orientation", "geometry_msgs/msg/QuaternionStamped"))}
        for k in range(300):
            t = 1.0 + 0.01 * k
            q = np.array([np.cos(0.001 * k), 0.0, 0.0, np.sin(0.001 * k)])
            for topic, msg in (("/imu/data_raw", raw_imu_message(t, "imu", np.array([0.0, 0.0, 9.81]), np.zeros(3),
                                                                 np.ones(3), np.ones(3))),
                               ("/orientation", vicon_message(t, "odom", q)), ("/vicon/orientation", vicon_message(t, "odom", q))):
                w.write(conns[topic], int(t * 1e9), serialize_message(msg))
            if k % 100 == 99:
                w.storage.close_chunk()
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    second = data.find(b"\x06", data.find(b"\x06", 8) + 1000)     # roughly: a byte inside the second chunk
    middle = len(data) // 2
    if kind == "flipped":
        data[middle] ^= 0x40
    elif kind == "cut-with-metadata":
        data = data[:middle]
    elif kind == "bad-record":
        at = data.find(b"\x05", middle)                            # a message record: its length -> huge
        data[at + 1:at + 9] = (2 ** 62).to_bytes(8, "little")
    assert second > 0
    mcap.write_bytes(bytes(data))
    return bag


def _bag(tmp: Path, kind: str) -> Path:
    bag = tmp / "bag"
    if kind in ("flipped", "cut-with-metadata", "bad-record"):
        return _graded_bag(tmp, kind)
    if kind == "garbage-mcap":
        bag = tmp / "x.mcap"
        bag.write_bytes(b"\x89MCAP0\r\n" + bytes(100))
        return bag
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from imu_replay_node.ros.messages import raw_imu_message
    w = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    c = w.add_connection("/imu/data_raw", "sensor_msgs/msg/Imu", typestore=get_typestore(Stores.ROS2_JAZZY))
    for k in range(10):
        w.write(c, 1000 + k, serialize_message(raw_imu_message(1.0 + k, "imu", np.zeros(3), np.zeros(3),
                                                               np.ones(3), np.ones(3))))
    if kind == "no-metadata":
        w.storage.close_chunk()
        w.abort()
    else:
        w.close()
    if kind == "bad-metadata":
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    return bag


def _broad(tmp: Path, kind: str) -> Path:
    """A small BROAD-layout file with one field spoiled (``kind``)."""
    from scipy import io
    n = 40
    rng = np.random.default_rng(1)
    fields = {"imu_gyr": rng.normal(0, 0.01, (n, 3)), "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)),
              "sampling_rate": np.array([[100.0]]), "opt_quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
              "movement": np.ones((n, 1))}
    if kind == "gyr text":
        fields["imu_gyr"] = np.array([["0.1"] * 3] * n)
    elif kind == "gyr complex":
        fields["imu_gyr"] = fields["imu_gyr"].astype(complex)
    elif kind == "gyr bool":
        fields["imu_gyr"] = fields["imu_gyr"] > 0
    elif kind == "gyr int16":
        fields["imu_gyr"] = (1000 * fields["imu_gyr"]).astype(np.int16)          # mrad/s counts
    elif kind == "acc int":
        fields["imu_acc"] = fields["imu_acc"].astype(np.int32)
    elif kind == "rate text":
        fields["sampling_rate"] = np.array(["100 Hz"])
    elif kind == "movement nan":
        fields["movement"][7] = np.nan
    elif kind == "opt_quat text":
        fields["opt_quat"] = np.array([["1"] * 4] * n)
    elif kind == "two stems":
        for sub in ("a", "b"):
            (tmp / "two" / sub).mkdir(parents=True)
            io.savemat(str(tmp / "two" / sub / "good.mat"), fields)
        return tmp / "two"
    elif kind != "ok":
        raise AssertionError(kind)
    io.savemat(str(tmp / "trial.mat"), fields)
    return tmp / "trial.mat"


_MOUNTS: list[Path] = []

BUILD = {
    "none": lambda tmp, arg: tmp / "unused",
    "imu": lambda tmp, arg: _imu_log(tmp, imu_log_case(arg)[0]),
    "ts": _ts,
    "samples": lambda tmp, arg: _imu_log(tmp, good_imu_fields(int(arg))),
    "mat": _mat,
    "params": _params,
    "path": lambda tmp, arg: Path(arg),
    "file": lambda tmp, arg: (tmp / "plain.txt", (tmp / "plain.txt").write_text("not a folder"))[0],
    "dir": lambda tmp, arg: (tmp / "a_dir", (tmp / "a_dir").mkdir())[0],
    "missing": lambda tmp, arg: tmp / "does_not_exist",
    "under-file": lambda tmp, arg: (tmp / "plain.txt", (tmp / "plain.txt").write_text("x"))[0] / "sub" / "out",
    "readonly": _readonly,
    "bag": _bag,
    "broad": _broad,
}

IN_PROCESS = {"ukf_batch": "ukf_orientation_node.offline.batch", "calibrate_imu": "ukf_orientation_node.offline.calibrate",
              "ukf_bag": "ukf_orientation_node.offline.bag_tool"}


@pytest.fixture
def unmount():
    yield
    while _MOUNTS:
        subprocess.run(["umount", str(_MOUNTS.pop())], check=False)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case_id, build, command, code, phrase", CASES, ids=[c[0] for c in CASES])
def test_error_corpus(tmp_path, capsys, unmount, case_id, build, command, code, phrase):
    name, _, arg = build.partition(":")
    bad = BUILD[name](tmp_path, arg)
    data = tmp_path / "data" if name in ("imu", "ts", "samples", "mat") else DEMO_DATA
    if data == DEMO_DATA and "{data}" in command:
        raise AssertionError("{data} needs an imu:/ts:/samples:/mat: builder")
    argv = [a.format(bad=bad, data=data, tmp=tmp_path, demo=DEMO_DATA) for a in command.split(" ")]
    tool, args = argv[0], argv[1:]
    if tool in IN_PROCESS:
        import importlib
        main = importlib.import_module(IN_PROCESS[tool]).main
        with pytest.raises(SystemExit) as info:
            main(args)
        status, err = info.value.code, capsys.readouterr().err
        assert status == code, err
        line = assert_one_line_error(err, phrase)
    else:
        proc = subprocess.run(console_script(tool) + args, env=os.environ.copy(), cwd=REPO, capture_output=True,
                              text=True, timeout=90)
        assert proc.returncode == code, proc.stdout + proc.stderr
        assert "Traceback" not in proc.stderr, proc.stderr
        errors = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
        assert len(errors) == 1, proc.stderr
        line = errors[0]
        assert line.startswith(f"{tool}: error: ") and phrase in line, line
    assert "\n" not in line
    if tool == "ukf_batch" and "--out" in args:   # nothing half-done: no output written at all
        out = Path(args[args.index("--out") + 1])
        assert not out.is_dir() or not any(out.iterdir()), list(out.iterdir())


def test_corpus_counts():
    """docs/reliability.md quotes these counts (its bold "**N kind**" items and "**N cases**")."""
    kinds = {"imu": 0, "input": 0, "params": 0, "out": 0, "bag": 0, "node": 0}
    for _case_id, build, command, _, _ in CASES:
        tool = command.split(" ")[0]
        if tool not in IN_PROCESS:
            kinds["node"] += 1
        elif tool == "ukf_bag":
            kinds["bag"] += 1
        elif "--params" in command or "--calibration" in command:
            kinds["params"] += 1
        elif build.split(":")[0] in ("imu", "ts", "samples", "mat"):
            kinds["imu"] += 1
        elif "--input" in command:
            kinds["input"] += 1
        else:
            kinds["out"] += 1
    assert len(CASES) == len({c[0] for c in CASES})
    doc = (REPO / "docs" / "reliability.md").read_text()
    names = {"malformed IMU logs": "imu", "other inputs": "input", "parameter files": "params",
             "output paths": "out", "bags": "bag", "node start-ups": "node"}
    documented = {names[m[2]]: int(m[1]) for m in re.finditer(r"\*\*(\d+) (" + "|".join(names) + r")\*\*", doc)}
    assert documented == kinds, (documented, kinds)
    assert f"**{len(CASES)} cases**" in doc
