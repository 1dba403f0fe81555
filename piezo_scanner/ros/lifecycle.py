"""A node's process from start to exit: the stop signals (:class:`StopFlag`: a second one within
a second is the same stop, a later or third one insists), the start-up watchdog
(:class:`StartupGuard`), the end with the parent (:func:`die_with_parent`), the rclpy context
(:func:`init_context`), and :func:`node_main` / :func:`run_node`, which every node's ``main()``
calls.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.ros import qos  # noqa: F401  (Fast DDS's profile, set before any rclpy.init)
from piezo_scanner.ros.domains import check_domain_id
from piezo_scanner.ros.spin import spin_nodes
from piezo_scanner.ros.transport import TRANSPORT_ENV, check_transport

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


# A stop signal repeated within this many seconds of the first is the same stop: a terminal's Ctrl-C
# under `ros2 launch` reaches a node twice (the terminal's SIGINT to the process group, and the one
# launch forwards), and a supervisor may send SIGINT then SIGTERM at once.
SAME_STOP_S = 1.0


INSIST_EXIT = 130  # a node cut short by an insisting stop signal (as a shell's 128 + SIGINT)


EXIT_DISK_FULL = 3  # a node whose output filled its disk while it wrote: the file is cut short


def stop_is_insisting(times: list[float], same_stop_s: float = SAME_STOP_S) -> bool:
    """The stop rule, on the arrival times (s) of the SIGINTs so far: the newest one insists
    (cut the node short) when it is the third, or when it came ``same_stop_s`` or more after the
    first; the first, and a repeat within ``same_stop_s``, stop it cleanly."""
    return len(times) >= 3 or (len(times) == 2 and times[1] - times[0] >= same_stop_s)


class StopFlag:
    """SIGINT, SIGTERM and SIGHUP end the run: the flag is set, and the loop ends at its next turn
    (within its wait timeout); no exception is thrown into whatever code runs at that moment, and
    the context stays valid until the nodes are finished. Installed after rclpy.init (it replaces
    rclpy's handler); it also undoes a SIG_IGN inherited from a shell that started the node in the
    background. SIGHUP (the terminal closed, or a supervisor's hang-up) and the death of a parent
    ``run --processes`` (:func:`die_with_parent`, delivered as SIGTERM) take the same path as
    Ctrl-C: a recorder finishes its file.

    A Ctrl-C (SIGINT) repeated within SAME_STOP_S of the first changes nothing
    (:func:`stop_is_insisting`); a third, or a repeat later than that, insists (SIGTERM and SIGHUP
    never do: a process that has lost its parent may get more than one, and a supervisor that
    means it sends SIGKILL): ``on_insist(signum)`` runs, by default a
    KeyboardInterrupt (the command line's runs catch it); a node process leaves at once with one
    line and exit INSIST_EXIT (:func:`node_main`)."""

    def __init__(self, context, on_insist=None, clock=time.monotonic):
        self.context = context
        self.stopped = False
        self.signal = None
        self.times: list[float] = []
        self.on_insist = on_insist
        self._clock = clock
        self._old = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}

    def _handle(self, signum, frame):
        if signum != signal.SIGINT:  # SIGTERM, SIGHUP: a supervisor's stop, however often sent
            if not self.stopped:
                self.stopped, self.signal = True, signum
            return
        self.times.append(self._clock())
        if self.stopped and stop_is_insisting(self.times):
            if self.on_insist is not None:
                self.on_insist(signum)
                return
            raise KeyboardInterrupt  # the user insists
        if not self.stopped:
            self.stopped = True
            self.signal = signum

    def restore(self):
        for s, h in self._old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def _insist_exit(name: str, what: str):
    """A node's answer to an insisting stop signal: one line, then exit INSIST_EXIT at once (no
    traceback, whatever the main thread was doing)."""

    def on_insist(signum) -> None:
        try:
            os.write(
                2,
                (
                    f"{name}: stopped at once by a repeated {signal.Signals(signum).name} "
                    f"(exit {INSIST_EXIT}){what}\n"
                ).encode(),
            )
        finally:
            os._exit(INSIST_EXIT)

    return on_insist


# seconds a node may take to be built (default 30)
STARTUP_TIMEOUT_ENV = "PIEZO_SCANNER_STARTUP_TIMEOUT_S"


STARTUP_TIMEOUT_S = 30.0


STALE_SHM_HINT = (
    "the likely cause is stale Fast DDS shared-memory files left in /dev/shm by a killed process "
    "(fastrtps_*, sem.fastrtps_*, fast_datasharing*): with no ROS 2 process running, remove them "
    "(`fastdds shm clean`, or rm -f /dev/shm/fastrtps_* /dev/shm/sem.fastrtps_* "
    "/dev/shm/fast_datasharing*) and start again"
)


def startup_timeout_s() -> float:
    """The start-up time limit, s: ``PIEZO_SCANNER_STARTUP_TIMEOUT_S`` if it holds a number > 0,
    else 30."""
    try:
        v = float(os.environ.get(STARTUP_TIMEOUT_ENV, STARTUP_TIMEOUT_S))
    except ValueError:
        return STARTUP_TIMEOUT_S
    return v if v > 0 and v == v else STARTUP_TIMEOUT_S


class StartupGuard:
    """From before rclpy.init until the node is built: SIGINT, SIGTERM and SIGHUP end the process at
    once (the default action, carried out by the kernel: it works while the main thread is stuck in
    C code, where a Python handler would never run), and a watchdog process ends it after
    ``timeout_s`` with one line naming the likely cause. The watchdog is forked before rclpy starts
    any thread; it waits on a pipe, so it goes as soon as the node is built (:meth:`done`) or the
    process dies. Nothing needs cleaning up before the node exists, so ending the process there
    loses nothing."""

    def __init__(self, name: str, timeout_s: float):
        self.name = name
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_DFL)
        self.pid = None
        self._w = None
        if not hasattr(os, "fork"):
            return
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the watchdog
            os.close(w)
            _startup_watchdog(r, os.getppid(), name, timeout_s)
        os.close(r)
        self.pid, self._w = pid, w

    def done(self) -> None:
        """The node is built: the watchdog goes."""
        if self._w is None:
            return
        try:
            os.write(self._w, b"1")
        except OSError:
            pass
        os.close(self._w)
        self._w = None
        try:
            os.waitpid(self.pid, 0)
        except ChildProcessError:
            pass


def _startup_watchdog(r: int, parent: int, name: str, timeout_s: float) -> None:
    """The watchdog process of :class:`StartupGuard`: it never returns."""
    import select

    try:
        for s in (
            signal.SIGINT,
            signal.SIGHUP,
        ):  # a Ctrl-C to the group: the node goes, then this (pipe EOF)
            signal.signal(s, signal.SIG_IGN)
        ready, _, _ = select.select([r], [], [], timeout_s)
        if not ready and os.getppid() == parent:
            os.write(
                2,
                (
                    f"{name}: error: not started after {timeout_s:g} s ({STARTUP_TIMEOUT_ENV}); "
                    f"{STALE_SHM_HINT}\n"
                ).encode(),
            )
            os.kill(parent, signal.SIGTERM)
            t0 = time.monotonic()
            while os.getppid() == parent and time.monotonic() - t0 < 2.0:
                time.sleep(0.05)
            if os.getppid() == parent:
                os.kill(parent, signal.SIGKILL)
    finally:
        os._exit(0)


PARENT_PID_ENV = "PIEZO_SCANNER_PARENT_PID"  # set by run_graph for the processes it starts


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def child_env(env: dict | None = None) -> dict:
    """The environment of a node process started by this one: it names this process, so that the
    node ends when this process dies (:func:`die_with_parent`)."""
    return {**(os.environ if env is None else env), PARENT_PID_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """In a process started with :func:`child_env`: ask the kernel for a SIGTERM when the parent
    dies (Linux PR_SET_PDEATHSIG; SIGTERM stops a node as Ctrl-C does, so a recorder finishes its
    file); if the parent is gone already, leave now. Elsewhere, or without the variable, nothing."""
    want = os.environ.get(PARENT_PID_ENV, "")
    if not want.isdigit() or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != int(want):  # the parent died before the request was made
        os._exit(0)


def node_main(node_cls, argv=None) -> int:
    """main() of one node in its own process: exit 0 on SIGINT, SIGTERM or SIGHUP, a clear line
    (exit 2) on bad parameters, a params file that cannot be read or an output that cannot be
    written.

    Until the node is built, those signals end the process at once and a watchdog ends it after
    ``PIEZO_SCANNER_STARTUP_TIMEOUT_S`` (30 s) with one line naming the likely cause
    (:class:`StartupGuard`). The process ends with ``os._exit`` once the node is finished, and a
    watchdog ends it ``SHUTDOWN_S`` (10 s; the recorder 120 s, to write its summary) after the
    shutdown began, whatever happens: with a peer vanishing at the same moment, Fast DDS can block
    in the writer's acknowledgement wait or in teardown, and a node must not hang on Ctrl-C.
    """
    import threading

    from piezo_scanner.core.errors import PiezoScannerError

    argv = sys.argv if argv is None else argv
    if _asks_for_help(argv):
        print(node_usage(node_cls))
        return 0
    die_with_parent()
    guard = StartupGuard(node_cls.NODE_NAME, startup_timeout_s())
    ctx = stop = node = None
    code = 0
    try:
        ctx = init_context(argv)
        node = node_cls(context=ctx, cli_args=None)
        # SIGINT, SIGTERM and SIGHUP end the node cleanly from here on
        stop = StopFlag(ctx, on_insist=_insist_exit(node_cls.NODE_NAME, _cut_short_text(node)))
        guard.done()
        spin_nodes(
            [node],
            ctx,
            should_stop=lambda: stop.stopped or node.done,
            batch_s=node_cls.TAKE_BATCH_S,
        )
    except PiezoScannerError as exc:
        print(f"{node_cls.NODE_NAME}: error: {exc}", file=sys.stderr)
        code = 2
    except OSError as exc:  # an output that cannot be written (read-only directory, full disk)
        from piezo_scanner.core.errors import is_disk_full, os_error_text

        param = getattr(node_cls, "OUTPUT_PARAM", None)  # the parameter that names its file
        out = (getattr(node, "params", None) or {}).get(param, "") if param else ""
        text = os_error_text(exc, out)
        if param and not is_disk_full(exc):
            text = f"parameter '{param}': {text}"
        print(f"{node_cls.NODE_NAME}: error: {text}", file=sys.stderr)
        # a disk that filled up while the node wrote: its file is cut short, readable up to its
        # last complete chunk (EXIT_DISK_FULL); any other: a refusal (2)
        code = EXIT_DISK_FULL if is_disk_full(exc) and node is not None else 2
        if code == EXIT_DISK_FULL and getattr(node, "writer", None) is not None:
            node.writer.abandon()  # no summary to write on a full disk: the file as it is
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        guard.done()
        stopped = stop is not None and stop.stopped
        watchdog = threading.Timer(node_cls.SHUTDOWN_S, _hard_exit, args=(code,))
        watchdog.daemon = True
        watchdog.start()
        # the watchdog is a Python thread: a call into rcl or Fast DDS that blocks holding the GIL
        # stops it too (rclpy's wait_for_all_acked holds it for its whole wait: another thread
        # ran once in a 1.5 s wait, ~430 times in a 0.5 s sleep). faulthandler's timer is a C
        # thread that needs no GIL: BACKSTOP_S later it prints where every thread stood and ends
        # the process (exit 1).
        _backstop(node_cls.SHUTDOWN_S + BACKSTOP_S)
        if node is not None:
            if stopped:
                node.get_logger().info("stopping on signal: last messages, then exit")
            try:
                node.finish(wait_for_acks=not stopped)
            except (Exception, KeyboardInterrupt):  # noqa: BLE001 - a second Ctrl-C while finishing
                pass
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        if ctx is not None:
            ctx.try_shutdown()
        # done: a signal that arrives while the process exits changes nothing
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
    return code


def _asks_for_help(argv) -> bool:
    """``-h`` or ``--help`` before any ``--ros-args`` (after it, the words are rcl's)."""
    args = list(argv[1:])
    if "--ros-args" in args:
        args = args[: args.index("--ros-args")]
    return "-h" in args or "--help" in args


def node_usage(node_cls) -> str:
    """What ``EXE --help`` prints: the node's module docstring and how to give it parameters."""
    doc = (sys.modules[node_cls.__module__].__doc__ or "").strip()
    name = node_cls.NODE_NAME
    return (
        f"usage: {name} [--ros-args [--params-file FILE] [-p NAME:=VALUE ...] [-r __ns:=/NS]]\n"
        f"   or: ros2 run piezo_scanner {name} --ros-args ...\n\n{doc}\n\n"
        f"Its parameters, with descriptions and ranges: `ros2 param describe /{name} NAME` while "
        "it runs; docs/parameters.md. A bad value is refused in one line naming it."
    )


def _cut_short_text(node) -> str:
    """What an insisting stop leaves of a node's output (the recorder's file), for its line."""
    out = (getattr(node, "params", None) or {}).get("output", "")
    if not out:
        return ""
    return f"; {out} was not finished: it reads up to its last complete chunk (recover=True)"


BACKSTOP_S = 5.0  # after the watchdog's SHUTDOWN_S: the GIL-free end of a shutdown that hangs


def _backstop(after_s: float) -> None:
    """End the process ``after_s`` from now, whatever holds the GIL (faulthandler's watchdog
    thread): its line ``Timeout (H:MM:SS)!`` and the stacks of the process's threads on stderr,
    then exit 1."""
    import faulthandler

    try:
        faulthandler.dump_traceback_later(after_s, exit=True, file=sys.stderr)
    except (ValueError, OSError, RuntimeError, AttributeError):  # no usable stderr: the watchdog
        pass


def _hard_exit(code: int) -> None:
    import os

    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def run_node(node_cls, argv=None) -> None:
    """The console-script entry of a node: run it, then leave at once (no interpreter teardown to
    hang in)."""
    _hard_exit(node_main(node_cls, argv))


def init_context(args=None):
    """A fresh rclpy context (the tests make their own; the nodes' main() uses this one).

    rclpy installs no signal handlers here: SIGINT and SIGTERM are ours (``graph.StopFlag``). Its
    own handlers would be uninstalled at shutdown, putting Python's KeyboardInterrupt back while the
    process is still exiting, so a late SIGINT would end it with a traceback.

    Each ``--params-file`` is checked first (it exists, is readable UTF-8 text, is YAML), and rcl's
    own refusal of the arguments becomes one line: a ConfigError naming ``--params-file`` or
    ``--ros-args``.
    """
    from rclpy.signals import SignalHandlerOptions

    _check_params_files(args or [])
    check_transport(os.environ.get(TRANSPORT_ENV) or "default")
    check_domain_id(os.environ.get("ROS_DOMAIN_ID"))
    ctx = rclpy.Context()
    try:
        rclpy.init(args=args, context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as exc:
        text = str(exc).split(", at /", 1)[0]  # rcl's source locations add nothing for a user
        raise ConfigError(
            "--params-file" if "params file" in text else "--ros-args",
            text,
            "a ROS 2 params YAML file: node_name: {ros__parameters: {...}}",
        ) from None
    return ctx


def _check_params_files(args) -> None:
    """A ConfigError naming ``--params-file`` for a file given after ``--ros-args`` that cannot
    be read as YAML."""
    from piezo_scanner.core.config import read_yaml

    args = list(args)
    if "--ros-args" not in args:
        return
    ros = args[args.index("--ros-args") + 1 :]
    for i, a in enumerate(ros):
        if a == "--params-file":
            if i + 1 >= len(ros):
                raise ConfigError("--params-file", "no file given", "a ROS 2 params YAML file")
            try:
                read_yaml(ros[i + 1])
            except ConfigError as exc:
                raise ConfigError("--params-file", exc.problem, exc.accepted) from None


# --- the end of a process's own nodes, bounded in time
# ------------------------------------------------------------------------

TEARDOWN_S = 15.0  # how long a process waits for its nodes' DDS entities to be destroyed, s
_STUCK: list[str] = []  # the nodes whose teardown did not end (teardown_stuck)


def destroy_within(nodes, ctx, timeout_s: float = TEARDOWN_S, record: bool = True) -> bool:
    """Destroy ``nodes`` and shut ``ctx`` down in a thread of their own, waited on for
    ``timeout_s``; False if that did not end (and, with ``record``, the nodes named for
    :func:`teardown_stuck`). Fast DDS can block for ever in a writer's deletion
    (``ResourceEvent::unregister_timer``) while its event thread removes a remote participant, as
    after a node process was killed (eProsima/Fast-DDS#6502): a run ends anyway, and
    :func:`teardown_stuck` tells its command to exit without waiting for that thread."""
    import threading

    names = [n.get_name() for n in nodes]

    def run():
        for n in nodes:
            n.destroy_node()
        ctx.try_shutdown()

    t = threading.Thread(target=run, daemon=True, name="teardown")
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        if record:
            _STUCK.extend(names)
        return False
    return True


def teardown_stuck() -> list[str]:
    """The nodes of this process whose teardown by :func:`destroy_within` did not end."""
    return list(_STUCK)
