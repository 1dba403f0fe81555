"""Issue 11, items 6 and 10: a stuck start-up, and errors that end in one line (never a traceback)."""
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A node process whose construction hangs in C code that keeps the GIL (a self-deadlocked pthread mutex,
# locked through ctypes.PyDLL), as a participant stuck on a stale Fast DDS shared-memory port file does:
# no Python signal handler and no Python thread runs while it waits.
HANGING_NODE = """
import ctypes, sys
from piezo_scanner import raster_generator_node as m
from piezo_scanner.graph import run_node

def hang(self, *args, **kwargs):
    print("building the node", flush=True)
    libc = ctypes.PyDLL(None)
    mutex = ctypes.create_string_buffer(64)
    libc.pthread_mutex_lock(mutex)
    libc.pthread_mutex_lock(mutex)

m.RasterGenerator.__init__ = hang
run_node(m.RasterGenerator, [sys.argv[0]])
"""


def wait_for(pred, timeout=20.0, what="condition"):
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


class Lines:
    """The lines a process writes to a pipe, read by a thread."""

    def __init__(self, stream):
        self.lines = []
        self._t = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._t.start()

    def _read(self, stream):
        for line in iter(stream.readline, ""):
            self.lines.append(line)

    def has(self, text: str) -> bool:
        return any(text in line for line in self.lines)

    @property
    def text(self) -> str:
        return "".join(self.lines)


@pytest.fixture
def hanging_node():
    procs = []

    def start(**env):
        p = subprocess.Popen([sys.executable, "-c", HANGING_NODE], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=ROOT, env={**os.environ, **env})
        procs.append(p)
        return p, Lines(p.stdout), Lines(p.stderr)

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_node_stuck_in_its_construction_ends_on_a_signal(hanging_node, sig):
    p, out, _ = hanging_node()
    wait_for(lambda: out.has("building the node") or p.poll() is not None, 30, "the node's construction")
    assert p.poll() is None
    t0 = time.monotonic()
    p.send_signal(sig)
    wait_for(lambda: p.poll() is not None, 3.0, f"the stuck node to end on {sig.name}")
    assert time.monotonic() - t0 < 3.0


def test_a_stuck_start_up_times_out_naming_stale_shared_memory_files(hanging_node):
    p, out, err = hanging_node(PIEZO_SCANNER_STARTUP_TIMEOUT_S="2")
    wait_for(lambda: p.poll() is not None, 30, "the start-up time limit")
    wait_for(lambda: err.has("\n") or err.lines, 5, "its message")
    assert p.returncode != 0
    line = [ln for ln in err.lines if "error" in ln]
    assert len(line) == 1, err.text
    assert "not started after 2 s" in line[0] and "/dev/shm" in line[0] and "fastrtps_" in line[0]
    assert "fast_datasharing" in line[0] and "Traceback" not in err.text


def _node(args, **kw):
    return subprocess.run([sys.executable, "-m", "piezo_scanner.raster_generator_node", "--ros-args", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=60, **kw)


@pytest.mark.parametrize("kind", ["missing", "binary", "directory", "not yaml", "not params"])
def test_a_node_given_a_bad_params_file_says_so_in_one_line(tmp_path, kind):
    path = tmp_path / "params.yaml"
    if kind == "binary":
        path.write_bytes(open(sys.executable, "rb").read(400))
    elif kind == "directory":
        path = tmp_path
    elif kind == "not yaml":
        path.write_text("a: [1, 2\n")
    elif kind == "not params":
        path.write_text("x: 1\n")
    r = _node(["--params-file", str(path)])
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "parameter '--params-file'" in errors[0], r.stderr
