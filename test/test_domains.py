"""Claimed ROS domains: a domain is held by one live process at a time and freed when it ends."""

import os
import subprocess
import sys

from common import start_plant_with

from piezo_scanner.ros.domains import own_domain

CLAIM = "from piezo_scanner.ros.domains import claim_domain as c; print(c({a}, {b}), flush=True)"


def _claim_in_child(first, last, hold=False):
    code = CLAIM.format(a=first, b=last) + ("; import sys; sys.stdin.read()" if hold else "")
    return subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )


def _free_range(width):
    """``width`` consecutive domains outside the suites' range (1-140) that nobody claims now: a
    suite run beside this one may hold some, and this test must not take its neighbours'."""
    for first in range(200, 232 - width + 1):
        probe = [_claim_in_child(d, d, hold=True) for d in range(first, first + width)]
        got = [p.stdout.readline().strip() for p in probe]
        for p in probe:
            p.stdin.close()
            p.wait(timeout=30)
        if all(g.isdigit() for g in got):
            return first, first + width - 1
    raise AssertionError("no free range of domains in 200-231")


def test_two_processes_never_share_a_domain_and_a_claim_ends_with_its_process():
    first, last = _free_range(3)
    holder = _claim_in_child(first, last, hold=True)
    mine = int(holder.stdout.readline())
    child = _claim_in_child(first, last, hold=True)
    theirs = int(child.stdout.readline())
    assert theirs != mine and first <= theirs <= last
    third = _claim_in_child(first, last)
    assert int(third.stdout.readline()) not in (mine, theirs)
    third.wait(timeout=30)
    child.stdin.close()
    child.wait(timeout=30)
    again = _claim_in_child(first, last)  # the ended child's domain is free again
    assert int(again.stdout.readline()) == theirs
    again.wait(timeout=30)
    holder.stdin.close()
    holder.wait(timeout=30)


def test_every_domain_taken_is_one_line_naming_the_range():
    d, _ = _free_range(1)
    holder = _claim_in_child(d, d, hold=True)
    assert int(holder.stdout.readline()) == d
    out = subprocess.run(
        [sys.executable, "-c", CLAIM.format(a=d, b=d)], capture_output=True, text=True
    )
    holder.stdin.close()
    holder.wait(timeout=30)
    assert out.returncode != 0
    assert f"every ROS domain in {d}-{d} is claimed" in out.stderr


def test_a_domain_the_caller_chose_is_kept(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "177")
    assert own_domain() == 177 and os.environ["ROS_DOMAIN_ID"] == "177"


def test_a_domain_id_fast_dds_cannot_use_is_one_line_naming_the_variable():
    """ROS_DOMAIN_ID beyond Fast DDS's ports (233 and above), negative or not a number: the check
    refuses it naming the variable and the range; 0 to 232 and unset are taken as they are. A node
    started with such a domain says so in one line and exits 2, where Fast DDS printed a port
    error and the node exited 1."""
    import pytest

    from piezo_scanner.core.errors import ConfigError
    from piezo_scanner.ros.domains import MAX_DOMAIN, check_domain_id

    assert [check_domain_id(v) for v in (None, "", "0", "7", " 232 ")] == [0, 0, 0, 7, 232]
    for bad in ("233", "-1", "abc", "1.5"):
        with pytest.raises(ConfigError, match=r"ROS_DOMAIN_ID.*\[0, 232\]"):
            check_domain_id(bad)
    # the bound is Fast DDS's: its highest port for the domain, 7400 + 250 d + 11, fits 16 bits
    assert 7400 + 250 * MAX_DOMAIN + 11 < 65536 <= 7400 + 250 * (MAX_DOMAIN + 1) + 11
    r = start_plant_with(ROS_DOMAIN_ID="240")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "parameter 'ROS_DOMAIN_ID': '240'" in lines[0]
