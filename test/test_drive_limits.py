"""The bounds of run-time parameter changes, without ROS: the peak drive a reference needs (against
the offline simulator), the bound after an amplitude change mid-scan (against the linear loop run
through the switch), and the timing bounds of timeout_s and retransmit_s."""

from dataclasses import replace

import numpy as np
import pytest

from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop import drive_limits as dl
from piezo_scanner.loop.simulator import simulate
from piezo_scanner.scan.reference import ReferenceGenerator
from piezo_scanner.scan.spec import ScanSpec


@pytest.fixture(scope="module", params=["config/voltage.yaml", "config/charge.yaml"])
def cfg(request):
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return InstrumentConfig.load(os.path.join(root, request.param))


@pytest.mark.parametrize(
    "feedforward,controller",
    [
        ("none", "pvpf"),
        ("closed-loop", "pvpf"),
        ("open-loop", "pvpf"),
        ("none", "off"),
        ("closed-loop", "ppf"),
    ],
)
def test_the_peak_drive_is_the_simulators_max_drive(cfg, feedforward, controller):
    spec = ScanSpec(
        duration_s=0.25,
        amplitude=30.0,
        y_amplitude=10.0,
        feedforward=feedforward,
        controller=controller,
    )
    res, _ = simulate(cfg, spec)
    assert res.method == "block"  # inside the linear range, where the bound's model is the loop
    assert dl.peak_drive(cfg, spec) == pytest.approx(float(np.max(np.abs(res.u))), abs=1e-6)


def _through_switch(cfg, old, new, s, n, controller):
    """max |u| from sample s on of the linear loop fed the old reference before s and the new one
    after."""
    a = ReferenceGenerator(cfg, replace(old, controller=controller)).block(0, s)[:2]
    b = ReferenceGenerator(cfg, replace(new, controller=controller)).block(s, n - s)[:2]
    r = np.column_stack([np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1]])])
    return float(np.max(np.abs(dl._loop_u(cfg, controller, new.shift_rad_s, r)[s:])))


@pytest.mark.parametrize(
    "change",
    [
        dict(amplitude=40.0),
        dict(amplitude=150.0),
        dict(y_amplitude=25.0),
        dict(amplitude=20.0, y_amplitude=5.0),
        dict(feedforward="closed-loop"),
    ],
)
def test_the_bound_after_a_change_mid_scan_holds_and_is_close(cfg, change):
    """The bound is never below what the loop does through the switch (with and without the
    controller), and within 25 % of it."""
    old = ScanSpec(duration_s=1.0, amplitude=30.0, y_amplitude=10.0, frame_s=1.0)
    new = replace(old, **change)
    s, n = (
        6123,
        20000,
    )  # mid-period, mid-ramp; the scan goes on past the y ramp's first peak (sample 5000 + ...)
    bound, _ = dl.scan_change_peak(cfg, old, new, s)
    actual = max(_through_switch(cfg, old, new, s, n, c) for c in ("pvpf", "off"))
    assert actual <= bound + 1e-9
    assert bound <= 1.25 * actual


def test_an_amplitude_at_the_rails_is_refused_with_the_peak_and_the_rail(cfg):
    old = ScanSpec(duration_s=1.0e6, frame_s=1.0)
    why = dl.scan_change_refusal(
        cfg, old, replace(old, amplitude=2000.0), 12000, {"scan.amplitude": 2000.0}
    )
    rail, unit, name = dl.command_rail(cfg)
    assert why.startswith("scan.amplitude 2000 refused")
    assert name in why and f"rail {rail:g} {unit}" in why and "peak at" in why
    assert dl.scan_change_refusal(cfg, old, replace(old, amplitude=40.0), 12000) is None
    why_y = dl.scan_change_refusal(cfg, old, replace(old, y_amplitude=1000.0), 12000)
    assert why_y.startswith("scan.y_amplitude 1000 refused")


def test_the_rail_of_the_drive_command(cfg):
    rail, unit, name = dl.command_rail(
        replace(cfg, amp_gain=2.0, amp_rail_V=200.0, charge_C_p=2.42, charge_rail_V=200.0)
    )
    if cfg.drive == "voltage":
        assert (rail, unit, name) == (100.0, "V", "voltage_amplifier.rail_V")
    else:
        assert (rail, unit, name) == (pytest.approx(484.0), "uC", "charge_amplifier.rail_V")


def test_timeout_and_retransmission_bounds_at_run_time():
    now = {"timeout_s": 1.0, "retransmit_s": 0.25}
    why = dl.timing_refusal(now, {"timeout_s": 0.001})
    assert why.startswith("timeout_s: 0.001 refused") and "[0.5, 3600] s" in why
    assert dl.timing_refusal(now, {"timeout_s": 0.5}) is None
    assert "retransmit_s: 0.6 refused" in dl.timing_refusal(now, {"retransmit_s": 0.6})
    assert "[0.01, 0.5] s" in dl.timing_refusal(now, {"retransmit_s": 0.001})
    # both at once: checked against each other's new value
    assert dl.timing_refusal(now, {"timeout_s": 0.1, "retransmit_s": 0.05}) is None
    assert dl.timing_refusal(now, {"timeout_s": 0.06, "retransmit_s": 0.05}).startswith(
        "retransmit_s"
    )
    assert dl.timing_refusal(
        {"timeout_s": 0.05, "retransmit_s": 0.02}, {"timeout_s": 0.04}
    ).startswith("timeout_s")
