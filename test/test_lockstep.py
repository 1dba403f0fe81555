"""The lock-step protocol as pure logic (no ROS): same samples as the offline loop, and the fault
rules."""

import math

import numpy as np
import pytest

from piezo_scanner.core.controller import LoopController, design_for
from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig
from piezo_scanner.loop import wire
from piezo_scanner.loop.lockstep import ControllerSide, PlantSide
from piezo_scanner.loop.simulator import run_block, run_stepped
from piezo_scanner.scan.reference import make_references
from piezo_scanner.scan.spec import ScanSpec


@pytest.fixture
def cfg():
    return InstrumentConfig.load("voltage")


def sides(cfg):
    plant = PlantSide(Instrument(cfg))
    ctrl = ControllerSide(LoopController(design_for(cfg.axis, "pvpf"), cfg.dt))
    return plant, ctrl


def test_message_exchange_gives_the_offline_samples_bit_for_bit(cfg):
    spec = ScanSpec(duration_s=0.05, feedforward="closed-loop", y_amplitude=5.0)
    refs = make_references(cfg, spec)
    plant, ctrl = sides(cfg)
    for start in range(0, len(refs.t), 256):  # the generator's blocks
        ctrl.refs.add(
            start,
            refs.r[start : start + 256, 0],
            refs.r[start : start + 256, 1],
            last=start + 256 >= len(refs.t),
        )
    drives, meas = [], []
    d = ctrl.start()
    while d is not None:
        drives.append(d)
        # through the wire format, as the nodes do
        d = wire.unpack_drive(wire.pack_drive(d[0], *wire.stamp_of(d[0], cfg.rate_hz), d[1], d[2]))
        m = plant.on_drive(d[0], d[3], d[4])
        meas.append(m)
        d = ctrl.on_measurement(m[0], m[1], m[2])
    off = run_stepped(cfg, spec, refs)
    assert len(meas) == len(refs.t)
    assert np.array_equal(np.array(drives)[:, 1:], off.u)
    assert np.array_equal(np.array(meas)[:, 1:3], off.V)
    assert np.array_equal(np.array(meas)[:, 3:5], off.d)
    # and an independent loop: the chain and both axes' laws as one LTI interconnection
    # (instrument.linear.linear_loop, by block products), which shares no code with the sides
    lti = run_block(cfg, spec, refs)
    assert lti is not None and lti.method == "block"
    scale_u, scale_d = np.max(np.abs(lti.u)), np.max(np.abs(lti.d))
    assert np.max(np.abs(np.array(drives)[:, 1:] - lti.u)) <= 1e-9 * scale_u
    assert np.max(np.abs(np.array(meas)[:, 3:5] - lti.d)) <= 1e-9 * scale_d


def test_bad_messages_never_reach_the_physics(cfg):
    plant, _ = sides(cfg)
    assert plant.on_drive(0, 1.0, 0.0, now=0.0)[0] == 0
    state = list(plant.instrument.x)
    assert plant.on_drive(1, math.nan, 0.0, now=0.0) is None
    assert plant.on_drive(1, 0.0, math.inf, now=0.0) is None
    assert plant.on_drive(5, 1.0, 0.0, now=0.0) is None  # ahead
    # duplicate, after half a retransmission period: the last measurement again, state untouched
    again = plant.on_drive(0, 1.0, 0.0, now=plant.retransmit_s)
    assert again[0] == 0
    assert plant.instrument.x == state and plant.next_sample == 1
    c = plant.counters
    assert (c.rejected_nonfinite, c.rejected_index, c.rejected_duplicate) == (2, 1, 1)


def test_timeout_drives_zero_and_the_loop_resumes(cfg):
    plant, ctrl = sides(cfg)
    # not started: wait for the first drive without a fault
    assert plant.on_timeout(now=0.0) is None
    ctrl.refs.add(0, np.ones(100), np.zeros(100))
    m = plant.on_drive(*ctrl.start(now=0.0), now=0.0)
    d = ctrl.on_measurement(*m[:3], now=0.0)
    # the controller goes quiet: the plant drives zero for sample 1 and flags it
    assert plant.poll(now=0.9) == m  # the last measurement again (retransmission), no fault yet
    assert not plant.faults
    m1 = plant.poll(now=1.1)
    assert m1[0] == 1 and plant.counters.timeouts == 1 and plant.faults
    ref = Instrument(cfg)
    ref.step(1.0, 0.0)
    assert m1[1:] == ref.step(0.0, 0.0)
    # the drive for sample 1 arrives late: a duplicate now; the new measurement 1 gets drive 2
    assert plant.on_drive(*d, now=1.3) == m1
    d2 = ctrl.on_measurement(*m1[:3], now=1.3)
    assert d2[0] == 2
    m2 = plant.on_drive(*d2, now=1.3)
    assert m2[0] == 2 and not plant.faults  # resumed: the fault clears


def test_retransmission_rules(cfg):
    plant, ctrl = sides(cfg)
    ctrl.refs.add(0, np.ones(100), np.zeros(100))
    d0 = ctrl.start(now=0.0)
    m0 = plant.on_drive(*d0, now=0.0)
    d1 = ctrl.on_measurement(*m0[:3], now=0.0)
    # a copy of m0 that crossed d1 on its way is not answered
    assert ctrl.on_measurement(*m0[:3], now=0.01) is None
    # the plant did not get d1 and sends m0 again: the controller sends d1 again, state unchanged
    assert plant.poll(now=0.3) == m0
    assert ctrl.on_measurement(*m0[:3], now=0.3) == d1
    assert ctrl.counters.retransmissions == 1
    assert (
        ctrl.on_measurement(*m0[:3], now=0.31) is None
    )  # at most once per half retransmission period
    # the controller did not get m0 and sends d0 again: the plant sends m0 again
    assert plant.on_drive(*d0, now=0.6) == m0


def test_controller_switch_takes_effect_at_a_sample_boundary(cfg):
    plant, ctrl = sides(cfg)
    ctrl.controller.set_enabled(False)
    ctrl.refs.add(0, np.ones(200), np.zeros(200), last=True)
    d = ctrl.start()
    out = []
    while d is not None:
        m = plant.on_drive(*d)
        out.append(d)
        if m[0] == 99:
            ctrl.request_enabled(True)
        d = ctrl.on_measurement(*m[:3])
    assert ctrl.switch_sample == 100 and len(out) == 200
    u = np.array(out)[:, 1]
    assert np.all(u[:101] == 1.0)  # off: u = r; on from sample 100 with a zero state: z[100] = 0
    assert np.any(u[101:] != 1.0)


def test_cdr_layout_matches_rclpy():
    import piezo_scanner_msgs.msg as msgs
    import rclpy.serialization as rclpy_ser

    sender = 0xF00DFACE12345678
    d = msgs.DriveCommand(sample=123456789, x_plus=1.25, y_plus=-3.5, sender_id=sender)
    d.stamp.sec, d.stamp.nanosec = 6172, 339450000
    assert rclpy_ser.serialize_message(d) == wire.pack_drive(
        123456789, 6172, 339450000, 1.25, -3.5, sender
    )
    assert wire.unpack_drive(rclpy_ser.serialize_message(d)) == (
        123456789,
        6172,
        339450000,
        1.25,
        -3.5,
        sender,
    )
    m = msgs.Measurement(
        sample=7, v_x_minus=0.1, v_y_minus=-0.2, d_x=1e-6, d_y=-2e-9, sender_id=(1 << 64) - 1
    )
    assert rclpy_ser.serialize_message(m) == wire.pack_measurement(
        7, 0, 0, 0.1, -0.2, 1e-6, -2e-9, (1 << 64) - 1
    )
    assert wire.unpack_measurement(rclpy_ser.serialize_message(m)) == (
        7,
        0,
        0,
        0.1,
        -0.2,
        1e-6,
        -2e-9,
        (1 << 64) - 1,
    )
    m.sender_id = 0
    assert rclpy_ser.serialize_message(m) == wire.pack_measurement(7, 0, 0, 0.1, -0.2, 1e-6, -2e-9)
    assert (
        rclpy_ser.deserialize_message(
            wire.pack_drive(1, 0, 5, 2.0, 3.0, 42), msgs.DriveCommand
        ).sender_id
        == 42
    )
    assert wire.stamp_of(20001, 20000.0) == (1, 50000)


def test_a_message_of_the_layout_without_sender_id_says_so():
    old_drive = wire.pack_drive(1, 0, 0, 1.0, 2.0)[
        :-8
    ]  # the 36 bytes of the layout before sender_id
    old_meas = wire.pack_measurement(1, 0, 0, 1.0, 2.0, 3.0, 4.0)[:-8]
    for unpack, data, kind in (
        (wire.unpack_drive, old_drive, "DriveCommand"),
        (wire.unpack_measurement, old_meas, "Measurement"),
    ):
        with pytest.raises(
            wire.OldLayout,
            match=f"{kind} of {len(data)} bytes: recorded by an older piezo_scanner.*regenerate it",
        ):
            unpack(data)
        with pytest.raises(ValueError, match="bytes, expected"):
            unpack(data + b"\0")
    assert wire.new_sender_id() != 0 and wire.new_sender_id() != wire.new_sender_id()


def test_reference_buffer_gives_the_newest_block_at_or_before_each_sample():
    """Lookups against the rule written out by brute force: the block that starts last at or before
    the sample, None past its end or before the first block, whatever was looked up before (the
    buffer keeps the block of its last lookup) and after a block that starts inside another."""
    from piezo_scanner.loop.reference_buffer import ReferenceBuffer

    buf, blocks = ReferenceBuffer(), {}

    def rule(k):
        starts = [s for s in blocks if s <= k]
        if not starts:
            return None
        s = max(starts)
        x, y = blocks[s]
        return (x[k - s], y[k - s]) if k - s < len(x) else None

    def add(start, n):
        x, y = np.arange(n) + 1000.0 * start, -np.arange(n) - 0.5
        blocks[start] = (x.tolist(), y.tolist())
        buf.add(start, x, y)

    add(100, 50)
    add(300, 50)  # a hole 150..299
    for k in list(range(90, 360)) + [120, 299, 120, 340]:
        assert buf.get(k) == rule(k), k
    add(120, 10)  # starts inside the first: overrides it from 120 on, and ends at 130
    for k in [110, 125, 129, 130, 135, 110, 149, 150, 305, 125]:
        assert buf.get(k) == rule(k), k
    assert buf.get(135) is None and buf.get(110) == (1000.0 * 100 + 10, -10.5)
