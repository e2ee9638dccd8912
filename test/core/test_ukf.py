"""The quaternion UKF: configuration validation, tracking accuracy on simulated logs, numerical health,
the frozen-gyro detector and the accelerometer gates."""
from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import REAL_DATA, needs_real_data, si_signals

from imu_replay_node.common.config_files import read_node_parameters
from imu_replay_node.common.errors import ParameterError
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.calibration import calibrated_samples, default_calibration_file, load_calibration
from imu_replay_node.sensor.logs import load_dataset
from ukf_orientation_node.core.faults import FrozenGyroDetector
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file
from ukf_orientation_node.core.ukf import FilterConfig, QuaternionUKF, attitude_from_accel, run_filter, run_filters
from ukf_orientation_node.offline.evaluation import accuracy, align_yaw, rotation_errors

G = 9.81


@pytest.fixture(scope="module")
def shipped() -> FilterConfig:
    return load_filter_config(rig_params_file())


@pytest.fixture(scope="module")
def sim_log():
    return sim.simulate(seed=1, duration=40.0, frozen_gyro_episodes=0)


def _tilt_deg(q_est, q_true):
    """Angle between estimated and true gravity direction in the body frame (yaw-free), deg."""
    up_e = quat.rotate(quat.conjugate(q_est), [0.0, 0.0, 1.0])
    up_t = quat.rotate(quat.conjugate(q_true), [0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(np.sum(up_e * up_t, axis=-1), -1.0, 1.0)))


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


# -- FilterConfig ------------------------------------------------------------------------------------
BAD_VALUES = [
    ("initial_covariance", (0.05,) * 5), ("initial_covariance", (0.05,) * 7), ("initial_covariance", (0.0,) * 6),
    ("initial_covariance", (0.05, 0.05, -0.05, 0.1, 0.1, 0.1)), ("initial_covariance", (math.nan,) * 6),
    ("initial_covariance", "abcdef"), ("initial_covariance", None),
    ("process_noise", (1e-5,) * 3 + (math.inf,) * 3), ("process_noise", ((1, 2),) * 6),
    ("measurement_noise", (5.0, 5.0, 5.0, 0.01, 0.01, 0.0)),
    ("gravity", 0.0), ("gravity", -9.81), ("gravity", math.nan), ("gravity", True),
    ("gravity", "9.81"), ("gravity", None),
    ("mean_tolerance", 0.0), ("mean_tolerance", 2.0),
    ("mean_max_iterations", 0), ("mean_max_iterations", 1001), ("mean_max_iterations", 2.5),
    ("mean_max_iterations", True), ("mean_max_iterations", "20"),
    ("accel_norm_gate", 0.0), ("accel_norm_gate", -1.0), ("accel_norm_gate", math.nan),
    ("accel_mahalanobis_gate", 0.0), ("accel_mahalanobis_gate", -math.inf),
    ("frozen_gyro_samples", -1), ("frozen_gyro_samples", 5.0), ("frozen_gyro_samples", False),
    ("startup_bias_seconds", -1.0), ("startup_bias_seconds", 601.0),
    ("static_gyro_threshold", 0.0), ("static_accel_threshold", -0.5),
    ("max_dt", 0.0), ("max_dt", 11.0), ("max_dt", math.inf),
]


@pytest.mark.parametrize("name, value", BAD_VALUES)
def test_bad_config_value_raises_naming_the_field(name, value):
    with pytest.raises(ParameterError) as info:
        FilterConfig(**{name: value})
    msg = str(info.value)
    assert f"parameter '{name}'" in msg and "expected" in msg, msg
    # from a parameters file: the source is named too
    params = FilterConfig().as_parameters()
    params[name] = list(value) if isinstance(value, tuple) else value
    with pytest.raises(ParameterError) as info:
        FilterConfig.from_parameters(params, source="ukf.yaml")
    assert str(info.value).startswith("ukf.yaml: ") and f"'{name}'" in str(info.value)


def test_infinite_gravity_is_rejected():
    try:
        FilterConfig(gravity=math.inf)  # never run a filter with it: it does not return
    except ParameterError as exc:
        assert "'gravity'" in str(exc)
    else:
        raise AssertionError("FilterConfig(gravity=inf) was accepted")


def test_replace_validates():
    with pytest.raises(ParameterError, match="'max_dt'"):
        FilterConfig().replace(max_dt=-1.0)


def test_good_config_values_and_round_trip(shipped):
    cfg = FilterConfig(accel_norm_gate=math.inf, accel_mahalanobis_gate=16.3, startup_bias_seconds=0.0,
                       frozen_gyro_samples=0, gravity=10, mean_max_iterations=np.int64(5))
    assert cfg.gravity == 10.0 and isinstance(cfg.gravity, float) and cfg.mean_max_iterations == 5
    params = cfg.as_parameters()
    assert isinstance(params["process_noise"], list) and len(params["process_noise"]) == 6
    assert FilterConfig.from_parameters({**params, "world_frame": "ned"}) == cfg       # the node's: not the filter's
    with pytest.raises(ParameterError, match="parameter 'world_frame': expected one of"):   # checked as the node does
        FilterConfig.from_parameters({**params, "world_frame": "nez"})
    assert FilterConfig.from_parameters(shipped.as_parameters()) == shipped
    # the shipped file's values arrive unchanged
    raw = read_node_parameters(rig_params_file(), "ukf_orientation_node")
    assert list(shipped.measurement_noise) == [float(x) for x in raw["measurement_noise"]]
    assert shipped.frozen_gyro_samples == raw["frozen_gyro_samples"]


# -- tracking a simulated log ----------------------------------------------------------------------------------
# Measured with config/ukf.yaml and the true calibration, 40 s logs, frozen_gyro_episodes=0, rotation-angle
# error after initial yaw alignment, RMSE (max), seeds 0..5:
#   config of 55a8ed1 (heading-pinned P0, startup bias): 1.53 (3.24), 1.43 (2.80), 0.80 (1.95), 0.58 (1.25),
#     0.91 (2.15), 0.98 (1.96) deg;
#   config of 4668dc3 (isotropic P0): 8.17, 2.29, 3.37, 2.79, 5.41, 2.51 deg -- yaw drifted: the accelerometer
#     update, fed the simulated hand's linear acceleration, moved the unobservable yaw (see the report).
#   Tilt (gravity direction) error RMSE 0.44-0.59 deg, max 1.03-1.47 deg over seeds 0-5 with both.
TRACK_RMSE_SEED1 = 3.0
TRACK_RMSE_ANY = 4.0
TILT_RMSE = 1.0
TILT_MAX = 2.5


def test_filter_tracks_the_true_attitude(sim_log, shipped):
    t, gyro, accel = si_signals(sim_log)
    out = run_filter(t, gyro, accel, shipped)
    q_aligned, offset = align_yaw(out.q, sim_log.q_true, t)
    err = np.degrees(rotation_errors(q_aligned, sim_log.q_true))
    assert _rms(err) < TRACK_RMSE_SEED1, _rms(err)
    assert err.max() < 2 * TRACK_RMSE_SEED1
    # the start attitude comes from the accelerometer at yaw 0; the offset is the true initial yaw
    true_yaw0 = quat.to_euler_zyx(sim_log.q_true[0])[2]
    assert abs(np.angle(np.exp(1j * (offset - true_yaw0)))) < np.radians(2.0)
    # without alignment yaw is off by that offset (about 106 deg for this seed)
    assert np.degrees(rotation_errors(out.q, sim_log.q_true)).mean() > 90.0
    assert _rms(_tilt_deg(out.q, sim_log.q_true)) < TILT_RMSE
    # omega tracks the true body rate (gyro noise 0.7 counts = 0.012 rad/s)
    assert _rms(out.omega - sim_log.omega_true) < 0.03


@pytest.mark.parametrize("seed", [0, 2, 3, 4, 5])
def test_filter_tracks_other_seeds(seed, shipped):
    log = sim.simulate(seed=seed, duration=40.0, frozen_gyro_episodes=0)
    t, gyro, accel = si_signals(log)
    out = run_filter(t, gyro, accel, shipped)
    q_aligned, _ = align_yaw(out.q, log.q_true, t)
    assert _rms(np.degrees(rotation_errors(q_aligned, log.q_true))) < TRACK_RMSE_ANY
    tilt = _tilt_deg(out.q, log.q_true)
    assert _rms(tilt) < TILT_RMSE and tilt.max() < TILT_MAX


# -- a static log ------------------------------------------------------------------------------------------
def _static_log(n=2000, rpy_deg=(12.0, -25.0, 40.0), seed=0):
    rng = np.random.default_rng(seed)
    t = 1.3e9 + np.cumsum(rng.uniform(0.0095, 0.0106, n))
    q = quat.from_euler_zyx(np.radians(rpy_deg))
    accel = quat.rotate(quat.conjugate(q), [0.0, 0.0, G]) + rng.normal(0.0, 0.05, (n, 3))
    gyro = rng.normal(0.0, 0.005, (n, 3))
    return t, gyro, accel, q


@pytest.mark.parametrize("config", ["shipped", "defaults"])
def test_static_log_converges_to_the_accelerometer_attitude(config, shipped):
    cfg = shipped if config == "shipped" else FilterConfig()
    t, gyro, accel, _ = _static_log()
    accel[0] = [0.0, 0.0, G]  # first sample level: the filter starts ~28 deg away and must converge
    out = run_filter(t, gyro, accel, cfg)
    a = accel[1:].mean(axis=0)
    roll_a, pitch_a = np.arctan2(a[1], a[2]), np.arctan2(-a[0], np.hypot(a[1], a[2]))
    rpy = quat.to_euler_zyx(out.q)
    start = np.degrees(np.abs(rpy[0, :2] - [roll_a, pitch_a]))
    assert start.max() > 20.0
    # measured: within 0.42 deg after 1 s, max 0.07 deg (shipped) / 0.05 deg (defaults) over the last 10 s
    late = slice(-1000, None)
    err = np.degrees(np.abs(rpy[late, :2] - [roll_a, pitch_a]))
    assert err.max() < 0.5, err.max(axis=0)
    # omega -> 0: measured |mean omega| over the last 10 s ~1e-4 rad/s, |omega| <= gyro noise (0.005 / axis)
    assert np.linalg.norm(out.omega[late].mean(axis=0)) < 0.002
    assert np.linalg.norm(out.omega[late], axis=1).max() < 0.03
    assert out.accel_used.all() and out.gyro_used.all()


def test_attitude_from_accel():
    q_true = quat.from_euler_zyx([0.3, -0.4, 0.0])
    a = quat.rotate(quat.conjugate(q_true), [0.0, 0.0, 2.0 * G])  # only the direction matters
    q = attitude_from_accel(a, yaw=0.0)
    np.testing.assert_allclose(quat.to_euler_zyx(q), [0.3, -0.4, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat.to_euler_zyx(attitude_from_accel(a, yaw=1.0))[2], 1.0, atol=1e-12)


# -- numerical health -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("config", ["shipped", "gated defaults"])
def test_covariance_stays_symmetric_positive_definite_over_a_long_run(config, shipped):
    log = sim.simulate(seed=2, duration=60.0, frozen_gyro_episodes=1)
    t, gyro, accel = si_signals(log)
    cfg = shipped if config == "shipped" else FilterConfig(accel_norm_gate=2.0, accel_mahalanobis_gate=11.3,
                                                           frozen_gyro_samples=20)
    out = run_filter(t, gyro, accel, cfg)
    p = out.covariance
    assert p.shape == (t.size, cfg.state_size, cfg.state_size) and t.size > 5500
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(out.q)) and np.all(np.isfinite(out.omega))
    assert np.abs(p - np.swapaxes(p, 1, 2)).max() <= 1e-12
    eig = np.linalg.eigvalsh(p)
    assert eig.min() > 0.0, eig.min()
    assert eig.max() < 10.0
    np.testing.assert_allclose(np.linalg.norm(out.q, axis=1), 1.0, rtol=0, atol=1e-9)
    if config == "gated defaults":
        assert out.status.frozen_episodes >= 1 and not out.gyro_used.all()


def test_run_filter_equals_step_by_step(shipped):
    log = sim.simulate(seed=4, duration=12.0, frozen_gyro_episodes=1, frozen_gyro_seconds=1.0)
    t, gyro, accel = si_signals(log)
    cfg = shipped.replace(frozen_gyro_samples=20, accel_norm_gate=3.0, startup_bias_seconds=1.0)
    out = run_filter(t, gyro, accel, cfg)
    ukf = QuaternionUKF(cfg)
    for k in range(t.size):
        st = ukf.step(t[k], gyro[k], accel[k])
        np.testing.assert_array_equal(ukf.q, out.q[k])
        np.testing.assert_array_equal(ukf.omega, out.omega[k])
        np.testing.assert_array_equal(ukf.covariance, out.covariance[k])
        assert st.accel_used == out.accel_used[k] and st.gyro_used == out.gyro_used[k]
    assert ukf.status == out.status
    assert out.status.samples == t.size and out.status.frozen_episodes >= 1 and not out.gyro_used.all()


def test_run_filters_equals_run_filter_for_each_configuration(shipped):
    """Several configurations at once (different noise, detector windows, gates, start-up) give
    exactly what each gives alone."""
    log = sim.simulate(seed=5, duration=10.0, frozen_gyro_episodes=1, frozen_gyro_seconds=1.0)
    t, gyro, accel = si_signals(log)
    configs = [shipped, shipped.replace(frozen_gyro_samples=25, accel_norm_gate=1.0),
               shipped.replace(measurement_noise=(1.0,) * 3 + (0.05,) * 3, frozen_gyro_samples=0),
               shipped.replace(startup_bias_seconds=0.0, accel_mahalanobis_gate=4.0, frozen_gyro_pseudo_std=math.inf)]
    many = run_filters(t, gyro, accel, configs)
    assert len(many) == len(configs) and run_filters(t, gyro, accel, []) == []
    for cfg, got in zip(configs, many):
        one = run_filter(t, gyro, accel, cfg)
        for name in ("q", "omega", "covariance", "accel_used", "gyro_used", "accel_mahalanobis2"):
            np.testing.assert_array_equal(getattr(got, name), getattr(one, name), err_msg=name)
        assert (got.status.samples, got.status.frozen_episodes, got.status.accel_rejected) == \
            (one.status.samples, one.status.frozen_episodes, one.status.accel_rejected)
    assert not np.array_equal(many[0].q, many[2].q)        # the configurations did differ
    for cfg, got in zip(configs[:2], run_filters(t, gyro, accel, configs[:2], smooth=True)):
        one = run_filter(t, gyro, accel, cfg, smooth=True)
        for name in ("q", "omega", "covariance"):
            np.testing.assert_array_equal(getattr(got, name), getattr(one, name), err_msg=f"smoothed {name}")


def test_plain_numpy_mode_runs_the_same_code(tmp_path, shipped):
    """NUMBA_DISABLE_JIT=1 (debugging) runs the very same step uncompiled: same result to rounding."""
    import os
    import subprocess
    import sys
    log = sim.simulate(seed=6, duration=8.0, frozen_gyro_episodes=0)
    t, gyro, accel = si_signals(log)
    np.savez(tmp_path / "in.npz", t=t[:150], gyro=gyro[:150], accel=accel[:150])
    code = ("import sys, numpy as np; from ukf_orientation_node.core.ukf import run_filter; "
            "from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file; "
            "d = np.load(sys.argv[1]); "
            "np.save(sys.argv[2], run_filter(d['t'], d['gyro'], d['accel'], load_filter_config(rig_params_file())).q)")
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "in.npz"), str(tmp_path / "q.npy")], check=True,
                   env=dict(os.environ, NUMBA_DISABLE_JIT="1"), timeout=120)
    np.testing.assert_allclose(np.load(tmp_path / "q.npy"), run_filter(t[:150], gyro[:150], accel[:150], shipped).q,
                               atol=1e-12)


def test_run_filter_is_deterministic_and_checks_shapes(sim_log, shipped):
    t, gyro, accel = si_signals(sim_log)
    a = run_filter(t[:500], gyro[:500], accel[:500], shipped)
    b = run_filter(t[:500], gyro[:500], accel[:500], shipped)
    np.testing.assert_array_equal(a.q, b.q)
    with pytest.raises(ValueError, match="gyro and accel of shape"):
        run_filter(t[:10], gyro[:9], accel[:10], shipped)


def test_max_dt_clamps_gaps(shipped):
    t, gyro, accel, _ = _static_log(n=300)
    t = t.copy()
    t[150:] += 5.0  # a 5 s hole in the input
    out = run_filter(t, gyro, accel, shipped)
    assert out.status.clamped_steps == 1
    assert np.all(np.isfinite(out.covariance))


# -- frozen gyroscope ---------------------------------------------------------------------------------------
# Measured (seeds 0-2, 40 s, one 1.5 s episode = 151 samples) with the bit-identical detector of the first
# release: window 5 -> 1 episode, 147/151 samples of the episode flagged, none outside; with the tolerance
# based FrozenGyroDetector of 55a8ed1 (imu_replay_node/faults.py): window 5 -> 138-146/151 flagged
# inside, 13-17 samples (0.4 %) flagged outside in 6-7 short spurious episodes; window 20 -> exactly
# 1 episode, 132/151 flagged, none outside. The contract below holds for both.
def _frozen_mask(log, t):
    inside = np.zeros(t.size, bool)
    for t0, t1 in log.frozen_intervals:
        inside |= (t >= t0) & (t <= t1)
    return inside


@pytest.fixture(scope="module")
def frozen_log():
    return sim.simulate(seed=1, duration=40.0, frozen_gyro_episodes=1)


def test_frozen_gyro_detector_counts_the_episode(frozen_log, shipped):
    t, gyro, accel = si_signals(frozen_log)
    inside = _frozen_mask(frozen_log, t)
    assert len(frozen_log.frozen_intervals) == 1 and inside.sum() > 140  # 1.5 s at ~100 Hz
    out = run_filter(t, gyro, accel, shipped.replace(frozen_gyro_samples=5))
    assert out.status.frozen_episodes >= 1
    flagged = ~out.gyro_used
    assert (flagged & inside).sum() >= 0.85 * inside.sum()
    assert (flagged & ~inside).sum() <= 0.01 * t.size
    assert out.status.gyro_frozen_samples == flagged.sum()
    # disabled: no episode, the gyro is always used
    off = run_filter(t, gyro, accel, shipped.replace(frozen_gyro_samples=0))
    assert off.status.frozen_episodes == 0 and off.gyro_used.all()


def test_frozen_gyro_detector_with_a_longer_window_is_exact(frozen_log, sim_log, shipped):
    cfg = shipped.replace(frozen_gyro_samples=20)
    t, gyro, accel = si_signals(frozen_log)
    inside = _frozen_mask(frozen_log, t)
    out = run_filter(t, gyro, accel, cfg)
    assert out.status.frozen_episodes == 1
    flagged = ~out.gyro_used
    assert not (flagged & ~inside).any() and flagged.sum() >= inside.sum() - 20
    # a log without frozen episodes: nothing flagged
    t, gyro, accel = si_signals(sim_log)
    clean = run_filter(t, gyro, accel, cfg)
    assert clean.status.frozen_episodes == 0 and clean.gyro_used.all()


def test_frozen_gyro_detector_rarely_fires_on_an_unfrozen_log(sim_log, shipped):
    t, gyro, accel = si_signals(sim_log)
    out = run_filter(t, gyro, accel, shipped.replace(frozen_gyro_samples=5))
    assert (~out.gyro_used).sum() <= 0.01 * t.size


#: The rig's stuck reading, rad/s: its gyro freezes at the same counts in every log (about 382, 382, 384
#: on datasets 1 and 2, 0.29 rad/s through the shipped calibration), not at the board's rest reading.
STUCK_RATE = np.array([0.13, 0.14, 0.22])


def test_frozen_gyro_detector_catches_a_gyro_stuck_while_the_board_rests(shipped):
    """The board rests; for 1.4 s the gyro reads the rig's stuck value. The accelerometer does not
    move, so only the still rule (``frozen_gyro_still_samples``: a run of one count at a reading of
    at least ``static_gyro_threshold``) catches it; without it the filter turns the board by 0.29
    rad/s x 1.4 s = 23 deg. The rest reading itself, within one count for the whole log, is never
    flagged."""
    t, gyro, accel, _ = _static_log(n=1000)
    gyro = np.round(gyro / 0.02) * 0.02                   # quantised: the rest reading holds one count
    clean = run_filter(t, gyro, accel, shipped)
    assert clean.status.frozen_episodes == 0 and clean.gyro_used.all()     # the rest reading is no freeze
    inside = (t - t[0] > 4.0) & (t - t[0] <= 5.4)
    gyro[inside] = STUCK_RATE
    still = shipped.frozen_gyro_still_samples
    assert still > 0 and shipped.frozen_accel_motion > 0.0
    out = run_filter(t, gyro, accel, shipped)
    flagged = ~out.gyro_used
    assert out.status.frozen_episodes == 1 and not (flagged & ~inside).any()
    assert flagged.sum() >= inside.sum() - still
    off = run_filter(t, gyro, accel, shipped.replace(frozen_gyro_still_samples=0))
    # the end's orientation against the clean run's (the start heading is the world yaw of both)
    caught, missed = (float(np.degrees(rotation_errors(o.q[-1:], clean.q[-1:])[0])) for o in (out, off))
    assert off.status.frozen_episodes == 0 and caught < 4.0 and missed > 15.0, (caught, missed)


def test_frozen_gyro_still_rule_needs_the_whole_run_at_a_rate():
    """FrozenGyroDetector's still rule: a run of ``still_samples`` readings within the tolerance whose
    value has a norm of at least ``still_rate``; one sample off the run starts it over, a run at the
    rest reading never counts, and the accelerometer rule is unchanged."""
    det = FrozenGyroDetector(window=5, tolerance=0.025, accel_motion=0.3, still_samples=8, still_rate=0.1)
    a = np.array([0.0, 0.0, G])
    for _ in range(30):                                   # the rest reading, stuck: not frozen
        assert not det.update(np.array([0.004, 0.0, 0.0]), a)
    for _ in range(7):                                    # a run of 7 at 0.29 rad/s: not yet
        assert not det.update(STUCK_RATE, a)
    assert not det.update(STUCK_RATE + [0.05, 0.0, 0.0], a)       # off the run: it starts over
    for _ in range(7):
        assert not det.update(STUCK_RATE, a)
    assert det.update(STUCK_RATE, a) and det.episodes == 1        # the 8th of a run
    assert not det.update(STUCK_RATE + [0.0, 0.03, 0.0], a)       # the gyro moves again: the episode ends
    off = FrozenGyroDetector(window=5, tolerance=0.025, accel_motion=0.3)  # still_samples 0: only with motion
    assert not any(off.update(STUCK_RATE, a) for _ in range(50))
    moving = FrozenGyroDetector(window=5, tolerance=0.025, accel_motion=0.3)
    assert [moving.update(STUCK_RATE, a + [0.1 * k, 0.0, 0.0]) for k in range(5)] == [False] * 4 + [True]


@needs_real_data
@pytest.mark.parametrize("dataset, start", [(3, 2.0), (1, 4.0)])
def test_a_freeze_at_rest_on_a_real_log(dataset, start, shipped):
    """The rig's stuck counts written into a real log while the board rests (dataset 3 at 2 s,
    dataset 1 at 4 s; 1.4 s, as the freezes of datasets 1 and 2 last): the rig profile catches it
    and stays near the clean log's error against Vicon, without the still rule it does not."""
    imu, vicon = load_dataset(REAL_DATA, dataset)
    cal = load_calibration(default_calibration_file())
    counts = imu.counts.copy()
    clean = calibrated_samples(imu.t, counts, cal)
    after = imu.t - imu.t[0]
    counts[(after >= start) & (after < start + 1.4), 3:] = [382.0, 382.0, 384.0]
    stuck = calibrated_samples(imu.t, counts, cal)
    err = {name: accuracy(run_filter(s.t, s.gyro, s.accel, cfg).q, imu.t, vicon).rotation_rmse
           for name, s, cfg in (("clean", clean, shipped), ("caught", stuck, shipped),
                                ("missed", stuck, shipped.replace(frozen_gyro_still_samples=0)))}
    assert err["caught"] < err["clean"] + 2.5 and err["missed"] > err["clean"] + 10.0, err


# -- accelerometer gates ----------------------------------------------------------------------------------
SPIKE_T = 10.0  # s after the start, during motion


@pytest.fixture(scope="module")
def spiked(sim_log):
    t, gyro, accel = si_signals(sim_log)
    k = int(np.searchsorted(t - t[0], SPIKE_T))
    big = accel.copy()
    big[k] += [25.0, -10.0, 15.0]            # a knock: |a| far from g
    turned = accel.copy()
    turned[k] = quat.rotate(quat.exp([np.pi / 2, 0.0, 0.0]), accel[k])  # same |a|, direction off by 90 deg
    assert abs(np.linalg.norm(turned[k]) - np.linalg.norm(accel[k])) < 1e-9
    return t, gyro, accel, big, turned, k


def test_norm_gate_rejects_a_large_spike(spiked, shipped):
    t, gyro, accel, big, _, k = spiked
    on = run_filter(t, gyro, big, shipped.replace(accel_norm_gate=3.0))
    assert not on.accel_used[k]
    assert on.accel_used[k - 1] and on.accel_used[k + 1]
    assert on.status.accel_rejected == np.count_nonzero(~on.accel_used) and on.status.accel_rejected < 10
    ungated = shipped.replace(accel_norm_gate=math.inf, accel_mahalanobis_gate=math.inf)
    off = run_filter(t, gyro, big, ungated)  # gates disabled (inf): accepted
    assert off.accel_used[k] and off.accel_used.all()
    # the rejected spike leaves the estimate (almost) as without the spike, the accepted one moves it;
    # measured 0.003 deg vs 0.44 deg with the shipped tuning (0.013 vs 1.02 with accel noise 5 (m/s^2)^2)
    clean = run_filter(t, gyro, accel, ungated)
    jump_on = np.degrees(rotation_errors(on.q[k], clean.q[k]))
    jump_off = np.degrees(rotation_errors(off.q[k], clean.q[k]))
    assert jump_on < 0.05 and jump_off > 0.2 and jump_off > 20 * jump_on, (jump_on, jump_off)


def test_mahalanobis_gate_rejects_a_turned_spike(spiked, shipped):
    t, gyro, accel, _, turned, k = spiked
    shipped = shipped.replace(accel_norm_gate=math.inf, accel_mahalanobis_gate=math.inf)
    # the norm gate cannot see it (|a| unchanged)
    assert run_filter(t, gyro, turned, shipped.replace(accel_norm_gate=3.0)).accel_used[k]
    cfg = shipped.replace(accel_mahalanobis_gate=16.27)  # chi-square 3 dof, p = 0.999
    on = run_filter(t, gyro, turned, cfg)
    assert not on.accel_used[k]
    assert on.accel_used[k - 1] and on.accel_used[k + 1]
    off = run_filter(t, gyro, turned, shipped)
    assert off.accel_used[k]
    # the squared distance that was gated, and the normal one just before
    ukf = QuaternionUKF(cfg)
    for j in range(k + 1):
        st = ukf.step(t[j], gyro[j], turned[j])
        if j == k - 1:
            assert st.accel_mahalanobis2 < 16.27
    assert st.accel_mahalanobis2 > 16.27 and not st.accel_used


def test_both_measurements_missing_keeps_the_prediction(frozen_log, shipped):
    # accelerometer gated and gyro frozen in the same step: prediction only, still healthy
    t, gyro, accel = si_signals(frozen_log)
    inside = np.flatnonzero(_frozen_mask(frozen_log, t))
    k = int(inside[len(inside) // 2])
    accel = accel.copy()
    accel[k] *= 3.0
    out = run_filter(t, gyro, accel, shipped.replace(accel_norm_gate=2.0, frozen_gyro_samples=20))
    assert not out.accel_used[k] and not out.gyro_used[k]
    p_before, p_at = out.covariance[k - 1], out.covariance[k]
    assert np.trace(p_at) > np.trace(p_before)  # no measurement: the uncertainty only grows
    assert np.all(np.isfinite(out.covariance)) and np.linalg.eigvalsh(p_at).min() > 0
    np.testing.assert_allclose(np.linalg.norm(out.q[k]), 1.0, atol=1e-12)
