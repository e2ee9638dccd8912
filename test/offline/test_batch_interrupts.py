"""``ukf_batch`` interrupted: a CSV cut off mid-write leaves no file, Ctrl-C exits 130 with one line."""
from __future__ import annotations
import shutil
import signal
import subprocess
import time
import pytest
from helpers import DEMO_DATA, console_script
from helpers import good_imu_fields, write_imu_mat
from imu_replay_node.sensor.logs import load_imu_log
rclpy = pytest.importorskip("rclpy")


# -- 1. ukf_batch outputs -----------------------------------------------------------------------------
def test_csv_interrupted_mid_write_leaves_no_file(tmp_path, monkeypatch):
    from ukf_orientation_node.offline import batch
    from imu_replay_node.sensor.calibration import load_calibration
    from ukf_orientation_node.core.profiles import load_filter_config
    imu = load_imu_log(write_imu_mat(tmp_path / "imuRaw1.mat", **good_imu_fields(50)))
    result = batch.run_log(imu, load_calibration(), load_filter_config())
    target = tmp_path / "estimate1.csv"
    from ukf_orientation_node.io import streaming
    original = streaming.CsvStream.write
    calls = []

    def interrupted(self, *args):      # the CSV writer, interrupted (Ctrl-C) after its first rows
        calls.append(1)
        if len(calls) > 1:
            raise KeyboardInterrupt
        original(self, *args)
    monkeypatch.setattr(streaming.CsvStream, "write", interrupted)
    monkeypatch.setattr(batch, "CHUNK", 10)
    with pytest.raises(KeyboardInterrupt):
        batch.write_csv(target, result)
    assert list(tmp_path.iterdir()) == [tmp_path / "imuRaw1.mat"]      # no CSV, no temporary file
    monkeypatch.undo()
    batch.write_csv(target, result)
    assert len(target.read_text().splitlines()) == 51 and [p.name for p in tmp_path.iterdir()
                                                           if p.name.startswith(".")] == []


@pytest.mark.timeout(300)
def test_ctrl_c_during_ukf_batch_filtering_exits_130_with_one_line(tmp_path):
    out, data = tmp_path / "out", tmp_path / "data"
    for n in range(3):      # three datasets, so the run lasts long enough to be interrupted
        for kind, name in (("imu", "imuRaw"), ("vicon", "viconRot")):
            (data / kind).mkdir(parents=True, exist_ok=True)
            shutil.copy(DEMO_DATA / kind / f"{name}0.mat", data / kind / f"{name}{n}.mat")
    proc = subprocess.Popen(console_script("ukf_batch") + ["--data-dir", str(data), "--dataset", "0",
                            "--dataset", "1", "--dataset", "2", "--self-calibrate", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240   # the output folder is made right before filtering starts
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert out.exists(), proc.communicate(timeout=60)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and [ln for ln in stderr.splitlines() if ln.strip()] == ["ukf_batch: interrupted"]
    for csv_file in out.iterdir():                 # what exists is complete (no partial files)
        assert csv_file.suffix == ".csv", csv_file
        assert len(csv_file.read_text().splitlines()) == 4024
