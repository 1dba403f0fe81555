"""A scenario file (a params file with an inject section) reproduces its recording bit for bit:
offline, through the graph composed in one process, and one process per node."""

import os

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from piezo_scanner.instrument.instrument import InstrumentConfig  # noqa: E402
from piezo_scanner.loop.simulator import ClosedLoop, simulate  # noqa: E402
from piezo_scanner.recordings.read import load  # noqa: E402
from piezo_scanner.ros.composed import run_composed  # noqa: E402
from piezo_scanner.ros.processes import run_processes
from piezo_scanner.scan.reference import make_references  # noqa: E402
from piezo_scanner.scan.spec import ScanSpec  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENARIOS = ("scenario_noisy_sensor", "scenario_thermal_drift", "scenario_dropouts")


def spec():
    return ScanSpec(duration_s=0.06, controller="pvpf", feedforward="closed-loop", y_amplitude=5.0)


def recorded_lost(path: str) -> list[int]:
    from mcap.reader import make_reader

    from piezo_scanner.loop import wire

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


def test_an_injection_set_while_the_loop_runs_acts_from_a_sample_boundary(ros):
    """`ros2 param set /plant_emulator inject.offset_m 1e-9` mid-scan: the samples are the offline
    run's up to one sample, and from there on the same with the offset, exactly; a bad value and
    the read-only seed are refused with a reason naming them."""
    from common import wait_for
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from test_graph import Graph

    from piezo_scanner.instrument.instrument import Instrument

    voltage = InstrumentConfig.load("voltage")
    n = 100000  # 5 s simulated: the loop still runs through the three parameter calls
    g = Graph(
        ros,
        n,
        plant_params=[Parameter("timeout_s", value=30.0), Parameter("retransmit_s", value=5.0)],
        ctrl_params=[Parameter("retransmit_s", value=5.0)],
    ).start()
    try:
        wait_for(lambda: len(g.samples) > 1000, what="1000 samples")
        cli = AsyncParameterClient(g.tester, "plant_emulator")
        assert cli.wait_for_services(timeout_sec=10)
        res = g.call(cli.set_parameters([Parameter("inject.offset_m", value=1e-9)]))
        assert res.results[0].successful
        bad = g.call(cli.set_parameters([Parameter("inject.dropout_rate", value=0.9)])).results[0]
        assert not bad.successful and "inject.dropout_rate" in bad.reason
        ro = g.call(cli.set_parameters([Parameter("inject.seed", value=5)])).results[0]
        assert not ro.successful and "inject.seed" in ro.reason
        wait_for(lambda: g.plant.done, what="the end of the scan")
    finally:
        g.close()
    got = np.array([s[1:] for s in g.samples])
    spec = ScanSpec(duration_s=n / 20000.0, controller="pvpf")
    refs = make_references(voltage, spec)
    plain = ClosedLoop(voltage, "pvpf").run(refs.r)
    k = int(np.argmax(got[:, 4] != plain[:, 4]))
    assert 1000 < k < n
    assert np.array_equal(got[:k], plain[:k])
    # offline: the same change at sample k
    loop = ClosedLoop(voltage, "pvpf")
    loop.instrument = loop.plant.instrument = Instrument(voltage, injectable=True)
    want = []
    for i, (rx, ry) in enumerate(refs.r.tolist()):
        if i == k:
            loop.instrument.injection.set("inject.offset_m", 1e-9)
        want.append(loop.step(rx, ry))
    assert np.array_equal(got, np.array(want))


def test_injected_noise_has_its_density_in_the_recorded_d_x(tmp_path):
    """The tube at rest (no scan, no controller), 5e-11 m/sqrt(Hz) injected: the Welch PSD of the
    recorded d_x is density^2 within 10 %."""
    from scipy.signal import welch

    s = ScanSpec(duration_s=0.5, amplitude=0.0, frequency_hz=40.0, controller="off")
    s.inject = {"inject.noise_m_per_rtHz": 5e-11, "inject.seed": 2}
    path = str(tmp_path / "noise.mcap")
    run_composed("config/voltage.yaml", s, progress=False, record=path)
    d_x = load(path).measurement[:, 3]
    assert len(d_x) == 10000
    f, p = welch(d_x, fs=20000.0, nperseg=1024)
    band = (f > 100) & (f < 9000)
    assert abs(np.mean(p[band]) / 5e-11**2 - 1) < 0.10
