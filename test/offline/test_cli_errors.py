"""The one-line error contract of the command-line tools on bad log files and bad calibration or Vicon inputs."""
from __future__ import annotations
import shutil
import numpy as np
import pytest
from scipy import io
from helpers import (DEMO_DATA, assert_one_line_error, run_module)
from ukf_orientation_node.offline import calibrate as calibrate_cli
from imu_replay_node.sensor.logs import load_vicon_log
from ukf_orientation_node.offline import batch as batch_cli


# -- command-line tools: one line on stderr, exit status 2 ----------------------------------------------------
def _good_data_dir(tmp_path, name: str = "data"):
    """A copy of the demo log as dataset 1 (imu/imuRaw1.mat, vicon/viconRot1.mat)."""
    d = tmp_path / name
    (d / "imu").mkdir(parents=True)
    (d / "vicon").mkdir()
    shutil.copy(DEMO_DATA / "imu" / "imuRaw0.mat", d / "imu" / "imuRaw1.mat")
    shutil.copy(DEMO_DATA / "vicon" / "viconRot0.mat", d / "vicon" / "viconRot1.mat")
    return d


def _bad_data_dir(tmp_path, kind: str):
    """A data dir whose dataset 1 is broken in the given way; returns (dir, the path the message names)."""
    d = _good_data_dir(tmp_path, f"data_{kind.replace(' ', '_')}")
    imu_p, vic_p = d / "imu" / "imuRaw1.mat", d / "vicon" / "viconRot1.mat"
    if kind == "garbage imu":
        imu_p.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
        return d, imu_p
    if kind == "missing imu":
        imu_p.unlink()
        return d, imu_p
    if kind == "truncated vicon":
        data = vic_p.read_bytes()
        vic_p.write_bytes(data[: len(data) // 2])
        return d, vic_p
    if kind == "decreasing imu ts":
        raw = io.loadmat(str(imu_p))
        raw["ts"][0, 100] = raw["ts"][0, 99] - 0.001
        io.savemat(str(imu_p), {"vals": raw["vals"], "ts": raw["ts"]})
        return d, imu_p
    if kind == "vicon not rotations":
        raw = io.loadmat(str(vic_p))
        raw["rots"][:, :, 50] *= 2.0
        io.savemat(str(vic_p), {"rots": raw["rots"], "ts": raw["ts"]})
        return d, vic_p
    raise AssertionError(kind)


CLI = {"calibrate_imu": ("ukf_orientation_node.offline.calibrate", calibrate_cli.main),
       "ukf_batch": ("ukf_orientation_node.offline.batch", batch_cli.main)}


def _cli_args(tool, d, tmp_path):
    args = ["--data-dir", str(d), "--dataset", "1"]
    if tool == "ukf_batch":
        args += ["--out", str(tmp_path / "out")]
    return args


@pytest.mark.parametrize("tool", sorted(CLI))
def test_cli_bad_file_subprocess(tmp_path, tool):
    d, named = _bad_data_dir(tmp_path, "garbage imu")
    proc = run_module(CLI[tool][0], *_cli_args(tool, d, tmp_path))
    assert proc.returncode == 2, proc.stderr
    line = assert_one_line_error(proc.stderr, str(named), "not a readable MATLAB .mat file")
    assert line.split(": error: ")[0] in (tool, CLI[tool][0].rsplit(".", 1)[1] + ".py")  # the program's name


@pytest.mark.parametrize("tool", sorted(CLI))
@pytest.mark.parametrize("kind, fragments", [
    ("garbage imu", ["not a readable MATLAB .mat file"]),
    ("missing imu", ["file not found"]),
    ("truncated vicon", ["not a readable MATLAB .mat file"]),
    ("decreasing imu ts", ["field 'ts'", "expected strictly increasing times"]),
    ("vicon not rotations", ["field 'rots'", "expected rotation matrices", "frame 50"]),
])
def test_cli_bad_file_in_process(tmp_path, capsys, tool, kind, fragments):
    d, named = _bad_data_dir(tmp_path, kind)
    with pytest.raises(SystemExit) as info:
        CLI[tool][1](_cli_args(tool, d, tmp_path))
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, str(named), *fragments)


def test_ukf_batch_bad_calibration_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "calibration.yaml"
    bad.write_text("imu_replay_node:\n  ros__parameters:\n    accel_bias: [1, 2]\n"
                   "    accel_sensitivity: [-330, -330, 330]\n    gyro_bias: [370, 370, 370]\n"
                   "    gyro_sensitivity: [190, 190, 190]\n")
    with pytest.raises(SystemExit) as info:
        batch_cli.main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--calibration", str(bad),
                        "--out", str(tmp_path / "out")])
    assert info.value.code == 2
    assert_one_line_error(capsys.readouterr().err, str(bad), "parameter 'accel_bias'", "expected 3 numbers")


def test_calibrate_cli_vicon_without_usable_frames_is_one_line(tmp_path, capsys):
    d = _good_data_dir(tmp_path)
    vic_p = d / "vicon" / "viconRot1.mat"
    raw = io.loadmat(str(vic_p))
    rots = raw["rots"].copy()
    rots[:, :, ::2] = np.nan  # a valid file by the loader's contract (NaN frames are dropouts)
    io.savemat(str(vic_p), {"rots": rots, "ts": raw["ts"]})
    assert load_vicon_log(vic_p).valid.sum() > 1000
    with pytest.raises(SystemExit) as info:
        calibrate_cli.main(["--data-dir", str(d), "--dataset", "1"])
    assert info.value.code == 2
    assert_one_line_error(capsys.readouterr().err, str(vic_p))


# evaluation.py:74 at 55a8ed1 raised a plain ValueError here (traceback, exit 1); fixed in the working tree
# (LogFormatError) while these tests were written.
def test_ukf_batch_cli_vicon_not_overlapping_is_one_line(tmp_path, capsys):
    d = _good_data_dir(tmp_path)
    vic_p = d / "vicon" / "viconRot1.mat"
    raw = io.loadmat(str(vic_p))
    io.savemat(str(vic_p), {"rots": raw["rots"], "ts": raw["ts"] + 1.0e5})  # a day later
    with pytest.raises(SystemExit) as info:
        batch_cli.main(["--data-dir", str(d), "--dataset", "1", "--out", str(tmp_path / "out")])
    assert info.value.code == 2
    assert_one_line_error(capsys.readouterr().err, str(vic_p))
