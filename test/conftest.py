"""Tests run from the checkout's top, whatever the caller's working directory."""

import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(autouse=True)
def _at_checkout_top(monkeypatch):
    monkeypatch.chdir(ROOT)


# Each test session talks on its own ROS domain, on this host only, so that parallel runs
# (another checkout's CI, a developer's graph) never hear each other.
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def ros():
    """Nodes in this process on a context of their own (common.InProcess), torn down after the test
    whatever it did: spin threads stopped and joined, nodes destroyed, executors and context shut
    down."""
    from common import InProcess

    harness = InProcess()
    try:
        yield harness
    finally:
        harness.close()
