"""Spinning nodes of the graph: the raw wait-set loop for the per-sample topics, an executor for the rest.

Every node of piezo_scanner offers ``fast_subs()`` (subscriptions handled from raw bytes) and
``poll(now)`` (timeouts, retransmission, status). :func:`spin_nodes` runs any set of them in one
thread: one node per process (``ros2 run``), or all composed in one (``piezo-scanner run``).
"""
from __future__ import annotations

import signal
import sys
import time
from typing import Callable

from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from .ros_io import RawLoop

SERVICE_PERIOD_S = 0.02  # wall time between executor turns (parameter services, other callbacks)

# A listener of the per-sample topics in a process of its own (the collector of `run --processes`, the
# recorder) takes its messages in batches: it sleeps this long after each turn that took some, so it wakes
# ~100 times a second instead of twice a sample. Each wake-up takes a core from the loop for as long as a hop; the queues
# (20,000 samples) hold the batch many times over. Measured with `run --processes` (1 s simulated,
# medians of 3): 5,400 samples/s taking each message as it came, 8,200 with 2 ms, 9,600 with 10 ms.
TAKE_BATCH_S = 0.01


def spin_nodes(nodes, context, should_stop: Callable[[], bool] = lambda: False,
               on_tick: Callable[[float], None] | None = None, wait_s: float = 0.02, batch_s: float = 0.0) -> None:
    """Spin ``nodes`` until ``should_stop()``; with ``batch_s``, sleep that long after each turn that took
    messages (a listener in a process of its own, so that it wakes per batch, not per message)."""
    executor = SingleThreadedExecutor(context=context)
    for n in nodes:
        executor.add_node(n)
    loop = RawLoop(context, [pair for n in nodes for pair in n.fast_subs()])
    last_service = 0.0
    it = 0
    try:
        while context.ok() and not should_stop():
            got = loop.spin_once(wait_s) if loop.subs else (time.sleep(0.0005) or 0)
            if got and batch_s:
                time.sleep(batch_s)
            it += 1
            if got == 0 or it & 63 == 0:
                now = time.monotonic()
                for n in nodes:
                    n.poll(now)
                subs = [pair for n in nodes for pair in n.fast_subs()]
                if len(subs) != len(loop.subs):  # a node subscribed to more (a recorder that discovered topics)
                    loop.subs = subs
                if now - last_service > SERVICE_PERIOD_S:
                    for _ in range(4):
                        executor.spin_once(timeout_sec=0)
                    last_service = now
                if on_tick is not None:
                    on_tick(now)
    finally:
        for n in nodes:
            executor.remove_node(n)
        executor.shutdown(timeout_sec=0)


class StopFlag:
    """SIGINT and SIGTERM end the run: the flag is set, and the loop ends at its next turn (within its wait
    timeout); no exception is thrown into whatever code runs at that moment, and the context stays valid
    until the nodes are finished. Installed after rclpy.init (it replaces rclpy's handler); it also undoes
    a SIG_IGN inherited from a shell that started the node in the background."""

    def __init__(self, context):
        self.context = context
        self.stopped = False
        self.signal = None
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.stopped and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: the user insists
        self.stopped = True
        self.signal = signum

    def restore(self):
        for s, h in self._old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def node_main(node_cls, argv=None) -> int:
    """main() of one node in its own process: exit 0 on SIGINT or SIGTERM, a clear line on bad parameters.

    The process ends with ``os._exit`` once the node is finished, and a watchdog ends it ``SHUTDOWN_S``
    (10 s; the recorder 120 s, to write its summary) after the shutdown began, whatever happens: with a peer vanishing at the same moment, Fast DDS can block in
    the writer's acknowledgement wait or in teardown, and a node must not hang on Ctrl-C.
    """
    import threading

    from .errors import PiezoScannerError
    from .ros_io import init_context

    argv = sys.argv if argv is None else argv
    ctx = init_context(argv)
    stop = StopFlag(ctx)  # SIGINT and SIGTERM end the node cleanly
    node = None
    code = 0
    try:
        node = node_cls(context=ctx, cli_args=None)
        spin_nodes([node], ctx, should_stop=lambda: stop.stopped or getattr(node, "done", False),
                   batch_s=getattr(node_cls, "TAKE_BATCH_S", 0.0))
    except PiezoScannerError as exc:
        print(f"{node_cls.NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        watchdog = threading.Timer(getattr(node_cls, "SHUTDOWN_S", 10.0), _hard_exit, args=(code,))
        watchdog.daemon = True
        watchdog.start()
        if node is not None:
            if stop.stopped:
                node.get_logger().info("stopping on signal: last messages, then exit")
            try:
                node.finish(wait_for_acks=not stop.stopped)
            except (Exception, KeyboardInterrupt):  # noqa: BLE001 - a second Ctrl-C while finishing
                pass
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        ctx.try_shutdown()
        # done: a signal that arrives while the process exits changes nothing
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return code


def _hard_exit(code: int) -> None:
    import os

    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def run_node(node_cls, argv=None) -> None:
    """The console-script entry of a node: run it, then leave at once (no interpreter teardown to hang in)."""
    _hard_exit(node_main(node_cls, argv))
