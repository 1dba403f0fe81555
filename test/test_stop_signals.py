"""The stop rule of every node: a stop signal (SIGINT, SIGTERM, SIGHUP) ends it cleanly, a Ctrl-C
repeated within SAME_STOP_S of the first is the same stop (a terminal's Ctrl-C under `ros2 launch`
arrives twice), a third or a later repeat cuts it short with one line and exit INSIST_EXIT;
SIGTERM and SIGHUP never cut it short."""

import os
import signal
import subprocess
import sys

import pytest

from piezo_scanner.ros.lifecycle import INSIST_EXIT, SAME_STOP_S, StopFlag, stop_is_insisting


def test_the_rule_on_arrival_times():
    assert not stop_is_insisting([0.0])
    assert not stop_is_insisting([0.0, 0.05])
    assert not stop_is_insisting([0.0, SAME_STOP_S * 0.99])
    assert stop_is_insisting([0.0, SAME_STOP_S])
    assert stop_is_insisting([0.0, 5.0])
    assert stop_is_insisting([0.0, 0.01, 0.02])


class FakeClock:
    def __init__(self, times):
        self.times = list(times)

    def __call__(self):
        return self.times.pop(0)


def _signals(flag, n, sig=signal.SIGINT):
    for _ in range(n):
        os.kill(os.getpid(), sig)  # the handler runs in this (the main) thread before kill returns


@pytest.mark.parametrize(
    "times, n, insisted",
    [
        ([10.0], 1, []),
        ([10.0, 10.2], 2, []),  # the terminal's and launch's SIGINT
        ([10.0, 10.2, 10.3], 3, [signal.SIGINT]),  # a third
        ([10.0, 12.5], 2, [signal.SIGINT]),  # a repeat seconds later
    ],
)
def test_stop_flag_follows_the_rule(times, n, insisted):
    got = []
    flag = StopFlag(None, on_insist=got.append, clock=FakeClock(times))
    try:
        _signals(flag, n)
    finally:
        flag.restore()
    assert flag.stopped and flag.signal == signal.SIGINT
    assert got == insisted


def test_repeated_sigterms_never_insist():
    """A node whose parent died, or a supervisor's SIGTERM sent again: it finishes its file."""
    got = []
    flag = StopFlag(None, on_insist=got.append, clock=FakeClock([]))
    try:
        _signals(flag, 3, signal.SIGTERM)
    finally:
        flag.restore()
    assert flag.stopped and flag.signal == signal.SIGTERM and got == []


def test_sigterm_after_sigint_is_the_same_stop():
    got = []
    flag = StopFlag(None, on_insist=got.append, clock=FakeClock([1.0, 1.1]))
    try:
        _signals(flag, 1, signal.SIGINT)
        _signals(flag, 1, signal.SIGTERM)
    finally:
        flag.restore()
    assert flag.stopped and flag.signal == signal.SIGINT and got == []


def test_without_a_handler_an_insisting_signal_is_a_keyboard_interrupt():
    flag = StopFlag(None, clock=FakeClock([0.0, 0.1, 0.2]))
    try:
        _signals(flag, 2)
        with pytest.raises(KeyboardInterrupt):
            _signals(flag, 1)
    finally:
        flag.restore()


def test_a_node_cut_short_says_so_in_one_line_and_exits_with_its_code():
    code = (
        "from piezo_scanner.ros.lifecycle import _insist_exit, _cut_short_text\n"
        "class N: params = {'output': 'run.mcap'}\n"
        "_insist_exit('recorder', _cut_short_text(N()))(2)\n"
        "print('not reached')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == INSIST_EXIT, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "SIGINT" in lines[0] and "run.mcap" in lines[0], r.stderr
    assert "not reached" not in r.stdout


@pytest.mark.parametrize("exe", ["plant_emulator", "recorder"])
def test_a_ctrl_c_while_a_node_is_still_importing_leaves_no_traceback(exe, tmp_path):
    """A launch stopped (or a terminal's Ctrl-C) while a node is still importing its modules: the
    node ends at once by the signal's default action, without a KeyboardInterrupt traceback."""
    import time

    venv_bin = os.path.dirname(sys.executable)
    p = subprocess.Popen(
        [os.path.join(venv_bin, exe), "--ros-args", "-p", f"output:={tmp_path / 'x.mcap'}"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(0.15)  # importing rclpy, numpy, scipy takes longer than this
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode in (0, -signal.SIGINT), (p.returncode, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
