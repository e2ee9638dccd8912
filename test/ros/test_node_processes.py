"""Console scripts as separate processes over DDS (localhost, this run's domain), and the colcon layout."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO_DATA, REPO, console_script, knock_until_answered, spin_until

rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import QuaternionStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402
from imu_replay_node.sensor.logs import load_imu_log  # noqa: E402

CONFIG = REPO / "config"


def _start(cmd: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


def _wait_for_line(proc: subprocess.Popen, text: str, timeout: float) -> bool:
    """Read ``proc``'s output until a line contains ``text`` (True), it exits or ``timeout`` s pass.
    The lines read are kept in ``proc.lines_read`` for the failure message."""
    import threading
    found = threading.Event()
    proc.lines_read = []

    def reader() -> None:
        for line in proc.stdout:
            proc.lines_read.append(line)
            if text in line:
                found.set()
                return
    threading.Thread(target=reader, daemon=True).start()
    return found.wait(timeout)


def _stop(proc: subprocess.Popen, sig=signal.SIGINT, timeout=60.0) -> str:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


@pytest.mark.timeout(300)
@pytest.mark.parametrize("executor", ["events", "single_threaded"])
def test_filter_node_process_params_file_and_cli_override(ros_context, executor_with, executor):
    proc = _start(console_script("ukf_orientation_node") + [
        "--executor", executor, "--ros-args", "--params-file", str(CONFIG / "ukf.yaml"), "-p", "fixed_frame:=odom_test",
        "-p", "measurement_noise:=[3.0, 3.0, 3.0, 0.02, 0.02, 0.02]"])
    try:
        probe = Node("probe", context=ros_context)
        got = []
        probe.create_subscription(QuaternionStamped, "orientation", got.append, QoSProfile(depth=1000))
        pub = probe.create_publisher(Imu, "imu/data_raw", QoSProfile(depth=1000))
        ex = executor_with(probe)
        assert spin_until(ex, lambda: pub.get_subscription_count() >= 1 and probe.count_publishers("orientation"),
                          timeout=30), "filter node did not come up"
        # knock until the node answers, then send the real messages
        assert knock_until_answered(ex, pub, lambda: len(got) > 0), "filter node never answered"
        level = (np.array([0, 0, 9.81]), np.zeros(3), np.ones(3), np.ones(3))
        for k in range(20):
            pub.publish(raw_imu_message(5.0 + 0.01 * k, "imu_link", *level))
        mine = lambda: [m for m in got if m.header.stamp.sec == 5]  # noqa: E731 - only the stamps sent here
        assert spin_until(ex, lambda: len(mine()) == 20, timeout=120)
        assert mine()[0].header.frame_id == "odom_test"
        assert mine()[-1].header.stamp.nanosec == 190_000_000
        client = AsyncParameterClient(probe, "ukf_orientation_node")
        assert client.wait_for_services(timeout_sec=120)
        fut = client.get_parameters(["measurement_noise", "gravity"])
        assert spin_until(ex, fut.done, timeout=120)
        noise, gravity = fut.result().values
        assert list(noise.double_array_value) == [3.0, 3.0, 3.0, 0.02, 0.02, 0.02]
        assert gravity.double_value == 9.81     # from the params file
    finally:
        out = _stop(proc)
        print(out)                       # shown by pytest when the test fails
    assert proc.returncode == 0, out
    assert f"'published': {len(got)}" in out            # everything it published arrived here


@pytest.mark.timeout(300)
def test_replay_process_publishes_the_whole_log_and_exits_0(ros_context, executor_with):
    # a topic of its own: no node of another test can be the subscriber the replay waits for
    proc = _start(console_script("imu_replay_node") + [
        "--ros-args", "--params-file", str(CONFIG / "calibration.yaml"), "-p", f"data_dir:={DEMO_DATA}",
        "-p", "dataset:=0", "-p", "rate:=0.0", "-p", "wait_for_subscribers:=1", "-p", "qos_depth:=10000",
        "-r", "imu/data_raw:=replay_test/imu"])
    try:
        probe = Node("probe", context=ros_context)
        got = []
        probe.create_subscription(Imu, "replay_test/imu", got.append, QoSProfile(depth=10000))
        ex = executor_with(probe)
        ok = spin_until(ex, lambda: proc.poll() is not None and len(got) >= 4023, timeout=300)
        out = _stop(proc)
        stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in got])
        log_t = load_imu_log(DEMO_DATA / "imu" / "imuRaw0.mat").t
        missing = np.flatnonzero(~np.isin(np.round(log_t, 6), np.round(stamps, 6)))
        assert ok, (f"received {len(got)} of 4023 (missing samples {missing[:20]}); the probe sees "
                    f"{probe.count_publishers('replay_test/imu')} publisher(s); exit {proc.returncode}:\n{out}")
    finally:
        _stop(proc)
    assert proc.returncode == 0, out
    assert len(got) == 4023 and "log finished" in out and "'imu/data_raw': 4023" in out
    t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in got])
    assert np.all(np.diff(t) > 0)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("script,args,needle", [
    ("imu_replay_node", ["-p", "imu_file:=/nonexistent/imuRaw9.mat"], "imuRaw9.mat: file not found"),
    ("imu_replay_node", ["-p", "data_dir:=data", "-p", "dataset:=0", "-p", "rate:=-1.0"], "rate"),
    ("ukf_orientation_node", ["-p", "initial_covariance:=[0.0, 1.0, 1.0, 1.0, 1.0, 1.0]"], "initial_covariance"),
    ("orientation_recorder", ["-p", "storage:=zip", "-p", "output:=/tmp/ukf_never_created"], "storage"),
])
def test_nodes_exit_2_with_one_clear_line_on_bad_start(script, args, needle):
    proc = subprocess.run(console_script(script) + ["--ros-args", *args], env=os.environ.copy(), cwd=REPO,
                          capture_output=True, text=True, timeout=45)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and needle in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.timeout(300)
def test_bad_executor_option_exits_2_naming_the_choices():
    proc = subprocess.run(console_script("ukf_orientation_node") + ["--executor", "multi"], env=os.environ.copy(),
                          cwd=REPO, capture_output=True, text=True, timeout=45)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "--executor" in errors[0] and "single_threaded" in errors[0], proc.stderr


@pytest.mark.timeout(360)
def test_filter_node_on_sim_time_follows_the_replayed_clock(ros_context, executor_with):
    """use_sim_time with the (default) events executor: the node's timer runs on /clock from the
    replay, so /diagnostics comes every diagnostics_period of *log* time, stamped with log time."""
    from diagnostic_msgs.msg import DiagnosticArray
    log_t = load_imu_log(DEMO_DATA / "imu" / "imuRaw0.mat").t
    node = _start(console_script("ukf_orientation_node") + [
        "--ros-args", "-p", "use_sim_time:=true", "-p", "diagnostics_period:=0.5"])
    replay = None
    try:
        probe = Node("probe", context=ros_context)
        diags = []
        probe.create_subscription(DiagnosticArray, "/diagnostics", diags.append, QoSProfile(depth=100))
        ex = executor_with(probe)
        assert spin_until(ex, lambda: probe.count_publishers("/diagnostics") >= 1, timeout=120)
        replay = _start(console_script("imu_replay_node") + [
            "--ros-args", "-p", f"data_dir:={DEMO_DATA}", "-p", "dataset:=0", "-p", "rate:=4.0",
            "-p", "publish_clock:=true", "-p", "wait_for_subscribers:=1"])
        assert spin_until(ex, lambda: sum(d.status[0].message == "ok" for d in diags) >= 8, timeout=120), \
            [d.status[0].message for d in diags]
    finally:
        if replay is not None:
            print(_stop(replay))
        out = _stop(node)
        print(out)
    assert node.returncode == 0, out
    stamps = np.array([d.header.stamp.sec + 1e-9 * d.header.stamp.nanosec for d in diags
                       if d.status[0].message == "ok"])
    assert np.all((stamps >= log_t[0] - 1.0) & (stamps <= log_t[-1] + 1.0)), (stamps, log_t[[0, -1]])
    # reports 0.5 s of log time apart (the first one follows the jump from wall to log time; the
    # events executor on sim time has been seen to fire one report twice at the same stamp)
    assert np.all(np.diff(stamps) >= 0.0) and abs(np.median(np.diff(stamps)) - 0.5) < 0.05, np.diff(stamps)


@pytest.mark.timeout(900)
def test_filter_node_on_an_empty_kernel_cache_says_so_compiles_and_gets_ready(tmp_path):
    """A machine where the kernels were never compiled (its own empty cache): the node says so in
    one line, compiles (two processes), then logs ``ready:``; minutes are a safety net."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.Popen(console_script("ukf_orientation_node") + ["--ros-args", "--params-file",
                            str(CONFIG / "ukf.yaml")], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        assert _wait_for_line(proc, "ready:", timeout=840), "".join(proc.lines_read)
        said = [ln for ln in proc.lines_read if "not compiled on this machine yet" in ln]
        assert len(said) == 1 and "ukf_compile" in said[0], "".join(proc.lines_read)
        assert any(p.name.startswith("kernels.run_log") for p in (tmp_path / "cache").rglob("*.nbi"))  # kept
    finally:
        out = _stop(proc)
    assert proc.returncode == 0, out


@pytest.mark.timeout(720)
def test_colcon_build_gives_ros2_run_layout_and_executables_start(tmp_path):
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.skip("colcon not installed in this environment")
    build = subprocess.run([str(colcon), "--log-base", str(tmp_path / "log"), "build", "--base-paths", str(REPO),
                            "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert build.returncode == 0, build.stdout + build.stderr
    prefix = tmp_path / "install" / "ukf_orientation"
    lib = prefix / "lib" / "ukf_orientation"
    for exe in ("imu_replay_node", "ukf_orientation_node", "orientation_recorder", "ukf_batch", "calibrate_imu",
                "calibrate_mag"):
        assert (lib / exe).is_file() and os.access(lib / exe, os.X_OK), exe
    share = prefix / "share" / "ukf_orientation"
    assert (share / "package.xml").is_file() and (share / "config" / "ukf.yaml").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "ukf_orientation").is_file()
    # what `source install/setup.bash` provides: the installed modules first, the ament prefix
    site = next(prefix.glob("lib/python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
               AMENT_PREFIX_PATH=os.pathsep.join([str(prefix), os.environ.get("AMENT_PREFIX_PATH", sys.prefix)]))
    # the documented one-time step of a colcon install: compile the kernels (a fresh install space
    # has no cache; minutes are a safety net on a busy machine, it takes about 20 s idle)
    compiled = subprocess.run([str(lib / "ukf_compile")], env=env, cwd=tmp_path, capture_output=True, text=True,
                              timeout=900)
    assert compiled.returncode == 0 and "compiled" in compiled.stdout, compiled.stdout + compiled.stderr
    # ukf_batch from the install space answers (reads the installed share/config) ...
    run = subprocess.run([str(lib / "ukf_batch"), "--data-dir", str(DEMO_DATA), "--dataset", "0", "--out",
                          str(tmp_path / "out")], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "rotation angle RMSE" in run.stdout
    # ... and the node starts, answers and shuts down cleanly on SIGINT
    node = subprocess.Popen([str(lib / "ukf_orientation_node")], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert _wait_for_line(node, "ready:", timeout=600), "colcon-installed ukf_orientation_node never got ready"
        probe_code = ("import rclpy,sys,time; from rclpy.node import Node; rclpy.init(); n=Node('p'); t=time.time()\n"
                      "while time.time()-t<300:\n"
                      "    rclpy.spin_once(n, timeout_sec=0.1)\n"
                      "    if ('ukf_orientation_node','/') in n.get_node_names_and_namespaces(): sys.exit(0)\n"
                      "sys.exit(1)")
        found = subprocess.run([sys.executable, "-c", probe_code], env=os.environ.copy(), timeout=400).returncode == 0
        assert found, "colcon-installed ukf_orientation_node not visible on the graph"
    finally:
        out = _stop(node)
    assert node.returncode == 0, out
    code = "import ukf_orientation_node; print(ukf_orientation_node.__file__)"
    installed = subprocess.run([sys.executable, "-c", code],
                               env=env, cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert str(site) in installed.stdout
