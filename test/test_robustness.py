"""A stuck start-up, and errors that end in one line (never a
traceback)."""

import os
import signal
import subprocess
import sys
import time

import pytest
from common import Lines, wait_for

from piezo_scanner.ros.domains import claim_domain

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A node process that hangs in C code that keeps the GIL (a self-deadlocked pthread mutex, locked
# through ctypes.PyDLL) when it calls METHOD: in its construction, as a participant stuck on a stale
# Fast DDS shared-memory port file does; in its shutdown, as rclpy's wait_for_all_acked (which holds
# the GIL for its whole wait) or a Fast DDS teardown stuck on a lock would. No Python signal handler
# and no Python thread runs while it waits.
HANG_IN = """
import ctypes, sys
from piezo_scanner.ros import raster_generator_node as m
from piezo_scanner.ros.lifecycle import run_node

def hang(self, *args, **kwargs):
    print("{say}", flush=True)
    libc = ctypes.PyDLL(None)
    mutex = ctypes.create_string_buffer(64)
    libc.pthread_mutex_lock(mutex)
    libc.pthread_mutex_lock(mutex)

m.RasterGenerator.{method} = hang
{extra}run_node(m.RasterGenerator, [sys.argv[0]])
"""
HANGING_NODE = HANG_IN.format(say="building the node", method="__init__", extra="")
STUCK_SHUTDOWN = HANG_IN.format(
    say="finishing", method="finish", extra="m.RasterGenerator.SHUTDOWN_S = 1.0\n"
)


@pytest.fixture
def hanging_node():
    procs = []

    def start(**env):
        p = subprocess.Popen(
            [sys.executable, "-c", HANGING_NODE],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env={**os.environ, **env},
        )
        procs.append(p)
        return p, Lines(p.stdout), Lines(p.stderr)

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_node_stuck_in_its_construction_ends_on_a_signal(hanging_node, sig):
    p, out, _ = hanging_node()
    wait_for(
        lambda: out.has("building the node") or p.poll() is not None, 30, "the node's construction"
    )
    assert p.poll() is None
    t0 = time.monotonic()
    p.send_signal(sig)
    wait_for(lambda: p.poll() is not None, 3.0, f"the stuck node to end on {sig.name}")
    assert time.monotonic() - t0 < 3.0


def test_a_stuck_start_up_times_out_naming_stale_shared_memory_files(hanging_node):
    p, out, err = hanging_node(PIEZO_SCANNER_STARTUP_TIMEOUT_S="2")
    wait_for(lambda: p.poll() is not None, 30, "the start-up time limit")
    wait_for(lambda: err.has("\n") or err.lines, 5, "its message")
    assert p.returncode != 0
    line = [ln for ln in err.lines if "error" in ln]
    assert len(line) == 1, err.text
    assert "not started after 2 s" in line[0] and "/dev/shm" in line[0] and "fastrtps_" in line[0]
    assert "fast_datasharing" in line[0] and "Traceback" not in err.text


def test_a_shutdown_stuck_holding_the_gil_ends_after_the_watchdog_with_the_stacks():
    from piezo_scanner.ros.lifecycle import BACKSTOP_S

    p = subprocess.Popen(
        [sys.executable, "-c", STUCK_SHUTDOWN],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        out, err = Lines(p.stdout), Lines(p.stderr)
        wait_for(lambda: err.has("triangle") or p.poll() is not None, 60, "the node's start")
        assert p.poll() is None, err.text
        p.send_signal(signal.SIGINT)
        wait_for(lambda: out.has("finishing"), 10, "its shutdown")
        t0 = time.monotonic()
        wait_for(lambda: p.poll() is not None, 1.0 + BACKSTOP_S + 10, "the stuck shutdown's end")
        took = time.monotonic() - t0
        wait_for(lambda: err.has("in hang"), 5, "the stacks")
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
    assert p.returncode == 1  # faulthandler's exit: the Python watchdog (SHUTDOWN_S) did not run
    assert 1.0 + BACKSTOP_S - 1 < took < 1.0 + BACKSTOP_S + 10
    assert "Timeout (0:00:06)!" in err.text and "run_node" in err.text


def _node(args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.ros.raster_generator_node", "--ros-args", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        **kw,
    )


@pytest.mark.parametrize("kind", ["missing", "binary", "directory", "not yaml", "not params"])
def test_a_node_given_a_bad_params_file_says_so_in_one_line(tmp_path, kind):
    path = tmp_path / "params.yaml"
    if kind == "binary":
        path.write_bytes(open(sys.executable, "rb").read(400))
    elif kind == "directory":
        path = tmp_path
    elif kind == "not yaml":
        path.write_text("a: [1, 2\n")
    elif kind == "not params":
        path.write_text("x: 1\n")
    r = _node(["--params-file", str(path)])
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "parameter '--params-file'" in errors[0], r.stderr


# --- item 10: the README's promises
# ---------------------------------------------------------------------------


def cli(*args, cwd=ROOT, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )


def one_line(r, code=2, *needles):
    """The command failed with ``code`` and one error line holding every needle, and no
    traceback."""
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    # (a node process of `run --processes` may say why it ended, before the run's own line)
    errors = [
        ln for ln in r.stderr.splitlines() if "error:" in ln and not ln.startswith("recorder: ")
    ]
    assert len(errors) == 1, r.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short offline recording (.mcap), and a multisine one for identify."""
    d = tmp_path_factory.mktemp("rec")
    scan, ms = d / "scan.mcap", d / "ms.mcap"
    assert cli("simulate", "--duration", "0.1", "--out", scan).returncode == 0
    assert (
        cli("simulate", "--waveform", "multisine", "--duration", "0.5", "--out", ms).returncode == 0
    )
    return scan, ms


def _mount(path, options: str) -> bool:
    path.mkdir(exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True
    )
    return r.returncode == 0


@pytest.fixture(scope="module")
def filesystems(tmp_path_factory):
    """A read-only file system and a full one (64 KiB tmpfs, filled), mounted for the test (root
    only)."""
    if (
        os.geteuid() != 0
        or not os.path.exists("/bin/mount")
        and not os.path.exists("/usr/bin/mount")
    ):
        pytest.skip("mounting a tmpfs needs root")
    d = tmp_path_factory.mktemp("fs")
    ro, full = d / "ro", d / "full"
    mounted = []
    try:
        for path, options in ((ro, "ro,size=64k"), (full, "size=64k")):
            if not _mount(path, options):
                pytest.skip("mount -t tmpfs is not allowed here")
            mounted.append(path)
        yield ro, full
    finally:
        for path in mounted:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _fill(full):
    """The full file system with about 1 KiB left, whatever the last test left on it."""
    for e in os.scandir(full):
        if e.is_dir():
            import shutil

            shutil.rmtree(e.path)
        else:
            os.unlink(e.path)
    with open(full / "fill", "wb") as fh:
        try:
            fh.write(b"\0" * (63 * 1024))
        except OSError:
            pass


@pytest.mark.parametrize(
    "command",
    [
        "simulate --out {d}/a.mcap",
        "simulate --out {d}/a.npz",
        "simulate --plot {d}/a.png",
        "run --quiet --duration 0.3 --out {d}/a.mcap",
        "run --processes --quiet --duration 0.3 --out {d}/a.mcap",
        "plot {scan} --out {d}/plots",
        "identify {ms} --save {d}/fit.json",
    ],
)
@pytest.mark.parametrize("fs", ["read-only", "full"])
def test_an_output_that_cannot_be_written_is_one_line(filesystems, recording, command, fs):
    ro, full = filesystems
    d = ro if fs == "read-only" else full
    if fs == "full":
        _fill(full)
    scan, ms = recording
    args = command.format(d=d, scan=scan, ms=ms).split()
    if args[0] == "simulate":
        args += ["--duration", "0.2"]
    r = cli(*args)
    if (
        "--processes" in args and fs == "full"
    ):  # the recorder process says why, and run that it ended
        one_line(r, 2, "node recorder exited with code 2")
        line = [ln for ln in r.stderr.splitlines() if ln.startswith("recorder: error:")][0]
    else:
        line = one_line(r, 2)
    assert "cannot write" in line
    if fs == "read-only":
        assert "not writable" in line
    else:
        assert "No space left on device" in line
        # nothing cut short is left behind (only the filler)
        left = [os.path.join(p, f) for p, _, fs_ in os.walk(full) for f in fs_ if f != "fill"]
        assert left == [], left


def test_replay_of_a_non_ros_mcap_is_one_line(tmp_path):
    import json

    from mcap.writer import Writer

    path = tmp_path / "points.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="Point", encoding="jsonschema", data=b'{"type": "object"}')
        cid = w.register_channel(topic="/points", message_encoding="json", schema_id=sid)
        for i in range(5):
            w.add_message(
                channel_id=cid, log_time=i, publish_time=i, data=json.dumps({"x": i}).encode()
            )
        w.finish()
    one_line(cli("replay", path, timeout=120), 2, "/points", "json", "not ROS 2 CDR")


@pytest.mark.parametrize("kind", ["text", "empty", "cut short"])
@pytest.mark.parametrize("command", ["analyze", "plot", "identify"])
def test_a_file_that_is_not_mcap_or_is_cut_short_says_so(tmp_path, recording, kind, command):
    scan, _ = recording
    path = tmp_path / "bad.mcap"
    if kind == "text":
        path.write_text("drive,measurement\n1,2\n")
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        path.write_bytes(scan.read_bytes()[:3000])  # in its first chunk
    args = [command, path] + (["--out", tmp_path / "plots"] if command == "plot" else [])
    needle = {"text": "is not an MCAP file", "empty": "is empty", "cut short": "is cut short"}[kind]
    line = one_line(cli(*args), 2, needle)
    assert "holds no drive and measurement samples" not in line


def test_a_damaged_mcap_says_so(tmp_path, recording):
    from mcap.reader import make_reader

    scan, _ = recording
    with open(scan, "rb") as fh:
        first = make_reader(fh).get_summary().chunk_indexes[0]
    data = bytearray(scan.read_bytes())
    a = first.chunk_start_offset + 40  # inside the first chunk's compressed records
    data[a : a + 3900] = b"\xff" * 3900  # with the summary and footer intact
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    one_line(cli("analyze", path), 2, str(path))


@pytest.mark.parametrize("how", ["--plot", "automatic"])
def test_a_plot_is_not_overwritten_without_force(tmp_path, how):
    png = tmp_path / "scan.png"
    png.write_bytes(b"an earlier plot")
    if how == "--plot":
        args = ["simulate", "--duration", "0.05", "--plot", png]
    else:  # run writes scan.png next to --out scan.npz
        args = ["run", "--quiet", "--duration", "0.05", "--out", tmp_path / "scan.npz"]
    one_line(cli(*args), 2, "'--plot'", "exists", "--force")
    assert png.read_bytes() == b"an earlier plot"
    assert not (tmp_path / "scan.npz").exists()
    r = cli(*args, "--force")
    assert r.returncode == 0, r.stderr
    assert png.read_bytes().startswith(b"\x89PNG")


def _config(tmp_path, edit):
    text = open(os.path.join(ROOT, "config", "voltage.yaml")).read()
    path = tmp_path / "edited.yaml"
    path.write_text(edit(text))
    return path


def test_simulate_refuses_a_string_for_a_bool(tmp_path):
    path = _config(
        tmp_path, lambda t: t.replace("controller:\n", "controller:\n      enabled: \"false\"\n", 1)
    )
    one_line(
        cli("simulate", "--config", path, "--duration", "0.05"),
        2,
        "'controller.enabled'",
        "'false'",
        "bool",
    )


def test_simulate_refuses_an_unknown_key_naming_it(tmp_path):
    path = _config(
        tmp_path, lambda t: t.replace("loop_rate_hz:", "loop_rate_hzz: 1\n    loop_rate_hz:", 1)
    )
    one_line(
        cli("simulate", "--config", path, "--duration", "0.05"),
        2,
        "'loop_rate_hzz'",
        "unknown",
        "loop_rate_hz'?",
    )


@pytest.mark.parametrize(
    "args, option",
    [
        (["design", "--shift", "1e9"], "'--shift'"),
        (["simulate", "--shift", "1e5", "--duration", "0.05"], "'--shift'"),
    ],
)
def test_an_unstable_design_is_refused_unless_asked_for(args, option):
    line = one_line(cli(*args), 2, option, "unstable", "max |z|", "real part", "--allow-unstable")
    assert "1.29" in line or "1.31" in line  # the sampled loop's max |z|
    r = cli(*args, "--allow-unstable")
    assert r.returncode == 0, r.stderr
    assert (
        cli(*args[:1], *(["--duration", "0.05"] if args[0] == "simulate" else [])).returncode == 0
    )


def test_replay_waits_for_a_listener_says_so_and_gives_up_in_one_line(tmp_path):
    """No subscriber at all: `replay` publishes nothing, logs what it waits for, and after
    --wait-timeout ends in one line naming --wait-for (exit 2)."""
    bag = os.path.join(ROOT, "bags", "open_loop_sweep.mcap")
    env = dict(os.environ, ROS_DOMAIN_ID=str(claim_domain()))  # a domain of its own
    r = subprocess.run(
        [sys.executable, "-m", "piezo_scanner.app.cli", "replay", bag, "--wait-timeout", "3"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env=env,
    )
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "waiting for 1 subscriber(s) on every replayed topic" in r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("piezo-scanner replay: error:")]
    assert len(errors) == 1 and "'--wait-for'" in errors[0], r.stderr
    assert "Traceback" not in r.stderr and "replayed" not in r.stdout


@pytest.mark.parametrize(
    "args, name",
    [(["--wait-for", "-1"], "--wait-for"), (["--wait-timeout", "nan"], "--wait-timeout")],
)
def test_replay_refuses_bad_waits(args, name):
    bag = os.path.join(ROOT, "bags", "open_loop_sweep.mcap")
    one_line(cli("replay", bag, *args), 2, f"'{name}'")
