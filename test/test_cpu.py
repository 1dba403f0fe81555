"""The CPU settings of the loop nodes: the wake-up latency request (Linux PM QoS,
/dev/cpu_dma_latency) they hold while their loop runs, and pinning a node's process to a core.

The request's own logic is tested on a stand-in file; the kernel's side (the value in force, the
idle states it keeps the CPUs out of) where this machine lets us write the device.
"""

import glob
import os
import signal
import struct
import subprocess
import sys
import time

import pytest
from common import Lines, catches, wait_for

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.ros.cpu import (
    DEVICE,
    NO_REQUEST_US,
    CpuLatencyRequest,
    allowed_cores,
    in_force,
    pin_process,
)

WRITABLE = os.path.exists(DEVICE) and os.access(DEVICE, os.W_OK)
needs_device = pytest.mark.skipif(not WRITABLE, reason=f"{DEVICE} is not writable here")


@pytest.mark.parametrize("bad", [-2, 1_000_001, 1.5, True, "0"])
def test_bad_latency_is_refused_naming_the_parameter_and_range(bad):
    with pytest.raises(ConfigError) as e:
        CpuLatencyRequest(bad)
    assert "cpu_wake_latency_us" in str(
        e.value
    ) and "-1 (off) or an integer 0..1,000,000 us" in str(e.value)


def test_request_writes_the_latency_and_holds_the_file_until_released(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    req = CpuLatencyRequest(7, device=str(dev))
    assert req.acquire() is None and req.active
    assert struct.unpack("=i", dev.read_bytes()) == (
        7,
    )  # a native 32-bit integer, as the kernel reads it
    fd = req._fd
    os.fstat(fd)  # open while held
    req.acquire()  # a second acquire does not open it again
    assert req._fd == fd
    req.release()
    assert not req.active
    with pytest.raises(OSError):
        os.fstat(fd)


def test_off_opens_nothing_and_a_refusal_is_reported_not_raised(tmp_path):
    off = CpuLatencyRequest(-1, device=str(tmp_path / "absent"))
    assert off.acquire() is None and not off.active and not off.enabled
    req = CpuLatencyRequest(0, device=str(tmp_path / "absent"))
    why = req.acquire()
    assert why is not None and str(tmp_path / "absent") in why and not req.active
    assert req.failure == why


@needs_device
def _holders() -> set[int]:
    """The processes that have /dev/cpu_dma_latency open (a request lasts while its file is
    open; the value in force is the lowest of all the open requests, machine-wide)."""
    pids = set()
    for fd in glob.glob("/proc/[0-9]*/fd/*"):
        try:
            if os.readlink(fd) == "/dev/cpu_dma_latency":
                pids.add(int(fd.split("/")[2]))
        except OSError:  # gone, or not ours to read
            pass
    return pids


@needs_device
def test_the_kernel_grants_the_request_while_it_is_held_and_drops_it_after():
    with CpuLatencyRequest(0) as req:
        assert req.active and os.getpid() in _holders()
        assert in_force() == 0
    assert os.getpid() not in _holders()
    if not _holders():  # nobody else asks (another suite or graph on this machine may)
        value = in_force()
        if not _holders():
            assert value == NO_REQUEST_US


def _halting_usage():
    """Entries into the idle states that take time to leave (exit latency > 0 us), summed over
    the CPUs."""
    total = 0
    for state in glob.glob("/sys/devices/system/cpu/cpu[0-9]*/cpuidle/state[0-9]*"):
        with open(os.path.join(state, "latency")) as fh:
            if int(fh.read()) == 0:
                continue
        with open(os.path.join(state, "usage")) as fh:
            total += int(fh.read())
    return total


@needs_device
@pytest.mark.skipif(
    not glob.glob("/sys/devices/system/cpu/cpu0/cpuidle/state1"), reason="no cpuidle states here"
)
def test_while_held_no_cpu_enters_an_idle_state_that_takes_time_to_leave():
    with CpuLatencyRequest(0):
        # a CPU that was halted when the request came leaves that state on its next wake
        time.sleep(0.05)
        n0 = _halting_usage()
        time.sleep(0.3)  # mostly idle: without the request the CPUs would halt hundreds of times
        n1 = _halting_usage()
    assert n1 == n0
    # Nobody else asks: now they halt again, if they idle at all (on a machine whose cores other
    # jobs keep busy, they have no idle time to halt in).
    if not _holders() and in_force() == NO_REQUEST_US:
        idle0 = _idle_jiffies()
        time.sleep(0.3)
        if _idle_jiffies() - idle0 >= 0.1 * os.sysconf("SC_CLK_TCK"):  # >= 0.1 s of idle CPU
            assert _halting_usage() > n1


def _idle_jiffies() -> int:
    """The machine's idle CPU time so far (/proc/stat), in clock ticks."""
    with open("/proc/stat") as f:
        return int(f.readline().split()[4])


@pytest.mark.parametrize("bad", [-2, 1.5, True])
def test_bad_core_is_refused_naming_the_parameter(bad):
    with pytest.raises(ConfigError) as e:
        pin_process(bad)
    assert "cpu_core" in str(e.value) and "-1 (no pinning)" in str(e.value)


def test_a_core_this_process_may_not_use_is_refused_with_the_ones_it_may():
    cores = allowed_cores()
    with pytest.raises(ConfigError) as e:
        pin_process(max(cores) + 1)
    assert f"core {max(cores) + 1} is not available" in str(e.value)
    assert ", ".join(map(str, cores)) in str(e.value)


PIN_CHILD = """
import os, sys, threading, time
from piezo_scanner.ros.cpu import pin_process
ev = threading.Event()
t = threading.Thread(target=ev.wait, daemon=True); t.start()   # a thread made before pinning
assert pin_process(int(sys.argv[1]))
t2 = threading.Thread(target=ev.wait, daemon=True); t2.start()  # and one after
time.sleep(0.05)
tids = os.listdir('/proc/self/task')
print(sorted({tuple(sorted(os.sched_getaffinity(int(tid)))) for tid in tids}))
"""


def test_pinning_covers_every_thread_of_the_process_and_later_ones():
    cores = allowed_cores()
    core = cores[-1]
    out = subprocess.run(
        [sys.executable, "-c", PIN_CHILD, str(core)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(
        [(core,)]
    )  # all threads (main, before, after) on that core alone


def test_plant_process_pins_itself_with_the_cpu_core_parameter():
    core = allowed_cores()[-1]
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # (the session's own domain: conftest)
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "piezo_scanner.ros.plant_emulator_node",
            "--ros-args",
            "-p",
            f"cpu_core:={core}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,
    )
    out = Lines(p.stdout)
    lines = out.lines
    try:
        wait_for(
            lambda: out.has("waiting for 'drive'") or out.ended, 60, "the plant's start-up lines"
        )
        assert any(f"pinned to CPU core {core}" in x for x in lines), lines
        # Ctrl-C ends the node cleanly once it is built (its handler caught, not the start-up's
        # default action): a process pinned to one core with the middleware's threads may take a few
        # ms to get there
        wait_for(lambda: catches(p.pid, signal.SIGINT), 10, "the plant to catch SIGINT")
        tids = os.listdir(f"/proc/{p.pid}/task")
        assert len(tids) > 1  # the middleware's threads too
        assert {tuple(sorted(os.sched_getaffinity(int(t)))) for t in tids} == {(core,)}
    finally:
        os.killpg(p.pid, signal.SIGINT)
        code = p.wait(timeout=30)
        out.join(30)
        assert code == 0, lines
