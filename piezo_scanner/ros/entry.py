"""The console-script entries of the node executables (setup.py's NODE_EXECUTABLES): each sets the
stop signals to their default action before it imports its node's module, which takes a second or
more (rclpy, numpy, scipy). A Ctrl-C or a launch's shutdown while a node is still starting then ends
it at once, as the kernel does, instead of a KeyboardInterrupt traceback from inside an import;
once the module is in, ``lifecycle.node_main`` takes the signals over (StartupGuard, then StopFlag).
This module imports nothing of the package at its top.
"""

import importlib
import signal

MODULES = {
    "plant_emulator": "piezo_scanner.ros.plant_emulator_node",
    "pvpf_controller": "piezo_scanner.ros.pvpf_controller_node",
    "raster_generator": "piezo_scanner.ros.raster_generator_node",
    "recorder": "piezo_scanner.ros.recorder_node",
    "replay": "piezo_scanner.ros.replay_node",
    "live_view": "piezo_scanner.ros.live_view_node",
}


def run(name: str) -> None:
    """Start node ``name`` (a key of MODULES): the signals' defaults first, then its main()."""
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_DFL)
    importlib.import_module(MODULES[name]).main()


def plant_emulator():
    run("plant_emulator")


def pvpf_controller():
    run("pvpf_controller")


def raster_generator():
    run("raster_generator")


def recorder():
    import sys

    from piezo_scanner.ros.early_checks import recorder_refusal

    line = recorder_refusal(sys.argv[1:])
    if line is not None:  # before rclpy and numpy are in: ros2 launch ends at once
        print(f"recorder: error: {line}", file=sys.stderr, flush=True)
        sys.exit(2)
    run("recorder")


def replay():
    run("replay")


def live_view():
    run("live_view")
