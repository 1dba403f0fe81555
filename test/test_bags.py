"""The example recordings in bags/: they decode, analyse to what the paper describes, and replay."""

import os

import pytest

from piezo_scanner.recordings.analysis import analyze  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
BAGS = {
    "open_loop": "bags/open_loop.mcap",
    "pvpf": "bags/pvpf.mcap",
    "pvpf_feedforward": "bags/pvpf_feedforward.mcap",
}


@pytest.mark.parametrize("name", sorted(BAGS))
def test_examples_are_small_complete_and_decode(name):
    from common import check_recording

    path = BAGS[name]
    assert os.path.getsize(path) < 2 * 1024 * 1024
    check_recording(path, 5000)


def test_examples_analyse_as_the_paper_says():
    ol, cl, ff = (analyze(BAGS[k]) for k in ("open_loop", "pvpf", "pvpf_feedforward"))
    for m in (ol, cl, ff):
        assert m["gaps"] == {"drive": [], "measurement": []} and m["samples"] == 5000
        assert m["window"]["steady_state"]
    assert ol["harmonics_db"]["h21"] > 25.0  # Fig. 6
    assert ol["harmonics_db"]["h21"] - cl["harmonics_db"]["h21"] >= 15.0  # Fig. 14
    assert max(cl["harmonics_db"].values()) < 10.0
    assert ff["tracking"]["rms_central80_pct"] < 0.1  # Fig. 16


def test_analyze_and_plot_commands(tmp_path):
    import json
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", BAGS["pvpf"], "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    for key in (
        "tracking",
        "harmonics_db",
        "hysteresis_width_pct",
        "saturated_samples",
        "messages",
        "gaps",
        "real_time_factor",
    ):
        assert key in m
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "piezo_scanner.app.cli",
            "plot",
            BAGS["pvpf"],
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["pvpf_dx.png", "pvpf_xy.png"]
    assert all((tmp_path / p).stat().st_size > 10000 for p in pngs)
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", "nope.mcap"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "FILE" in r.stderr and "Traceback" not in r.stderr


def test_offline_simulator_writes_the_same_kind_of_recording(tmp_path):
    """One writer for both: `simulate --out x.mcap` gives a file that decodes two ways and analyses
    to the simulator's own metrics."""
    import json
    import subprocess
    import sys

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = str(tmp_path / "sim.mcap")
    args = [
        sys.executable,
        "-m",
        "piezo_scanner.app.cli",
        "simulate",
        "--controller",
        "pvpf",
        "--feedforward",
        "closed-loop",
        "--duration",
        "0.1",
        "--json",
    ]
    r = subprocess.run(args + ["--out", path], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    sim = json.loads(r.stdout)
    again = subprocess.run(args + ["--out", path], capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "--force" in again.stderr
    m = analyze(path)
    assert m["tracking"] == pytest.approx(sim["tracking"], rel=1e-9)
    assert m["harmonics_db"] == pytest.approx(sim["harmonics_db"], rel=1e-9)
    n = 0
    with open(path, "rb") as fh:
        for _s, _c, _m, decoded in make_reader(
            fh, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            n += 1
    assert n == 2 * 2000 + 2


@pytest.mark.parametrize(
    "name, controller, feedforward",
    [
        ("open_loop", "off", "none"),
        ("pvpf", "pvpf", "none"),
        ("pvpf_feedforward", "pvpf", "closed-loop"),
    ],
)
def test_each_example_analyses_to_the_offline_simulators_figures(name, controller, feedforward):
    """The example bags were made by `run` (the graph) with a +-10 V y ramp: analyze of each gives
    the metrics of the same scan offline, to 1e-6 (the desired path of a controller-off run at the
    open-loop gain)."""
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.scan.spec import ScanSpec

    m = analyze(BAGS[name])
    _, off = simulate(
        InstrumentConfig.load("voltage"),
        ScanSpec(controller=controller, feedforward=feedforward, y_amplitude=10.0),
    )
    for key in ("rms_central80_pct", "peak_pct", "lines"):
        assert m["tracking"][key] == pytest.approx(off["tracking"][key], rel=1e-6), key
    for key in ("h21", "h23"):
        assert m["harmonics_db"][key] == pytest.approx(off["harmonics_db"][key], rel=1e-6), key
