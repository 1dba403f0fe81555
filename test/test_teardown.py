"""A process's own nodes are torn down within a bounded time (ros.lifecycle.destroy_within): a
teardown that Fast DDS blocks does not hang a command, which then exits with its own code."""

import subprocess
import sys
import threading
import time

import pytest

from piezo_scanner.ros import lifecycle


class FakeNode:
    def __init__(self, name, release=None):
        self.name, self.release, self.destroyed = name, release, False

    def get_name(self):
        return self.name

    def destroy_node(self):
        if self.release is not None:
            self.release.wait()
        self.destroyed = True


class FakeContext:
    def __init__(self):
        self.shut = False

    def try_shutdown(self):
        self.shut = True


@pytest.fixture
def stuck(monkeypatch):
    """This test's own record of stuck teardowns."""
    record = []
    monkeypatch.setattr(lifecycle, "_STUCK", record)
    return record


def test_a_teardown_that_ends_is_waited_for(stuck):
    nodes, ctx = [FakeNode("a"), FakeNode("b")], FakeContext()
    assert lifecycle.destroy_within(nodes, ctx, timeout_s=5.0)
    assert all(n.destroyed for n in nodes) and ctx.shut
    assert lifecycle.teardown_stuck() == []


def test_a_blocked_teardown_ends_the_wait_and_is_named(stuck):
    release = threading.Event()
    ctx = FakeContext()
    t0 = time.monotonic()
    try:
        assert not lifecycle.destroy_within([FakeNode("collector", release)], ctx, timeout_s=0.3)
        took = time.monotonic() - t0
        assert 0.3 <= took < 3.0
        assert lifecycle.teardown_stuck() == ["collector"] and not ctx.shut
    finally:
        release.set()


def test_a_command_whose_teardown_was_stuck_exits_with_its_code_at_once():
    """main() returns the handler's code, and with a stuck teardown ends the process there
    (os._exit: no atexit handler runs, so nothing waits on the blocked thread)."""
    code = (
        "import atexit, sys\n"
        "from piezo_scanner.ros import lifecycle\n"
        "from piezo_scanner.app.cli import main\n"
        "atexit.register(lambda: print('atexit ran', flush=True))\n"
        "lifecycle._STUCK.append('collector')\n"
        "sys.exit(main(['design', '--config', 'config/voltage.yaml']))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "atexit ran" not in r.stdout and r.stdout.strip()
    plain = subprocess.run(
        [sys.executable, "-c", code.replace("lifecycle._STUCK.append('collector')\n", "")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert plain.returncode == 0 and "atexit ran" in plain.stdout


def test_a_blocked_teardown_not_recorded_leaves_the_process_to_go_on(stuck):
    release = threading.Event()
    try:
        nodes = [FakeNode("tester", release)]
        assert not lifecycle.destroy_within(nodes, FakeContext(), timeout_s=0.2, record=False)
        assert lifecycle.teardown_stuck() == []
    finally:
        release.set()
