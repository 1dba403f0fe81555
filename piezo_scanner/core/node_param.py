"""One row of the nodes' parameter tables (:class:`NodeParam`, pure, no rclpy): the scan's
(:mod:`piezo_scanner.scan.params`), the injected imperfections'
(:mod:`piezo_scanner.instrument.injection`) and the nodes' own settings
(:mod:`piezo_scanner.ros.parameters`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class NodeParam:
    """A ROS 2 parameter of the nodes: its name, what it is (with its unit), its range or choices,
    whether it may be set while the loop runs, and its default."""

    name: str  # the ROS 2 parameter
    text: str  # what it is, with its unit
    low: float | int | None = None  # range of a number (None: no range)
    high: float | int | None = None
    choices: tuple[str, ...] = ()  # the values a string takes
    settable: bool = False  # may change while the loop runs
    default: Any = None  # the node's default; None: the config's or the node table's
    field: str | None = None  # the ScanSpec field it carries (scan parameters); None: none
    differs: str = ""  # why the node's default is not ScanSpec's (scan parameters)

    @property
    def description(self) -> str:
        """The descriptor's text: the choices, then what it is."""
        return f"{' | '.join(self.choices)}: {self.text}" if self.choices else self.text

    @property
    def read_only(self) -> bool:
        """Fixed while the node runs."""
        return not self.settable
