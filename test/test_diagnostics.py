"""/diagnostics (diagnostic_msgs/DiagnosticArray) from every node: the level a node's mode and
faults give, and a recorded scan whose file holds every node's diagnostics, decodable by an
independent ROS 2 decoder, with the key values of the status beside them."""

import pytest

from piezo_scanner.ros.diagnostics import level_and_message  # noqa: E402

OK, WARN, ERROR = b"\x00", b"\x01", b"\x02"


@pytest.mark.parametrize(
    "mode, faults, level, start",
    [
        ("running", [], OK, "running"),
        ("finished", [], OK, "finished"),
        ("waiting", [], WARN, "waiting for its peers"),
        ("fault", ["controller not answering since sample 6001"], ERROR, "fault: controller not"),
        ("running", ["3 rejected out of range"], ERROR, "fault: 3 rejected"),
        ("finished", ["ended: controller not answering 6001-6480"], WARN, "finished, after faults"),
        ("fault", [], ERROR, "fault"),
    ],
)
def test_levels_follow_the_mode_and_the_faults(mode, faults, level, start):
    got, text = level_and_message(mode, faults)
    assert got == level and text.startswith(start), (got, text)
    assert all(f in text for f in faults)


def test_a_recorded_scan_holds_every_nodes_diagnostics(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from piezo_scanner.ros.composed import run_composed
    from piezo_scanner.scan.params import ScanSpec

    out = str(tmp_path / "d.mcap")
    spec = ScanSpec(duration_s=0.3, controller="pvpf", y_amplitude=0.0)
    run_composed("config/voltage.yaml", spec, progress=False, record=out)
    n = int(round(spec.duration_s * 20000.0))  # samples of the scan at the loop rate
    seen = {}
    with open(out, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages(topics=["/diagnostics"]):
            assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
            for st in msg.status:
                seen.setdefault(st.name, []).append(st)
    names = {
        f"piezo_scanner: /{x}" for x in ("plant_emulator", "pvpf_controller", "raster_generator")
    }
    assert names <= set(seen), sorted(seen)
    assert "piezo_scanner: /recorder" in seen
    for name in names:
        values = {kv.key: kv.value for kv in seen[name][-1].values}
        assert {"mode", "sample", "faults", "rejected", "duplicates", "real_time_factor"} <= set(
            values
        )
        assert all(st.hardware_id == "piezo_scanner" for st in seen[name])
        assert all(st.level != ERROR for st in seen[name]), [st.message for st in seen[name]]
    plant = {kv.key: kv.value for kv in seen["piezo_scanner: /plant_emulator"][-1].values}
    assert 0 < int(plant["sample"]) <= n - 1
    ctrl = {kv.key: kv.value for kv in seen["piezo_scanner: /pvpf_controller"][-1].values}
    assert ctrl["controller_enabled"] == "True"
