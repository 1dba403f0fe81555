"""What ends a launch of the scanner's graph (launch/scanner.launch.py), as a rule without the
launch packages, so that it is tested where they are not installed.

* The recorder exits 0: it has finished its file after the scan's last sample (end_with_scan), so
  the scan is over and the launch shuts down, exit 0.
* Any node exits with a code other than 0: a refusal at start (an existing output, a bad
  parameter: its one line is above), a fault, a repeated Ctrl-C (exit 130) or a signal; the launch
  ends with that line and a nonzero exit (ros2 launch exits 1 on an error raised in the launch).
  While the launch stops its nodes (a Ctrl-C), a node that exits 0 or by that SIGINT or SIGTERM
  (still starting) is no failure.
* A loop node or the generator exits 0: its part of the scan is done; the recorder ends the launch
  once it has the scan's last samples.
* With ``respawn:=true`` launch starts a loop node again whatever its exit (launch's respawn), so
  no exit of a loop node ends the launch: the loop resumes with the new one (docs/faults.md), and
  the recorder's end ends the launch.

Only the first exit that ends the launch counts (:class:`LaunchEnd`).
"""

from __future__ import annotations

import os
import signal

from piezo_scanner.core.errors import exit_text

END, FAIL = "end", "fail"


# how a node ends when the launch stops it: exit 0, or its default action for the signal (it was
# still starting)
STOPPED = (0, -signal.SIGINT, -signal.SIGTERM)


LOOP_EXECUTABLES = ("plant_emulator", "pvpf_controller", "raster_generator")


def respawn_on(value) -> bool:
    """The launch argument ``respawn`` ('true' / 'false', as launch writes booleans) as a bool."""
    return str(value).strip().lower() in ("true", "1", "yes", "on")


def on_node_exit(
    executable: str, returncode: int, shutting_down: bool = False, respawn: bool = False
) -> tuple[str, str] | None:
    """(END or FAIL, the line to log) for the exit of node ``executable`` with ``returncode``, or
    None when the launch goes on. ``shutting_down``: the launch is stopping its nodes (Ctrl-C, or an
    end already decided); a node it stopped that way is no failure. ``respawn``: the loop nodes are
    started again by launch whatever their exit (``respawn:=true``), so none of theirs ends it."""
    exe = os.path.basename(executable)
    if shutting_down and returncode in STOPPED:
        return None
    if respawn and exe in LOOP_EXECUTABLES:
        return None
    if returncode != 0:
        return (
            FAIL,
            f"{exe} exited with {exit_text(returncode)} (see its output above): the launch ends",
        )
    if exe == "recorder":
        return END, "the recorder has finished its file at the scan's end: the launch ends"
    return None


class LaunchEnd:
    """The rule over a launch's life: the first exit that ends the launch decides its line and its
    exit code; the exits that follow (the nodes stopped by the shutdown, with SIGINT while they
    were still starting) add nothing."""

    def __init__(self):
        self.verdict = None

    def on_exit(
        self, executable: str, returncode: int, shutting_down: bool = False, respawn: bool = False
    ) -> tuple[str, str] | None:
        if self.verdict is not None:
            return None
        self.verdict = on_node_exit(executable, returncode, shutting_down, respawn)
        return self.verdict
