"""Pause, step and resume of the lock-step loop as pure logic (no ROS): a paused loop holds at a
sample boundary, neither side times out or sends again while it is paused, a step of n runs
exactly n samples, and the samples of a paused and resumed run are those of an unpaused one bit
for bit (the offline simulator's)."""

import numpy as np
import pytest

from piezo_scanner.core.controller import LoopController, design_for
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop.lockstep import ControllerSide, PlantSide
from piezo_scanner.loop.simulator import run_stepped
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec

BLOCK = 256


@pytest.fixture(scope="module")
def cfg():
    return InstrumentConfig.load("voltage")


@pytest.fixture(scope="module")
def spec():
    return ScanSpec(duration_s=0.05, feedforward="closed-loop", y_amplitude=5.0)


def loop(cfg, spec):
    """Plant and controller sides with the whole reference of ``spec`` in the controller."""
    refs = make_references(cfg, spec)
    n = len(refs.t)
    plant = PlantSide(Instrument(cfg), max_samples=n)
    ctrl = ControllerSide(LoopController(design_for(cfg.axis, "pvpf"), cfg.dt))
    for start in range(0, n, BLOCK):
        ctrl.refs.add(
            start,
            refs.r[start : start + BLOCK, 0],
            refs.r[start : start + BLOCK, 1],
            last=start + BLOCK >= n,
        )
    return plant, ctrl, refs


def exchange(plant, ctrl, d, now, rows):
    """Messages back and forth from the drive ``d`` until one side sends nothing; the rows
    (sample, drive x, drive y, V_x-, V_y-, d_x, d_y) of the new samples appended to ``rows``; the
    drive left unanswered (or None)."""
    while d is not None:
        m = plant.on_drive(d[0], d[1], d[2], now=now)
        if m is None:
            return d
        rows.append((m[0], d[1], d[2], *m[1:]))
        d = ctrl.on_measurement(m[0], m[1], m[2], now=now, dx=m[3], dy=m[4])
    return None


def answer(plant, ctrl, got, now, rows):
    """Hand a (measurement, drive) that resume or step released to the controller and go on."""
    if got is None:
        return None
    m, u = got
    rows.append((m[0], *u, *m[1:]))
    return exchange(plant, ctrl, ctrl.on_measurement(m[0], m[1], m[2], now=now), now, rows)


def offline_rows(cfg, spec, refs):
    off = run_stepped(cfg, spec, refs)
    return np.column_stack([np.arange(len(off.t)), off.u, off.V, off.d])


def test_a_paused_loop_holds_without_faults_and_resumes_bit_for_bit(cfg, spec):
    plant, ctrl, refs = loop(cfg, spec)
    rows = []
    t = 0.0
    d = ctrl.start(now=t)
    # play to sample 300, then pause: the drive of sample 300 is held, not stepped with
    for _ in range(300):
        m = plant.on_drive(d[0], d[1], d[2], now=t)
        rows.append((m[0], d[1], d[2], *m[1:]))
        d = ctrl.on_measurement(m[0], m[1], m[2], now=t, dx=m[3], dy=m[4])
    assert plant.pause(now=t) == (True, "paused before sample 300")
    ctrl.plant_paused(True, now=t)
    state = plant.instrument.x.copy()
    assert plant.on_drive(d[0], d[1], d[2], now=t) is None and plant.held[0] == 300
    # far beyond both timeouts (1 s) and retransmission periods (0.25 s): nothing sent, no fault
    for t in np.arange(0.1, 60.0, 0.1):
        assert plant.poll(now=t) is None and ctrl.poll(now=t) is None
    assert np.array_equal(plant.instrument.x, state)
    assert plant.counters.timeouts == 0 and plant.zero_driven == []
    assert not plant.faults and not ctrl.faults
    assert plant.counters.retransmissions == ctrl.counters.retransmissions == 0
    # resume: the held drive steps the plant at once; the controller hears it is playing again
    ok, text, got = plant.resume(now=t)
    assert ok and text == "resumed at sample 300" and got[0][0] == 300
    ctrl.plant_paused(False, now=t)
    assert answer(plant, ctrl, got, t, rows) is None and plant.finished
    # right after the resume, the timeouts count from it: a poll within timeout_s raises nothing
    assert plant.poll(now=t + 0.5) is None and not ctrl.faults
    want = offline_rows(cfg, spec, refs)
    assert np.array_equal(np.array(rows), want)


def test_step_n_runs_exactly_n_samples_then_holds(cfg, spec):
    plant, ctrl, refs = loop(cfg, spec)
    rows = []
    assert plant.step(10, now=0.0)[:2] == (
        False,
        "not paused: pause the loop first, then step it",
    )
    plant.pause(now=0.0)  # before the start: drive 0 is held
    ctrl.plant_paused(True, now=0.0)
    d = exchange(plant, ctrl, ctrl.start(now=0.0), 0.0, rows)
    assert rows == [] and d[0] == 0 and plant.held[0] == 0
    assert plant.step(0, now=0.0)[0] is False
    for first in (0, 100, 200):
        ok, text, k, got = plant.step(100, now=1.0)
        assert ok and k == first and text == f"stepping 100 samples from sample {first}"
        d = answer(plant, ctrl, got, 1.0, rows)
        assert len(rows) == first + 100 and rows[-1][0] == first + 99
        assert plant.next_sample == first + 100 and d[0] == first + 100  # held again
        for t in (2.0, 30.0):
            assert plant.poll(now=t) is None and ctrl.poll(now=t) is None
    # two steps granted before the loop takes them add up; the grant is cut at the scan's end
    n = len(refs.t)
    ok, _, k, got = plant.step(5, now=3.0)
    assert ok and k == 300 and got[0][0] == 300
    ok, text, k, none = plant.step(10 * n, now=3.0)
    assert ok and k == 305 and f"cut from {10 * n}" in text and none is None
    d = answer(plant, ctrl, got, 3.0, rows)
    assert plant.finished and len(rows) == n
    assert plant.step(1, now=4.0)[0] is False and plant.pause(now=4.0)[0] is False
    assert np.array_equal(np.array(rows), offline_rows(cfg, spec, refs))
    assert plant.counters.timeouts == 0 and not plant.faults and not ctrl.faults


def test_while_stepping_the_plant_keeps_its_timeout(cfg, spec):
    """Steps granted and no drive coming: the loop is meant to move, so the plant drives zero
    after its timeout as when playing (docs/faults.md)."""
    plant, ctrl, _ = loop(cfg, spec)
    plant.pause(now=0.0)
    rows = []
    exchange(plant, ctrl, ctrl.start(now=0.0), 0.0, rows)
    plant.step(3, now=0.0)  # the held drive 0 is stepped with at once
    assert plant.poll(now=0.5) == plant.last_measurement  # retransmission, the loop moves
    assert plant.poll(now=1.6)[0] == 1 and plant.counters.timeouts == 1


def test_a_controller_fault_raised_before_it_heard_of_the_pause_ends(cfg, spec):
    plant, ctrl, _ = loop(cfg, spec)
    plant.pause(now=0.0)
    d = exchange(plant, ctrl, ctrl.start(now=0.0), 0.0, [])
    assert d[0] == 0 and plant.held is not None
    assert ctrl.poll(now=1.5) == d  # a resend: the controller has not heard of the pause yet
    assert ctrl.faults == ["plant not answering"]
    ctrl.plant_paused(True, now=1.6)
    assert ctrl.faults == [] and any("not a stall" in e for e in ctrl.events)
    assert ctrl.poll(now=9.0) is None and ctrl.faults == []


def test_reset_starts_again_at_sample_0_from_rest(cfg, spec):
    """Reset in the middle of a run, paused and playing: the samples from the reset on are those
    of a fresh offline run, bit for bit; messages of the run before are rejected by index."""
    plant, ctrl, refs = loop(cfg, spec)
    want = offline_rows(cfg, spec, refs)
    rows = []
    t = 0.0
    d = ctrl.start(now=t)
    for _ in range(400):
        m = plant.on_drive(d[0], d[1], d[2], now=t)
        d = ctrl.on_measurement(m[0], m[1], m[2], now=t, dx=m[3], dy=m[4])
    stale_m = m
    plant.pause(now=t)
    assert plant.on_drive(d[0], d[1], d[2], now=t) is None  # drive 400 held
    ok, text = plant.reset(now=t)
    assert ok and text == (
        "reset at sample 400: the scan starts again at sample 0 from rest (paused)"
    )
    assert plant.next_sample == 0 and plant.held is None and plant.paused
    ctrl.reset(now=t)
    # the run before, still on its way: drive 400 and measurement 399 are rejected by index
    assert plant.on_drive(d[0], d[1], d[2], now=t) is None
    assert ctrl.on_measurement(*stale_m[:3], now=t) is None and ctrl.next_drive == 0
    # the generator sends the scan again from its start
    for start in range(0, len(refs.t), BLOCK):
        ctrl.on_reference(
            start,
            refs.r[start : start + BLOCK, 0],
            refs.r[start : start + BLOCK, 1],
            last=start + BLOCK >= len(refs.t),
        )
    d = exchange(plant, ctrl, ctrl.start(now=t), t, rows)
    assert rows == [] and d[0] == 0  # paused at 0: drive 0 held
    got = plant.step(250, now=t)[3]
    d = answer(plant, ctrl, got, t, rows)
    assert np.array_equal(np.array(rows), want[:250])
    # playing: reset again, the loop goes on from 0 at once
    plant.resume(now=t)
    plant.reset(now=t)
    ctrl.reset(now=t)
    assert plant.resets == ctrl.resets == 2
    for start in range(0, len(refs.t), BLOCK):
        ctrl.on_reference(
            start,
            refs.r[start : start + BLOCK, 0],
            refs.r[start : start + BLOCK, 1],
            last=start + BLOCK >= len(refs.t),
        )
    rows = []
    assert exchange(plant, ctrl, ctrl.start(now=t), t, rows) is None and plant.finished
    assert np.array_equal(np.array(rows), want)
    assert not plant.faults and not ctrl.faults and plant.counters.timeouts == 0


def test_a_reset_before_the_start_changes_nothing(cfg, spec):
    plant, ctrl, refs = loop(cfg, spec)
    assert plant.reset(now=0.0)[0] and not plant.started
    assert plant.poll(now=5.0) is None and plant.counters.timeouts == 0  # no timeout before start
    rows = []
    assert exchange(plant, ctrl, ctrl.start(now=0.0), 0.0, rows) is None
    assert np.array_equal(np.array(rows), offline_rows(cfg, spec, refs))
