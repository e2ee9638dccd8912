"""``calibrate_mag``: the CLI contract (report, YAML parameters in tesla with a header, exit 2 with
one line on bad input, never overwriting) on simulated BROAD-layout files."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest
import yaml
from helpers import BROAD_RATE, DEMO_DATA, assert_one_line_error, broad_mag_file, console_script
from helpers import HARD, distorted_field, uT

from imu_replay_node.sensor.logs import load_broad_log
from imu_replay_node.sensor.magnetometer import MagCalibration, fit_ellipsoid
from ukf_orientation_node.offline import calibrate_mag


def _sim_file(tmp_path, name="sim.mat", n=3000, seed=10):
    return broad_mag_file(tmp_path / name, distorted_field(np.random.default_rng(seed), n) / uT)


def test_cli_fits_prints_the_report_and_writes_the_parameters(tmp_path, capsys):
    f = _sim_file(tmp_path)
    out = tmp_path / "cfg" / "mag.yaml"
    assert calibrate_mag.main(["--input", str(f), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for needle in ("fitted field norm F:", "residual before:", "residual after:", "hard iron [uT]:",
                   "soft iron (det 1):", f"wrote {out}"):
        assert needle in printed, needle
    text = out.read_text()
    header = [ln for ln in text.splitlines() if ln.startswith("#")]
    assert any("tesla" in ln for ln in header) and any("row-major" in ln for ln in header)
    assert any(f"calibrate_mag --input {f}" in ln for ln in header)
    params = yaml.safe_load(text)["ukf_orientation_node"]["ros__parameters"]
    assert set(params) == {"mag_hard_iron", "mag_soft_iron"}
    assert len(params["mag_hard_iron"]) == 3 and len(params["mag_soft_iron"]) == 9
    np.testing.assert_allclose(params["mag_hard_iron"], HARD, atol=0.1 * uT)       # tesla, not uT
    fit = fit_ellipsoid(load_broad_log(f).mag)
    np.testing.assert_array_equal(MagCalibration.from_yaml(out).soft_iron, fit.calibration.soft_iron)
    assert not list(out.parent.glob(".*.tmp"))


def test_cli_overwrites_an_existing_output_only_with_force(tmp_path, capsys):
    f = _sim_file(tmp_path)
    out = tmp_path / "mag.yaml"
    out.write_text("# mine\n")
    with pytest.raises(SystemExit) as info:
        calibrate_mag.main(["--input", str(f), "--out", str(out)])
    assert info.value.code == 2
    assert_one_line_error(capsys.readouterr().err, "already exists; refusing to overwrite it",
                          "or --force to replace it")
    assert out.read_text() == "# mine\n"
    assert calibrate_mag.main(["--input", str(f), "--out", str(out), "--force"]) == 0
    assert MagCalibration.from_yaml(out).soft_iron.shape == (3, 3)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []     # no partial file left


def test_cli_time_span_selects_the_samples(tmp_path, capsys):
    """--start/--end: the calibration motion of a longer log (here: a static stretch, then rotations)."""
    rng = np.random.default_rng(11)
    static = np.tile(np.array([10.0, 20.0, -40.0]), (1000, 1)) + rng.normal(0, 0.5, (1000, 3))
    f = broad_mag_file(tmp_path / "two.mat", np.vstack([static, distorted_field(rng, 3000) / uT]))
    with pytest.raises(SystemExit):
        calibrate_mag.main(["--input", str(f), "--end", str(999 / BROAD_RATE)])
    assert_one_line_error(capsys.readouterr().err, "span too few orientations", str(f))
    assert calibrate_mag.main(["--input", str(f), "--start", str(1000 / BROAD_RATE)]) == 0
    assert "samples:              3000" in capsys.readouterr().out


@pytest.mark.parametrize("build, args, phrase", [
    ("missing", [], "file not found"),
    ("rig", [], "the rig has no magnetometer"),
    ("no_mag", [], "field 'imu_mag': missing"),
    ("bag", [], "not a rosbag2 bag"),
    ("static", [], "span too few orientations"),
    ("sim", ["--start", "5", "--end", "1"], "expected start < end"),
    ("sim", ["--start", "100"], "no samples in that span"),
    ("sim", ["--out", "{tmp}/a_file/x.yaml"], "which is a file"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, build, args, phrase):
    (tmp_path / "a_file").write_text("x")
    paths = {"missing": lambda: tmp_path / "nope.mat",
             "rig": lambda: DEMO_DATA / "imu" / "imuRaw0.mat",
             "no_mag": lambda: broad_mag_file(tmp_path / "nomag.mat", None),
             "bag": lambda: (tmp_path / "bag").mkdir() or tmp_path / "bag",
             "static": lambda: broad_mag_file(tmp_path / "s.mat", np.tile([10.0, 20.0, -40.0], (500, 1))
                                              + np.random.default_rng(0).normal(0, 0.5, (500, 3))),
             "sim": lambda: _sim_file(tmp_path, n=500)}
    f = paths[build]()
    argv = ["--input", str(f), *(a.format(tmp=tmp_path) for a in args)]
    with pytest.raises(SystemExit) as info:
        calibrate_mag.main(argv)
    assert info.value.code == 2
    assert_one_line_error(capsys.readouterr().err, phrase)
    assert not (tmp_path / "a_file").is_dir()


def test_cli_console_script_exit_codes(tmp_path):
    """The installed script: 0 on a good file, 2 with one line on a bad one, 2 from argparse without --input."""
    f = _sim_file(tmp_path, n=1000)
    ok = subprocess.run(console_script("calibrate_mag") + ["--input", str(f)], capture_output=True, text=True,
                        timeout=120)
    assert ok.returncode == 0 and "residual after:" in ok.stdout, ok.stderr
    bad = subprocess.run(console_script("calibrate_mag") + ["--input", str(tmp_path / "nope.mat")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert_one_line_error(bad.stderr, "calibrate_mag: error:", "file not found")
    usage = subprocess.run(console_script("calibrate_mag"), capture_output=True, text=True, timeout=120)
    assert usage.returncode == 2 and "--input" in usage.stderr


def test_cli_reads_a_bag_with_a_magnetic_field_topic(tmp_path, capsys):
    """A rosbag2 bag with sensor_msgs/MagneticField on --mag-topic fits as the .mat does."""
    from helpers import MAG_TYPE, mag_cdr, write_bag
    field = distorted_field(np.random.default_rng(10), 3000)                 # tesla
    t = 1000.0 + np.arange(field.shape[0]) / BROAD_RATE
    bag = write_bag(tmp_path / "magbag", [("/mag", MAG_TYPE, int(round(tk * 1e9)), mag_cdr(tk, f))
                                           for tk, f in zip(t, field)])
    assert calibrate_mag.main(["--input", str(bag), "--mag-topic", "/mag"]) == 0
    printed = capsys.readouterr().out
    assert "samples:              3000" in printed and "residual after:" in printed
    _, m_mat = calibrate_mag.load_magnetometer(broad_mag_file(tmp_path / "same.mat", field / uT))    # uT
    _, m_bag = calibrate_mag.load_magnetometer(bag, mag_topic="/mag")
    np.testing.assert_allclose(m_bag, m_mat, rtol=1e-12)                   # the same samples, in tesla
