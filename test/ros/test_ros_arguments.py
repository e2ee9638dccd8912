"""Bad ROS arguments to a node script: one line, exit 2."""
from __future__ import annotations
import os
import subprocess
import pytest
from helpers import console_script
rclpy = pytest.importorskip("rclpy")


# -- 5. ROS argument errors before the node exists --------------------------------------------------------
@pytest.mark.timeout(120)
@pytest.mark.parametrize("script", ["imu_replay_node", "ukf_orientation_node", "orientation_recorder"])
def test_bad_ros_args_are_one_line_exit_2(tmp_path, script):
    for args in (["--params-file", str(tmp_path / "missing.yaml")], ["-p", "name_without_value"]):
        proc = subprocess.run(console_script(script) + ["--ros-args", *args], capture_output=True, text=True,
                              timeout=60, env=os.environ.copy())
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"{script}: error: "), proc.stderr
