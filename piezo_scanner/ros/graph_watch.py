"""What a recorder learns from the graph it records: every node's parameters through its parameter
services, and the changes made while it runs from ``/parameter_events``.

A recorder started on its own (``ros2 run piezo_scanner recorder``) has no params file and no run
description. :class:`GraphWatch` asks every node of the recorder's namespace for its parameters
(``~/list_parameters``, ``~/get_parameters``) once it appears, and again when it comes back after a
restart, and keeps the parameter events of those nodes: the values they declare at start-up (a
fallback for a node without parameter services) and every change (``ros2 param set``). The
recorder writes the events to the file as ``/parameter_events`` and both into its metadata
(``piezo_scanner.graph``), from which ``piezo-scanner analyze`` rebuilds the instrument, the scan
and its regimes (:mod:`piezo_scanner.recordings.regimes`).
"""

from __future__ import annotations

import time

from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import qos_profile_parameter_events
from rclpy.serialization import deserialize_message

from piezo_scanner.ros.spin import take_all

LIST_PERIOD_S = 1.0  # wall time between looks at the node list
REQUEST_TIMEOUT_S = 5.0  # a parameter request unanswered this long is asked again


def _value(v):
    """A parameter value as plain Python (arrays as lists), for JSON."""
    x = parameter_value_to_python(v)
    return list(x) if isinstance(x, (list, tuple)) or hasattr(x, "tolist") else x


class GraphWatch:
    """The parameters of the nodes in ``node``'s namespace and their changes.

    ``sample_now()`` gives the newest sample the recorder has seen (events are tied to it);
    ``on_event(data)`` gets the CDR bytes of each kept event, to be written to the file."""

    def __init__(self, node, sample_now, on_event=None):
        self.node = node
        self.sample_now = sample_now
        self.on_event = on_event
        ns = node.get_namespace()
        self.prefix = ns.rstrip("/") + "/"  # full names of the nodes watched: PREFIX + name
        self.me = self.prefix + node.get_name()
        self.snapshots: dict[str, list[dict]] = {}  # full node name -> parameter snapshots
        self.declared: dict[str, dict] = {}  # full node name -> values from its own events
        self.events: list[dict] = []  # changes, in the order received
        self.present: set[str] = set()
        self.pending: dict[str, dict] = {}  # node -> request state
        self.last_list = 0.0
        # raw, and drained at every poll (``drain``): the executor of a busy node takes one message
        # a turn, every 50 ms, and the nodes' start-up alone sends one event a parameter declared
        self.sub = node.create_subscription(
            ParameterEvent,
            "/parameter_events",
            self._on_bytes,
            qos_profile_parameter_events,
            raw=True,
        )

    def _ours(self, full: str) -> bool:
        rest = full[len(self.prefix) :] if full.startswith(self.prefix) else None
        return bool(rest) and "/" not in rest and not rest.startswith("_") and full != self.me

    def drain(self) -> int:
        """Handle every parameter event queued; how many there were."""

        return take_all(self.sub, self._on_bytes)

    def _on_bytes(self, data: bytes) -> None:
        msg = deserialize_message(data, ParameterEvent)
        if not self._ours(msg.node):
            return
        if msg.new_parameters:
            d = self.declared.setdefault(msg.node, {})
            for p in msg.new_parameters:
                d[p.name] = _value(p.value)
        if msg.changed_parameters or msg.deleted_parameters:
            changed = {p.name: _value(p.value) for p in msg.changed_parameters}
            self.events.append(
                {
                    "node": msg.node,
                    "stamp_ns": msg.stamp.sec * 1_000_000_000 + msg.stamp.nanosec,
                    "received_ns": time.time_ns(),
                    "sample_seen": int(self.sample_now()),
                    "changed": changed,
                    "deleted": [p.name for p in msg.deleted_parameters],
                }
            )
        if self.on_event is not None:
            self.on_event(data)

    def poll(self, now: float) -> None:
        """Look for new (or restarted) nodes every LIST_PERIOD_S, and ask each for its
        parameters."""
        self.drain()
        if now - self.last_list >= LIST_PERIOD_S:
            self.last_list = now
            names = {f"{ns.rstrip('/')}/{n}" for n, ns in self.node.get_node_names_and_namespaces()}
            names = {n for n in names if self._ours(n)}
            for full in names - self.present:  # a new node, or one back after a restart
                self.pending[full] = {"stage": "new", "t": 0.0}
            self.present = names
        for full, st in list(self.pending.items()):
            self._advance(full, st, now)

    def _advance(self, full: str, st: dict, now: float) -> None:
        if st["stage"] == "new" or (st["stage"] != "done" and now - st["t"] > REQUEST_TIMEOUT_S):
            if full not in self.present:  # gone before it answered
                self._drop(full, st)
                return
            if "list" not in st:
                st["list"] = self.node.create_client(ListParameters, f"{full}/list_parameters")
                st["get"] = self.node.create_client(GetParameters, f"{full}/get_parameters")
            if not st["list"].service_is_ready():
                st["stage"], st["t"] = "waiting", now  # no parameter services (yet): try again
                return
            st["future"] = st["list"].call_async(ListParameters.Request(depth=0))
            st["stage"], st["t"] = "list", now
        elif st["stage"] == "list" and st["future"].done():
            res = st["future"].result()
            st["names"] = list(res.result.names) if res is not None else []
            st["future"] = st["get"].call_async(GetParameters.Request(names=st["names"]))
            st["stage"] = "get"
        elif st["stage"] == "get" and st["future"].done():
            res = st["future"].result()
            if res is not None:
                values = {n: _value(v) for n, v in zip(st["names"], res.values)}
                self.snapshots.setdefault(full, []).append(
                    {
                        "received_ns": time.time_ns(),
                        "sample_seen": int(self.sample_now()),
                        "parameters": values,
                    }
                )
                self.node.get_logger().info(f"parameters of {full}: {len(values)} recorded")
            self._drop(full, st)

    def _drop(self, full: str, st: dict) -> None:
        for key in ("list", "get"):
            if key in st:
                self.node.destroy_client(st[key])
        del self.pending[full]

    def metadata(self) -> dict:
        """What the recorder writes to its metadata record ``piezo_scanner.graph``: for each node,
        the values it declared at start-up (when the recorder heard its start) and the snapshots of
        its parameter services (the sample the recorder had seen when each arrived), and the
        changes."""
        params = {}
        for full in sorted(set(self.snapshots) | set(self.declared)):
            params[full] = {
                "declared": self.declared.get(full, {}),
                "snapshots": self.snapshots.get(full, []),
            }
        return {"node_parameters": params, "parameter_events": self.events}
