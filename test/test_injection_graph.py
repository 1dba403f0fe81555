"""A scenario file (a params file with an inject section) reproduces its recording bit for bit:
offline, through the graph composed in one process, and one process per node."""

import os

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.instrument.simulator import (  # noqa: E402
    ClosedLoop,
    ScanSpec,
    make_references,
    simulate,
)
from piezo_scanner.recordings.read import load  # noqa: E402
from piezo_scanner.ros.run_graph import run_composed, run_processes  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIOS = ("scenario_noisy_sensor", "scenario_thermal_drift", "scenario_dropouts")


def spec():
    return ScanSpec(duration_s=0.06, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)


def recorded_lost(path: str) -> list[int]:
    from mcap.reader import make_reader

    from piezo_scanner.recordings import cdr as wire

    out = []
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            if channel.topic.endswith("/lost_measurement"):
                out.append(wire.unpack_drive(message.data)[0])
    return sorted(out)


@pytest.mark.parametrize("name", SCENARIOS)
def test_a_scenario_file_reproduces_its_recording_offline_and_through_the_graph(name, tmp_path):
    config = os.path.join(ROOT, "config", f"{name}.yaml")
    cfg = InstrumentConfig.load(config)
    assert cfg.injecting
    path = str(tmp_path / "run.mcap")
    run = run_composed(config, spec(), progress=False, record=path)
    off, _ = simulate(cfg, spec(), "stepped")
    for what in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, what), getattr(off, what)), what
    rec = load(path)
    assert np.array_equal(rec.measurement[:, 1:3], off.V)
    assert np.array_equal(rec.measurement[:, 3:5], off.d)
    assert np.array_equal(rec.drive[:, 1:], off.u)
    # the recording says how the plant was set: its inject.* parameters
    from piezo_scanner.recordings.read import recorded_setup

    again, _, _ = recorded_setup(rec, path)
    assert again.inject == cfg.inject
    # the losses: named in the recording, the samples the offline plant lost
    loop = ClosedLoop(cfg, "pvpf")
    loop.run(make_references(cfg, spec()).r)
    assert recorded_lost(path) == loop.plant.lost
    if name == "scenario_dropouts":
        assert len(loop.plant.lost) > 3
        assert run.statuses["plant_emulator"]["retransmissions"] >= len(loop.plant.lost)


def test_inject_overrides_reach_the_plant_and_the_offline_run():
    """`run --inject` / `simulate --inject`: inject.* over the config's, in the graph as offline."""
    s = spec()
    s.inject = {"inject.delay_samples": 1, "inject.noise_V_per_rtHz": 1e-5, "inject.seed": 4}
    run = run_composed("config/voltage.yaml", s, progress=False)
    cfg = InstrumentConfig.load("voltage", inject=s.inject)
    off, _ = simulate(cfg, s, "stepped")
    plain, _ = simulate(InstrumentConfig.load("voltage"), spec(), "stepped")
    assert np.array_equal(run.result.V, off.V) and np.array_equal(run.result.d, off.d)
    assert not np.array_equal(off.V, plain.V)


def test_a_scenario_through_one_process_per_node_gives_the_offline_samples():
    config = os.path.join(ROOT, "config", "scenario_noisy_sensor.yaml")
    run = run_processes(config, spec(), progress=False, timeout_s=60)
    off, _ = simulate(InstrumentConfig.load(config), spec(), "stepped")
    for what in ("u", "V", "d"):
        assert np.array_equal(getattr(run.result, what), getattr(off, what)), what
