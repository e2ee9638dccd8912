"""The main job (``make demo``): calibrate, replay -> filter -> bag, grade from the bag.

1. ``calibrate_imu`` on the log's Vicon -> ``<out>/calibration.yaml``;
2. starts ``orientation_recorder``, ``ukf_orientation_node`` (the rig profile ``config/penn_rig.yaml``) and, once both
   are connected, ``imu_replay_node`` with that calibration, as separate processes over DDS
   (localhost only, this run's ``ROS_DOMAIN_ID``);
3. when the replay ends the recorder closes the bag; prints the bag summary and the accuracy of
   ``/orientation`` against ``/vicon/orientation`` read back from the bag.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path
from importlib.metadata import entry_points
from shutil import which
from collections.abc import Sequence

from ukf_orientation_node.offline.calibrate import calibrate
from imu_replay_node.ros import topics
from imu_replay_node.common.errors import one_line_errors
from ukf_orientation_node.io.bag_reader import bag_info
from ukf_orientation_node.offline.bag_tool import evaluate_bag
from ukf_orientation_node.core.profiles import pipeline_params_file, rig_params_file
from ukf_orientation_node.offline.evaluation import markdown_table



def executable(name: str) -> list[str]:
    """Command of one of the package's console scripts: this environment's scripts folder (the
    venv's bin/) or PATH, else ``python -m <module>`` of its entry point (setup.py, as installed)."""
    found = which(name, path=os.pathsep.join([sysconfig.get_path("scripts"), os.environ.get("PATH", "")]))
    if found:
        return [found]
    points = entry_points(group="console_scripts", name=name)
    if not points:
        raise FileNotFoundError(f"console script {name} is not installed (run make install, or colcon build)")
    return [sys.executable, "-m", next(iter(points)).value.split(":")[0]]


class NotReady(RuntimeError):
    """A process of the demo did not become ready (or died first); the message says which."""


def wait_for_graph(procs: dict[str, subprocess.Popen], timeout: float, log_dir: Path) -> None:
    """Wait until the filter subscribes to the replay's topic and the recorder to the filter's
    outputs (each node creates its subscriptions once it is ready), printing progress every 10 s.

    Raises :class:`NotReady` naming what is missing when ``timeout`` s pass or a process exits.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("demo_graph_probe", context=ctx)
    needed = {"/" + topics.IMU_RAW: "ukf_orientation_node"}
    needed.update({"/" + t: "orientation_recorder" for t in (topics.ORIENTATION, topics.IMU_FILTERED, topics.POSE)})
    started = time.monotonic()
    next_note = started + 10.0
    try:
        while True:
            missing = sorted({who for topic, who in needed.items() if node.count_subscribers(topic) < 1})
            if not missing:
                return
            for name, proc in procs.items():
                if proc.poll() is not None:
                    raise NotReady(f"{name} exited with status {proc.returncode} before it was ready; "
                                   f"see {log_dir / (name + '.log')}")
            now = time.monotonic()
            if now - started > timeout:
                raise NotReady(f"{', '.join(missing)} not ready after {timeout:.0f} s; see {log_dir}")
            if now >= next_note:
                print(f"   waiting for {', '.join(missing)} ({now - started:.0f} s; a first start compiles "
                      f"the filter kernels)", flush=True)
                next_note = now + 10.0
            time.sleep(0.1)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _recorded_messages(bag: Path) -> int:
    """Messages a closed bag's ``metadata.yaml`` counts (0 when the recorder wrote none or no metadata)."""
    import yaml
    try:
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return int(info["message_count"])
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return 0


def _stop(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ukf_demo", description=__doc__.split("\n")[0])
    parser.add_argument("--data-dir", type=Path, default=Path("data"))
    parser.add_argument("--dataset", default="0")
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument("--rate", type=float, default=10.0, help="replay speed factor (default 10x real time)")
    parser.add_argument("--timeout", type=float, default=300.0, help="longest replay and recording, s")
    parser.add_argument("--ready-timeout", type=float, default=600.0,
                        help="longest wait for the filter and recorder to be ready, s (a cold start compiles)")
    args = parser.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 60))
    args.out.mkdir(parents=True, exist_ok=True)

    print(f"1/3 calibrating from {args.data_dir} dataset {args.dataset} (Vicon)")
    result = calibrate(args.data_dir, [args.dataset])
    cal_file = args.out / "calibration.yaml"
    result.calibration.to_yaml(cal_file, comment=f"calibrate_imu --data-dir {args.data_dir} --dataset {args.dataset}")
    print(result.report())

    bag = args.out / time.strftime("bag-%Y%m%d-%H%M%S")
    print(f"\n2/3 replay -> ukf_orientation_node -> orientation_recorder ({bag}), "
          f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}, rate {args.rate:g}x")
    log_dir = args.out / "logs"
    log_dir.mkdir(exist_ok=True)
    procs: list[subprocess.Popen] = []

    def start(name: str, *ros_args: str) -> subprocess.Popen:
        f = (log_dir / f"{name}.log").open("w")
        p = subprocess.Popen(executable(name) + ["--ros-args", *ros_args], stdout=f, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        recorder = start("orientation_recorder", "-p", f"output:={bag}", "-p", "stop_after_idle:=2.0")
        filt = start("ukf_orientation_node", "--params-file", str(rig_params_file()),
                     "--params-file", str(pipeline_params_file()))
        wait_for_graph({"orientation_recorder": recorder, "ukf_orientation_node": filt}, args.ready_timeout, log_dir)
        print("   filter and recorder ready; starting the replay", flush=True)
        replay = start("imu_replay_node", "--params-file", str(cal_file), "--params-file", str(pipeline_params_file()),
                       "-p", f"data_dir:={args.data_dir}",
                       "-p", f"dataset:={args.dataset}", "-p", f"rate:={args.rate}", "-p", "wait_for_subscribers:=2")
        if replay.wait(args.timeout) != 0:
            raise NotReady(f"imu_replay_node exited with {replay.returncode}; see {log_dir}")
        recorder.wait(args.timeout)
        if recorder.returncode != 0:
            raise NotReady(f"orientation_recorder exited with {recorder.returncode}; see {log_dir}")
        _stop(filt)
    except (NotReady, subprocess.TimeoutExpired) as exc:
        for proc in procs:
            _stop(proc)
        if bag.exists() and _recorded_messages(bag) == 0:
            shutil.rmtree(bag, ignore_errors=True)      # no empty output left behind
        print(f"ukf_demo: error: {exc}", file=sys.stderr)
        return 1
    finally:
        for proc in procs:
            _stop(proc)
    replay_log = (log_dir / "imu_replay_node.log").read_text()
    print("   " + next((line for line in replay_log.splitlines() if "log finished" in line), "replay finished"))

    print("\n3/3 " + bag_info(bag).replace("\n", "\n    "))
    aligned, raw = evaluate_bag(bag)
    print("\naccuracy of /orientation against /vicon/orientation, read back from the bag:")
    print(markdown_table([(f"demo dataset {args.dataset}", aligned), (f"demo dataset {args.dataset}", raw)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
