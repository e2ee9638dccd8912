"""Loading of imuRaw*.mat / viconRot*.mat: every problem is one LogFormatError naming the file, the
field and what was expected; and the one-line error contract of the command-line tools."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from scipy import io

from helpers import (DEMO_DATA, REAL_DATA, REAL_DATASETS, assert_one_line_error, good_imu_fields, good_vicon_fields,
                     needs_real_data,
                     run_module, write_imu_mat)
from ukf_orientation_node import calibrate as calibrate_cli
from imu_replay_node.errors import LogFormatError
from imu_replay_node.logs import ImuLog, ViconLog, load_dataset, load_imu_log, load_vicon_log
from ukf_orientation_node import batch as batch_cli



def _load(kind: str):
    return load_imu_log if kind == "imu" else load_vicon_log


def _good(kind: str, n: int = 20) -> dict:
    return good_imu_fields(n) if kind == "imu" else good_vicon_fields(n)


def _expect_error(loader, path, field, *expected: str) -> LogFormatError:
    with pytest.raises(LogFormatError) as info:
        loader(path)
    err = info.value
    msg = str(err)
    assert str(path) in msg, msg
    assert err.path == path
    assert err.field == field, msg
    if field is not None:
        assert f"field '{field}'" in msg, msg
    for e in expected:
        assert e in msg, (e, msg)
    assert "\n" not in msg
    return err


# -- files that are not (readable) MATLAB files ---------------------------------------------------------------
@pytest.mark.parametrize("kind", ["imu", "vicon"])
def test_missing_file(tmp_path, kind):
    _expect_error(_load(kind), tmp_path / "nope.mat", None, "file not found")


@pytest.mark.parametrize("kind", ["imu", "vicon"])
def test_directory_instead_of_file(tmp_path, kind):
    d = tmp_path / "dir.mat"
    d.mkdir()
    _expect_error(_load(kind), d, None, "file not found")


@pytest.mark.parametrize("kind", ["imu", "vicon"])
@pytest.mark.parametrize("content", ["random", "text", "empty", "matlab-like header"])
def test_not_a_mat_file(tmp_path, kind, content):
    rng = np.random.default_rng(3)
    data = {"random": rng.integers(0, 256, 3000, dtype=np.uint8).tobytes(),
            "text": b"vals,ts\n1,2\n" * 50,
            "empty": b"",
            "matlab-like header": b"MATLAB 5.0 MAT-file" + bytes(200)}[content]
    p = tmp_path / "bad.mat"
    p.write_bytes(data)
    _expect_error(_load(kind), p, None, "not a readable MATLAB .mat file")


@pytest.mark.parametrize("kind", ["imu", "vicon"])
@pytest.mark.parametrize("compressed", [False, True])
def test_truncated_mat_file(tmp_path, kind, compressed):
    full = tmp_path / "full.mat"
    io.savemat(str(full), _good(kind, 200), do_compression=compressed)
    _load(kind)(full)  # the full file is fine
    half = tmp_path / "half.mat"
    data = full.read_bytes()
    half.write_bytes(data[: len(data) // 2])
    _expect_error(_load(kind), half, None, "not a readable MATLAB .mat file")


@pytest.mark.parametrize("src", ["imu/imuRaw0.mat", "vicon/viconRot0.mat"])
def test_truncated_demo_log_at_many_lengths(tmp_path, src):
    data = (DEMO_DATA / src).read_bytes()
    loader = load_imu_log if src.startswith("imu") else load_vicon_log
    p = tmp_path / "cut.mat"
    for frac in (0.01, 0.1, 0.5, 0.9, 0.999):
        p.write_bytes(data[: int(len(data) * frac)])
        _expect_error(loader, p, None, "not a readable MATLAB .mat file")


# -- IMU fields ------------------------------------------------------------------------------------
def _imu_case(name):
    f = good_imu_fields(20)
    vals, ts = f["vals"], f["ts"]
    t_nan, t_inf, t_rep, t_dec = ts.copy(), ts.copy(), ts.copy(), ts.copy()
    t_nan[0, 5] = np.nan
    t_inf[0, 7] = np.inf
    t_rep[0, 4] = t_rep[0, 3]
    t_dec[0, 9] = t_dec[0, 8] - 0.005
    v_nan = vals.astype(float)
    v_nan[2, 3] = np.nan
    v_neg = vals.astype(float)
    v_neg[0, 0] = -3.0
    return {
        # name: (fields, field, expected fragments)
        "missing vals": ({"ts": ts}, "vals", ["missing", "'ts'"]),
        "missing ts": ({"vals": vals}, "ts", ["missing", "'vals'"]),
        "vals 5 rows": ({"vals": vals[:5], "ts": ts}, "vals", ["expected shape (6, T)", "(5, 20)"]),
        "vals transposed": ({"vals": vals.T.copy(), "ts": ts}, "vals", ["expected shape (6, T)", "(20, 6)"]),
        "vals 3-d": ({"vals": np.zeros((6, 20, 2)), "ts": ts}, "vals", ["expected shape (6, T)"]),
        "vals strings": ({"vals": np.array([list("abcdefghijklmnopqrst")] * 6), "ts": ts}, "vals",
                         ["expected integer ADC counts", "<U1"]),
        "vals complex": ({"vals": vals.astype(complex), "ts": ts}, "vals", ["expected integer ADC counts", "complex"]),
        "vals cell": ({"vals": np.array([vals, vals[:3]], dtype=object), "ts": ts}, "vals",
                      ["expected a numeric array"]),
        "vals NaN": ({"vals": v_nan, "ts": ts}, "vals", ["expected finite counts"]),
        "vals negative": ({"vals": v_neg, "ts": ts}, "vals", ["expected counts in [0, 65535]"]),
        "ts column": ({"vals": vals, "ts": ts.T.copy()}, "ts", ["expected shape (1, N)", "(20, 1)"]),
        "ts string": ({"vals": vals, "ts": "yesterday"}, "ts", ["expected shape (1, N)"]),
        "ts integer": ({"vals": vals, "ts": ts.astype(np.int64)}, "ts", ["expected float64 unix seconds", "int64"]),
        "ts complex": ({"vals": vals, "ts": ts.astype(complex)}, "ts", ["expected float64 unix seconds", "complex"]),
        "empty": ({"vals": np.zeros((6, 0), np.uint16), "ts": np.zeros((1, 0))}, "ts",
                  ["expected at least one sample", "empty"]),
        "empty vals": ({"vals": np.zeros((0, 0), np.uint16), "ts": ts}, "vals", ["expected shape (6, T)", "(0, 0)"]),
        "ts NaN": ({"vals": vals, "ts": t_nan}, "ts", ["expected finite times", "nan", "index 5"]),
        "ts Inf": ({"vals": vals, "ts": t_inf}, "ts", ["expected finite times", "inf", "index 7"]),
        "ts repeated": ({"vals": vals, "ts": t_rep}, "ts", ["expected strictly increasing times", "index 4"]),
        "ts decreasing": ({"vals": vals, "ts": t_dec}, "ts", ["expected strictly increasing times", "index 9"]),
        "length mismatch": ({"vals": vals[:, :19], "ts": ts}, "vals", ["expected 20 columns to match 'ts'", "19"]),
        "length mismatch longer": ({"vals": np.hstack([vals, vals[:, :1]]), "ts": ts}, "vals",
                                   ["expected 20 columns", "21"]),
    }[name]


IMU_CASES = ["missing vals", "missing ts", "vals 5 rows", "vals transposed", "vals 3-d", "vals strings",
             "vals complex", "vals cell", "vals NaN", "vals negative", "ts column", "ts string", "ts integer",
             "ts complex", "empty", "empty vals", "ts NaN", "ts Inf", "ts repeated", "ts decreasing",
             "length mismatch", "length mismatch longer"]


@pytest.mark.parametrize("case", IMU_CASES)
def test_imu_log_errors(tmp_path, case):
    fields, field, expected = _imu_case(case)
    p = write_imu_mat(tmp_path / "imuRaw1.mat", **fields)
    _expect_error(load_imu_log, p, field, *expected)


def test_imu_log_good_file_round_trips(tmp_path):
    f = good_imu_fields(20)
    log = load_imu_log(write_imu_mat(tmp_path / "imuRaw1.mat", **f))
    assert isinstance(log, ImuLog) and len(log) == 20
    assert log.counts.shape == (20, 6) and log.counts.dtype == np.float64
    np.testing.assert_array_equal(log.counts, f["vals"].T.astype(float))
    np.testing.assert_array_equal(log.t, f["ts"][0])
    assert not log.counts.flags.writeable and not log.t.flags.writeable


# -- Vicon fields ------------------------------------------------------------------------------------------
def _vicon_case(name):
    f = good_vicon_fields(20)
    rots, ts = f["rots"], f["ts"]
    scaled, reflected, garbage = rots.copy(), rots.copy(), rots.copy()
    scaled[:, :, 3] *= 1.1
    reflected[:, :, 6] = reflected[:, :, 6] @ np.diag([1.0, 1.0, -1.0])
    garbage[:, :, 11] = np.arange(9.0).reshape(3, 3)
    t_rep, t_nan = ts.copy(), ts.copy()
    t_rep[0, 12] = t_rep[0, 11]
    t_nan[0, 2] = np.nan
    return {
        "missing rots": ({"ts": ts}, "rots", ["missing", "'ts'"]),
        "missing ts": ({"rots": rots}, "ts", ["missing", "'rots'"]),
        "rots 2-d": ({"rots": rots[:, :, 0], "ts": ts}, "rots", ["expected shape (3, 3, N)", "(3, 3)"]),
        "rots N first": ({"rots": np.moveaxis(rots, 2, 0).copy(), "ts": ts}, "rots",
                         ["expected shape (3, 3, N)", "(20, 3, 3)"]),
        "rots integer": ({"rots": np.round(rots).astype(np.int32), "ts": ts}, "rots",
                         ["expected float64 rotation matrices", "int32"]),
        "rots complex": ({"rots": rots.astype(complex), "ts": ts}, "rots",
                         ["expected float64 rotation matrices", "complex"]),
        "rots strings": ({"rots": np.array([["a", "b", "c"]] * 3), "ts": ts}, "rots", ["expected shape (3, 3, N)"]),
        "rots scaled": ({"rots": scaled, "ts": ts}, "rots", ["expected rotation matrices", "frame 3"]),
        "rots reflection": ({"rots": reflected, "ts": ts}, "rots", ["expected rotation matrices", "det 1",
                                                                    "frame 6"]),
        "rots garbage": ({"rots": garbage, "ts": ts}, "rots", ["expected rotation matrices", "frame 11"]),
        "all NaN": ({"rots": rots * np.nan, "ts": ts}, "rots", ["expected at least one finite rotation"]),
        "length mismatch": ({"rots": rots[:, :, :18], "ts": ts}, "rots", ["expected 20 frames to match 'ts'", "18"]),
        "empty": ({"rots": np.zeros((3, 3, 0)), "ts": np.zeros((1, 0))}, "ts", ["expected at least one sample"]),
        "ts repeated": ({"rots": rots, "ts": t_rep}, "ts", ["expected strictly increasing times", "index 12"]),
        "ts NaN": ({"rots": rots, "ts": t_nan}, "ts", ["expected finite times", "index 2"]),
        "ts integer": ({"rots": rots, "ts": ts.astype(np.int64)}, "ts", ["expected float64 unix seconds"]),
    }[name]


VICON_CASES = ["missing rots", "missing ts", "rots 2-d", "rots N first", "rots integer", "rots complex",
               "rots strings", "rots scaled", "rots reflection", "rots garbage", "all NaN", "length mismatch",
               "empty", "ts repeated", "ts NaN", "ts integer"]


@pytest.mark.parametrize("case", VICON_CASES)
def test_vicon_log_errors(tmp_path, case):
    fields, field, expected = _vicon_case(case)
    p = write_imu_mat(tmp_path / "viconRot1.mat", **fields)
    _expect_error(load_vicon_log, p, field, *expected)


def test_vicon_nan_frames_are_kept_and_flagged(tmp_path):
    f = good_vicon_fields(20)
    rots = f["rots"].copy()
    rots[:, :, 4:7] = np.nan     # a dropout
    rots[1, 2, 10] = np.nan      # a single bad element also makes the frame a dropout
    rots[0, 0, 15] = np.inf      # non-finite, flagged the same way
    log = load_vicon_log(write_imu_mat(tmp_path / "viconRot1.mat", rots=rots, ts=f["ts"]))
    assert isinstance(log, ViconLog) and len(log) == 20
    expected_valid = np.ones(20, bool)
    expected_valid[[4, 5, 6, 10, 15]] = False
    np.testing.assert_array_equal(log.valid, expected_valid)
    assert log.rotations.shape == (20, 3, 3)
    assert np.all(np.isnan(log.rotations[4:7]))
    np.testing.assert_array_equal(log.rotations[expected_valid], np.moveaxis(f["rots"], 2, 0)[expected_valid])
    np.testing.assert_array_equal(log.t, f["ts"][0])
    assert not log.valid.flags.writeable and not log.rotations.flags.writeable


def test_vicon_tolerates_rounding_but_not_scaling(tmp_path):
    f = good_vicon_fields(20)
    rots = f["rots"] + 1e-6  # far below the 1e-3 orthogonality tolerance
    log = load_vicon_log(write_imu_mat(tmp_path / "viconRot1.mat", rots=rots, ts=f["ts"]))
    assert log.valid.all()


def test_load_dataset_without_vicon(tmp_path):
    (tmp_path / "imu").mkdir()
    shutil.copy(DEMO_DATA / "imu" / "imuRaw0.mat", tmp_path / "imu" / "imuRaw0.mat")
    imu, vicon = load_dataset(tmp_path, 0)
    assert vicon is None and len(imu) > 1000
    _expect_error(load_imu_log, tmp_path / "imu" / "imuRaw7.mat", None, "file not found")


@needs_real_data
@pytest.mark.parametrize("n", REAL_DATASETS)
def test_real_logs_load_with_the_documented_layout(n):
    imu, vicon = load_dataset(REAL_DATA, n)
    assert vicon is not None
    assert imu.counts.shape == (len(imu), 6) and len(imu) > 1000
    assert imu.counts.min() >= 0 and imu.counts.max() <= 1023          # 10-bit ADC
    assert np.all(np.diff(imu.t) > 0) and 1.2e9 < imu.t[0] < 1.4e9     # unix seconds
    dt = np.diff(imu.t)
    assert 0.005 < np.median(dt) < 0.015
    assert vicon.rotations.shape == (len(vicon), 3, 3) and vicon.valid.any()
    assert abs(vicon.t[0] - imu.t[0]) < 5.0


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


CLI = {"calibrate_imu": ("ukf_orientation_node.calibrate", calibrate_cli.main),
       "ukf_batch": ("ukf_orientation_node.batch", batch_cli.main)}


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
