"""Every node of the package has the interface the spin loop and the graph's runs ask of it
(ros/node_interface.py), as attributes of its own or the defaults."""

import importlib

import pytest

from piezo_scanner.ros.node_interface import SpunNode, SpunNodeDefaults

NODES = {
    "plant_emulator_node": "PlantEmulator",
    "pvpf_controller_node": "PVPFController",
    "raster_generator_node": "RasterGenerator",
    "recorder_node": "Recorder",
    "live_view_node": "LiveView",
    "replay_node": "Replay",
}

MEMBERS = ("TAKE_BATCH_S", "SHUTDOWN_S", "spin_wait_s", "side", "sample_out", "done") + (
    "fast_subs",
    "batched_subs",
    "poll",
    "use_intra_process",
)


@pytest.mark.parametrize("module,name", NODES.items())
def test_every_node_class_has_the_interface(module, name):
    cls = getattr(importlib.import_module(f"piezo_scanner.ros.{module}"), name)
    assert issubclass(cls, SpunNodeDefaults)
    for member in MEMBERS:
        assert hasattr(cls, member), member
    for method in ("fast_subs", "batched_subs", "poll", "use_intra_process"):
        assert callable(getattr(cls, method)), method


def test_the_protocol_names_every_member_and_documents_it():
    named = set(SpunNode.__annotations__) | {n for n in vars(SpunNode) if not n.startswith("_")}
    assert named == set(MEMBERS)
    for member in ("done", "fast_subs", "batched_subs", "poll", "use_intra_process"):
        assert getattr(SpunNode, member).__doc__, member


def test_the_defaults_satisfy_the_protocol():
    assert isinstance(SpunNodeDefaults(), SpunNode)
    assert not isinstance(object(), SpunNode)


def test_every_node_built_satisfies_the_protocol(ros, tmp_path):
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.live_view_node import LiveView
    from piezo_scanner.ros.plant_emulator_node import PlantEmulator
    from piezo_scanner.ros.pvpf_controller_node import PVPFController
    from piezo_scanner.ros.raster_generator_node import RasterGenerator
    from piezo_scanner.ros.recorder_node import Recorder
    from piezo_scanner.ros.replay_node import Replay

    ctx = ros.ctx
    nodes = [
        ros.add(PlantEmulator(context=ctx)),
        ros.add(PVPFController(context=ctx)),
        ros.add(RasterGenerator(context=ctx)),
        ros.add(
            Recorder(
                context=ctx, parameter_overrides=[Parameter("output", value=str(tmp_path / "a"))]
            )
        ),
        ros.add(LiveView(context=ctx, parameter_overrides=[Parameter("port", value=0)])),
        ros.add(
            Replay(context=ctx, parameter_overrides=[Parameter("file", value="bags/pvpf.mcap")])
        ),
    ]
    for node in nodes:
        assert isinstance(node, SpunNode), type(node).__name__
    plant, ctrl, gen = nodes[:3]
    assert plant.side is not None and ctrl.side is not None and gen.side is None
