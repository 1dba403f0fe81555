"""Tests run from the checkout's top, whatever the caller's working directory."""

import os

import pytest

from piezo_scanner.ros.domains import own_domain

# ROS 2 is a requirement of the suite, not an option: without rclpy or the package's messages the
# session ends at once with a nonzero exit, instead of hundreds of tests being skipped.
try:
    import piezo_scanner_msgs.msg  # noqa: F401
    import rclpy  # noqa: F401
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


# What a module that runs ROS 2 nodes names: those of its tests are marked `graph`, so that
# `-m "not graph"` runs the pure core alone (no node, no DDS), in a fraction of the suite's time.
GRAPH_WORDS = (
    "rclpy",
    "InProcess",
    "run_composed",
    "run_processes",
    "start_node_processes",
    "piezo_scanner.app.cli",
    ".venv",
    "piezo-scanner",
    "piezo_scanner.ros",
)


def pytest_collection_modifyitems(config, items):
    starts_nodes = {}
    for item in items:
        path = str(item.path)
        if path not in starts_nodes:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
            starts_nodes[path] = any(word in text for word in GRAPH_WORDS)
        if starts_nodes[path] or "ros" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.graph)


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
