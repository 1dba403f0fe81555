"""The live view: a Foxglove WebSocket client (benchmarks.live_cost.watch, `websockets` with the
SDK's subprotocol) subscribes to every channel while a short scan runs and decodes what it gets;
the decimated rate; one-line refusals of a bad rate_hz and of a port in use; the layout names only
what the live view serves; foxglove is imported only in the ros and app layers."""

import ast
import json
import math
import os
import socket
import subprocess
import sys
import threading

import foxglove  # noqa: F401
import numpy as np
import piezo_scanner_msgs.msg as msgs  # noqa: E402
import pytest
import websockets  # noqa: F401
from common import wait_for  # noqa: E402
from mcap.records import Schema  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402

from benchmarks.live_cost import watch  # noqa: E402
from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop.simulator import simulate  # noqa: E402
from piezo_scanner.recordings.ros2_profile import schema_text  # noqa: E402
from piezo_scanner.ros.live_view_node import DERIVED, LiveView, served_topics  # noqa: E402
from piezo_scanner.ros.parameters import NODE_OVERRIDES, takes  # noqa: E402
from piezo_scanner.ros.run_graph import prepare  # noqa: E402
from piezo_scanner.ros.spin import take_all  # noqa: E402
from piezo_scanner.scan.spec import ScanSpec

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPEC = dict(duration_s=0.2, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)
STEP = 20  # 20 kHz / the default rate_hz 1000 Hz
TYPES = {
    "/drive": msgs.DriveCommand,
    "/measurement": msgs.Measurement,
    "/reference": msgs.ReferenceBlock,
    "/status": msgs.ScannerStatus,
}


def _finite_numbers(value) -> bool:
    if isinstance(value, dict):
        return all(_finite_numbers(v) for v in value.values())
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return not isinstance(value, (list, tuple)) or all(_finite_numbers(v) for v in value)
    return math.isfinite(value)


def test_a_client_gets_every_channel_decoded_at_the_decimated_rate(ros):
    from piezo_scanner.ros.plant_emulator_node import PlantEmulator
    from piezo_scanner.ros.pvpf_controller_node import PVPFController
    from piezo_scanner.ros.raster_generator_node import RasterGenerator
    from piezo_scanner.ros.spin import spin_nodes

    ctx = ros.ctx
    every = ["drive", "measurement", "reference", "status"]
    live = ros.add(
        LiveView(
            context=ctx,
            parameter_overrides=[
                Parameter("port", value=0),
                Parameter("serve_topics", value=every),
            ],
        )
    )
    live.take_in_batches = True  # as composed with the loop (`run --live`)
    got, heard = {}, {}
    client = threading.Thread(
        target=lambda: got.update(watch(live.url, seconds=60.0, counts=heard)), daemon=True
    )
    client.start()
    channels = list(live.channels.values()) + list(live.derived.values())
    wait_for(lambda: all(c.has_sinks() for c in channels), 20, "the client's subscriptions")
    _, n, ov = prepare("config/voltage.yaml", ScanSpec(**SPEC))
    ov["min_subscribers"] = 2  # the peer and the live view (drive and measurement)

    def params(node):
        return [Parameter(k, value=v) for k, v in ov.items() if takes(k, NODE_OVERRIDES[node])]

    loop_ov = [Parameter("cpu_wake_latency_us", value=-1)]
    plant = ros.add(
        PlantEmulator(context=ctx, parameter_overrides=params("plant_emulator") + loop_ov)
    )
    ctrl = ros.add(
        PVPFController(context=ctx, parameter_overrides=params("pvpf_controller") + loop_ov)
    )
    gen = ros.add(RasterGenerator(context=ctx, parameter_overrides=params("raster_generator")))
    spin_nodes([plant, ctrl, gen, live], ctx, should_stop=lambda: plant.done)
    for sub, handler in live.subs:  # what the loop's last turns left queued
        take_all(sub, handler)
    # what the server sent has reached the client before the server stops (a message still on
    # its way when the connection ends is not the server's to count)
    wait_for(
        lambda: all(heard.get("/" + t, 0) >= n for t, n in live.served.items()),
        20,
        "the client to hear every message served",
        detail=lambda: f"served {live.served}, heard {heard}",
    )
    served = live.finish()  # the server stops: the client's connection ends
    client.join(30)
    assert not client.is_alive()

    assert sorted(got["channels"]) == sorted(served_topics(every))
    off, _ = simulate(InstrumentConfig.load("voltage"), ScanSpec(**SPEC), "stepped")
    for topic, ch in got["channels"].items():
        payloads = [p for _, p in got["messages"].get(topic, [])]
        assert payloads, f"no message on {topic}"
        if topic in DERIVED:
            assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
            assert json.loads(ch["schema"]) == DERIVED[topic]
            for p in payloads:
                m = json.loads(p)
                assert set(m) == set(DERIVED[topic]["properties"]), topic
                assert _finite_numbers(m), (topic, m)
            continue
        # CDR: the recorder's schema text; decoded by mcap_ros2 and by rclpy into the type named
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg"
        assert ch["schema"] == schema_text(ch["schemaName"])
        cls = TYPES[topic]
        assert ch["schemaName"] == f"piezo_scanner_msgs/msg/{cls.__name__}"
        decode = DecoderFactory().decoder_for(
            "cdr",
            Schema(id=1, name=ch["schemaName"], encoding="ros2msg", data=ch["schema"].encode()),
        )
        for p in payloads:
            ours, theirs = deserialize_message(p, cls), decode(p)
            if hasattr(ours, "sample"):
                assert ours.sample == theirs.sample
        assert len(payloads) == served[topic.strip("/")]

    # every STEP-th sample in simulated time, none missing, with the offline simulator's values
    for topic in ("/measurement", "/drive"):
        ks = [deserialize_message(p, TYPES[topic]).sample for _, p in got["messages"][topic]]
        assert ks == list(range(0, n, STEP)), topic
    err = [json.loads(p) for _, p in got["messages"]["/live/tracking_error"]]
    k = np.array([m["sample"] for m in err])
    assert np.array_equal(k, np.arange(0, n, STEP))
    assert np.array_equal([m["d_x_m"] for m in err], off.d[k, 0])
    assert np.array_equal([m["desired_d_x_m"] for m in err], off.desired_dx_m[k])
    e = off.d[k, 0] - off.desired_dx_m[k]
    assert np.array_equal([m["error_m"] for m in err], e)
    xy = [json.loads(p) for _, p in got["messages"]["/live/xy"]]
    assert np.array_equal([[m["d_x_m"], m["d_y_m"]] for m in xy], off.d[k])
    last = json.loads(got["messages"]["/live/rms_error"][-1][1])
    w = last["window_samples"]
    assert w == round(0.025 * 1000) and last["window_s"] == pytest.approx(0.025)
    assert last["rms_error_m"] == pytest.approx(np.sqrt(np.mean(e[-w:] ** 2)), rel=1e-9)


def test_run_composed_serves_and_prints_where_to_connect(capfd):
    from piezo_scanner.ros.composed import run_composed

    # log_level info: the line is an INFO log, and rclpy's log level is the process's (an earlier
    # run of this process may have set it to warn)
    run = run_composed(
        "config/voltage.yaml",
        ScanSpec(**dict(SPEC, duration_s=0.05)),
        progress=False,
        live_port=0,
        log_level="info",
    )
    n = run.metrics["samples"]
    assert n == 1000
    served = run.statuses["live_view"]
    assert set(served) == {"measurement", "reference", "status"}  # drive only on request
    assert served["measurement"] == n // STEP and served["reference"] == 1 and served["status"] > 0
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if "live view: ws://127.0.0.1:" in ln]
    assert len(lines) == 1 and "foxglove_layout.json" in lines[0], err


def test_the_parameters_have_descriptions_and_ranges():
    from piezo_scanner.ros.parameters import LIVE_VIEW_DEFAULTS, OTHER_NODE_PARAMS, SPECS

    for name, value in LIVE_VIEW_DEFAULTS.items():
        p = SPECS[name]
        assert p.description and p.read_only and name in OTHER_NODE_PARAMS, name
        if isinstance(value, (int, float)):
            assert p.low <= value <= p.high, name
    assert served_topics() == [
        "/measurement",
        "/reference",
        "/status",
        "/live/tracking_error",
        "/live/xy",
        "/live/rms_error",
        "/live/loop_state",
    ]


def _refusal(args: list[str]) -> tuple[int, str]:
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.ros.live_view_node", "--ros-args", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    return r.returncode, r.stderr


@pytest.mark.parametrize("rate", ["3000.0", "0.5"])  # does not divide 20 kHz; below the range
def test_a_bad_rate_is_refused_in_one_line(rate):
    code, err = _refusal(["-p", f"rate_hz:={rate}", "-p", "port:=0"])
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert code == 2 and len(lines) == 1 and "parameter 'rate_hz'" in lines[0], err
    assert "Traceback" not in err


def test_a_port_in_use_is_refused_in_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, err = _refusal(["-p", f"port:={port}"])
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert code == 2 and len(lines) == 1 and "parameter 'port'" in lines[0], err
    assert str(port) in lines[0] and "Traceback" not in err


def _layout_refs(node, out):
    """The panel ids of a layout tree (mosaic: a panel id, or direction/first/second)."""
    if isinstance(node, str):
        out.append(node)
    else:
        _layout_refs(node["first"], out)
        _layout_refs(node["second"], out)
    return out


def _fields(topic: str) -> set[str]:
    if topic in DERIVED:
        return set(DERIVED[topic]["properties"])
    return set(TYPES[topic].get_fields_and_field_types())


def test_the_layout_parses_and_names_only_what_the_live_view_serves():
    import foxglove.layouts as fl

    with open(os.path.join(ROOT, "config", "foxglove_layout.json"), encoding="utf-8") as fh:
        layout = json.load(fh)
    assert {"configById", "globalVariables", "userNodes", "layout"} <= set(layout)
    panels = layout["configById"]
    assert sorted(_layout_refs(layout["layout"], [])) == sorted(panels)
    # the keys the app knows (foxglove-sdk's layout types), and the exported panel title
    known = {
        "Plot": set(fl.PlotConfig()._to_dict()) | {"foxglovePanelTitle"},
        "RawMessages": set(fl.RawMessagesConfig()._to_dict()) | {"foxglovePanelTitle"},
    }
    series_keys = set(fl.PlotSeries()._to_dict())
    paths = []
    for pid, cfg in panels.items():
        kind = pid.split("!")[0]
        assert kind in known and set(cfg) <= known[kind], (pid, set(cfg) - known.get(kind, set()))
        if kind == "Plot":
            for s in cfg["paths"]:
                assert set(s) <= series_keys, (pid, s)
                paths.append(s["value"])
            if cfg["xAxisVal"] == "custom":
                paths.append(cfg["xAxisPath"]["value"])
        else:
            paths.append(cfg["topicPath"])
    served = set(served_topics())
    for path in paths:
        topic, _, rest = path.partition(".") if "{" not in path else path.partition("{")
        assert topic in served, path
        field = rest.split(".")[0] if "{" not in path else rest.split("=")[0]
        assert field in _fields(topic), path
    assert any(p.startswith("/live/xy") for p in paths) and any("/status" in p for p in paths)
    xy = [c for c in panels.values() if c.get("xAxisVal") == "custom"]
    assert xy and xy[0]["xAxisPath"]["value"] == "/live/xy.d_x_m"


def test_foxglove_is_imported_only_in_the_ros_and_app_layers():
    pkg = os.path.join(ROOT, "piezo_scanner")
    bad = []
    for layer in sorted(os.listdir(pkg)):
        d = os.path.join(pkg, layer)
        if not os.path.isdir(d) or layer.startswith("__"):
            continue
        for name in sorted(os.listdir(d)):
            if not name.endswith(".py"):
                continue
            path = os.path.join(d, name)
            tree = ast.parse(open(path, encoding="utf-8").read(), path)
            for node in ast.walk(tree):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom)
                    else []
                )
                for mod in names:
                    top = mod.split(".")[0]
                    if top == "foxglove" and layer not in ("ros", "app"):
                        bad.append(f"{path}:{node.lineno}: foxglove in {layer}")
                    if top == "websockets":
                        bad.append(f"{path}:{node.lineno}: websockets (tests and benchmarks only)")
    assert not bad, "\n".join(bad)
