"""What a side of the loop counts and reports: its counters (:class:`Counters`), its faults and
events (:class:`FaultLog`), the sender it follows (:class:`SenderLock`: the first sender of a
role is pinned, any other is counted and dropped), and which reference blocks it admits.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from piezo_scanner.loop.limits import INF


@dataclass
class Counters:
    rejected_nonfinite: int = 0
    rejected_duplicate: int = 0
    rejected_index: int = 0
    rejected_range: int = 0  # finite, but outside the physical limits
    timeouts: int = 0
    retransmissions: int = 0  # messages sent again (timer and answers to duplicates)
    rejected_sender: int = 0  # messages from a sender other than the loop's peer
    rejected_reference: int = 0  # reference blocks from a generator other than the loop's


class FaultLog:
    """Active faults by name, and the intervals of the ended ones (samples and wall time)."""

    def __init__(self):
        self.active: dict[str, tuple[int, float]] = {}  # name: (first sample, wall time it began)
        self.ended: list[str] = []
        self.counts: dict[str, int] = {}  # name: events of an active fault counted with count()

    def count(self, name: str, sample: int, now: float) -> bool:
        """One more event of a counted fault (shown as 'N name'); True when the fault is new."""
        new = self.raise_(name, sample, now)
        self.counts[name] = 1 if new else self.counts.get(name, 0) + 1
        return new

    def raise_(self, name: str, sample: int, now: float) -> bool:
        """Flag a fault; True when it is new."""
        if name in self.active:
            return False
        self.active[name] = (sample, now)
        return True

    def clear(self, prefix: str, sample: int, now: float) -> list[str]:
        """End the active faults whose names start with ``prefix``; the interval lines."""
        out = []
        for name in [n for n in self.active if n.startswith(prefix)]:
            s0, t0 = self.active.pop(name)
            n = self.counts.pop(name, None)
            out.append(
                f"{'' if n is None else f'{n} '}{name}: samples {s0}-{sample}, {now - t0:.2f} s"
            )
        self.ended += out
        return out

    def status_lines(self) -> list[str]:
        """Active faults, then the ended ones as 'ended: ...'."""
        return [f"{self.counts[n]} {n}" if n in self.counts else n for n in self.active] + [
            f"ended: {e}" for e in self.ended[-20:]
        ]


class SenderLock:
    """The sender id of a side's peer (``role``: 'controller' or 'plant'), and the faults of other
    senders.

    ``admit`` before a message is handled, ``take`` when the side takes or answers it. The first
    sender taken is locked onto; another one is admitted only after the locked one has been silent
    (no message at all) for ``timeout_s``; until then its messages are rejected, counted in ``log``
    as 'N messages from another <role> (sender 0x...)', a fault that ends ``timeout_s`` after its
    last one.
    """

    def __init__(self, role: str, log: FaultLog, counters: Counters, events: list):
        self.role, self.log, self.counters, self.events = role, log, counters, events
        self.peer: int | None = None
        self.heard = -INF  # wall time of the locked sender's newest message
        self.others: dict[str, float] = {}  # fault name: wall time of that sender's newest message

    pinned = False

    def pin(self, peer: int) -> None:
        """Lock onto ``peer`` for good, before any message: a peer whose id is known from the start
        (composed in one process; or given as a ``senders.*`` parameter, which a restarted peer
        keeps: ``run --processes``, the launch file). No other
        sender is taken then, however early it comes (a rogue driving before the loop started would
        otherwise be taken for a loop already running) or however long the peer is silent."""
        self.peer, self.pinned = peer, True

    def admit(self, sender: int | None, sample: int, now: float, timeout_s: float) -> bool:
        if sender is None:
            return not self.pinned  # a message without an id: never the pinned peer's
        if self.peer is None:
            return True
        if sender == self.peer:
            self.heard = now
            return True
        if now - self.heard > timeout_s and not self.pinned:
            return True  # the locked one is silent: a restarted peer (a new id) may take over
        self.counters.rejected_sender += 1
        name = f"messages from another {self.role} (sender 0x{sender:016x})"
        if self.log.count(name, sample, now):
            self.events.append(
                f"a {self.role} that is not the loop's (sender 0x{sender:016x}; the loop's: "
                f"0x{self.peer:016x}) sends at sample {sample}: its messages are rejected (fault)"
            )
        self.others[name] = now
        return False

    def take(self, sender: int | None, sample: int, now: float) -> None:
        if sender is None:
            return
        if sender != self.peer:
            if self.peer is not None:
                self.events.append(
                    f"{self.role} 0x{self.peer:016x} silent for {now - self.heard:.2f} s: "
                    f"following the new {self.role} 0x{sender:016x} from sample {sample}"
                )
            self.peer = sender
        self.heard = now

    def expire(self, sample: int, now: float, timeout_s: float) -> None:
        """End the faults of the other senders not heard for ``timeout_s``."""
        for name, t in list(self.others.items()):
            if now - t > timeout_s:
                del self.others[name]
                for line in self.log.clear(name, sample, now):
                    self.events.append(f"no more messages from that {self.role}: {line}")


def admit_block(
    lock: SenderLock,
    counters: Counters,
    sender: int | None,
    start: int,
    now: float | None,
    timeout_s: float,
) -> bool:
    """Whether a reference block of ``sender`` is the loop generator's (``lock``: the generator
    followed; the first one heard, or the one pinned); a rejected block counts in
    ``counters.rejected_reference``."""
    now = time.monotonic() if now is None else now
    if not lock.admit(sender, start, now, timeout_s):
        counters.rejected_reference += 1
        return False
    lock.take(sender, start, now)
    return True
