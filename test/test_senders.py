"""The sender rule on every topic the loop reads (docs/protocol.md: senders): reference blocks carry
their generator's id, the loop's nodes follow the ids given by the senders.* parameters from the
start, the samples the plant drove zero are part of the loop's record (zero_drive), and `run` keeps
to the loop's own messages, as the reader does."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from common import analyze_as_loaded

from piezo_scanner.loop.lockstep import ControllerSide, PlantSide
from piezo_scanner.loop.reference_wire import reference_block_cdr, unpack_reference_block
from piezo_scanner.recordings.read import applied_drive, loop_generator, runs_of

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PARAMS = os.path.join(ROOT, "config", "voltage.yaml")


def test_a_reference_block_decodes_as_rclpy_serializes_it_and_the_old_layout_as_sender_0():
    from piezo_scanner_msgs.msg import ReferenceBlock
    from rclpy.serialization import deserialize_message, serialize_message

    m = ReferenceBlock(start_sample=3000, rate_hz=20000.0, feedforward="closed-loop", last=True)
    m.x, m.y, m.desired_dx = [1.5, -2.0, 3.25], [0.0, 1.0, 2.0], [1e-6, 2e-6, 3e-6]
    m.sender_id = 0x7FFF_0000_1234_5678
    got = unpack_reference_block(serialize_message(m))
    assert (got.start_sample, got.rate_hz, got.feedforward, got.last, got.sender_id) == (
        3000,
        20000.0,
        "closed-loop",
        True,
        m.sender_id,
    )
    assert got.x.tolist() == [1.5, -2.0, 3.25] and got.desired_dx.tolist() == [1e-6, 2e-6, 3e-6]
    # the package's own packer: rclpy reads its bytes to the same message
    ours = reference_block_cdr(3000, 20000.0, "closed-loop", True, m.x, m.y, m.desired_dx, 77)
    back = deserialize_message(ours, ReferenceBlock)
    assert back.sender_id == 77 and list(back.x) == [1.5, -2.0, 3.25]
    # a block of the layout before sender_id (the bytes end after the sequences): sender 0
    old = reference_block_cdr(0, 20000.0, "none", False, [1.0], [2.0], [3.0])[:-8]
    assert unpack_reference_block(old).sender_id == 0
    for bad in (b"", b"\x00\x00\x00\x00" + ours[4:], ours[:30]):
        with pytest.raises(ValueError, match="ReferenceBlock"):
            unpack_reference_block(bad)


def _controller_side():
    from piezo_scanner.core.controller import LoopController, design_for
    from piezo_scanner.instrument.instrument import InstrumentConfig

    cfg = InstrumentConfig.load(PARAMS)
    return ControllerSide(LoopController(design_for(cfg.axis, "pvpf"), cfg.dt))


def test_a_pinned_generator_is_the_only_one_followed_and_others_are_counted():
    side = _controller_side()
    side.generator.pin(5)
    ones, rogue = np.ones(1000), np.full(1000, 90.0)
    assert not side.on_reference(0, rogue, rogue, last=True, sender=9, now=0.0)
    assert not side.on_reference(0, rogue, rogue, sender=None, now=0.0)  # no id: not the pinned
    assert side.refs.get(0) is None and side.refs.last_sample is None
    assert side.on_reference(0, ones, ones, sender=5, now=100.0)  # however late it comes
    assert not side.on_reference(0, rogue, rogue, sender=9, now=200.0)  # or silent the pinned is
    assert side.refs.get(0) == (1.0, 1.0) and side.counters.rejected_reference == 3
    assert any("another generator" in f for f in side.faults)


def test_an_unpinned_side_follows_the_first_generator_it_hears():
    side = _controller_side()
    ones, rogue = np.ones(1000), np.full(1000, 90.0)
    assert side.on_reference(0, ones, ones, sender=5, now=0.0)
    assert not side.on_reference(0, rogue, rogue, sender=9, now=0.5)
    assert side.refs.get(10) == (1.0, 1.0)


def test_the_plant_rejects_blocks_of_another_generator_for_its_end():
    from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig

    plant = PlantSide(Instrument(InstrumentConfig.load(PARAMS)))
    plant.generator.pin(5)
    assert not plant.on_reference(1000, 1000, True, sender=9, now=0.0)
    assert plant.end is None  # a rogue's 'last' block does not end the scan
    assert plant.on_reference(4000, 1000, True, sender=5, now=0.0) and plant.end == 5000


def test_the_samples_driven_zero_are_listed_and_applied_as_zero():
    from piezo_scanner.instrument.instrument import Instrument, InstrumentConfig

    plant = PlantSide(Instrument(InstrumentConfig.load(PARAMS)), timeout_s=1.0)
    assert plant.on_drive(0, 1.0, 0.0, now=0.0, sender=3) is not None
    assert plant.poll(now=2.0)[0] == 1 and plant.poll(now=3.5)[0] == 2  # two timeouts
    assert plant.on_drive(3, 1.0, 0.0, now=3.6, sender=3)[0] == 3
    assert plant.zero_driven == [1, 2]
    # the record: the plant's zeros replace a late drive and fill a missing one
    drive = np.array([[0, 1.0, 0.0], [1, 18.1, 2.0], [3, 1.0, 0.0]])
    out = applied_drive(drive, np.array([1, 2]))
    assert out.tolist() == [[0, 1.0, 0.0], [1, 0.0, 0.0], [2, 0.0, 0.0], [3, 1.0, 0.0]]
    assert runs_of([1, 2, 3, 7, 9, 10]) == [[1, 3], [7, 7], [9, 10]] and runs_of([]) == []


def test_the_reader_takes_the_generator_the_run_named_else_the_one_with_most_blocks():
    blocks = {1: {0: "a", 1000: "b"}, 2: {0: "c"}}
    assert loop_generator(blocks, {}) == 1
    named = {"piezo_scanner.parameters": {"run_info": {"overrides": {"senders.generator_id": 2}}}}
    assert loop_generator(blocks, named) == 2
    assert loop_generator({}, {}) is None


def test_the_launch_file_gives_every_node_the_same_senders():
    from common import launch_description

    _, entities = launch_description()
    nodes = {
        e.kwargs["executable"]: e.kwargs["parameters"] for e in entities if "executable" in e.kwargs
    }
    ids = set()
    for exe in ("plant_emulator", "pvpf_controller", "raster_generator"):
        given = {k: v for p in nodes[exe] if isinstance(p, dict) for k, v in p.items()}
        mine = {k: v for k, v in given.items() if k.startswith("senders.")}
        assert sorted(mine) == [f"senders.{r}_id" for r in ("controller", "generator", "plant")]
        assert all(0 < v < 2**63 for v in mine.values()), mine
        ids.add(tuple(sorted(mine.items())))
    assert len(ids) == 1  # one set, the same for all three
    rec = {k: v for p in nodes["recorder"] if isinstance(p, dict) for k, v in p.items()}
    assert rec["senders.generator_id"] == dict(next(iter(ids)))["senders.generator_id"]


# --- the graph, with real processes ---------------------------------------------------------------


def _rogue(*kinds):
    p = subprocess.Popen(
        [sys.executable, os.path.join(HERE, "rogue.py"), *kinds],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert p.stdout.readline().startswith("rogue: publishing"), p.stdout.read()
    return p


def _run(args, timeout=240):
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--config", PARAMS, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r, time.monotonic() - t0


def _popen_run(*args, merge_stderr=False):
    """`piezo-scanner run --config voltage ARGS` in a process of its own, its output piped."""
    return subprocess.Popen(
        [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--config", PARAMS, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT if merge_stderr else subprocess.PIPE,
        text=True,
    )


def _node_process(run, module: str) -> int:
    """The pid of the node process of ``run`` whose command line names ``module``."""
    from common import children_of, cmdline

    pids = [p for p in children_of(run.pid) if module in cmdline(p)]
    assert len(pids) == 1, pids
    return pids[0]


def _offline(duration):
    from piezo_scanner.app.cli import build_parser
    from piezo_scanner.app.cli.common import scan_spec
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate

    spec = scan_spec(build_parser().parse_args(["run", "--duration", str(duration)]))
    off, _ = simulate(InstrumentConfig.load(PARAMS, perturb=spec.perturb), spec, "stepped")
    return off


def _analyze(path):
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "analyze", path, "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


FIGURES = ("rms_central80_pct", "peak_pct")


def _last_json(stdout):
    return json.loads([ln for ln in stdout.splitlines() if ln.startswith("{")][-1])


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["composed", "processes"])
def test_rogues_on_every_topic_change_no_sample_and_run_prints_what_analyze_prints(tmp_path, mode):
    """A rogue generator (blocks 3x the scan, one marked last), a rogue driving sample 12 from
    before the loop starts, malformed drives (40 bytes, big-endian), a rogue measuring every
    sample and one sending plausible drives at 2 kHz: the loop's samples are the offline
    simulator's, bit for bit, with no sample driven zero; run's figures are analyze's of its
    recording, which counts the rogue blocks as foreign and the malformed drives as malformed."""
    from piezo_scanner.recordings.read import load

    rogues = [_rogue("reference", "drive", "malformed"), _rogue("measurement", "plausible")]
    try:
        out = str(tmp_path / "scan.mcap")
        extra = ["--processes"] if mode == "processes" else []
        # composed: long enough (1 s or more of wall time) for the run's nodes to discover the
        # rogues and reject them
        seconds = "0.2" if mode == "processes" else "3"
        r, _ = _run([*extra, "--duration", seconds, "--out", out, "--json", "--quiet"])
    finally:
        for p in rogues:
            p.kill()
            p.wait()
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    off = _offline(float(seconds))
    rec = load(out)
    n = off.u.shape[0]
    assert rec.drive[:, 0].tolist() == list(range(n)) and rec.measurement.shape[0] == n
    assert np.array_equal(rec.drive[:, 1:], off.u)
    assert np.array_equal(rec.measurement[:, 1:3], off.V)
    assert np.array_equal(rec.measurement[:, 3:5], off.d)
    assert rec.foreign["reference"] > 0 and rec.foreign["measurement"] > 0
    assert rec.zero_driven.size == 0  # the plausible rogue caused no timeout
    assert rec.malformed["drive"] > 0  # recorded, counted, and no reason to refuse the file
    ran, read = _last_json(r.stdout), _analyze(out)
    for key in FIGURES:
        assert ran["tracking"][key] == read["tracking"][key], key
    assert ran["harmonics_db"] == read["harmonics_db"]
    analyze_as_loaded(out)  # (the rogues' blocks, measurements and malformed drives too)


@pytest.mark.slow
def test_a_stalled_controller_ends_with_its_zero_drives_named_not_a_wait(tmp_path):
    """SIGSTOP of the controller for 3 s during `run --processes --out`: the plant drives zero
    after its 1 s timeout, the run ends by itself within seconds of the scan's end, exit 0, names
    the samples driven zero, and its figures (computed as the samples came) are analyze's; the
    recording's drives of those samples are 0, what the plant applied."""
    from common import Lines, wait_for

    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "stall.mcap")
    # (a run longer than --keep-samples: its figures computed as the samples come)
    run = _popen_run(
        "--processes", "--duration", "1.0", "--out", out, "--json", "--keep-samples", "4096"
    )
    err = Lines(run.stderr)
    try:
        wait_for(
            lambda: any("samples " in ln and " samples 0/" not in ln for ln in err.lines),
            120,
            "the loop's first samples",
        )
        ctrl = _node_process(run, "pvpf_controller")
        os.kill(ctrl, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(ctrl, signal.SIGCONT)
        stdout, _ = run.communicate(timeout=180)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, stdout[-2000:] + "".join(err.lines[-30:])
    ran = _last_json(stdout)
    zero = ran["zero_driven"]
    assert zero and sum(b - a + 1 for a, b in zero) >= 2, zero  # 3 s stopped, 1 s timeout
    assert "driven zero by the plant" in stdout
    rec = load(out)
    assert runs_of(rec.zero_driven) == zero
    k = rec.zero_driven
    assert np.all(rec.drive[np.isin(rec.drive[:, 0], k), 1:] == 0.0)
    assert rec.drive.shape[0] == rec.measurement.shape[0] == 20000
    read = _analyze(out)
    for key in FIGURES:
        assert ran["tracking"][key] == read["tracking"][key], key
    assert analyze_as_loaded(out)["zero_driven"] == zero


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["composed", "processes"])
def test_run_time_changes_give_run_the_figures_and_regimes_of_analyze(tmp_path, mode):
    """The amplitude changed 30 -> 40 -> 150 V while the scan runs (ros2 param set on the
    generator): run measures against the reference the generator sent, and reports the regimes
    analyze finds in its recording, with the same figures."""
    from common import Lines, ParamSetter

    out = str(tmp_path / "changes.mcap")
    extra = ["--processes"] if mode == "processes" else []
    # composed: 5 s or more of wall time
    seconds = "1.5" if mode == "processes" else "12"
    # (longer than --keep-samples: the figures computed as the samples come, in a window that wraps
    # around in the composed run)
    run = _popen_run(
        *extra,
        "--duration",
        seconds,
        "--out",
        out,
        "--json",
        "--keep-samples",
        "4096",
        merge_stderr=True,
    )
    lines = Lines(run.stdout)
    t = ParamSetter()
    try:
        first = 4000 if mode == "processes" else 20000
        t.spin_until(lambda: t.newest() >= first, 120, f"{first} samples")
        assert t.set("raster_generator", "scan.amplitude", 40.0).successful
        t.spin_until(lambda: t.newest() >= 3 * first, 120, f"{3 * first} samples")
        ok = t.set("raster_generator", "scan.amplitude", 150.0)
        assert ok.successful, ok.reason
        # (a reader that stops taking holds a per-process loop back: docs/protocol.md, watchers)
        t.close()
        run.wait(timeout=240)
        lines.join()
    finally:
        if t.ctx.ok():
            t.close()
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, lines.text[-3000:]
    ran, read = _last_json(lines.text), _analyze(out)
    for key in FIGURES:
        assert ran["tracking"][key] == read["tracking"][key], key
    assert len(read["regimes"]) == 3, read["regimes"]
    assert [r["first_sample"] for r in ran["regimes"]] == [
        r["first_sample"] for r in read["regimes"]
    ]
    for a, b in zip(ran["regimes"], read["regimes"]):
        assert a["tracking"] == b["tracking"]
        assert a["changed"] == b["changed"]
    assert "mixes 3 regimes" in lines.text
    assert analyze_as_loaded(out)["regimes"] == read["regimes"]


@pytest.mark.slow
def test_exit_3_counts_what_the_recording_holds(tmp_path):
    """The recorder killed (SIGKILL) mid-scan under `run --processes --out`: run exits 3 and its
    line says how many samples the file holds whole, as the reader counts them, and how many it
    misses: together, the samples the loop ran."""
    import re

    from common import Lines, wait_for

    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "cut.mcap")
    run = _popen_run("--processes", "--duration", "1.0", "--out", out)
    err = Lines(run.stderr)
    try:
        wait_for(
            # past the first chunks (1 MiB each: about 5,000 samples), so the file holds some
            lambda: any(re.search(r"samples (1[2-9]|[2-9]\d)\d{3}/", ln) for ln in err.lines),
            120,
            "12000 samples",
        )
        os.kill(_node_process(run, "recorder_node"), signal.SIGKILL)
        run.wait(timeout=180)
        stdout = run.stdout.read()
    finally:
        if run.poll() is None:
            run.kill()
    err.join()
    assert run.returncode == 3, stdout[-1500:] + err.text[-1500:]
    line = next(ln for ln in err.lines if "holds" in ln and "samples the loop ran" in ln)
    held, ran, missing = map(
        int, re.search(r"holds (\d+) of the (\d+) .*\((\d+) missing", line).groups()
    )
    smp = load(out, recover=True).samples()
    whole = int(np.count_nonzero(np.isfinite(smp.u[:, 0]) & np.isfinite(smp.m[:, 0])))
    assert held == whole and held + missing == ran == 20000, line


@pytest.mark.slow
def test_two_composed_graphs_in_one_namespace_each_give_their_own_samples(tmp_path):
    """Two composed runs at once in the root namespace, at 30 V and 10 V: each follows its own
    senders, gives the offline simulator's samples of its own scan bit for bit, and prints the
    figures analyze gives of its recording (the other graph's messages counted as foreign)."""
    from piezo_scanner.app.cli import build_parser
    from piezo_scanner.app.cli.common import scan_spec
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.read import load

    runs = {}
    for amp in ("30", "10"):
        out = str(tmp_path / f"a{amp}.mcap")
        argv = ["run", "--config", PARAMS, "--duration", "4", "--amplitude", amp]
        runs[amp] = (
            argv,
            out,
            subprocess.Popen(
                [sys.executable, "-m", "piezo_scanner.app.cli", *argv, "--out", out, "--json"],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            ),
        )
    results = {amp: p.communicate(timeout=240) for amp, (_, _, p) in runs.items()}
    for amp, (argv, out, p) in runs.items():
        assert p.returncode == 0, results[amp][1][-2000:]
        spec = scan_spec(build_parser().parse_args(argv))
        off, _ = simulate(InstrumentConfig.load(PARAMS, perturb=spec.perturb), spec, "stepped")
        rec = load(out)
        assert np.array_equal(rec.drive[:, 1:], off.u), amp
        assert np.array_equal(rec.measurement[:, 3:5], off.d), amp
        ran, read = _last_json(results[amp][0]), _analyze(out)
        for key in FIGURES:
            assert ran["tracking"][key] == read["tracking"][key], (amp, key)


@pytest.mark.slow
def test_a_recording_replayed_into_a_running_graph_changes_none_of_its_samples(tmp_path):
    """`piezo-scanner replay --loop` of an example recording (its drives, measurements, reference
    blocks, statuses and /clock, at their recorded pace) into the same namespace while a composed
    run scans: the run follows its own senders and its own plant's clock, gives the offline
    samples bit for bit, and prints analyze's figures of its recording."""
    from piezo_scanner.recordings.read import load

    replay = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "piezo_scanner.app.cli",
            "replay",
            os.path.join(ROOT, "bags", "open_loop.mcap"),
            "--loop",
            "--wait-for",
            "0",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        time.sleep(3.0)  # replaying, discovered
        out = str(tmp_path / "scan.mcap")
        r, _ = _run(["--duration", "3", "--out", out, "--json", "--quiet"])
    finally:
        replay.kill()
        replay.wait()
    assert r.returncode == 0, r.stderr[-3000:]
    off = _offline(3.0)
    rec = load(out)
    assert np.array_equal(rec.drive[:, 1:], off.u) and np.array_equal(
        rec.measurement[:, 3:5], off.d
    )
    assert rec.foreign["drive"] > 0 and rec.foreign["measurement"] > 0  # the replay was heard
    ran, read = _last_json(r.stdout), _analyze(out)
    for key in FIGURES:
        assert ran["tracking"][key] == read["tracking"][key], key


def test_a_second_publisher_is_a_fault_at_once_and_one_of_a_node_not_yet_named_at_the_next_look():
    """peer_faults on a fake graph: the loop's own writer and the watch mirror's are not faults; a
    writer of a named node is, at once; a writer whose node's name has not arrived (rmw's
    _NODE_NAME_UNKNOWN_, as a new process's writer is for a moment) is one from the next look on,
    if it is still unnamed, and never once its name has come."""
    from types import SimpleNamespace as NS

    from piezo_scanner.ros import loop_node

    def info(name, gid):
        return NS(node_name=name, endpoint_gid=[gid])

    class Graph:
        def __init__(self):
            self.writers = []
            self.logged = []

        def count_publishers(self, topic):
            return len(self.writers)

        def get_publishers_info_by_topic(self, topic):
            return list(self.writers)

        def get_logger(self):
            return NS(error=self.logged.append)

    g = Graph()
    ep = [(NS(topic_name="/g/drive"), "drive", "controller")]
    g.writers = [info("pvpf_controller", 1), info(loop_node.MIRROR, 2)]
    assert loop_node.peer_faults(g, ep) == []
    g.writers.append(info(loop_node.UNNAMED, 3))  # a new writer, its node not yet known
    assert loop_node.peer_faults(g, ep) == []
    g.writers[2] = info(loop_node.MIRROR, 3)  # named at the next look: the mirror
    assert loop_node.peer_faults(g, ep) == []
    g.writers.append(info(loop_node.UNNAMED, 4))  # unnamed at two looks: a second writer
    assert loop_node.peer_faults(g, ep) == []
    faults = loop_node.peer_faults(g, ep)
    assert len(faults) == 1 and faults[0].startswith("2 publishers on '/g/drive'"), faults
    g.writers[3] = info("rogue", 4)  # a named one: at once, logged once
    again = loop_node.peer_faults(g, ep, faults)
    assert again == faults and g.logged == faults
