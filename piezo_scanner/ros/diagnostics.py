"""``/diagnostics`` (diagnostic_msgs/DiagnosticArray) from every node, next to its ``status``: what
``rqt_robot_monitor``, the diagnostic aggregator and Foxglove's diagnostics panels read.

One DiagnosticStatus a message, named ``piezo_scanner: <node's full name>`` (two graphs in one
domain stay apart: ``/g1/plant_emulator``), hardware_id ``piezo_scanner``:

* level OK while the node runs, is paused (the pause service) or has finished, WARN while it
  waits for its peers or after faults that have ended ("ended: ..." in the status), ERROR in a
  fault (the message lists the faults, as the status does);
* key values: mode, sample, faults, rejected (non-finite or out of range), duplicates, index
  rejects, timeouts, saturated samples, the real-time factor, and what the node adds (the
  controller: whether it is on).

The topic is absolute, as diagnostic_updater publishes it, with its QoS (reliable, volatile, depth
10). The stamp is the simulated time of the status. A node publishes at most one message every
``MIN_PERIOD_S`` unless its level or its mode changes (a fault, its end, the scan's end), however
often its status goes out.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

TOPIC = "/diagnostics"
DEPTH = 10
HARDWARE_ID = "piezo_scanner"
MIN_PERIOD_S = 0.1

LEVELS = {
    "running": DiagnosticStatus.OK,
    "finished": DiagnosticStatus.OK,
    "paused": DiagnosticStatus.OK,  # held by the pause service: not a stall
    "reset": DiagnosticStatus.OK,  # the plant's reset service: the scan starts again
}


def level_and_message(mode: str, faults) -> tuple[bytes, str]:
    """The level and message of a node in ``mode`` with ``faults`` (lines of text)."""
    faults = list(faults)
    active = [f for f in faults if not f.startswith("ended:")]
    if mode == "fault" or active:
        return DiagnosticStatus.ERROR, "fault: " + "; ".join(faults) if faults else "fault"
    if mode == "waiting":
        return DiagnosticStatus.WARN, "waiting for its peers"
    if faults:  # faults that have ended: the node recovered from them
        return DiagnosticStatus.WARN, f"{mode}, after faults: " + "; ".join(faults)
    return LEVELS.get(mode, DiagnosticStatus.WARN), mode


def status_values(msg) -> dict:
    """The key values of a ScannerStatus."""
    return {
        "mode": msg.mode,
        "sample": msg.sample,
        "faults": len(msg.faults),
        "rejected": msg.rejected_nonfinite,
        "duplicates": msg.rejected_duplicate,
        "rejected_index": msg.rejected_index,
        "timeouts": msg.timeouts,
        "saturated_samples": msg.saturated_samples,
        "real_time_factor": f"{msg.real_time_factor:.3f}",
    }


class Diagnostics:
    """The ``/diagnostics`` publisher of one node."""

    def __init__(self, node):
        from rclpy.qos import QoSProfile

        self.pub = node.create_publisher(DiagnosticArray, TOPIC, QoSProfile(depth=DEPTH))
        self.name = f"{HARDWARE_ID}: {node.get_fully_qualified_name()}"
        self.last_t = -1.0e9
        self.last = None  # the key of the last message published

    def publish(self, now: float, level, message: str, values: dict, stamp=None, key=None) -> bool:
        """One DiagnosticArray (``stamp``: a builtin_interfaces Time, the simulated time); False
        when held back by MIN_PERIOD_S (the same ``key`` as the last one: by default the level and
        the message)."""
        key = (level, message) if key is None else key
        if key == self.last and now - self.last_t < MIN_PERIOD_S:
            return False
        self.last_t, self.last = now, key
        arr = DiagnosticArray()
        if stamp is not None:
            arr.header.stamp = stamp
        st = DiagnosticStatus(level=level, name=self.name, message=message, hardware_id=HARDWARE_ID)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr.status = [st]
        self.pub.publish(arr)
        return True

    def publish_status(self, now: float, msg, **extra) -> bool:
        """The diagnostics of a ScannerStatus just published, with ``extra`` key values."""
        level, text = level_and_message(msg.mode, msg.faults)
        values = {**status_values(msg), **extra}
        # held back by level and mode, not by the text (a fault's text may change each time)
        return self.publish(now, level, text, values, msg.stamp, key=(level, msg.mode))
