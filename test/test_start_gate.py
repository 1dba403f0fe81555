"""StartGate: when a loop node may start the loop (min_subscribers matched, every subscriber the
graph shows matched, then start_settle_s), and the lines it says while it waits."""

import pytest

from piezo_scanner.ros.loop_node import DISCOVERY_WAIT_S, StartGate  # noqa: E402


class Logger:
    def __init__(self):
        self.lines = []

    def warning(self, line):
        self.lines.append(line)


class FakeNode:
    def __init__(self):
        self.seen = 0
        self.log = Logger()

    def count_subscribers(self, topic):
        return self.seen

    def get_logger(self):
        return self.log


class FakePub:
    topic_name = "/measurement"

    def __init__(self):
        self.matched = 0

    def get_subscription_count(self):
        return self.matched


def gate(min_subscribers=1, settle_s=0.5):
    node, pub = FakeNode(), FakePub()
    return StartGate(node, pub, min_subscribers, settle_s, clock=lambda: 0.0), node, pub


def test_waits_for_min_subscribers_and_says_so_naming_the_parameter():
    g, node, pub = gate(min_subscribers=2)
    pub.matched = node.seen = 1
    assert not g.ready(1.0) and node.log.lines == []  # nothing said in the first 2 s
    assert not g.ready(2.5)
    assert len(node.log.lines) == 1
    line = node.log.lines[0]
    assert "'/measurement'" in line and "1 matched" in line and "min_subscribers" in line
    assert not g.ready(3.0) and len(node.log.lines) == 1  # then every 5 s
    assert not g.ready(7.6) and len(node.log.lines) == 2


def test_settles_after_the_subscribers_are_matched():
    g, node, pub = gate(settle_s=0.5)
    pub.matched = node.seen = 1
    assert not g.ready(10.0)
    assert not g.ready(10.49)
    assert g.ready(10.5)
    pub.matched = 0
    assert g.ready(11.0)  # open for good once open


def test_a_subscriber_the_graph_shows_is_waited_for():
    """A recorder started first: the graph shows it before its match; the gate waits for it."""
    g, node, pub = gate(settle_s=0.0)
    pub.matched, node.seen = 1, 2
    assert not g.ready(1.0)
    assert not g.ready(1.0 + DISCOVERY_WAIT_S * 0.5)
    pub.matched = 2
    assert g.ready(1.0 + DISCOVERY_WAIT_S * 0.5)
    assert node.log.lines == []


def test_one_that_never_matches_is_given_up_after_the_discovery_wait_with_a_warning():
    g, node, pub = gate(settle_s=0.0)
    pub.matched, node.seen = 1, 2  # e.g. a transient-local reader of a volatile writer
    assert not g.ready(0.0)
    assert g.ready(DISCOVERY_WAIT_S + 0.01)
    assert any("did not match" in line for line in node.log.lines)


@pytest.mark.parametrize("name, value", [("max_samples", 1), ("clock_every", 1_000_000)])
def test_a_parameter_that_would_cut_or_stall_the_loop_is_refused_while_it_runs(ros, name, value):
    """max_samples set from outside cut a scan short unseen; clock_every of 10^6 made the loop
    crawl at the generator's lead: both are fixed while the plant runs, and the refusal names
    them."""
    from rclpy.parameter import Parameter

    from piezo_scanner.ros.plant_emulator_node import PlantEmulator

    plant = ros.add(PlantEmulator(context=ros.ctx))
    (result,) = plant.set_parameters([Parameter(name, value=value)])
    assert not result.successful and name in result.reason, result.reason
    assert plant.get_parameter(name).value != value


def test_clock_every_beyond_a_block_is_refused_at_start(ros):
    from rclpy.parameter import Parameter

    from piezo_scanner.core.errors import ConfigError
    from piezo_scanner.ros.plant_emulator_node import PlantEmulator

    with pytest.raises(ConfigError, match=r"clock_every.*\[1, 1000\]"):
        PlantEmulator(context=ros.ctx, parameter_overrides=[Parameter("clock_every", value=5000)])
