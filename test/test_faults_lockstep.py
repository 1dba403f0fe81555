"""Faults of the lock-step protocol without ROS: the two sides exchange messages over a simulated
link (latency, loss, duplicates, a stalled side) with a simulated wall clock, and every message is
counted."""

import heapq
import math
from collections import Counter

import numpy as np
import pytest

from piezo_scanner.core.controller import LoopController, design_for
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop.limits import limits_for
from piezo_scanner.loop.lockstep import ControllerSide, PlantSide
from piezo_scanner.loop.simulator import run_stepped
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec

RETRANSMIT_S, TIMEOUT_S = 0.25, 1.0


@pytest.fixture(scope="module")
def cfg():
    return InstrumentConfig.load("voltage")


@pytest.fixture(scope="module")
def limits(cfg):
    return limits_for(cfg)


def make_plant(cfg, limits=None, **kw):
    return PlantSide(
        Instrument(cfg), retransmit_s=RETRANSMIT_S, timeout_s=TIMEOUT_S, limits=limits, **kw
    )


def make_ctrl(cfg, limits=None):
    return ControllerSide(
        LoopController(design_for(cfg.axis, "pvpf"), cfg.dt),
        retransmit_s=RETRANSMIT_S,
        timeout_s=TIMEOUT_S,
        limits=limits,
    )


class Link:
    """Plant and controller on a simulated link: ``latency_s`` a hop, ``work_s`` to handle a
    message, both sides polled every ``poll_s`` (the nodes poll when idle). ``stall`` = {side: (t0,
    t1)}: the side handles nothing in between (SIGSTOP); ``drop`` and ``dup`` are (topic, sample)
    pairs lost or sent twice, once."""

    def __init__(
        self,
        plant,
        ctrl,
        refs,
        n,
        latency_s=50e-6,
        work_s=20e-6,
        poll_s=1e-3,
        stall=None,
        drop=(),
        dup=(),
    ):
        self.plant, self.ctrl = plant, ctrl
        self.latency, self.work, self.poll_s = latency_s, work_s, poll_s
        self.stall = stall or {}
        self.drop, self.dup = set(drop), set(dup)
        self.sent = {"drive": Counter(), "measurement": Counter()}
        self.used = {}  # sample: the drive the plant stepped with
        self.events = []
        self.seq = 0
        self.busy = {"plant": 0.0, "ctrl": 0.0}
        for start in range(0, n, 1000):
            ctrl.refs.add(
                start,
                refs.r[start : start + 1000, 0],
                refs.r[start : start + 1000, 1],
                last=start + 1000 >= n,
            )
            plant.on_reference(start, min(1000, n - start), start + 1000 >= n)
        self.at(0.0, "ctrl", "start", None)
        self.at(0.0, "plant", "poll", None)
        self.at(0.0, "ctrl", "poll", None)

    def at(self, t, side, kind, payload):
        self.seq += 1
        heapq.heappush(self.events, (t, self.seq, side, kind, payload))

    def send(self, t, topic, msg):
        if msg is None:
            return
        self.sent[topic][msg[0]] += 1
        if (topic, msg[0]) in self.drop:
            self.drop.discard((topic, msg[0]))
            return
        dest = "plant" if topic == "drive" else "ctrl"
        self.at(t + self.latency, dest, topic, msg)
        if (topic, msg[0]) in self.dup:
            self.dup.discard((topic, msg[0]))
            self.at(t + 2 * self.latency, dest, topic, msg)

    def run(self, until_s=60.0):
        while self.events and not (self.plant.finished and self.ctrl.finished):
            t, seq, side, kind, payload = heapq.heappop(self.events)
            if t > until_s:
                break
            t0, t1 = self.stall.get(side, (math.inf, math.inf))
            start = max(t, self.busy[side])
            if t0 <= start < t1:
                start = t1  # stopped: handled when it runs again, in the order it arrived
            if start > t:
                heapq.heappush(self.events, (start, seq, side, kind, payload))
                continue
            now = t
            self.busy[side] = now + self.work
            if side == "plant":
                if kind == "drive":
                    before = self.plant.next_sample
                    m = self.plant.on_drive(payload[0], payload[1], payload[2], now=now)
                    if self.plant.next_sample != before:
                        self.used[m[0]] = payload[1:]
                    self.send(now + self.work, "measurement", m)
                else:
                    before = self.plant.next_sample
                    m = self.plant.poll(now)
                    if m is not None and self.plant.next_sample != before:
                        self.used[m[0]] = (0.0, 0.0)
                    self.send(now + self.work, "measurement", m)
                    self.at(now + self.poll_s, "plant", "poll", None)
            else:
                if kind == "measurement":
                    d = self.ctrl.on_measurement(
                        payload[0], payload[1], payload[2], now=now, dx=payload[3], dy=payload[4]
                    )
                elif kind == "start":
                    d = self.ctrl.start(now)
                else:
                    d = self.ctrl.poll(now)
                    self.at(now + self.poll_s, "ctrl", "poll", None)
                self.send(now + self.work, "drive", d)
        return self

    def per_sample(self, topic, frm, to):
        return [self.sent[topic][k] for k in range(frm, to)]


def loop(cfg, n, **kw):
    spec = ScanSpec(duration_s=n / cfg.rate_hz, y_amplitude=5.0)
    refs = make_references(cfg, spec)
    return (
        Link(make_plant(cfg, limits_for(cfg)), make_ctrl(cfg, limits_for(cfg)), refs, n, **kw),
        spec,
        refs,
    )


def test_the_happy_path_sends_one_message_per_sample_and_gives_the_offline_samples(cfg):
    link, spec, refs = loop(cfg, 4000)
    link.run()
    assert link.plant.finished and link.ctrl.finished
    assert link.per_sample("drive", 0, 4000) == [1] * 4000
    assert link.per_sample("measurement", 0, 4000) == [1] * 4000
    off = run_stepped(cfg, spec, refs)
    assert np.array_equal(np.array([link.used[k] for k in range(4000)]), off.u)


@pytest.mark.parametrize("stalled", ["plant", "ctrl"])
def test_a_stall_is_followed_by_one_message_per_sample(cfg, stalled):
    """A side stopped for 0.5 s (SIGSTOP): the other resends its last message (twice, at 0.25 s and
    0.5 s); the copies are not answered again, and the loop goes on with one message per sample (it
    used to go on with two for ever: the retransmission echo)."""
    n = 20000
    t_stall = 0.05  # about sample 700 at 50 us + 20 us a hop each way
    link, spec, refs = loop(cfg, n, stall={stalled: (t_stall, t_stall + 0.5)})
    link.run()
    assert link.plant.finished and link.ctrl.finished
    k = link.plant.counters.rejected_duplicate + link.ctrl.counters.rejected_duplicate
    assert 1 <= k <= 4
    stall_sample = max(s for s, c in link.sent["drive"].items() if c > 1)
    assert stall_sample < 2000
    after = stall_sample + 3  # back to one message per sample within a few samples
    assert link.per_sample("drive", after, n) == [1] * (n - after)
    assert link.per_sample("measurement", after, n) == [1] * (n - after)
    extra = sum(link.sent["drive"].values()) + sum(link.sent["measurement"].values()) - 2 * n
    assert extra <= 4, link.sent
    # no fault: the stall was shorter than the timeout; the samples are the offline ones
    assert link.plant.counters.timeouts == 0
    off = run_stepped(cfg, spec, refs)
    assert np.array_equal(np.array([link.used[k] for k in range(n)]), off.u)


def test_a_lost_or_duplicated_message_costs_one_resend(cfg):
    n = 6000
    link, spec, refs = loop(
        cfg,
        n,
        drop=[("drive", 1000), ("measurement", 2000)],
        dup=[("drive", 3000), ("measurement", 4000)],
    )
    link.run()
    assert link.plant.finished and link.ctrl.finished
    total = sum(link.sent["drive"].values()) + sum(link.sent["measurement"].values())
    assert total <= 2 * n + 6
    for k in range(4010, n):
        assert link.sent["drive"][k] == 1 and link.sent["measurement"][k] == 1
    off = run_stepped(cfg, spec, refs)
    assert np.array_equal(np.array([link.used[k] for k in range(n)]), off.u)


def test_a_duplicate_is_answered_at_most_once_per_retransmission_period(cfg):
    plant = make_plant(cfg)
    m0 = plant.on_drive(0, 1.0, 0.0, now=0.0)
    answers = [plant.on_drive(0, 1.0, 0.0, now=t) for t in np.arange(0.0, 1.0, 0.01)]
    # a copy is answered only when the last answer is half a retransmission period old
    n = sum(a is not None for a in answers)
    assert 1 <= n <= 1.0 / (0.5 * RETRANSMIT_S) and answers[1] is None
    assert all(a == m0 for a in answers if a is not None)


def test_a_restarted_controller_joins_the_running_loop(cfg):
    """The controller is killed (its messages stop) and a new one starts with a zero state: the
    plant drives zero after its timeout and says so; the new controller's drive 0 is answered with
    the plant's last measurement, the controller joins there, and the fault interval is kept."""
    plant = make_plant(cfg)
    ctrl = make_ctrl(cfg)
    ctrl.refs.add(0, np.ones(10000), np.zeros(10000), last=True)
    plant.on_reference(0, 10000, True)
    d = ctrl.start(now=0.0)
    t = 0.0
    while d[0] < 500:
        m = plant.on_drive(*d, now=t)
        d = ctrl.on_measurement(*m[:3], now=t)
        t += 1e-4
    # killed: the plant goes on alone for 2.5 s
    while t < 2.5:
        plant.poll(now=t)
        t += 0.01
    assert plant.faults and plant.counters.timeouts >= 2
    k = plant.next_sample
    new = make_ctrl(cfg)
    new.refs.add(0, np.ones(10000), np.zeros(10000), last=True)
    d0 = new.start(now=t)
    assert d0[0] == 0
    m = plant.on_drive(
        *d0, now=t
    )  # from behind: the last measurement, which says where the loop is
    assert m[0] == k - 1 and plant.next_sample == k
    d = new.on_measurement(*m[:3], now=t)
    assert d[0] == k and new.joined_at == k
    m = plant.on_drive(*d, now=t)
    assert m[0] == k and not plant.faults
    # the interval: the samples driven zero, the last of them k - 1 (k's drive came)
    zeros = [e for e in plant.log.ended if e.startswith("controller not answering")]
    assert len(zeros) == 1 and f"samples {plant.zero_driven[0]}-{k - 1}," in zeros[0], zeros
    assert plant.zero_driven[-1] == k - 1, plant.zero_driven
    # and the loop runs to the end, one message per sample
    d = new.on_measurement(*m[:3], now=t)
    while d is not None:
        m = plant.on_drive(*d, now=t)
        d = new.on_measurement(*m[:3], now=t)
    assert plant.finished and new.finished and plant.next_sample == 10000


def test_a_restarted_plant_joins_at_the_controllers_sample(cfg):
    plant, ctrl = make_plant(cfg), make_ctrl(cfg)
    ctrl.refs.add(0, np.ones(5000), np.zeros(5000), last=True)
    d = ctrl.start(now=0.0)
    while d[0] < 300:
        d = ctrl.on_measurement(*plant.on_drive(*d, now=0.0)[:3], now=0.0)
    # the plant dies: the controller resends its drive and, after the timeout, reports a fault
    assert ctrl.poll(now=0.3) == d
    assert ctrl.poll(now=1.2) == d and ctrl.faults == ["plant not answering"]
    new = make_plant(cfg)
    new.on_reference(0, 5000, True)
    m = new.on_drive(*d, now=1.3)
    assert m[0] == 300 and new.joined_at == 300
    d = ctrl.on_measurement(*m[:3], now=1.3)
    assert d[0] == 301 and not ctrl.faults
    assert ctrl.log.ended and ctrl.log.ended[0].startswith("plant not answering: samples 300-300")


def test_one_scan_length_is_enough_the_plant_ends_with_the_reference(cfg):
    plant = make_plant(cfg)
    assert not plant.finished and plant.end is None
    plant.on_reference(0, 1000, False)
    plant.on_reference(1000, 500, True)
    assert plant.end == 1500
    for k in range(1500):
        assert plant.on_drive(k, 0.0, 0.0, now=0.0)[0] == k
    assert plant.finished and plant.on_drive(1500, 0.0, 0.0, now=0.0) is None
    assert plant.poll(now=100.0) is None  # no zero drive after the end
    assert "scan finished: 1500 samples" in plant.events
    # max_samples, when set, still ends the scan (the smaller of the two)
    p2 = make_plant(cfg, max_samples=200)
    p2.on_reference(0, 1000, True)
    assert p2.end == 200


def test_limits_hold_every_sample_of_a_scan_at_the_rails(cfg, limits):
    spec = ScanSpec(duration_s=0.05, amplitude=190.0, y_amplitude=190.0)
    run = run_stepped(cfg, spec, make_references(cfg, spec))
    assert np.abs(run.u).max() < limits.drive
    assert np.abs(run.V).max() < limits.voltage and np.abs(run.d).max() < limits.displacement_m
    assert limits.voltage < 1e6 and limits.displacement_m < 0.1 and limits.drive <= 2000.0
    charge = limits_for(InstrumentConfig.load("charge"))
    assert math.isfinite(charge.voltage) and charge.drive > 0


def test_rogue_values_at_the_right_index_are_rejected_and_counted(cfg, limits):
    plant, ctrl = make_plant(cfg, limits), make_ctrl(cfg, limits)
    ctrl.refs.add(0, np.ones(100), np.zeros(100))
    d0 = ctrl.start(now=0.0)
    state = [(a.x0, a.x1) for a in ctrl.controller.axes]
    assert ctrl.on_measurement(0, 1e30, 0.0, now=0.0) is None  # finite, at the index expected
    assert ctrl.on_measurement(0, 0.0, 0.0, now=0.0, dx=1.0) is None  # a displacement of 1 m
    assert ctrl.counters.rejected_range == 2 and ctrl.next_drive == 1
    assert [(a.x0, a.x1) for a in ctrl.controller.axes] == state
    assert plant.on_drive(0, 1e30, 0.0, now=0.0) is None
    assert (
        plant.counters.rejected_range == 1
        and plant.next_sample == 0
        and plant.instrument.x == [0.0] * 4
    )
    m0 = plant.on_drive(*d0, now=0.0)
    assert ctrl.on_measurement(*m0[:3], now=0.0)[0] == 1  # the real one still goes through


def test_a_rogue_measurement_ahead_does_not_move_a_running_controller(cfg):
    plant, ctrl = make_plant(cfg), make_ctrl(cfg)
    ctrl.refs.add(0, np.ones(1000), np.zeros(1000))
    d = ctrl.start(now=0.0)
    for _ in range(10):
        d = ctrl.on_measurement(*plant.on_drive(*d, now=0.0)[:3], now=0.0)
    assert (
        ctrl.on_measurement(500, 0.1, 0.1, now=0.01) is None
    )  # the loop moves: ahead is a wrong index
    assert ctrl.counters.rejected_index == 1 and ctrl.next_drive == 11


PLANT, CTRL, ROGUE = 0x1111, 0x2222, 0x3333


def test_a_rogue_sender_at_the_right_index_ahead_of_the_loop_is_rejected_unanswered(cfg, limits):
    """From sample 10 on, a rogue sends, ahead of each real message, a copy with plausible other
    values and its own sender id: the plant and the controller locked onto each other reject it
    without an answer, count it, and the loop's samples are the offline ones bit for bit; the fault
    ends timeout_s after the rogue's last."""
    n = 4000
    spec = ScanSpec(duration_s=n / cfg.rate_hz, y_amplitude=5.0)
    refs = make_references(cfg, spec)
    plant, ctrl = make_plant(cfg, limits), make_ctrl(cfg, limits)
    ctrl.refs.add(0, refs.r[:, 0], refs.r[:, 1], last=True)
    plant.on_reference(0, n, True)
    t, used, sent = 0.0, [], 0
    d = ctrl.start(now=t)
    while d is not None:
        if d[0] >= 10:
            assert plant.on_drive(d[0], d[1] * 0.9 + 0.5, d[2], now=t, sender=ROGUE) is None
            sent += 1
        m = plant.on_drive(*d, now=t, sender=CTRL)
        used.append(d[1:])
        if m[0] >= 10:
            assert (
                ctrl.on_measurement(
                    m[0], m[1] + 0.01, m[2], now=t, dx=m[3] * 1.1, dy=m[4], sender=ROGUE
                )
                is None
            )
        d = ctrl.on_measurement(m[0], m[1], m[2], now=t, dx=m[3], dy=m[4], sender=PLANT)
        t += 5e-5
    off = run_stepped(cfg, spec, refs)
    assert plant.finished and ctrl.finished and np.array_equal(np.array(used), off.u)
    assert plant.counters.rejected_sender == sent and ctrl.counters.rejected_sender == sent
    assert plant.counters.retransmissions == 0 and ctrl.counters.retransmissions == 0
    line = f"{sent} messages from another controller (sender 0x{ROGUE:016x})"
    assert line in plant.log.status_lines() and plant.faults
    assert any("not the loop's" in e and "(fault)" in e for e in plant.events)
    assert f"{sent} messages from another plant (sender 0x{ROGUE:016x})" in ctrl.log.status_lines()
    ctrl.poll(now=t + TIMEOUT_S + 0.1)
    assert not ctrl.faults and ctrl.log.ended[-1].startswith(f"{sent} messages from another plant")


def _running(cfg, n=10000):
    plant, ctrl = make_plant(cfg), make_ctrl(cfg)
    ctrl.refs.add(0, np.ones(n), np.zeros(n), last=True)
    plant.on_reference(0, n, True)
    d = ctrl.start(now=0.0)
    t = 0.0
    while d[0] < 500:
        m = plant.on_drive(*d, now=t, sender=CTRL)
        d = ctrl.on_measurement(*m[:3], now=t, sender=PLANT)
        t += 1e-4
    return plant, ctrl, d, t


def test_a_new_sender_is_followed_only_once_the_locked_one_is_silent_for_the_timeout(cfg):
    """A restarted controller draws a new id: while the old one is heard (here: a second controller
    at once), its drives are rejected; once the old one has been silent for timeout_s, the plant
    answers the new one and follows it (the restart of the controller, as
    test_a_restarted_controller_joins_the_running_loop)."""
    plant, ctrl, d, t = _running(cfg)
    new = make_ctrl(cfg)
    new.refs.add(0, np.ones(10000), np.zeros(10000), last=True)
    d0 = new.start(now=t)
    assert (
        plant.on_drive(*d0, now=t + 0.5, sender=0x4444) is None
    )  # the loop's controller spoke 0.5 s ago
    assert plant.counters.rejected_sender == 1 and plant.faults
    # the old controller dies: silent from t on; after the timeout the plant drives zero, and takes
    # the new one
    s = t
    while s < t + 2.5:
        plant.poll(now=s)
        s += 0.01
    k = plant.next_sample
    m = plant.on_drive(*d0, now=s, sender=0x4444)  # from behind: answered with the last measurement
    assert m is not None and m[0] == k - 1 and plant.sender.peer == 0x4444
    assert any("following the new controller 0x0000000000004444" in e for e in plant.events)
    d = new.on_measurement(*m[:3], now=s, sender=PLANT)
    assert d[0] == k
    assert plant.on_drive(*d, now=s, sender=0x4444)[0] == k
    assert (
        plant.on_drive(k + 1, 0.0, 0.0, now=s, sender=CTRL) is None
    )  # the old id is now the other one
    # the fault of the second controller ended timeout_s after its last message
    assert any(
        e.startswith("1 messages from another controller (sender 0x0000000000004444)")
        for e in plant.log.ended
    )


def test_a_restarted_plant_with_a_new_id_is_followed_after_the_timeout(cfg):
    plant, ctrl, d, t = _running(cfg, 5000)
    new = make_plant(cfg)
    new.on_reference(0, 5000, True)
    m = new.on_drive(*d, now=t + 0.3)
    assert m[0] == d[0]
    assert (
        ctrl.on_measurement(*m[:3], now=t + 0.3, sender=0x5555) is None
    )  # the old plant spoke 0.3 s ago
    assert ctrl.counters.rejected_sender == 1
    assert ctrl.poll(now=t + 1.2) == d and "plant not answering" in ctrl.faults
    d2 = ctrl.on_measurement(*m[:3], now=t + 1.3, sender=0x5555)
    assert (
        d2[0] == d[0] + 1
        and ctrl.sender.peer == 0x5555
        and "plant not answering" not in ctrl.faults
    )


def test_a_sample_the_plant_drove_with_zero_is_no_missed_measurement(cfg):
    """The reference runs out (generator gone): the controller cannot send drive k, the plant times
    out and drives k with zero, then answers with measurement k. The controller joins at k + 1 and
    reports no 'measurements ... missed' (nothing was: the only message it did not get was its own
    drive's answer)."""
    plant, ctrl = make_plant(cfg), make_ctrl(cfg)
    ctrl.refs.add(
        0, np.ones(1000), np.zeros(1000)
    )  # no last block: the generator is gone after 1000 samples
    plant.on_reference(0, 5000, True)
    d = ctrl.start(now=0.0)
    t = 0.0
    while d is not None:
        m = plant.on_drive(*d, now=t)
        d = ctrl.on_measurement(*m[:3], now=t)
        t += 1e-4
    assert ctrl.next_drive == 1000 and ctrl.waiting_for_reference
    while plant.next_sample == 1000:
        m = plant.poll(now=t)
        t += 0.01
    assert m[0] == 1000 and plant.counters.timeouts == 1
    ctrl.refs.add(1000, np.ones(4000), np.zeros(4000), last=True)  # a generator again
    d = ctrl.on_measurement(*m[:3], now=t)
    assert d[0] == 1001
    assert not any("missed" in f for f in [*ctrl.log.active, *ctrl.log.ended]), (
        ctrl.log.active,
        ctrl.log.ended,
    )


def test_a_first_drive_sent_late_for_its_reference_is_no_fault(cfg):
    """The controller is up long before the first reference block: drive 0 goes out when the block
    comes (resume), and the wait for its measurement starts then, not when the controller
    started (there was a false 'no measurement for sample 0' fault at every start)."""
    ctrl = make_ctrl(cfg)
    t0 = 100.0
    assert ctrl.start(t0) is None and ctrl.waiting_for_reference
    assert ctrl.poll(t0 + 10 * TIMEOUT_S) is None
    ctrl.refs.add(0, np.zeros(1000), np.zeros(1000))
    t1 = t0 + 20 * TIMEOUT_S
    d = ctrl.resume(t1)
    assert d is not None and d[0] == 0
    ctrl.poll(t1 + 0.5 * TIMEOUT_S)
    assert not ctrl.faults and not any("fault" in e for e in ctrl.events), ctrl.events
    ctrl.poll(t1 + 1.5 * TIMEOUT_S)  # no answer for longer than the timeout: the fault, as before
    assert ctrl.faults and "plant not answering" in ctrl.faults[0]


def test_a_pinned_sender_lock_takes_no_other_sender_ever():
    """Composed in one process, each side's peer is pinned before any message: another sender is
    rejected before the peer has said anything, and after any silence of the peer."""
    from piezo_scanner.loop.faults import Counters, FaultLog, SenderLock

    log, counters, events = FaultLog(), Counters(), []
    lock = SenderLock("controller", log, counters, events)
    lock.pin(0xA)
    assert not lock.admit(0xB, 100, now=0.0, timeout_s=1.0)  # before the peer said a word
    assert lock.admit(0xA, 0, now=0.1, timeout_s=1.0)
    assert not lock.admit(0xB, 101, now=50.0, timeout_s=1.0)  # after 50 s of silence
    assert counters.rejected_sender == 2 and any("not the loop's" in e for e in events)
    free = SenderLock("controller", FaultLog(), Counters(), [])
    free.take(0xA, 0, now=0.0)
    assert free.admit(0xB, 101, now=50.0, timeout_s=1.0)  # unpinned: a restarted peer takes over


def test_a_side_whose_own_process_stalled_times_its_peer_out_from_the_resume(cfg):
    """A side's own stall (its process stopped for 3 s, longer than the timeout) counts against no
    peer: after own_stall_ended the plant waits the whole timeout again for the drive before it
    drives zero, and the controller the whole timeout for the measurement before its fault."""
    plant, ctrl = make_plant(cfg), make_ctrl(cfg)
    ctrl.refs.add(0, np.ones(10000), np.zeros(10000), last=True)
    plant.on_reference(0, 10000, True)
    d, t = ctrl.start(now=0.0), 0.0
    while d[0] < 100:
        m = plant.on_drive(*d, now=t)
        d = ctrl.on_measurement(*m[:3], now=t)
        t += 1e-4
    timeout = plant.timeout_s
    resumed = t + 3.0  # both stalled from t to t + 3 s: no poll ran meanwhile
    for side in (plant, ctrl):
        side.own_stall_ended(resumed)
    for dt in np.arange(0.0, timeout - 0.01, 0.01):  # within the timeout: resends, no fault
        plant.poll(now=resumed + dt)
        ctrl.poll(now=resumed + dt)
    assert plant.counters.timeouts == 0 and not plant.faults and not ctrl.faults
    assert plant.next_sample == d[0]  # the drive it waits for is still the one sent
    plant.poll(now=resumed + timeout + 0.02)
    ctrl.poll(now=resumed + timeout + 0.02)
    assert plant.counters.timeouts == 1 and plant.zero_driven == [d[0]]
    assert ctrl.faults, "the controller names the plant after the timeout"
    # without the call, the stall itself is taken for the peer's silence at the first look
    p2, c2 = make_plant(cfg), make_ctrl(cfg)
    c2.refs.add(0, np.ones(10000), np.zeros(10000), last=True)
    p2.on_reference(0, 10000, True)
    d2 = c2.start(now=0.0)
    p2.on_drive(*d2, now=0.0)
    p2.poll(now=3.0)
    assert p2.counters.timeouts == 1
