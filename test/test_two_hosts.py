"""The lock-step graph across two network hosts on DDS (benchmarks/two_hosts.py): two network
namespaces joined by a veth pair, UDPv4 only, discovery by unicast initial peers. The scan
completes, every sample is recorded with no gap, the samples are the offline simulator's bit for
bit, and the namespaces are removed afterwards. Skipped where ``ip netns`` cannot be used."""

import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _netns_unavailable() -> str | None:
    """Why network namespaces cannot be made here, or None (a probe namespace, removed)."""
    if shutil.which("ip") is None:
        return "the ip command is missing (Debian: apt-get install iproute2)"
    if os.geteuid() != 0:
        return "ip netns needs root"
    name = f"piezo-probe-t{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns not permitted: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def _namespaces() -> str:
    return subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


@pytest.mark.slow
def test_a_scan_across_two_hosts_gives_the_offline_samples_bit_for_bit(tmp_path):
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    tag = f"t{os.getpid()}"
    r = subprocess.run(
        [sys.executable, "-m", "benchmarks.two_hosts", "--duration", "0.25", "--no-one-host"]
        + ["--tag", tag, "--keep", str(tmp_path), "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert f"piezo-a-{tag}" not in _namespaces() and f"piezo-b-{tag}" not in _namespaces()
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["samples"] == res["samples_expected"] == 5000, res
    assert res["complete"] and not res["gaps"], res
    assert res["bit_for_bit"], res
    assert res["rtf_two_hosts"] > 0
