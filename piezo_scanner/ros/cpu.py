"""CPU settings for the lock-step loop between processes (pure, no rclpy): a short CPU wake-up
latency while the loop runs (a Linux PM QoS request), and pinning a node's process to a core.

With one process per node, every sample is two hops (measurement to the controller, drive back), and
the loop is serial: while one process computes, the other's core is idle. Each hop therefore costs
the time an idle core takes to wake. On a virtual machine whose idle vCPUs halt, that is most of it:
on the 2-core KVM VM of the README, a hop took about 100 us with idle cores halting and about 25 us
with a request of 0 us (idle cores poll instead of halting); see ``python -m benchmarks.bench
pingpong``.

The request is the kernel's CPU-latency QoS (``Documentation/power/pm_qos_interface.rst``): write a
32-bit latency in microseconds to ``/dev/cpu_dma_latency`` and keep the file open. The kernel takes
the smallest of all open requests for every CPU, and drops a request when its file is closed,
so a node that crashes or is killed cannot leave it behind. Reading the device gives the value in
force (2,000,000,000 us when nobody asks).

The cost: while a request of 0 is held, idle CPUs spin instead of sleeping. The nodes hold it only
while their loop moves: from its first sample to its end, and not while it waits for a peer that
stopped answering (a plant in fault, a controller without measurements for ``IDLE_RELEASE_S``);
``cpu_wake_latency_us: -1`` turns it off.
"""

from __future__ import annotations

import os
import struct

from piezo_scanner.core.errors import ConfigError

DEVICE = "/dev/cpu_dma_latency"
# a loop that has made no progress for this long gives its request up until it moves again
IDLE_RELEASE_S = 1.0
OFF = -1
MAX_US = 1_000_000
# what the device reads when nobody asks (PM_QOS_CPU_LATENCY_DEFAULT_VALUE)
NO_REQUEST_US = 2_000_000_000


def in_force(device: str = DEVICE) -> int | None:
    """The CPU wake-up latency the kernel grants now, us (None if the device cannot be read)."""
    try:
        fd = os.open(device, os.O_RDONLY)
    except OSError:
        return None
    try:
        data = os.read(fd, 4)
    finally:
        os.close(fd)
    return struct.unpack("=i", data)[0] if len(data) == 4 else None


class CpuLatencyRequest:
    """One request of at most ``latency_us`` us, held from :meth:`acquire` to :meth:`release`."""

    _fd: int | None = None

    def __init__(self, latency_us: int, device: str = DEVICE, name: str = "cpu_wake_latency_us"):
        if (
            isinstance(latency_us, bool)
            or not isinstance(latency_us, int)
            or not OFF <= latency_us <= MAX_US
        ):
            raise ConfigError(
                name, f"{latency_us!r} refused", f"{OFF} (off) or an integer 0..{MAX_US:,} us"
            )
        self.latency_us = latency_us
        self.device = device
        self.failure: str | None = None  # why the last acquire failed

    @property
    def enabled(self) -> bool:
        return self.latency_us != OFF

    @property
    def active(self) -> bool:
        return self._fd is not None

    def acquire(self) -> str | None:
        """Ask for the latency; None when it is held (or off), else the reason it could not be
        asked."""
        if not self.enabled or self.active:
            return None
        try:
            fd = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            self.failure = f"cannot open {self.device} for writing ({exc.strerror})"
            return self.failure
        try:
            os.write(fd, struct.pack("=i", self.latency_us))
        except OSError as exc:
            os.close(fd)
            self.failure = f"cannot write {self.device} ({exc.strerror})"
            return self.failure
        self._fd = fd
        self.failure = None
        return None

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()

    def __del__(self):
        self.release()


def allowed_cores() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def pin_process(core: int, name: str = "cpu_core") -> bool:
    """Pin every thread of this process to ``core``, as ``taskset -c`` does at start (-1: leave it
    alone).

    The middleware's threads exist before a node is made, so each of them is pinned, not only the
    caller; threads made later inherit the setting. With one process per node, plant and controller
    on different cores ran 13,500 samples/s against 7,200 unpinned (README, Benchmarks).
    """
    if isinstance(core, bool) or not isinstance(core, int) or core < -1:
        raise ConfigError(
            name, f"{core!r} refused", "-1 (no pinning) or a core of " + _cores_text()
        )
    if core == -1:
        return False
    if core not in allowed_cores():
        raise ConfigError(
            name, f"core {core} is not available to this process", "-1 or one of " + _cores_text()
        )
    for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setaffinity(tid, {core})
        except ProcessLookupError:  # a thread that ended meanwhile
            pass
    return True


def _cores_text() -> str:
    return ", ".join(str(c) for c in allowed_cores())
