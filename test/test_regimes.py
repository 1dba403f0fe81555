"""The regimes of a recording (recordings/regimes.py) on a synthetic recording whose answer is
known: reference blocks made from one scan up to a chosen block and another after it, a controller
switch in the status, and parameter events whose timing hints are deliberately a block or two
off."""

import numpy as np

from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.recordings.read import Recording
from piezo_scanner.recordings.regimes import find_regimes, initial_parameters, overrides_from_nodes
from piezo_scanner.scan.params import spec_from_params
from piezo_scanner.scan.reference import ReferenceGenerator

BLOCK = 1000


def _recording(ov, changed_at, new, switch_at, n, hint):
    cfg = InstrumentConfig.load("voltage")
    old_spec = spec_from_params(ov)
    new_spec = spec_from_params({**ov, **new})
    new_spec.frame_s, new_spec.controller = old_spec.frame_s, old_spec.controller
    ref = {}
    for k in range(0, n, BLOCK):
        rx, ry, _, d = ReferenceGenerator(cfg, old_spec if k < changed_at else new_spec).block(
            k, BLOCK
        )
        ref[k] = (rx, ry, d)
    status = [
        {"node": "pvpf_controller", "controller_enabled": True, "controller_switch_sample": 0},
        {"node": "plant_emulator", "controller_enabled": False, "controller_switch_sample": 0},
        {
            "node": "pvpf_controller",
            "controller_enabled": False,
            "controller_switch_sample": switch_at,
        },
        {
            "node": "pvpf_controller",
            "controller_enabled": False,
            "controller_switch_sample": switch_at,
        },
    ]
    events = [
        {
            "node": "/raster_generator",
            "changed": new,
            "sample_seen": hint,
            "first_block_after": hint,
        },
        {
            "node": "/pvpf_controller",
            "changed": {"controller.enabled": False},
            "sample_seen": switch_at + 700,
        },
    ]
    meta = {"piezo_scanner.graph": {"parameter_events": events, "node_parameters": {}}}
    empty = np.empty((0, 3))
    return cfg, Recording(empty, np.empty((0, 5)), ref, status, {}, meta)


def test_boundaries_are_the_changed_block_and_the_switch_sample():
    ov = {"scan.amplitude": 30.0, "scan.frequency_hz": 40.0, "scan.feedforward": "closed-loop"}
    n = 20000
    for hint in (7000, 9000, 6000):  # the recorder saw the change a block early or late
        cfg, rec = _recording(ov, 8000, {"scan.amplitude": 20.0}, 13457, n, hint)
        r = find_regimes(rec, cfg, ov, n)
        assert [(x["first_sample"], x["last_sample"]) for x in r] == [
            (0, 7999),
            (8000, 13456),
            (13457, n - 1),
        ], hint
        assert r[0]["changed"] == {}
        assert r[1]["changed"] == {"scan.amplitude": 20.0}
        assert r[2]["changed"] == {"scan.amplitude": 20.0, "controller.enabled": False}
        assert r[2]["started_by"] == "controller off"


def test_nothing_changed_is_one_regime():
    ov = {"scan.amplitude": 30.0}
    cfg, rec = _recording(ov, 10**9, {"scan.amplitude": 30.0}, 0, 5000, 2000)
    rec.status = []
    rec.metadata = {}
    assert find_regimes(rec, cfg, ov, 5000) == [
        {
            "first_sample": 0,
            "last_sample": 4999,
            "overrides": {"controller.enabled": True, "scan.amplitude": 30.0},
            "started_by": "start",
            "changed": {},
        }
    ]


def test_a_change_that_leaves_the_reference_as_it_was_is_no_boundary():
    # the scan "changed" to the values it had: no block differs, so no regime starts
    ov = {"scan.amplitude": 30.0}
    cfg, rec = _recording(ov, 10**9, {"scan.amplitude": 30.0}, 0, 6000, 3000)
    rec.status = []
    events = rec.metadata["piezo_scanner.graph"]["parameter_events"]
    del events[1:]
    assert len(find_regimes(rec, cfg, ov, 6000)) == 1


def test_without_a_controller_status_the_switch_is_placed_by_its_event():
    # no status recorded: the event's sample (the newest the recorder had seen) is the boundary,
    # and the regime says so
    ov = {"scan.amplitude": 30.0}
    cfg, rec = _recording(ov, 10**9, {"scan.amplitude": 30.0}, 2000, 6000, 3000)
    rec.status = []
    r = find_regimes(rec, cfg, ov, 6000)
    assert [x["first_sample"] for x in r] == [0, 2701]
    assert r[1]["started_by"].startswith("controller off (from its parameter event")


def test_start_values_come_from_declarations_over_a_later_snapshot():
    rec = Recording(np.empty((0, 3)), np.empty((0, 5)), {}, [], {})
    rec.metadata = {
        "piezo_scanner.graph": {
            "node_parameters": {
                "/g1/raster_generator": {
                    "declared": {"scan.amplitude": 30.0},
                    "snapshots": [
                        {"parameters": {"scan.amplitude": 20.0, "scan.frequency_hz": 10.0}}
                    ],
                },
                "/g1/pvpf_controller": {
                    "declared": {},
                    "snapshots": [{"parameters": {"controller.enabled": False, "timeout_s": 1.0}}],
                },
                "/g1/plant_emulator": {"declared": {"perturb": 0.95, "plant.G_vv.k1": 1.0}},
            }
        }
    }
    nodes = initial_parameters(rec)
    assert nodes["raster_generator"] == {"scan.amplitude": 30.0, "scan.frequency_hz": 10.0}
    assert overrides_from_nodes(nodes) == {
        "perturb": 0.95,
        "scan.amplitude": 30.0,
        "scan.frequency_hz": 10.0,
        "controller.enabled": False,
    }


def test_the_graph_watch_takes_every_queued_parameter_event_at_once(ros):
    """A recorder started before the nodes hears one event a parameter declared (hundreds); they
    are taken all at once at each poll, not one an executor turn, so that the changes made later in
    the scan are not left in the queue when the recording ends (they were, on a loaded machine)."""
    import time

    from common import wait_for
    from rcl_interfaces.msg import Parameter, ParameterEvent, ParameterValue
    from rclpy.qos import qos_profile_parameter_events

    from piezo_scanner.ros.graph_watch import GraphWatch

    watcher = ros.node("watcher")
    written = []
    watch = GraphWatch(watcher, lambda: 0, written.append)
    pub = ros.node("raster_generator").create_publisher(
        ParameterEvent, "/parameter_events", qos_profile_parameter_events
    )
    wait_for(lambda: pub.get_subscription_count() >= 1, 10, "the watch's subscription")
    n = 600
    for k in range(n):
        e = ParameterEvent(node="/raster_generator")
        value = ParameterValue(type=3, double_value=float(k))  # PARAMETER_DOUBLE
        p = Parameter(name=f"p{k}" if k < n - 1 else "scan.amplitude", value=value)
        (e.changed_parameters if k == n - 1 else e.new_parameters).append(p)
        pub.publish(e)
    wait_for(lambda: watch.drain() == 0 and len(written) >= n, 10, "every event", interval_s=0.05)
    time.sleep(0.2)
    # (the node's own start-up events too: it declares use_sim_time)
    assert watch.drain() == 0 and n <= len(written) <= n + 5
    assert {f"p{k}" for k in range(n - 1)} <= set(watch.declared["/raster_generator"])
    assert [e["changed"] for e in watch.events] == [{"scan.amplitude": float(n - 1)}]


def test_an_injection_changed_while_the_scan_runs_starts_a_regime_at_its_event():
    ov = {"scan.amplitude": 30.0}
    cfg, rec = _recording(ov, 10**9, {"scan.amplitude": 30.0}, 0, 6000, 3000)
    rec.status = []
    events = rec.metadata["piezo_scanner.graph"]["parameter_events"]
    events[1:] = [
        {"node": "/plant_emulator", "changed": {"inject.delay_samples": 2}, "sample_seen": 4100}
    ]
    r = find_regimes(rec, cfg, ov, 6000)
    assert [(x["first_sample"], x["last_sample"]) for x in r] == [(0, 4100), (4101, 5999)]
    assert r[1]["changed"] == {"inject.delay_samples": 2}
    assert r[1]["started_by"].startswith("inject.delay_samples=2 (from the plant's parameter event")
