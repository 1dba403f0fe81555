"""A recorder started on its own, as `ros2 run piezo_scanner recorder` starts it (no params file, no
run description), learns the run from the graph: the nodes' parameters through their parameter
services, and the changes made while the scan runs from /parameter_events. `analyze` then rebuilds
the instrument from them and reports each regime: here the scan's amplitude changed, then the
controller switched off, mid-scan.

The boundaries are checked against the samples themselves: with the controller off, the drive is
the reference exactly (eq. 12 with a zero controller output), and a scan change shows in the
reference blocks' amplitude.
"""

import json
import os
import signal

import numpy as np
import pytest
from common import (
    PARAMS,
    RATE_HZ,
    ParamSetter,
    ended_by_themselves,
    stop_all,
    wait_for,  # noqa: E402
)

from piezo_scanner.core.config import load_params  # noqa: E402
from piezo_scanner.recordings.analysis import analyze  # noqa: E402
from piezo_scanner.recordings.read import load  # noqa: E402
from piezo_scanner.ros.processes import recorder_command, spawn_node, start_node_processes  # noqa: E402

pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"), pytest.mark.slow]


def test_a_recorder_on_its_own_learns_the_run_and_its_regimes(tmp_path):
    n = 40000
    out = str(tmp_path / "learnt.mcap")
    t = ParamSetter()
    procs = {}
    try:
        # the recorder first, with nothing but its output: it must hear the nodes start
        procs["recorder"] = spawn_node(recorder_command({"output": out, "loop_rate_hz": RATE_HZ}))
        wait_for(lambda: t.node.count_subscribers("drive") >= 1, 30, "the recorder's subscription")
        procs.update(
            start_node_processes(
                PARAMS,
                {
                    "scan.duration_s": n / RATE_HZ,
                    "scan.feedforward": "closed-loop",
                    "min_subscribers": 3,
                },
                pin=False,
            )
        )
        t.spin_until(lambda: t.newest() >= 12000, 90, "12000 samples", procs)
        assert t.set("raster_generator", "scan.amplitude", 20.0).successful
        t.spin_until(lambda: t.newest() >= 24000, 90, "24000 samples", procs)
        assert t.set("pvpf_controller", "controller.enabled", False).successful
        t.spin_until(lambda: t.newest() >= n - 1, 120, "the end of the scan", procs)
        loop = {k: p for k, p in procs.items() if k != "recorder"}
        assert set(ended_by_themselves(t, loop, 60).values()) == {0}
        procs["recorder"].send_signal(signal.SIGINT)
        assert procs["recorder"].wait(60) == 0
    finally:
        stop_all(procs)
        t.close()

    rec = load(out)
    graph = rec.metadata["piezo_scanner.graph"]
    nodes = graph["node_parameters"]
    assert {"/plant_emulator", "/pvpf_controller", "/raster_generator"} <= set(nodes)
    file_params = load_params(PARAMS)
    plant = nodes["/plant_emulator"]
    # the snapshot, with the declarations the recorder heard (it may hear only some of them)
    values = {**plant["snapshots"][0]["parameters"], **plant["declared"]}
    for k in ("plant.G_vv.k1", "plant.G_dv.c3", "voltage_amplifier.rail_V", "drive"):
        assert values[k] == file_params[k], k
    assert nodes["/raster_generator"]["snapshots"], "no answer from the parameter services"
    changed = [e["changed"] for e in graph["parameter_events"]]
    assert {"scan.amplitude": 20.0} in changed and {"controller.enabled": False} in changed
    assert rec.counts["/parameter_events"] >= 2  # the events are in the file as a topic, too

    m = analyze(out)
    assert m["parameters_from"].startswith("learnt from the graph")
    regimes = m["regimes"]
    assert [r["started_by"] for r in regimes][0] == "start" and len(regimes) == 3, regimes
    assert "mixes 3 regimes" in m["warning"]
    k_amp, k_off = regimes[1]["first_sample"], regimes[2]["first_sample"]
    assert regimes[1]["changed"] == {"scan.amplitude": 20.0}
    assert regimes[2]["changed"] == {"scan.amplitude": 20.0, "controller.enabled": False}
    # independent of the recorder's metadata: the amplitude of each reference block ...
    starts = sorted(rec.reference)
    peak = {k: float(np.max(np.abs(rec.reference[k][2]))) for k in starts}
    first_small = next(k for k in starts if peak[k] < 0.8 * peak[starts[0]])
    assert k_amp == first_small
    # ... and the drive: the reference itself exactly from the switch on, not the sample before
    smp = rec.samples()
    r_x = rec.reference_samples(0, smp.n)
    assert np.array_equal(smp.u[k_off:, 0], r_x[k_off:])
    assert smp.u[k_off - 1, 0] != r_x[k_off - 1]
    # the damped loop tracks far better than the undamped one with the same input shaping
    rms = [r["tracking"]["rms_central80_pct"] for r in regimes]
    assert rms[2] > 10 * max(rms[0], rms[1]), rms
    # a parameter event decodes with an independent ROS 2 decoder
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(out, "rb") as fh:
        msgs = [
            d
            for _, ch, _, d in make_reader(
                fh, decoder_factories=[DecoderFactory()]
            ).iter_decoded_messages(topics=["/parameter_events"])
        ]
    assert any(p.name == "controller.enabled" for e in msgs for p in e.changed_parameters)
    assert json.loads(json.dumps(m["regimes"]))  # plain JSON
    assert os.path.getsize(out) > 0
