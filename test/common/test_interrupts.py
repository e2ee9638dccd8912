"""Ctrl-C in a command-line tool (``errors.one_line_errors``): one line and exit 130, also when the
interrupt lands inside a finalizer, where Python would print "Exception ignored" and lose it (what
made a ``ukf_batch`` interrupted while numba compiled run on to the end with exit 0)."""
from __future__ import annotations

import os
import signal
import time

import pytest

from imu_replay_node.common.errors import one_line_errors


class _InterruptedWhileFinalized:
    """An object whose finalizer receives SIGINT (as llvmlite's do when Ctrl-C comes mid-compile)."""

    def __del__(self):
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:    # bytecodes run here: the handler runs inside __del__
            pass


def _tool(work):
    @one_line_errors
    def main() -> int:
        work()
        return 0
    return main


def _expect_interrupted(main, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [err.strip().splitlines()[0]] and err.strip().endswith(": interrupted"), err
    assert "Exception ignored" not in err and "Traceback" not in err, err


@pytest.mark.timeout(60)
def test_an_interrupt_inside_a_finalizer_is_not_lost_while_the_tool_goes_on(capsys):
    def work():
        _InterruptedWhileFinalized()          # finalized at once, SIGINT inside
        deadline = time.monotonic() + 30.0    # the tool goes on: the interrupt arrives meanwhile
        while time.monotonic() < deadline:
            time.sleep(0.01)
        raise AssertionError("never interrupted")
    _expect_interrupted(_tool(work), capsys)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler       # restored


@pytest.mark.timeout(60)
def test_an_interrupt_inside_a_finalizer_at_the_very_end_still_exits_130(capsys):
    _expect_interrupted(_tool(_InterruptedWhileFinalized), capsys)            # the tool ends first
    time.sleep(0.2)                                                            # no late retry lands
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_plain_interrupt_exits_130(capsys):
    def work():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5.0)
    _expect_interrupted(_tool(work), capsys)
