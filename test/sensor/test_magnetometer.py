"""Magnetometer, sensor side: BROAD ``imu_mag`` loading (uT -> T), ``MagCalibration`` and the
ellipsoid fit (a simulated known distortion, a real BROAD trial, degenerate input)."""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from helpers import (D_SYM, FIELD, HARD, NOISE, REAL_BROAD, broad_fields, broad_mag_file, distorted_field,
                     random_directions, uT)
from scipy import io
from scipy.spatial.transform import Rotation

from imu_replay_node.common.errors import LogFormatError, ParameterError
from imu_replay_node.sensor.logs import load_broad_log
from imu_replay_node.sensor.magnetometer import MagCalibration, fit_ellipsoid

BROAD = REAL_BROAD
BROAD_TRIAL = BROAD / "01_undisturbed_slow_rotation_A.mat"
needs_broad = pytest.mark.skipif(not BROAD_TRIAL.is_file(), reason=f"BROAD trial {BROAD_TRIAL} not found")
def test_broad_imu_mag_is_loaded_in_tesla_and_absent_is_none(tmp_path):
    mag_ut = np.random.default_rng(1).normal([20.0, -5.0, -40.0], 1.0, (300, 3))
    log = load_broad_log(broad_mag_file(tmp_path / "m.mat", mag_ut))
    assert log.mag is not None and log.mag.shape == (300, 3)
    np.testing.assert_allclose(log.mag, mag_ut * 1e-6, rtol=1e-15)
    assert not log.mag.flags.writeable
    assert load_broad_log(broad_mag_file(tmp_path / "none.mat", None)).mag is None


@pytest.mark.parametrize("case, phrase", [
    ("nan", "expected finite values (uT), got [nan, 0.0, -40.0] at row 7"),
    ("inf", "expected finite values (uT)"),
    ("short", "expected shape (300, 3)"),
    ("two columns", "expected shape (300, 3)"),
    ("tesla", "expected microtesla"),
    ("nanotesla", "expected microtesla"),
    ("strings", "expected a numeric array"),
])
def test_broad_imu_mag_errors_name_file_field_and_expectation(tmp_path, case, phrase):
    mag = np.tile([20.0, 0.0, -40.0], (300, 1))
    bad = {"nan": lambda m: (m.__setitem__((7, 0), np.nan), m)[1],
           "inf": lambda m: (m.__setitem__((3, 2), np.inf), m)[1],
           "short": lambda m: m[:299], "two columns": lambda m: m[:, :2],
           "tesla": lambda m: m * 1e-6, "nanotesla": lambda m: m * 1e3,
           "strings": lambda m: np.array(["x"] * 300, dtype=object)}[case](mag.copy())
    path = tmp_path / "bad.mat"
    fields = broad_fields(300, None)
    fields["imu_mag"] = bad
    io.savemat(str(path), fields)
    with pytest.raises(LogFormatError) as info:
        load_broad_log(path)
    msg = str(info.value)
    assert str(path) in msg and "field 'imu_mag'" in msg and phrase in msg, msg


# -- MagCalibration -------------------------------------------------------------------------------------
def test_calibration_apply_is_row_wise_soft_iron_times_offset_removed():
    rng = np.random.default_rng(2)
    cal = MagCalibration(hard_iron=HARD, soft_iron=D_SYM)
    m = rng.normal(0, 50 * uT, (7, 3))
    expected = np.array([D_SYM @ (row - HARD) for row in m])
    np.testing.assert_allclose(cal.apply(m), expected, rtol=1e-14, atol=0)
    np.testing.assert_allclose(cal.apply(m[0]), expected[0], rtol=1e-14, atol=0)
    np.testing.assert_array_equal(MagCalibration().apply(m), m)          # default: identity


def test_calibration_parameters_round_trip_and_errors(tmp_path):
    cal = MagCalibration(hard_iron=HARD, soft_iron=D_SYM)
    params = cal.as_parameters()
    assert params["mag_hard_iron"] == HARD.tolist() and params["mag_soft_iron"] == D_SYM.ravel().tolist()
    back = MagCalibration.from_parameters(params)
    np.testing.assert_array_equal(back.soft_iron, D_SYM)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({"ukf_orientation_node": {"ros__parameters": params}}))
    np.testing.assert_array_equal(MagCalibration.from_yaml(path).hard_iron, HARD)
    for bad, phrase in ((dict(params, mag_soft_iron=[1.0] * 8), "9 numbers"),
                        (dict(params, mag_hard_iron=[0.0, float("nan"), 0.0]), "finite"),
                        (dict(params, mag_soft_iron=[0.0] * 9), "invertible"),
                        (dict(params, mag_hard_iron=[True, 0.0, 0.0]), "3 numbers")):
        with pytest.raises(ParameterError, match=phrase):
            MagCalibration.from_parameters(bad, source="f.yaml")


# -- the fit on simulated data ----------------------------------------------------------------------------
def test_fit_recovers_a_known_hard_and_soft_iron_distortion():
    """3000 orientations, 0.5 uT noise per axis (~1 % of the field): the hard iron within 0.1 uT,
    the soft-iron matrix within 0.005 per element, the norm within 0.2 %; the residual falls from
    the distortion's size to the noise's."""
    fit = fit_ellipsoid(distorted_field(np.random.default_rng(3)))
    cal = fit.calibration
    # the symmetric, volume-preserving inverse of D and the norm it maps onto
    det = np.linalg.det(D_SYM)
    s_true = np.linalg.inv(D_SYM) * det ** (1.0 / 3.0)
    f_true = FIELD * det ** (1.0 / 3.0)
    assert np.abs(cal.hard_iron - HARD).max() < 0.1 * uT, (cal.hard_iron - HARD) / uT
    assert np.abs(cal.soft_iron - s_true).max() < 0.005, cal.soft_iron - s_true
    assert abs(fit.field_norm / f_true - 1.0) < 0.002
    assert np.allclose(cal.soft_iron, cal.soft_iron.T) and abs(np.linalg.det(cal.soft_iron) - 1.0) < 1e-12
    assert fit.rms_before > 10 * uT and fit.rms_before_percent > 20
    # after: the noise's radial part (0.5 uT) and nothing of the distortion
    assert 0.4 * uT < fit.rms_after < 0.6 * uT and fit.rms_after_percent < 1.3
    assert fit.direction_moments[0] > 0.3 and fit.iterations >= 1


def test_fit_with_a_rotating_soft_iron_maps_onto_the_sphere():
    """A general distortion (scales, shear and a rotation): the calibration is determined up to a
    rotation, so what must hold is S^T S ~ (D D^T)^-1 (to scale) and |m_cal| = F up to the noise."""
    rng = np.random.default_rng(4)
    d = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix() @ np.diag([1.3, 0.8, 1.0]) @ D_SYM
    m = distorted_field(rng, 4000, d=d, hard=np.array([-150.0, 40.0, 90.0]) * uT)
    fit = fit_ellipsoid(m)
    s = fit.calibration.soft_iron
    target = np.linalg.inv(d @ d.T)
    target /= np.linalg.det(target) ** (1.0 / 3.0)
    np.testing.assert_allclose(s.T @ s, target, atol=0.01)
    np.testing.assert_allclose(fit.calibration.hard_iron, [-150e-6, 40e-6, 90e-6], atol=0.2 * uT)
    norms = np.linalg.norm(fit.calibration.apply(m), axis=1)
    assert abs(norms.mean() / fit.field_norm - 1.0) < 0.002 and fit.rms_after < 0.6 * uT
    assert fit.rms_before > 20 * uT


def test_refinement_minimises_the_reported_residual():
    """The Levenberg-Marquardt refinement minimises the radial residual the report gives (the
    algebraic fit an algebraic distance): never worse than the algebraic fit, and on a 3 : 1
    ellipsoid both recover the hard iron."""
    m = distorted_field(np.random.default_rng(6), 3000, d=np.diag([3.0, 1.0, 1.0]))
    algebraic, refined = fit_ellipsoid(m, refine=False), fit_ellipsoid(m)
    assert algebraic.iterations == 0 and refined.iterations > 0
    assert refined.rms_after_percent <= algebraic.rms_after_percent
    for fit in (algebraic, refined):
        assert np.abs(fit.calibration.hard_iron - HARD).max() < 0.1 * uT


# -- degenerate input ------------------------------------------------------------------------------------
def test_one_orientation_is_a_clear_error():
    """All samples in one orientation (noise only): refused before any fit, naming what was expected."""
    rng = np.random.default_rng(7)
    m = np.array([10.0, 20.0, -40.0]) * uT + rng.normal(0, 0.7 * uT, (3000, 3))
    with pytest.raises(ParameterError) as info:
        fit_ellipsoid(m)
    msg = str(info.value)
    assert "span too few orientations" in msg and "expected >= 5 %" in msg and "\n" not in msg, msg


def test_rotation_about_one_axis_only_is_a_clear_error():
    rng = np.random.default_rng(8)
    a = rng.uniform(0, 2 * np.pi, 3000)
    b = FIELD * np.column_stack([np.cos(a) * 0.9, np.sin(a) * 0.9, np.full_like(a, 0.436)])   # a cone about z
    weakest_is_z = r"span too few orientations.*weakest direction \(body \[0.0, 0.0, 1.0\]\)"
    with pytest.raises(ParameterError, match=weakest_is_z):
        fit_ellipsoid(b + HARD + rng.normal(0, NOISE, b.shape))


def test_a_small_cap_of_orientations_is_refused_after_the_fit():
    """Directions within 14 deg of one axis (the spread check switched off): the calibrated
    directions do not cover the sphere, and the second check refuses them."""
    rng = np.random.default_rng(9)
    u = random_directions(rng, 20000)
    u = u[u[:, 2] > 0.97]
    with pytest.raises(ParameterError, match="smallest second moment"):
        fit_ellipsoid(FIELD * u + rng.normal(0, 0.05 * uT, u.shape), min_spread=0, min_condition=0)


def test_an_ill_conditioned_fit_is_refused():
    """A belt of orientations (|z| < 0.15: rotations about z with a small wobble) passes the spread
    check, but the samples hardly determine the ellipsoid's z extent: refused on the conditioning."""
    rng = np.random.default_rng(13)
    u = random_directions(rng, 20000)
    u = u[np.abs(u[:, 2]) < 0.15][:4000]
    m = FIELD * u @ D_SYM.T + HARD + rng.normal(0, NOISE, u.shape)
    with pytest.raises(ParameterError, match=r"do not determine the ellipsoid.*expected >= 0.0004"):
        fit_ellipsoid(m)
    assert fit_ellipsoid(m, min_condition=0, min_direction_moment=0).condition < 4e-4


@pytest.mark.parametrize("m, phrase", [
    (np.zeros((10, 3)), "at least 50 samples, got 10"),
    (np.zeros((100, 2)), "expected an (N, 3) array"),
    (np.full((100, 3), np.nan), "expected finite values"),
    (np.full((100, 3), 40e-6), "span too few orientations"),
])
def test_bad_sample_arrays_are_clear_errors(m, phrase):
    with pytest.raises(ParameterError) as info:
        fit_ellipsoid(m)
    assert phrase in str(info.value)


# -- real BROAD trials ------------------------------------------------------------------------------------
@needs_broad
def test_fit_on_a_broad_trial():
    """BROAD trial 01 (Laidig et al. 2021, CC BY 4.0; slow rotations, undisturbed): the residual
    drops and the fitted norm is the Earth's (the lab reads 41-48 uT)."""
    log = load_broad_log(BROAD_TRIAL)
    assert log.mag is not None
    fit = fit_ellipsoid(log.mag)
    assert 25 * uT <= fit.field_norm <= 65 * uT
    assert fit.rms_after < fit.rms_before
    assert fit.rms_after_percent < 5.0
    # the sensor is factory calibrated: small corrections
    assert np.abs(fit.calibration.hard_iron).max() < 5 * uT
    assert np.abs(fit.calibration.soft_iron - np.eye(3)).max() < 0.1


MAGNET_TRIAL = BROAD / "34_disturbed_attached_magnet_3cm.mat"


@pytest.mark.skipif(not MAGNET_TRIAL.is_file(), reason=f"BROAD trial {MAGNET_TRIAL} not found")
def test_fit_on_a_broad_trial_with_a_magnet_attached():
    """BROAD trial 34, 48-98 s: a magnet fixed 3 cm from the sensor moves with it, a real hard iron
    (and in the whole trial, with and without it, no single ellipsoid fits: refused)."""
    log = load_broad_log(MAGNET_TRIAL)
    assert log.mag is not None
    span = (log.t >= 48.0) & (log.t <= 98.0)
    fit = fit_ellipsoid(log.mag[span])
    assert 25 * uT <= fit.field_norm <= 65 * uT
    assert abs(fit.calibration.hard_iron[2]) > 10 * uT
    assert fit.rms_after < 0.3 * fit.rms_before and fit.rms_after_percent < 3.0
    with pytest.raises(ParameterError, match="span too few orientations|do not determine the ellipsoid"):
        fit_ellipsoid(log.mag)
