"""`piezo-scanner check-controller`: the rules on known sequences (pure), then the check against
the package's own controller (passes) and against deliberately broken controllers (each fails the
rule it breaks)."""

import math

import pytest

from piezo_scanner.loop.conformance import ControllerCheck

LIMIT = 100.0


def _run(events, samples=5, duplicate_at=2, timeout_s=1.0):
    """events: ('m', k, t) a measurement sent, ('d', k, x, y, sender, t) a drive received."""
    c = ControllerCheck(samples, LIMIT, timeout_s, duplicate_at=duplicate_at)
    for e in events:
        if e[0] == "m":
            c.sent(e[1], e[2])
        else:
            c.drive(*e[1:])
    return {rule: ok for rule, ok, _ in c.verdicts()}, c


def _good(samples=5, dup_copy=False):
    ev, t = [], 0.0
    for k in range(samples):
        ev.append(("d", k, 1.0 * k, 0.0, 7, t))
        if dup_copy and k == 3:
            ev.append(("d", k, 1.0 * k, 0.0, 7, t))  # the duplicate's allowed answer
        ev.append(("m", k, t + 0.001))
        t += 0.01
    return ev


def test_a_correct_sequence_passes_every_rule_and_gives_its_rate():
    v, c = _run(_good())
    assert all(v.values()), v
    assert c.rate_hz() == pytest.approx(4 / 0.04)
    v, _ = _run(_good(dup_copy=True))  # an identical copy answering the duplicate is allowed
    assert all(v.values()), v


@pytest.mark.parametrize(
    "edit, rule",
    [
        (lambda ev: [e for e in ev if not (e[0] == "d" and e[1] == 2)], "in order"),  # skips 2
        (lambda ev: ev[:3] + [("d", 1, 9.0, 0.0, 7, 0.011)] + ev[3:], "once"),  # 1 twice, other
        (lambda ev: ev[:7] + [("d", 3, 3.0, 5.0, 7, 0.031)] + ev[7:], "duplicate"),  # new values
        (
            lambda ev: [("d", 1, math.nan, 0.0, 7, e[5]) if e[:2] == ("d", 1) else e for e in ev],
            "finite, within the rails",
        ),
        (
            lambda ev: [("d", 1, 2 * LIMIT, 0.0, 7, e[5]) if e[:2] == ("d", 1) else e for e in ev],
            "finite, within the rails",
        ),
        (
            lambda ev: [("d", 4, 4.0, 0.0, 8, e[5]) if e[:2] == ("d", 4) else e for e in ev],
            "one sender",
        ),
        (
            lambda ev: [("d", 3, 3.0, 0.0, 7, 5.0) if e[:2] == ("d", 3) else e for e in ev],
            "in time",
        ),
        (lambda ev: [], "starts"),
        # a controller counting measurements: the repeat of measurement 2 answered with a new
        # drive 4, which comes while the checker holds measurement 3 back
        (
            lambda ev: (
                ev[:7] + [("d", 4, 4.0, 0.0, 7, 0.031)] + [e for e in ev[7:] if e[:2] != ("d", 4)]
            ),
            "duplicate",
        ),
    ],
)
def test_each_broken_sequence_fails_its_rule(edit, rule):
    v, _ = _run(edit(_good()))
    assert v[rule] is False, v


# --- through the graph
# --------------------------------------------------------------------------------------


def broken_controller(ctx, how, at=300):
    """A raw controller node that answers measurement k with drive k + 1 of a constant 0.1 V, and
    breaks one rule at sample ``at`` (``how``: skip, twice, nan), or answers every measurement it
    receives with the next drive of its own count (counter: a duplicate taken for a new one);
    ``how`` None: a correct one."""
    from piezo_scanner_msgs.msg import DriveCommand, Measurement
    from rclpy.node import Node

    from piezo_scanner.loop import wire
    from piezo_scanner.ros.node_interface import SpunNodeDefaults
    from piezo_scanner.ros.qos import SAMPLE_QOS

    class Broken(SpunNodeDefaults, Node):  # the spin loop's interface, its defaults
        def __init__(self):
            super().__init__("broken_controller", context=ctx)
            self.pub = self.create_publisher(DriveCommand, "drive", SAMPLE_QOS)
            self.started = False
            self.sub = self.create_subscription(
                Measurement, "measurement", self.on_measurement, SAMPLE_QOS, raw=True
            )

        def send(self, k, x=0.1):
            self.pub.publish(wire.pack_drive(k, 0, 0, x, 0.0, 0x5EED))

        def on_measurement(self, data):
            k = wire.unpack_measurement(data)[0]
            if how == "counter":  # counts measurements: a duplicate is taken for the next one
                self.count = getattr(self, "count", 0) + 1
                self.send(self.count)
                return
            nxt = k + 2 if (k == at and how == "skip") else k + 1
            self.send(nxt, math.nan if (k == at and how == "nan") else 0.1)
            if k == at and how == "twice":
                self.send(nxt, 0.2)

        def fast_subs(self):
            return [(self.sub, self.on_measurement)]

        def poll(self, now):
            if not self.started and self.pub.get_subscription_count() > 0:
                self.started = True
                self.send(0)

    return Broken()


def _check(node_name, samples=1000):
    from piezo_scanner.ros.check_controller import check_controller

    c = check_controller(node_name, "config/voltage.yaml", samples=samples, wait_s=20)
    return {rule: ok for rule, ok, _ in c.verdicts()}, c


def test_the_packages_controller_passes(ros):
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.pvpf_controller_node import PVPFController

    ctrl = ros.add(
        PVPFController(
            context=ros.ctx, parameter_overrides=[Parameter("cpu_wake_latency_us", value=-1)]
        )
    )
    ros.spin_in_thread([ctrl], should_stop=lambda: ctrl.done).start()
    v, c = _check("pvpf_controller", samples=2000)
    assert all(v.values()), v
    assert len(c.drives) == 2000 and c.rate_hz() > 0


@pytest.mark.parametrize(
    "how, rule",
    [
        (None, None),
        ("skip", "in order"),
        ("twice", "once"),
        ("nan", "finite, within the rails"),
        ("counter", "duplicate"),
    ],
)
def test_a_broken_controller_fails_the_rule_it_breaks(ros, how, rule):
    bad = ros.add(broken_controller(ros.ctx, how))
    ros.spin_in_thread([bad]).start()
    v, _ = _check("broken_controller")
    if rule is None:
        assert all(v.values()), v  # the harness itself passes a correct controller
    else:
        assert v[rule] is False, v


def test_a_controller_node_through_a_scenario_keeps_every_rule_and_gets_its_figures(ros):
    """`check-controller NODE --config SCENARIO`: the emulated plant has the scenario's
    imperfections; each lost measurement is held back and sent again (the rules still hold), and
    the tracking figures are those of the same loop offline."""
    import numpy as np
    from rclpy.parameter import Parameter

    from piezo_scanner.app.scenarios import node_figures
    from piezo_scanner.ros.check_controller import check_controller
    from piezo_scanner.ros.pvpf_controller_node import PVPFController

    ctrl = ros.add(
        PVPFController(
            context=ros.ctx, parameter_overrides=[Parameter("cpu_wake_latency_us", value=-1)]
        )
    )
    ros.spin_in_thread([ctrl], should_stop=lambda: ctrl.done).start()
    config = "config/scenario_dropouts.yaml"
    c = check_controller("pvpf_controller", config, samples=4000, wait_s=20)
    assert all(ok for _, ok, _ in c.verdicts()), c.verdicts()
    assert len(c.lost) > 10  # 1 % of 4000
    fig = node_figures(c, config)
    assert fig["lost_resent"] == len(c.lost)
    assert 0 < fig["e_rms_pct"] < 3.0 and fig["e_max_pct"] >= fig["e_rms_pct"]
    assert node_figures(c, "config/voltage.yaml") is None  # a nominal plant: no figures
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.scan.spec import ScanSpec

    off, _ = simulate(
        InstrumentConfig.load(config), ScanSpec(duration_s=0.2, y_amplitude=5.0), "stepped"
    )
    assert np.array_equal(np.array([c.d_x[k] for k in range(4000)]), off.d[:, 0])
