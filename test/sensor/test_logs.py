"""Loading of imuRaw*.mat / viconRot*.mat: every problem is one LogFormatError naming the file, the
field and what was expected."""
from __future__ import annotations
import shutil
import numpy as np
import pytest
from scipy import io
from helpers import (DEMO_DATA, REAL_DATA, REAL_DATASETS, good_imu_fields, good_vicon_fields, imu_log_case,
                     needs_real_data, write_imu_mat)
from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor.logs import ImuLog, ViconLog, load_dataset, load_imu_log, load_vicon_log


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


# -- IMU fields ------------------------------------------------------------------------------------
IMU_CASES = ["missing vals", "missing ts", "vals 5 rows", "vals transposed", "vals 3-d", "vals strings",
             "vals complex", "vals cell", "vals NaN", "vals negative", "ts column", "ts string", "ts integer",
             "ts complex", "empty", "empty vals", "ts NaN", "ts Inf", "ts repeated", "ts decreasing",
             "length mismatch", "length mismatch longer"]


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


@pytest.mark.parametrize("case", IMU_CASES)
def test_imu_log_errors(tmp_path, case):
    fields, field, expected = imu_log_case(case)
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
    shutil.copy(DEMO_DATA / "imu" / "imuRaw0.mat", tmp_path / "imu" / "imuRaw12.mat")
    for missing in (7, "one"):      # a dataset that is not there names the ones that are
        with pytest.raises(LogFormatError, match=f"imuRaw{missing}.mat: file not found: no dataset '{missing}' in "
                                                 f"{tmp_path} \\(datasets there: 0, 12\\)"):
            load_dataset(tmp_path, missing)
    with pytest.raises(LogFormatError, match="it holds no imu/imuRaw<N>.mat: is it the data folder"):
        load_dataset(tmp_path / "imu", 1)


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
