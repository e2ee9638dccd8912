"""``ukf_batch --bag`` and the ``ukf_bag`` tool (info, evaluate) on the written bag."""
from __future__ import annotations
import subprocess
import pytest
from helpers import DEMO_DATA, console_script
rclpy = pytest.importorskip("rclpy")


@pytest.mark.timeout(360)
def test_ukf_batch_bag_and_ukf_bag_cli(tmp_path):
    bag = tmp_path / "bag"
    run = subprocess.run(console_script("ukf_batch") + ["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out",
                                                        str(tmp_path / "out"), "--bag", str(bag)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    info = subprocess.run(console_script("ukf_bag") + ["info", str(bag)], capture_output=True, text=True, timeout=60)
    assert info.returncode == 0 and "/pose" in info.stdout and "4023 msgs" in info.stdout
    ev = subprocess.run(console_script("ukf_bag") + ["evaluate", str(bag)], capture_output=True, text=True, timeout=60)
    assert ev.returncode == 0 and "| yes |" in ev.stdout
    again = subprocess.run(console_script("ukf_batch") + ["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out",
                                                          str(tmp_path / "out"), "--bag", str(bag)],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "already exists" in again.stderr and "Traceback" not in again.stderr
