"""The one ``main`` of the package's node scripts: init, spin, clean shutdown, one-line errors.

Every node script accepts, before ``--ros-args``, ``--executor {events,single_threaded}``:
``events`` (the default) is rclpy's C++ ``EventsExecutor`` (``rclpy.experimental``, Jazzy since
rclpy 7.1.4), which takes and dispatches each message without rebuilding a wait set and roughly
halves the filter node's CPU per message (``benchmarks/results.md``); ``single_threaded`` is the
classic ``SingleThreadedExecutor``. Where the events executor does not exist the scripts say so on
stderr and use the classic one.
"""
from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
import time
from collections.abc import Callable

import rclpy
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from imu_replay_node.common.config_files import read_parameters_document
from imu_replay_node.common.errors import USER_ERRORS


EXECUTORS = ("events", "single_threaded")
#: The error rcl calls raise (publish under back-pressure, bad ROS arguments): rclpy's
#: ``_rclpy_pybind11.RCLError``, reached through its public implementation handle.
RCLError = rclpy_implementation.RCLError


def make_executor(kind: str, prog: str = "node"):
    """The executor named ``kind`` (one of :data:`EXECUTORS`) on the default context."""
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            print(f"{prog}: rclpy has no EventsExecutor (needs rclpy >= 7.1.4): using single_threaded",
                  file=sys.stderr)
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def parse_script_args(prog: str, args: list[str]) -> argparse.Namespace:
    """The non-ROS command-line options of a node script (``argparse`` exits 2 on bad ones)."""
    parser = argparse.ArgumentParser(prog=prog, description=f"{prog}: a ROS 2 node of the ukf_orientation "
                                     "package. ROS arguments (parameters, remapping) follow --ros-args, e.g. "
                                     f"{prog} --ros-args --params-file FILE -p NAME:=VALUE -r FROM:=TO; every "
                                     "parameter, topic and QoS: docs/nodes.md (ros2 param describe on a running "
                                     "node)")
    parser.add_argument("--executor", choices=EXECUTORS, default="events",
                        help="rclpy executor: events (C++ EventsExecutor, default) or single_threaded")
    return parser.parse_args(remove_ros_args(args)[1:])


def _one_line(exc: BaseException) -> str:
    """An rcl error as one line: its first line without rcl's ``, at /project/src/...`` source locations."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return re.sub(r"(, at /[^,]*:\d+)+$", "", text)


def params_files(args: list[str]) -> list[str]:
    """The ``--params-file F`` arguments after ``--ros-args``, each read first with the package's
    checks (not a directory, FIFO or device, UTF-8 text, no YAML aliases): rcl's own parser would
    block on a FIFO and reports the rest as an unreadable file."""
    files = []
    in_ros = False
    for i, a in enumerate(args):
        if a == "--ros-args":
            in_ros = True
        elif a == "--":
            in_ros = False
        elif in_ros and a == "--params-file" and i + 1 < len(args):
            read_parameters_document(args[i + 1])
            files.append(args[i + 1])
    return files


#: Longest time a node keeps taking its queued messages after a stop signal, s.
SHUTDOWN_DRAIN_SECONDS = 10.0


def _drain(executor, node: Node, progress: Callable[[Node], int]) -> None:
    """Spin while ``progress(node)`` grows: the messages already delivered to the node's queues get
    handled before it closes (a reliable publisher saw them acknowledged)."""
    deadline = time.monotonic() + SHUTDOWN_DRAIN_SECONDS
    last = progress(node)
    idle = 0
    while idle < 3 and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        now = progress(node)
        idle = idle + 1 if now == last else 0
        last = now


def run_node(prog: str, make_node: Callable[[list[str]], Node], args: list[str] | None = None, *,
             done: Callable[[Node], bool] = lambda node: False, drain_seconds: float = 0.0,
             finish: Callable[[Node], None] | None = None,
             progress: Callable[[Node], int] | None = None) -> int:
    """Run the node ``make_node(params_files)`` builds until ``done(node)``, SIGINT or SIGTERM; exit
    status 0. ``params_files``: the command line's ``--params-file`` arguments (:func:`params_files`).

    SIGINT and SIGTERM only set a flag that the spin loop checks every 50 ms, so the node stops
    between callbacks with its context still valid (rclpy's own handlers shut the context down
    asynchronously, in the middle of whatever the executor does). Start-up problems (unreadable
    params file, bad parameter, bad log) print ``<prog>: error: <message>`` on stderr and give
    status 2. ``drain_seconds`` keeps spinning after ``done`` so reliable transport can deliver
    the tail; ``finish(node)`` runs before the node is destroyed, also after a signal (the
    recorder closes its bag there). ``progress(node)`` counts the messages the node has handled:
    after a signal the node keeps taking what is already queued while that count grows (up to
    :data:`SHUTDOWN_DRAIN_SECONDS`), so nothing delivered is lost at shutdown. ``args`` is the whole
    command line, program name first (default ``sys.argv``): ``--executor``
    (:func:`parse_script_args`) before ``--ros-args``.
    """
    args = list(args if args is not None else sys.argv)
    try:
        # remove_ros_args parses the ROS arguments (params files, -p rules) and raises on bad ones
        files = params_files(args)     # before rcl reads them (it would block on a FIFO)
        options = parse_script_args(prog, args)
    except (RCLError, *USER_ERRORS) as exc:
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    node = None
    code = 0
    # One executor for the node's life: rclpy.spin_once(node) adds and removes the node on every
    # call, which costs hundreds of microseconds per message.
    executor = make_executor(options.executor, prog)
    try:
        node = make_node(files)
        node.stop_requested = stop.is_set    # long waits inside callbacks (publish retries) poll it
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok() and not done(node):
            executor.spin_once(timeout_sec=0.05)
        deadline = time.monotonic() + drain_seconds
        while not stop.is_set() and rclpy.ok() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if progress is not None and rclpy.ok():
            _drain(executor, node, progress)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (*USER_ERRORS, ParameterException) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        code = 2
    except (RCLError, RuntimeError) as exc:
        if node is not None:        # not a start-up problem: a bug, with its traceback
            raise
        # rclpy refuses a bad qos_overrides value (a policy name, a negative depth) while the node is made
        print(f"{prog}: error: cannot create the node: {_one_line(exc)}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            if finish is not None:
                finish(node)
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return code
