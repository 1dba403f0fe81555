"""Tests run from the checkout's top, whatever the caller's working directory."""

import os

import pytest

from piezo_scanner.ros.domains import own_domain

# ROS 2 is a requirement of the suite, not an option: without rclpy or the package's messages the
# session ends at once with a nonzero exit, instead of hundreds of tests being skipped.
try:
    import rclpy  # noqa: F401

    import piezo_scanner_msgs.msg  # noqa: F401
except ImportError as exc:
    pytest.exit(
        f"the tests need ROS 2 Jazzy's rclpy and the package's messages ({exc}); run "
        "`bash scripts/setup.sh` and use .venv/bin/python"
    )

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(autouse=True)
def _at_checkout_top(monkeypatch):
    monkeypatch.chdir(ROOT)


# Each test session talks on a ROS domain that it alone has claimed, on this host only, so that
# parallel runs (another checkout's CI, a developer's graph, a second suite) never hear each other.
own_domain()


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
