"""What the spin loop and the graph's runs ask of a node of the package (:class:`SpunNode`), and
the defaults a node has of it unless it says otherwise (:class:`SpunNodeDefaults`).

:func:`piezo_scanner.ros.spin.spin_nodes` waits on each node's :meth:`~SpunNode.fast_subs`,
drains its :meth:`~SpunNode.batched_subs`, calls its :meth:`~SpunNode.poll` and ends on its
:attr:`~SpunNode.done`; :mod:`piezo_scanner.ros.composed` hands it the process's intra-process
delivery (:meth:`~SpunNode.use_intra_process`) and reads its lock-step :attr:`~SpunNode.side`;
:mod:`piezo_scanner.ros.lifecycle` runs it in a process of its own.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, runtime_checkable

# a subscription and the handler of its raw messages (CDR bytes)
SubHandler = tuple[Any, Callable[[bytes], None]]


@runtime_checkable
class SpunNode(Protocol):
    """The interface of a node that :func:`~piezo_scanner.ros.spin.spin_nodes` spins."""

    TAKE_BATCH_S: float
    """In a process of its own: the sleep after each turn that took messages, s (0: none; a
    listener of the per-sample topics takes them in batches)."""

    SHUTDOWN_S: float
    """In a process of its own: how long its shutdown may take before the process is ended, s."""

    spin_wait_s: float
    """The spin loop's busy wait before it blocks (``RawLoop.spin_s``), s; the largest of the
    nodes spun together counts."""

    side: Any
    """The node's lock-step side (:mod:`piezo_scanner.loop.lockstep`), whose counters the run's
    statuses report; None for a node outside the loop."""

    sample_out: Any
    """The per-sample publisher with intra-process delivery
    (:class:`~piezo_scanner.ros.intra_process.IntraPublisher`), or None."""

    @property
    def done(self) -> bool:
        """The node has finished: its spin may end."""
        ...

    def fast_subs(self) -> list[SubHandler]:
        """The subscriptions the spin loop waits on, with their handlers."""
        ...

    def batched_subs(self) -> list[SubHandler]:
        """The subscriptions the spin loop drains every ``TAKE_BATCH_S`` without waiting on them
        (a listener composed with the loop)."""
        ...

    def poll(self, now: float) -> None:
        """The node's periodic work at monotonic time ``now`` (timeouts, retransmission, status),
        at least every ``POLL_PERIOD_S`` of the spin loop."""
        ...

    def use_intra_process(self, intra) -> None:
        """Composed in one process: take the per-sample topics through ``intra``
        (:class:`~piezo_scanner.ros.intra_process.IntraProcess`)."""
        ...


class SpunNodeDefaults:
    """The members of :class:`SpunNode` a node has unless it defines them: no subscriptions, no
    busy wait, no side, never done, nothing to poll, no intra-process delivery."""

    TAKE_BATCH_S = 0.0
    SHUTDOWN_S = 10.0
    spin_wait_s = 0.0
    side = None
    sample_out = None
    done = False

    def fast_subs(self) -> list[SubHandler]:
        """None."""
        return []

    def batched_subs(self) -> list[SubHandler]:
        """None."""
        return []

    def poll(self, now: float) -> None:
        """Nothing to do."""

    def use_intra_process(self, intra) -> None:
        """Nothing to deliver: the node publishes and takes no per-sample topic."""
