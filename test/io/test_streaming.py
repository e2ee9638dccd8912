"""Long logs: ``ukf_batch`` streams the filter, the smoother, the CSV and the evaluation in chunks;
the results equal the whole-log, in-memory ones (speed and memory: benchmarks/long_logs.py)."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import DEMO_DATA

from imu_replay_node.sensor.calibration import calibrated_samples, load_calibration
from imu_replay_node.sensor.logs import load_imu_log, load_vicon_log
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file
from ukf_orientation_node.core.ukf import FilterConfig, run_filter
from ukf_orientation_node.io import csvfast, streaming
from ukf_orientation_node.offline import evaluation
from ukf_orientation_node.offline.batch import CSV_COLUMNS, BatchResult, write_csv
from ukf_orientation_node.offline.batch import main as batch_main
from ukf_orientation_node.offline.evaluation import accuracy, benchmark_errors, consistency

IMU = DEMO_DATA / "imu" / "imuRaw0.mat"
VICON = DEMO_DATA / "vicon" / "viconRot0.mat"


@pytest.fixture(scope="module")
def log():
    imu = load_imu_log(IMU, float_counts=False)
    return imu, load_calibration(), load_filter_config(rig_params_file())


def _reference_csv(path, imu, cal, cfg, smooth):
    s = calibrated_samples(imu.t, imu.counts, cal)
    out = run_filter(s.t, s.gyro, s.accel, cfg, smooth=smooth)
    write_csv(path, BatchResult(imu=imu, accel=s.accel, gyro=s.gyro, output=out))
    return out


def test_fast_csv_numbers_are_percent_16e_and_parse_back_exactly():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((3000, 7)) * 10.0 ** rng.uniform(-27, 15.9, (3000, 7))
    x[0] = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e-300, 1e300]       # the repr fallback
    x[1] = [1.0, 0.1, 1e-6, 9.999999999999999e15, 1e15, 123.0, -0.5]  # powers of ten, carries
    flags = rng.random((3000, 2)) > 0.5
    text = csvfast.format_rows(x, flags).decode()
    rows = [line.split(",") for line in text.split("\r\n")[:-1]]
    back = np.array([[float(v) for v in r[:7]] for r in rows])
    np.testing.assert_array_equal(back, x)                            # bit for bit (NaN equal to NaN)
    assert [[int(v) for v in r[7:]] for r in rows] == flags.astype(int).tolist()
    assert rows[0][:5] == ["0.0", "-0.0", "nan", "inf", "-inf"]
    fast = [(cell, v) for r, xr in zip(rows[1:], x[1:]) for cell, v in zip(r[:7], xr) if 1e-28 <= abs(v) < 1e16]
    assert len(fast) > 15000 and all(cell == f"{v:.16e}" for cell, v in fast)


def test_uint16_counts_are_kept_and_equal_the_float_ones():
    a, b = load_imu_log(IMU), load_imu_log(IMU, float_counts=False)
    assert np.issubdtype(b.counts.dtype, np.integer)
    assert b.counts.nbytes * 4 <= a.counts.nbytes and not b.counts.flags.writeable
    np.testing.assert_array_equal(a.counts, b.counts.astype(float))


@pytest.mark.parametrize("smooth, generic", [(False, False), (True, False), (True, True)])
def test_streamed_csv_equals_the_whole_log_csv_with_chunks_shorter_than_the_log(tmp_path, log, smooth, generic):
    """The rig profile, and the generic defaults' smoother (6-D: the zero-phase accelerometer,
    whose sweeps cross the windows)."""
    imu, cal, cfg = log
    if generic:
        cfg = FilterConfig()
        assert cfg.smoother_zero_phase()
    out = _reference_csv(tmp_path / "whole.csv", imu, cal, cfg, smooth)
    chunk = 613                                       # not a divisor of the log's length
    assert len(imu) > 5 * chunk
    run = streaming.stream_smoother if smooth else streaming.stream_filter
    kw = {"chunk": chunk} if smooth else {}
    summary = run(streaming.imu_chunks(imu.t, imu.counts, cal, chunk=chunk), cfg, tmp_path / "s.csv",
                  list(CSV_COLUMNS), **kw)
    assert summary.samples == len(imu)
    assert (tmp_path / "s.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()
    table = np.loadtxt(tmp_path / "s.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(table[:, 1:5], out.q)              # the filter's (smoother's) q exactly
    np.testing.assert_array_equal(table[:, 5:8], out.omega)
    np.testing.assert_array_equal(table[:, 8:14], np.diagonal(out.covariance, axis1=1, axis2=2)[:, :6])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv", "whole.csv"]   # no temporary left


def test_streaming_evaluation_equals_the_whole_log_functions(log):
    imu, cal, cfg = log
    vicon = load_vicon_log(VICON)
    s = calibrated_samples(imu.t, imu.counts, cal)
    out = run_filter(s.t, s.gyro, s.accel, cfg)
    ev = evaluation.StreamingEvaluation(vicon)
    for a in range(0, len(imu), 400):
        ev.add(np.arange(a, min(a + 400, len(out.t))), out.t[a:a + 400], out.q[a:a + 400], out.covariance[a:a + 400])
    r = ev.result()
    for got, want in ((r.aligned, accuracy(out.q, out.t, vicon, True)), (r.raw, accuracy(out.q, out.t, vicon, False))):
        assert got.samples == want.samples and got.yaw_aligned == want.yaw_aligned
        np.testing.assert_allclose([got.rotation_rmse, got.roll_rmse, got.pitch_rmse, got.yaw_rmse, got.yaw_offset_deg],
                                   [want.rotation_rmse, want.roll_rmse, want.pitch_rmse, want.yaw_rmse,
                                    want.yaw_offset_deg], rtol=1e-9)
    np.testing.assert_allclose([r.inside, r.nees], consistency(out.q, out.covariance, out.t, vicon), rtol=1e-9)


def test_streaming_benchmark_metric_equals_the_whole_log_one(log):
    imu, cal, cfg = log
    s = calibrated_samples(imu.t, imu.counts, cal)
    out = run_filter(s.t, s.gyro, s.accel, cfg)
    rng = np.random.default_rng(0)
    truth = out.q + 0.01 * rng.standard_normal(out.q.shape)
    truth[::50] = np.nan
    movement = rng.random(len(imu)) > 0.3
    b = evaluation.StreamingBenchmark(truth, movement)
    for a in range(0, len(imu), 777):
        b.add(np.arange(a, min(a + 777, len(imu))), out.t[a:a + 777], out.q[a:a + 777], out.covariance[a:a + 777])
    got, want = b.result(), benchmark_errors(out.q, truth, movement)
    assert got.samples == want.samples and b.dropped == 0
    np.testing.assert_allclose([got.inclination_rmse, got.heading_rmse, got.total_rmse],
                               [want.inclination_rmse, want.heading_rmse, want.total_rmse], rtol=1e-9)


def test_ukf_batch_streams_the_same_csv_and_evaluation(tmp_path, log, capsys):
    imu, cal, cfg = log
    _reference_csv(tmp_path / "whole.csv", load_imu_log(IMU), cal, cfg, smooth=False)
    assert batch_main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "estimate0.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()
    md = (tmp_path / "o" / "evaluation.md").read_text()
    s = calibrated_samples(imu.t, imu.counts, cal)
    out = run_filter(s.t, s.gyro, s.accel, cfg)
    acc = accuracy(out.q, out.t, load_vicon_log(VICON), True)
    assert f"| dataset 0 | yes | {acc.rotation_rmse:.2f} |" in md


@pytest.mark.parametrize("smooth, generic", [(False, False), (True, False), (True, True)])
def test_an_error_mid_stream_leaves_no_csv_and_no_temporaries(tmp_path, log, smooth, generic):
    imu, cal, cfg = log
    cfg = FilterConfig() if generic else cfg       # generic: the 6-D smoother's input file too

    class Interrupt:
        def add(self, index, t, q, cov):
            if index[0] > 1000:
                raise KeyboardInterrupt

    run = streaming.stream_smoother if smooth else streaming.stream_filter
    with pytest.raises(KeyboardInterrupt):
        run(streaming.imu_chunks(imu.t, imu.counts, cal, chunk=500), cfg, tmp_path / "e.csv", list(CSV_COLUMNS),
            observers=[Interrupt()], **({"chunk": 500} if smooth else {}))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("smooth", [False, True], ids=["filter thread", "zero-phase pass"])
def test_a_broken_input_reaches_the_caller_and_leaves_no_temporaries(tmp_path, log, smooth):
    """The online filter's worker thread; the generic 6-D smoother's first pass (its input file)."""
    imu, cal, cfg = log

    def chunks():
        yield from streaming.imu_chunks(imu.t, imu.counts, cal, stop=1000, chunk=300)
        raise ValueError("broken input")

    with pytest.raises(ValueError, match="broken input"):
        if smooth:
            streaming.stream_smoother(chunks(), FilterConfig(), tmp_path / "e.csv", list(CSV_COLUMNS), chunk=300)
        else:
            streaming.stream_filter(chunks(), cfg, tmp_path / "e.csv", list(CSV_COLUMNS))
    assert list(tmp_path.iterdir()) == []
