"""Claimed ROS domains: a domain is held by one live process at a time and freed when it ends."""

import os
import subprocess
import sys

from piezo_scanner.ros.domains import claim_domain, own_domain

CLAIM = "from piezo_scanner.ros.domains import claim_domain as c; print(c({a}, {b}), flush=True)"


def _claim_in_child(first, last, hold=False):
    code = CLAIM.format(a=first, b=last) + ("; import sys; sys.stdin.read()" if hold else "")
    return subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )


def test_two_processes_never_share_a_domain_and_a_claim_ends_with_its_process():
    first, last = 200, 202  # outside the suites' range, so that this test takes nobody's
    mine = claim_domain(first, last)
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


def test_every_domain_taken_is_one_line_naming_the_range():
    mine = claim_domain(203, 203)
    child = _claim_in_child(203, 203)
    child.wait(timeout=30)
    assert child.returncode != 0 and mine == 203
    out = subprocess.run(
        [sys.executable, "-c", CLAIM.format(a=203, b=203)], capture_output=True, text=True
    )
    assert "every ROS domain in 203-203 is claimed" in out.stderr


def test_a_domain_the_caller_chose_is_kept(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "177")
    assert own_domain() == 177 and os.environ["ROS_DOMAIN_ID"] == "177"
