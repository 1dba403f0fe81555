"""Who may change what while a scan runs, with real node processes and a parameter client in this
process: an amplitude that would reach the rails is refused with the reason and the scan goes on
unsaturated; one within the rails is taken from the next block on; a timeout_s of 1 ms is refused.
"""

import pytest
from common import PARAMS, RATE_HZ, ParamSetter, ended_by_themselves, stop_all

from piezo_scanner.ros.processes import start_node_processes  # noqa: E402

pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"), pytest.mark.slow]


def test_run_time_changes_are_bounded():
    n = 60000
    t = ParamSetter()
    procs = {}
    try:
        procs.update(
            start_node_processes(
                PARAMS, {"scan.duration_s": n / RATE_HZ, "min_subscribers": 2}, pin=False
            )
        )
        t.spin_until(lambda: t.newest() >= 4000, 60, "4000 samples", procs)
        # 2000 V: 20,000 samples at the rails before; refused, with the parameter, the peak and the
        # rail
        # an integer, as `ros2 param set ... scan.amplitude 2000` sends it: the node's own check
        # answers, not rclpy's type error
        bad = t.set("raster_generator", "scan.amplitude", 2000)
        assert not bad.successful
        assert (
            bad.reason.startswith("scan.amplitude 2000 refused") and "rail 200 V" in bad.reason
        ), bad.reason
        assert "voltage_amplifier.rail_V" in bad.reason and "peak at" in bad.reason
        bad_y = t.set("raster_generator", "scan.y_amplitude", 500.0)
        assert not bad_y.successful and "scan.y_amplitude 500" in bad_y.reason
        # 1 ms: refused on both loop nodes, naming the parameter and the range it accepts
        for node in ("plant_emulator", "pvpf_controller"):
            tb = t.set(node, "timeout_s", 0.001)
            assert not tb.successful and tb.reason.startswith("timeout_s: 0.001 refused"), tb.reason
            assert "accepted: [0.5, 3600] s" in tb.reason
        assert t.set("plant_emulator", "timeout_s", 2.0).successful  # within the bounds: taken
        # within the rails: taken from the next block on
        published_before = max(t.blocks)
        ok = t.set("raster_generator", "scan.amplitude", 40)
        assert ok.successful, ok.reason
        t.spin_until(lambda: t.newest() >= n - 1, 120, "the end of the scan", procs)
        codes = ended_by_themselves(t, procs, 60)
        assert set(codes.values()) == {0}, codes
        t.spin_until(
            lambda: (
                t.status.get("plant_emulator") is not None
                and t.status["plant_emulator"].mode == "finished"
            ),
            10,
            "the plant's last status",
        )
        assert t.status["plant_emulator"].saturated_samples == 0
        assert t.status["plant_emulator"].timeouts == 0
        starts = sorted(t.blocks)
        amps = [t.blocks[k] for k in starts]
        switch = next(k for k, a in zip(starts, amps) if a > 35.0)
        assert switch > published_before  # a later block, whole: the loop's sample boundary
        assert all(a == pytest.approx(30.0) for k, a in zip(starts, amps) if k < switch)
        assert all(a == pytest.approx(40.0) for k, a in zip(starts, amps) if k >= switch)
        assert sorted(t.meas) == list(range(n))
    finally:
        stop_all(procs)
        t.close()
