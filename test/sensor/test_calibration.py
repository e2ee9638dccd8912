"""The rig's sensor model (``ImuCalibration``): the seed's formula, row order and sign flips, and its
parameter files."""
from __future__ import annotations
import numpy as np
import pytest
import yaml
from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.calibration import ACCEL_COLUMNS, GYRO_COLUMNS, PARAMETER_NAMES, ImuCalibration
from imu_replay_node.common.config_files import read_node_parameters
from imu_replay_node.common.errors import ParameterError
from imu_replay_node.sensor.calibration import default_calibration_file, load_calibration


TRUE = sim.TRUE_CALIBRATION


G = 9.81


def _params(cal: ImuCalibration = TRUE) -> dict:
    return cal.as_parameters()


# -- the sensor model ----------------------------------------------------------------------------------------
def _seed_formula(raw, bias, sens):
    return (raw - bias) * 3300.0 / (1023.0 * sens)


# -- parameter files --------------------------------------------------------------------------------------
@pytest.mark.parametrize("cal", [TRUE, ImuCalibration(),
                                 ImuCalibration(accel_bias=[511.739126982843, 500.5454917017551, 1e-7],
                                                accel_sensitivity=[-332.725, -1e3, 1 / 3],
                                                gyro_bias=[0.0, 1023.0, 369.74796039801447],
                                                gyro_sensitivity=[-196.75, 2.5e-9, 175.96160076226835])])
def test_yaml_round_trip_is_exact(tmp_path, cal):
    p = tmp_path / "cal.yaml"
    cal.to_yaml(p, comment="first line\n\nthird line")
    text = p.read_text()
    assert text.startswith("# first line\n#\n# third line\n")
    doc = yaml.safe_load(text)
    assert list(doc) == ["imu_replay_node"] and set(doc["imu_replay_node"]["ros__parameters"]) == set(PARAMETER_NAMES)
    back = ImuCalibration.from_yaml(p)
    for name in PARAMETER_NAMES:
        np.testing.assert_array_equal(getattr(back, name), getattr(cal, name))
        assert getattr(back, name).dtype == np.float64


def test_yaml_accepts_wildcard_node_section(tmp_path):
    p = tmp_path / "cal.yaml"
    p.write_text(yaml.safe_dump({"/**": {"ros__parameters": _params()}}))
    np.testing.assert_array_equal(ImuCalibration.from_yaml(p).gyro_sensitivity, TRUE.gyro_sensitivity)


def test_shipped_calibration_file_is_valid():
    cal = load_calibration()
    assert default_calibration_file().is_file()
    # plausible for the rig (README hints): biases ~500 / ~370 counts, |accel sens| 300-350 mV/g,
    # x and y flipped
    assert np.all(np.abs(cal.accel_bias - 500) < 30) and np.all(np.abs(cal.gyro_bias - 370) < 30)
    assert np.all((300 < np.abs(cal.accel_sensitivity)) & (np.abs(cal.accel_sensitivity) < 350))
    np.testing.assert_array_equal(np.sign(cal.accel_sensitivity), [-1, -1, 1])
    assert np.all(cal.gyro_sensitivity > 0)


@pytest.mark.parametrize("name, value, fragment", [
    ("accel_bias", [1.0, 2.0], "expected 3 numbers"),
    ("accel_bias", [1.0, 2.0, 3.0, 4.0], "expected 3 numbers"),
    ("accel_sensitivity", 330.0, "expected 3 numbers"),
    ("gyro_bias", [[370.0, 370.0, 370.0]], "expected 3 numbers"),
    ("gyro_bias", ["a", "b", "c"], "expected 3 numbers"),
    ("gyro_bias", "370 370 370", "expected 3 numbers"),
    ("gyro_bias", None, "expected 3 numbers"),
    ("gyro_bias", {"x": 1}, "expected 3 numbers"),
    ("accel_bias", [500.0, None, 500.0], "expected finite numbers"),
    ("accel_bias", [500.0, float("nan"), 500.0], "expected finite numbers"),
    ("gyro_sensitivity", [190.0, float("inf"), 190.0], "expected finite numbers"),
    ("gyro_sensitivity", [190.0, 0.0, 190.0], "expected non-zero"),
    ("accel_sensitivity", [0.0, -330.0, 330.0], "expected non-zero"),
    ("accel_sensitivity", [-330.0, -330.0, 1e-12], "expected non-zero"),
])
def test_bad_parameter_raises_naming_it(name, value, fragment):
    params = _params()
    params[name] = value
    with pytest.raises(ParameterError) as info:
        ImuCalibration.from_parameters(params, source="my.yaml")
    msg = str(info.value)
    assert msg.startswith("my.yaml: ") and f"parameter '{name}'" in msg and fragment in msg, msg
    # direct construction validates the same way
    with pytest.raises(ParameterError, match=f"'{name}'"):
        ImuCalibration(**{**_params(), name: value})


def test_boolean_parameter_is_rejected():
    params = _params()
    params["gyro_bias"] = [True, False, True]
    try:
        ImuCalibration.from_parameters(params)
    except ParameterError as exc:
        assert "'gyro_bias'" in str(exc)
    else:
        raise AssertionError("gyro_bias [True, False, True] was accepted")


@pytest.mark.parametrize("missing", [["gyro_bias"], ["accel_bias", "gyro_sensitivity"]])
def test_missing_parameter_is_named(tmp_path, missing):
    params = {k: v for k, v in _params().items() if k not in missing}
    p = tmp_path / "cal.yaml"
    p.write_text(yaml.safe_dump({"imu_replay_node": {"ros__parameters": params}}))
    with pytest.raises(ParameterError) as info:
        ImuCalibration.from_yaml(p)
    msg = str(info.value)
    assert str(p) in msg and "missing calibration parameter" in msg
    for m in missing:
        assert repr(m) in msg
    for present in set(PARAMETER_NAMES) - set(missing):
        assert repr(present) not in msg.split(";")[0]


def test_bad_parameter_file(tmp_path):
    with pytest.raises(ParameterError, match="file not found"):
        ImuCalibration.from_yaml(tmp_path / "none.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("imu_replay_node: [unclosed\n")
    with pytest.raises(ParameterError, match="not a readable YAML"):
        ImuCalibration.from_yaml(p)
    p.write_text("other_node:\n  ros__parameters: {a: 1}\n")
    with pytest.raises(ParameterError, match="no 'imu_replay_node: ros__parameters:' section"):
        ImuCalibration.from_yaml(p)
    p.write_text("- just a list\n")
    with pytest.raises(ParameterError, match="expected a mapping"):
        read_node_parameters(p, "imu_replay_node")


def test_parameters_are_read_only():
    with pytest.raises(ValueError):
        TRUE.accel_bias[0] = 0.0


def test_accel_matches_the_seed_formula():
    rng = np.random.default_rng(1)
    counts = rng.integers(0, 1024, (50, 6)).astype(float)
    a = TRUE.accel(counts)
    assert a.shape == (50, 3)
    for axis in range(3):  # raw columns Ax, Ay, Az are body x, y, z
        np.testing.assert_allclose(a[:, axis], 9.81 * _seed_formula(counts[:, axis], TRUE.accel_bias[axis],
                                                                     TRUE.accel_sensitivity[axis]), rtol=1e-13)


def test_gyro_matches_the_seed_formula_and_row_order():
    rng = np.random.default_rng(2)
    counts = rng.integers(0, 1024, (50, 6)).astype(float)
    w = TRUE.gyro(counts)
    assert w.shape == (50, 3)
    # raw rows are [Ax Ay Az Wz Wx Wy]: body x <- column 4, y <- 5, z <- 3
    for axis, col in enumerate((4, 5, 3)):
        np.testing.assert_allclose(w[:, axis], _seed_formula(counts[:, col], TRUE.gyro_bias[axis],
                                                             TRUE.gyro_sensitivity[axis]), rtol=1e-13)
    assert tuple(GYRO_COLUMNS) == (4, 5, 3) and tuple(ACCEL_COLUMNS) == (0, 1, 2)


def test_a_single_gyro_column_moves_a_single_body_axis():
    base = np.r_[TRUE.accel_bias, TRUE.gyro_bias[2], TRUE.gyro_bias[0], TRUE.gyro_bias[1]]
    np.testing.assert_allclose(TRUE.gyro(base), 0.0, atol=1e-12)
    np.testing.assert_allclose(TRUE.accel(base), 0.0, atol=1e-12)
    for col, axis in ((3, 2), (4, 0), (5, 1)):  # Wz, Wx, Wy
        c = base.copy()
        c[col] += 50.0
        w = TRUE.gyro(c)
        assert w[axis] > 0 and np.count_nonzero(np.abs(w) > 1e-12) == 1, (col, w)


def test_flipped_accelerometer_axes():
    # level and still: +g on z; a positive x or y count change reads as negative specific force
    counts = np.r_[TRUE.accel_counts([0.0, 0.0, G]), TRUE.gyro_bias[[2, 0, 1]]]
    np.testing.assert_allclose(TRUE.accel(counts), [0.0, 0.0, G], atol=1e-12)
    for axis in (0, 1):
        c = counts.copy()
        c[axis] += 10.0
        assert TRUE.accel(c)[axis] < 0
    c = counts.copy()
    c[2] += 10.0
    assert TRUE.accel(c)[2] > G


def test_counts_functions_invert_the_conversion():
    rng = np.random.default_rng(3)
    f = rng.normal(0.0, 10.0, (40, 3))
    w = rng.normal(0.0, 3.0, (40, 3))
    counts = np.empty((40, 6))
    counts[:, ACCEL_COLUMNS] = TRUE.accel_counts(f)
    counts[:, GYRO_COLUMNS] = TRUE.gyro_counts(w)
    np.testing.assert_allclose(TRUE.accel(counts), f, atol=1e-12)
    np.testing.assert_allclose(TRUE.gyro(counts), w, atol=1e-12)
    raw = rng.integers(0, 1024, (40, 6)).astype(float)
    np.testing.assert_allclose(TRUE.accel_counts(TRUE.accel(raw)), raw[:, ACCEL_COLUMNS], atol=1e-9)
    np.testing.assert_allclose(TRUE.gyro_counts(TRUE.gyro(raw)), raw[:, GYRO_COLUMNS], atol=1e-9)
