"""The rules of the lock-step contract a controller must keep (docs/protocol.md), checked from what
it sends: pure logic, fed by `piezo-scanner check-controller` (``ros.check_controller``), which
plays the plant and the generator.

The checker sends measurement k (sample k's V_x-, V_y-) and expects drive k + 1 once; it sends one
measurement twice on purpose (``duplicate_at``) and expects no new drive for the copy (an identical
copy of the drive already sent is allowed: a controller may answer a duplicate with its last drive).
It then holds the next measurement back for DUPLICATE_QUIET_S, so that a drive answering the copy
as a new measurement comes before it and is caught.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

DUPLICATE_QUIET_S = 0.2  # the checker's pause after the answer to the repeated measurement, s

RULES = (
    ("starts", "sends drive 0 once the plant hears it and the reference is there"),
    ("once", "answers every measurement with one drive"),
    ("in order", "drive k + 1 answers measurement k; no index skipped or repeated"),
    ("in time", "each drive within timeout_s of its measurement"),
    ("finite, within the rails", "x_plus and y_plus finite and within the drive limit"),
    ("one sender", "one nonzero sender_id on every drive"),
    ("duplicate", "a repeated measurement gets no new drive (at most an identical copy)"),
)


@dataclass
class ControllerCheck:
    """Feed :meth:`sent` (each measurement the checker published) and :meth:`drive` (each drive
    that came); :meth:`verdicts` gives pass or fail per rule with the first offence."""

    samples: int
    drive_limit: float
    timeout_s: float = 1.0
    duplicate_at: int = -1
    loop_rate_hz: float = 20000.0  # the plant's loop rate: rate_hz() against it is the RTF
    failures: dict = field(default_factory=dict)
    drives: dict = field(default_factory=dict)  # sample -> (x, y) of its first drive
    sent_at: dict = field(default_factory=dict)  # measurement sample -> wall time sent
    senders: set = field(default_factory=set)
    t_first: float | None = None
    t_last: float | None = None
    lost: list = field(default_factory=list)  # measurements an injection lost (sent later)
    d_x: dict = field(default_factory=dict)  # sample -> the d_x sent (m)
    desired_dx: object = None  # the scan's desired d_x (m), an array

    def fail(self, rule: str, why: str) -> None:
        self.failures.setdefault(rule, why)

    def sent(self, k: int, t: float) -> None:
        self.sent_at.setdefault(k, t)

    def drive(self, k: int, x: float, y: float, sender: int, t: float) -> None:
        """A drive for sample ``k`` arrived at wall time ``t``, s."""
        self.senders.add(sender)
        if sender == 0:
            self.fail("one sender", f"drive {k} has sender_id 0")
        if len(self.senders) > 1:
            self.fail("one sender", f"drives from {len(self.senders)} senders")
        if not (math.isfinite(x) and math.isfinite(y)):
            self.fail("finite, within the rails", f"drive {k}: ({x!r}, {y!r})")
        elif abs(x) > self.drive_limit or abs(y) > self.drive_limit:
            self.fail(
                "finite, within the rails",
                f"drive {k}: ({x:.6g}, {y:.6g}) beyond |{self.drive_limit:.6g}|",
            )
        if k in self.drives:
            if self.drives[k] == (x, y) and k == self.duplicate_at + 1:
                return  # the allowed answer to the duplicate: the same drive again
            rule = "duplicate" if k == self.duplicate_at + 1 else "once"
            self.fail(
                rule,
                f"drive {k} sent again ({'same' if self.drives[k] == (x, y) else 'other'} values)",
            )
            return
        expected = len(self.drives)
        if k != expected:
            self.fail("in order", f"drive {k} came where drive {expected} was due")
        self.drives[k] = (x, y)
        if k == 0:
            self.t_first = t
        else:
            t_meas = self.sent_at.get(k - 1)
            if t_meas is None and k - 1 == self.duplicate_at + 1:
                # the checker holds measurement duplicate_at + 1 back (DUPLICATE_QUIET_S): a drive
                # now answers the repeated measurement, counted as a new one
                self.fail(
                    "duplicate",
                    f"drive {k} came after the repeated measurement {self.duplicate_at}, before "
                    f"measurement {k - 1} was sent: the repeat was answered with a new drive",
                )
            elif t_meas is None:
                self.fail("in order", f"drive {k} came before measurement {k - 1} was sent")
            elif t - t_meas > self.timeout_s:
                self.fail("in time", f"drive {k} came {t - t_meas:.3f} s after its measurement")
        self.t_last = t

    @property
    def complete(self) -> bool:
        return len(self.drives) >= self.samples

    def rate_hz(self) -> float:
        """Samples/s the loop reached, from drive 0 to the last drive."""
        if self.t_first is None or self.t_last is None or self.t_last <= self.t_first:
            return 0.0
        return (len(self.drives) - 1) / (self.t_last - self.t_first)

    def verdicts(self) -> list[tuple[str, bool, str]]:
        """(rule, passed, detail) for every rule of :data:`RULES`."""
        if not self.drives:
            self.fail("starts", "no drive 0 came")
        elif not self.complete:
            self.fail("once", f"{len(self.drives)} of {self.samples} drives came")
        out = []
        for rule, what in RULES:
            why = self.failures.get(rule)
            out.append((rule, why is None, why or what))
        return out
