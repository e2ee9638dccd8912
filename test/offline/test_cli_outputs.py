"""The command-line tools check every input and option before they write, and never lose an output of an
earlier run: all samples dropped, flags that would do nothing, inputs that collide, existing files, a
bag topic of the wrong type, parameter files read as the node reads them."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from helpers import (DEMO_DATA, IMU_TYPE, assert_one_line_error, broad_fields, broad_trial_file, imu_cdr,
                     write_bag)
from scipy import io

from ukf_orientation_node.io import csvfast
from ukf_orientation_node.offline import batch, bag_tool, calibrate, calibrate_mag
from ukf_orientation_node.problem1 import cli as problem1_cli
from imu_replay_node.sensor import simulator


def _fails(main, argv, capsys, *fragments: str) -> str:
    """``main(argv)`` exits 2 with one error line holding every fragment; returns the line."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    return assert_one_line_error(capsys.readouterr().err, *fragments)


def _trial(path, **replace):
    """A small BROAD-layout trial (1000 level samples) with ``replace``'d fields."""
    io.savemat(str(path), {**broad_fields(1000, None), **replace})
    return path


# -- every sample dropped: one line, and the CSV of an earlier run stays -------------------------------
def test_csv_rows_of_no_samples_are_no_text():
    assert csvfast.format_rows(np.zeros((0, 4)), np.zeros((0, 2), bool)) == b""


@pytest.mark.parametrize("smooth", [False, True])
def test_a_log_whose_samples_are_all_dropped_keeps_the_earlier_csv(tmp_path, capsys, smooth):
    good = _trial(tmp_path / "trial.mat")
    out = tmp_path / "out"
    assert batch.main(["--input", str(good), "--out", str(out)]) == 0
    earlier = (out / "trial.csv").read_bytes()
    capsys.readouterr()
    bad_dir = tmp_path / "later"
    bad_dir.mkdir()
    bad = _trial(bad_dir / "trial.mat", imu_gyr=np.full((1000, 3), 500.0))     # beyond max_angular_rate
    _fails(batch.main, ["--input", str(bad), "--out", str(out)] + ["--smooth"] * smooth, capsys,
           str(bad), "expected at least 2 usable IMU messages, got 0", "1000 beyond max_angular_rate")
    assert (out / "trial.csv").read_bytes() == earlier
    assert sorted(p.name for p in out.iterdir()) == ["benchmark.md", "trial.csv"]   # no partial file left


def test_a_bag_whose_messages_are_all_non_finite_is_one_line(tmp_path, capsys):
    bag = write_bag(tmp_path / "nan", [("/imu/data_raw", IMU_TYPE, 10 ** 9 + k * 10 ** 7,
                                        imu_cdr(1.0 + 0.01 * k, [np.nan, 0.0, 0.0], [0.0, 0.0, 9.81]))
                                       for k in range(50)])
    _fails(batch.main, ["--input", str(bag), "--out", str(tmp_path / "out")], capsys,
           str(bag), "expected at least 2 usable IMU messages, got 0", "50 non-finite")
    assert list((tmp_path / "out").iterdir()) == []


# -- options and inputs checked before anything is written -------------------------------------------------
@pytest.mark.parametrize("flag", [["--plots"], ["--self-calibrate"], ["--bag", "BAG"]])
def test_options_for_the_rigs_logs_are_refused_without_a_dataset(tmp_path, capsys, flag):
    trial = _trial(tmp_path / "trial.mat")
    flag = [str(tmp_path / "bag") if f == "BAG" else f for f in flag]
    _fails(batch.main, ["--input", str(trial), "--out", str(tmp_path / "out")] + flag, capsys,
           flag[0], "applies to the rig's logs only")
    assert not (tmp_path / "out").exists() and not (tmp_path / "bag").exists()


def test_mag_is_refused_for_the_rigs_logs_alone(tmp_path, capsys):
    _fails(batch.main, ["--data-dir", str(DEMO_DATA), "--dataset", "0", "--mag", "--out", str(tmp_path / "out")],
           capsys, "--mag", "expected --input")


def test_a_missing_dataset_fails_before_the_first_bag_is_written(tmp_path, capsys):
    bags = tmp_path / "bags"
    _fails(batch.main, ["--data-dir", str(DEMO_DATA), "--dataset", "0", "--dataset", "9", "--bag", str(bags),
                        "--out", str(tmp_path / "out")], capsys, "imuRaw9.mat", "file not found")
    assert not bags.exists()
    assert not (tmp_path / "out" / "estimate0.csv").exists()


@pytest.mark.parametrize("later, extra, fragments", [
    ("missing.mat", [], ["not found"]),
    ("no_mag.mat", ["--mag"], ["field 'imu_mag'", "expected a magnetometer"]),
    ("other_topic", [], ["expected topic /imu/data_raw in the bag"]),
])
def test_a_later_bad_input_fails_before_anything_is_written(tmp_path, capsys, later, extra, fragments):
    good = _trial(tmp_path / "good.mat", imu_mag=np.tile([20.0, 0.0, -40.0], (1000, 1)))
    bad = tmp_path / later
    if later == "no_mag.mat":
        _trial(bad)
    elif later == "other_topic":
        write_bag(bad, [("/other", IMU_TYPE, 10 ** 9 + k * 10 ** 7, imu_cdr(1.0 + 0.01 * k, [0.0] * 3, [0, 0, 9.81]))
                        for k in range(5)])
    _fails(batch.main, ["--input", str(good), "--input", str(bad), "--out", str(tmp_path / "out")] + extra, capsys,
           str(bad), *fragments)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, fragments", [
    (["--input", "IN/estimate0.mat", "--data-dir", str(DEMO_DATA), "--dataset", "0"],
     ["writes estimate0.csv, as --dataset 0 does"]),
    (["--data-dir", str(DEMO_DATA), "--dataset", "0", "--dataset", "0"], ["--dataset 0: given twice"]),
])
def test_outputs_that_would_overwrite_each_other_are_refused(tmp_path, capsys, argv, fragments):
    _trial(tmp_path / "estimate0.mat")
    argv = [a.replace("IN", str(tmp_path)) for a in argv] + ["--out", str(tmp_path / "out")]
    _fails(batch.main, argv, capsys, *fragments)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("why", ["no movement", "scored samples dropped"])
def test_a_trial_without_scored_samples_gets_its_csv_and_no_score(tmp_path, capsys, why):
    movement, gyro = np.zeros((1000, 1), np.uint8), np.zeros((1000, 3))
    if why == "scored samples dropped":
        movement[500:600] = 1
        gyro[500:600] = 500.0           # beyond max_angular_rate: the input rules drop exactly the scored samples
    trial = _trial(tmp_path / "still.mat", movement=movement, imu_gyr=gyro)
    out = tmp_path / "out"
    assert batch.main(["--input", str(trial), "--out", str(out)]) == 0
    assert (out / "still.csv").is_file()
    assert not (out / "benchmark.md").exists()
    note = ("no sample has movement == 1 and a finite opt_quat" if why == "no movement" else
            "the input rules dropped all 100 scored samples")
    assert f"no BROAD score: {note}" in capsys.readouterr().err


# -- parameter files: the batch reads them as the node does -------------------------------------------------
def test_the_batch_reads_wildcard_sections_and_ros_keys_as_the_node(tmp_path, capsys):
    trial = broad_trial_file(tmp_path / "trial.mat", seconds=6.0)
    wild = tmp_path / "wild.yaml"
    wild.write_text("/**:\n  ros__parameters:\n    gravity: 1.0\n"
                    "ukf_orientation_node:\n  ros__parameters:\n    max_dt: 0.1\n")
    _fails(batch.main, ["--input", str(trial), "--params", str(wild), "--out", str(tmp_path / "a")], capsys,
           str(wild), "parameter 'gravity'")
    ros = tmp_path / "ros.yaml"
    ros.write_text("/**:\n  ros__parameters:\n    use_sim_time: true\n    some_other_nodes_rate: 3\n"
                   "ukf_orientation_node:\n  ros__parameters:\n    max_dt: 0.1\n"
                   "    qos_overrides:\n      /imu/data_raw:\n        subscription:\n"
                   "          reliability: best_effort\n")
    assert batch.main(["--input", str(trial), "--params", str(ros), "--out", str(tmp_path / "b")]) == 0
    typo = tmp_path / "typo.yaml"
    typo.write_text("/**:\n  ros__parameters:\n    max_dt: 0.1\nukf_orientation_node:\n  ros__parameters:\n"
                    "    proces_noise: 1.0\n")
    _fails(batch.main, ["--input", str(trial), "--params", str(typo), "--out", str(tmp_path / "c")], capsys,
           "unknown parameter 'proces_noise'")


# -- files that exist are never overwritten without --force ----------------------------------------------
def test_make_demo_log_never_overwrites_a_log(tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(DEMO_DATA, data)
    before = (data / "imu" / "imuRaw0.mat").read_bytes()
    short = ["--duration", "6", "--static-seconds", "1", "--frozen-gyro-episodes", "0"]
    _fails(simulator.main, ["--out", str(data), "--dataset", "0"] + short, capsys,
           "imuRaw0.mat: already exists", "--force to replace it")
    assert (data / "imu" / "imuRaw0.mat").read_bytes() == before
    with pytest.raises(SystemExit) as info:
        simulator.main(["--out", str(data), "--dataset", "../../x"] + short)
    assert info.value.code == 2 and "expected a non-negative integer" in capsys.readouterr().err
    assert simulator.main(["--out", str(data), "--dataset", "0", "--force"] + short) == 0
    assert (data / "imu" / "imuRaw0.mat").read_bytes() != before
    assert sorted(p.name for p in (data / "imu").iterdir()) == ["imuRaw0.mat"]     # no partial file left
    assert sorted(p.name for p in (data / "vicon").iterdir()) == ["viconRot0.mat"]
    assert simulator.main(["--out", str(data), "--dataset", "01"] + short) == 0    # the number as given
    assert (data / "imu" / "imuRaw01.mat").is_file()


def test_make_demo_log_force_refuses_a_folder_and_keeps_the_pair(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    shutil.copytree(DEMO_DATA, data)
    (data / "vicon" / "viconRot0.mat").unlink()
    (data / "vicon" / "viconRot0.mat").mkdir()
    before = (data / "imu" / "imuRaw0.mat").read_bytes()
    monkeypatch.setattr(simulator, "simulate", lambda *a, **k: pytest.fail("simulated before the paths were checked"))
    _fails(simulator.main, ["--out", str(data), "--dataset", "0", "--force"], capsys, "is not a file")
    assert (data / "imu" / "imuRaw0.mat").read_bytes() == before


def test_a_failed_write_leaves_neither_half_of_the_pair(tmp_path, monkeypatch):
    log = simulator.simulate(seed=1, duration=6.0, static_seconds=1.0, frozen_gyro_episodes=0)
    real = io.savemat

    def fail_on_vicon(name, *args, **kwargs):
        if "viconRot" in str(name):
            raise OSError(28, "No space left on device")
        return real(name, *args, **kwargs)
    monkeypatch.setattr(simulator.io, "savemat", fail_on_vicon)
    with pytest.raises(OSError):
        simulator.write_mat(log, tmp_path, 3)
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == []


def test_calibrate_imu_checks_its_options_before_the_fit(tmp_path, capsys, monkeypatch):
    existing = tmp_path / "cal.yaml"
    existing.write_text("# mine\n")
    base = ["--data-dir", str(DEMO_DATA), "--dataset", "0"]
    with monkeypatch.context() as m:
        m.setattr(calibrate, "calibrate", lambda *a, **k: pytest.fail("fitted before the options were checked"))
        _fails(calibrate.main, base + ["--out", str(existing)], capsys, str(existing), "already exists", "--force")
        _fails(calibrate.main, base + ["--out", str(existing / "cal.yaml")], capsys, "which is a file")
        _fails(calibrate.main, base + ["--dataset", "0"], capsys, "--dataset 0: given twice")
        _fails(calibrate.main, base + ["--leave-one-out"], capsys, "--leave-one-out", "at least 2 --dataset, got 1")
    assert existing.read_text() == "# mine\n"
    assert calibrate.main(base + ["--out", str(existing), "--force"]) == 0
    assert "imu_replay_node:" in existing.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.yaml"]


def test_ekf_parameter_estimation_bad_out_is_one_line(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert problem1_cli.main(["--out", str(a_file / "sub"), "--steps", "10"]) == 2
    assert_one_line_error(capsys.readouterr().err, f"--out {a_file / 'sub'}", "which is a file")
    assert problem1_cli.main(["--out", str(a_file), "--steps", "10"]) == 2
    assert_one_line_error(capsys.readouterr().err, f"--out {a_file}", "is an existing file")


def test_calibrate_mag_refuses_a_bag_topic_for_a_mat_file(tmp_path, capsys):
    trial = _trial(tmp_path / "trial.mat")
    _fails(calibrate_mag.main, ["--input", str(trial), "--mag-topic", "/x"], capsys,
           "--mag-topic /x", "is not one")
    _fails(calibrate_mag.main, ["--input", str(tmp_path / "nothing"), "--mag-topic", "/x"], capsys,
           "nothing: file not found")


def test_evaluate_refuses_a_topic_of_the_wrong_type(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", [("/imu/data", IMU_TYPE, 10 ** 9 + k * 10 ** 7,
                                        imu_cdr(1.0 + 0.01 * k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]))
                                       for k in range(5)])
    _fails(bag_tool.main, ["evaluate", str(bag), "--estimate-topic", "/imu/data"], capsys,
           "expected geometry_msgs/msg/QuaternionStamped, got sensor_msgs/msg/Imu")


# -- parameter files: repeatable, merged in order, every key checked ------------------------------------
def test_params_files_merge_in_order_and_the_node_keys_are_checked(tmp_path, capsys):
    """``--params`` as the node's ``--params-file``: given twice, a later file's key overrides an
    earlier one's (a calibrate_mag result on top of a profile); a bad value of a node-only key is
    refused as the node refuses it; a node-only key the batch does not follow gets one note."""
    trial = _trial(tmp_path / "trial.mat", imu_gyr=np.tile([0.0, 0.0, 0.3], (1000, 1)))
    loose, tight = tmp_path / "loose.yaml", tmp_path / "tight.yaml"
    loose.write_text("ukf_orientation_node:\n  ros__parameters:\n    max_angular_rate: 0.1\n")
    tight.write_text("ukf_orientation_node:\n  ros__parameters:\n    max_angular_rate: 35.0\n")
    _fails(batch.main, ["--input", str(trial), "--params", str(tight), "--params", str(loose),
                        "--out", str(tmp_path / "a")], capsys, "1000 beyond max_angular_rate")
    ned = tmp_path / "ned.yaml"
    ned.write_text("ukf_orientation_node:\n  ros__parameters:\n    world_frame: ned\n")
    assert batch.main(["--input", str(trial), "--params", str(loose), "--params", str(tight), "--params", str(ned),
                       "--out", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert err.count("note: world_frame: the node's own parameters") == 1, err
    bad = tmp_path / "bad.yaml"
    bad.write_text("ukf_orientation_node:\n  ros__parameters:\n    world_frame: nez\n")
    _fails(batch.main, ["--input", str(trial), "--params", str(bad), "--out", str(tmp_path / "c")], capsys,
           str(bad), "parameter 'world_frame': expected one of ['enu', 'ned', 'nwu'], got 'nez'")


def test_the_bundled_demo_log_without_its_calibration_gets_a_note(tmp_path, capsys):
    """The demo log is simulated with its own sensor constants: graded with the shipped (real rig's)
    calibration it scores about 10 deg, so the batch says how to calibrate it; with --calibration
    (what make demo writes) it says nothing."""
    assert batch.main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out", str(tmp_path / "a")]) == 0
    assert "note: " + str(DEMO_DATA) + " holds the bundled demo log" in capsys.readouterr().err
    cal = tmp_path / "cal.yaml"
    assert calibrate.main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out", str(cal)]) == 0
    capsys.readouterr()
    assert batch.main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--calibration", str(cal),
                       "--out", str(tmp_path / "b")]) == 0
    assert "bundled demo log" not in capsys.readouterr().err


def test_a_bag_with_truth_is_scored_as_the_rig_logs_are(tmp_path, capsys):
    """A bag with the replay's /vicon/orientation (here the batch's own bag of the demo log) is
    scored as the rig's logs are: rotation-angle RMSE, yaw aligned and raw, and the covariance's
    consistency, within 0.01 deg of the dataset's own score (the bag holds the valid Vicon frames
    only); a bag without the topic gets no score."""
    from imu_replay_node.common.config_files import config_dir
    cal = tmp_path / "cal.yaml"
    assert calibrate.main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out", str(cal)]) == 0
    bag = tmp_path / "demo_bag"
    assert batch.main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--calibration", str(cal), "--bag", str(bag),
                       "--out", str(tmp_path / "a")]) == 0
    dataset = capsys.readouterr().out
    assert batch.main(["--input", str(bag), "--params", str(config_dir() / "penn_rig.yaml"),
                       "--out", str(tmp_path / "b")]) == 0
    scored = capsys.readouterr().out

    def rmse(out: str, name: str, aligned: str) -> float:
        return float(next(ln for ln in out.splitlines() if ln.startswith(f"| {name} | {aligned} |")).split("|")[3])
    for aligned in ("yes", "no"):
        assert rmse(scored, "demo_bag", aligned) == pytest.approx(rmse(dataset, "dataset 0", aligned), abs=0.01)
    assert "demo_bag: " in scored and "inside the 3-sigma orientation bound" in scored
    plain = write_bag(tmp_path / "plain", [("/imu/data_raw", IMU_TYPE, 10 ** 9 + k * 10 ** 7,
                                            imu_cdr(1.0 + 0.01 * k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]))
                                           for k in range(50)])
    assert batch.main(["--input", str(plain), "--out", str(tmp_path / "c")]) == 0
    assert "rotation angle RMSE" not in capsys.readouterr().out and not (tmp_path / "c" / "evaluation.md").exists()


def test_a_calibration_file_given_as_params_and_the_reverse_say_which_option_takes_it(tmp_path, capsys):
    from imu_replay_node.common.config_files import config_dir
    args = ["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out", str(tmp_path / "out")]
    _fails(batch.main, args + ["--params", str(config_dir() / "calibration.yaml")], capsys,
           "no 'ukf_orientation_node: ros__parameters:' section", "it is imu_replay_node's file, for --calibration")
    _fails(batch.main, args + ["--calibration", str(config_dir() / "ukf.yaml")], capsys,
           "no 'imu_replay_node: ros__parameters:' section", "it is ukf_orientation_node's file, for --params")
