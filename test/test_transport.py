"""The transport between processes (ros/transport.py, docs/protocol.md: transports): the variables
each choice sets, a user's own profile winning, a bad name refused in one line, and a run with
data sharing giving the offline samples bit for bit while its writers share their pools."""

import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from common import start_plant_with

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.ros.transport import (
    PROFILE_ENV,
    QOS_FROM_XML_ENV,
    TRANSPORT_ENV,
    profile_path,
    select_transport,
    transport_in_use,
)

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PARAMS = os.path.join(ROOT, "config", "voltage.yaml")
NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"


def test_each_transport_sets_its_profile_and_back():
    env = {}
    assert select_transport(env=env) == "default"
    assert env == {PROFILE_ENV: profile_path("default"), TRANSPORT_ENV: "default"}
    select_transport("data_sharing", env)
    # without the second variable rmw_fastrtps turns data sharing off for every endpoint
    assert env[PROFILE_ENV] == profile_path("data_sharing") and env[QOS_FROM_XML_ENV] == "1"
    assert transport_in_use(env) == "data_sharing"
    select_transport("default", env)
    assert QOS_FROM_XML_ENV not in env and transport_in_use(env) == "default"
    # the variable chooses when no name is given (a node started by `run --transport`)
    env = {TRANSPORT_ENV: "data_sharing"}
    assert select_transport(env=env) == "data_sharing" and env[QOS_FROM_XML_ENV] == "1"


def test_a_profile_file_of_the_users_own_wins(tmp_path):
    mine = str(tmp_path / "mine.xml")
    env = {PROFILE_ENV: mine, QOS_FROM_XML_ENV: "1"}
    select_transport("data_sharing", env)
    assert env[PROFILE_ENV] == mine and transport_in_use(env) == "user profile"
    select_transport("default", env)
    assert env[PROFILE_ENV] == mine and env[QOS_FROM_XML_ENV] == "1"


@pytest.mark.parametrize("bad", ["shm", "", "DATA_SHARING"])
def test_a_name_that_is_no_transport_is_refused_naming_the_variable(bad):
    env = {TRANSPORT_ENV: bad} if bad else {}
    if not bad:  # unset or empty: the default
        assert select_transport(env=env) == "default"
        return
    with pytest.raises(ConfigError) as e:
        select_transport(env=env)
    assert e.value.name == TRANSPORT_ENV and "default, data_sharing" in str(e.value)


def test_a_node_refuses_to_start_with_a_bad_transport_in_one_line():
    r = start_plant_with(**{TRANSPORT_ENV: "udp"})
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and TRANSPORT_ENV in r.stderr, r.stderr


def _profile(name):
    return {
        e.tag.removeprefix(NS): e for e in ET.parse(profile_path(name)).getroot() if NS in e.tag
    }


def test_the_data_sharing_profile_is_the_default_one_plus_data_sharing():
    base, ds = _profile("default"), _profile("data_sharing")
    # the participant's lease and announcements (why: fastdds_profile.xml) are the same
    assert ET.tostring(base["participant"]) == ET.tostring(ds["participant"])
    beat = ".//{0}times/{0}heartbeatPeriod/{0}nanosec".format(NS)
    assert base["data_writer"].find(beat).text == ds["data_writer"].find(beat).text
    for end in ("data_writer", "data_reader"):
        kind = ds[end].find(".//{0}data_sharing/{0}kind".format(NS))
        assert kind is not None and kind.text == "AUTOMATIC", end
        policy = ds[end].find(f"{NS}historyMemoryPolicy")
        assert policy.text == "PREALLOCATED_WITH_REALLOC", end


@pytest.mark.slow
def test_a_run_by_processes_with_data_sharing_gives_the_offline_samples(tmp_path):
    """`run --processes --transport data_sharing --out`: the writers of the run's processes share
    their pools (Fast DDS's fast_datasharing_* segments in /dev/shm exist while it runs, and no
    process of the suite makes them otherwise), and the recording holds the offline samples bit
    for bit."""
    import threading

    from piezo_scanner.app.cli import build_parser
    from piezo_scanner.app.cli.common import scan_spec
    from piezo_scanner.instrument.instrument import InstrumentConfig
    from piezo_scanner.loop.simulator import simulate
    from piezo_scanner.recordings.read import load

    out = str(tmp_path / "ds.mcap")
    # a namespace of its own (a stale graph of the suite in the root namespace is not its peer);
    # no progress lines, so that a failure's output ends with the nodes' own lines
    args = ["--processes", "--transport", "data_sharing", "--duration", "0.2", "--out", out]
    args += ["--namespace", f"ds{os.getpid()}", "--quiet"]
    run = subprocess.Popen(
        [sys.executable, "-m", "piezo_scanner.app.cli", "run", "--config", PARAMS, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    shared = [0]

    def look_at_the_pools():
        while run.poll() is None:
            names = os.listdir("/dev/shm") if os.path.isdir("/dev/shm") else []
            shared[0] = max(shared[0], sum(n.startswith("fast_datasharing") for n in names))
            time.sleep(0.05)

    looker = threading.Thread(target=look_at_the_pools, daemon=True)
    looker.start()
    try:  # (its output read as it comes: a full pipe would stop the run)
        stdout, stderr = run.communicate(timeout=240)
    finally:
        if run.poll() is None:
            run.kill()
        looker.join(5)
    shared = shared[0]
    assert run.returncode == 0, stdout[-2000:] + stderr[-6000:]
    assert shared >= 2, "no data-sharing pool seen: the profile did not take effect"
    spec = scan_spec(build_parser().parse_args(["run", "--duration", "0.2"]))
    off, _ = simulate(InstrumentConfig.load(PARAMS, perturb=spec.perturb), spec, "stepped")
    rec = load(out)
    assert rec.drive[:, 0].tolist() == list(range(off.u.shape[0]))
    assert np.array_equal(rec.drive[:, 1:], off.u)
    assert np.array_equal(rec.measurement[:, 1:3], off.V)
    assert np.array_equal(rec.measurement[:, 3:5], off.d)
