"""Shared pytest set-up: ROS traffic on localhost only, one ROS domain per run and xdist worker,
ROS logs in a temp dir, and fixtures for in-process node tests (a fresh context per test)."""
from __future__ import annotations

import gc
import os
import signal
import tempfile

import pytest
from helpers import console_script, spin_until  # noqa: F401 - fixtures' helpers, one home: helpers.py

# Before any rclpy.init: localhost discovery, a domain per run/worker, logs out of ~/.ros.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
_worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
if "UKF_TEST_DOMAIN_BASE" not in os.environ:
    # xdist workers share their parent's base; a plain run uses its own pid (two runs started in the
    # background both have init as parent, and getppid alone put them on one domain)
    _run = os.getppid() if "PYTEST_XDIST_WORKER" in os.environ else os.getpid()
    os.environ["UKF_TEST_DOMAIN_BASE"] = str(1 + (_run % 40) * 2)
os.environ["ROS_DOMAIN_ID"] = str(int(os.environ["UKF_TEST_DOMAIN_BASE"]) + _worker)
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="ukf_ros_log_"))
os.environ.setdefault("MPLBACKEND", "Agg")
# A run started in the background of a non-interactive shell (`cmd &`, nohup) has SIGINT ignored,
# and its children would inherit that: the Ctrl-C tests would find their processes deaf to it.
# A handler here is reset to the default in every child started by exec.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def ros_context():
    """A fresh rclpy context on this run's domain, shut down after the test."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)
        # A node a test did not destroy keeps its DDS readers (and so a subscription that a later
        # test's publisher counts, but nobody serves) until garbage collection frees it and the
        # context's participant: do both now, not at some later collection.
        gc.collect()
        ctx.destroy()


@pytest.fixture
def executor_with(ros_context):
    """``executor_with(*nodes)`` -> SingleThreadedExecutor holding the nodes; all torn down after."""
    from rclpy.executors import SingleThreadedExecutor
    created = []

    def make(*nodes):
        ex = SingleThreadedExecutor(context=ros_context)
        for n in nodes:
            ex.add_node(n)
        created.append((ex, nodes))
        return ex
    yield make
    for ex, nodes in created:
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
