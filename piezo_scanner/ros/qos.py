"""The QoS of every topic of the graph, and the Fast DDS profile the nodes start with."""

from __future__ import annotations

from piezo_scanner.core.errors import ConfigError
from piezo_scanner.ros.transport import select_transport

# Fast DDS reads its default profile when the first participant is made: set it before rclpy.init
# (children inherit it), for the transport PIEZO_SCANNER_TRANSPORT names (ros/transport.py). A
# user's own profile file wins.
try:
    select_transport()
except ConfigError:
    pass  # init_context refuses to start, naming the variable

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

RCLError = _rclpy.RCLError  # what rcl raises, e.g. for a publish Fast DDS refused

# Per-sample topics: reliable keep-all. A writer keeps every sample until each reader has
# acknowledged it, so a reader starved of CPU for a while (a recorder, a collector) loses nothing:
# the backlog is held in memory (about 0.3 kB a message) until the reader catches up, or until its
# participant's lease (2 s, config/fastdds_profile.xml) ends after it died. rmw_fastrtps sets no
# resource limits, so the backlog is bounded by Fast DDS's default of 5,000 samples (20,000 with
# config/fastdds_data_sharing.xml): beyond it a publish waits up to 100 ms, then is refused.
# Keep-last 20,000 overwrote the oldest unacknowledged samples of a flood: a recorder lost 1,655
# and 1,894 of 100,000 in two of five runs, none with keep-all (docs/benchmarks.md).
SAMPLE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# the per-sample topics (their last name component): one message a sample of the loop
SAMPLE_TOPICS = ("drive", "measurement")

# reference blocks: late joiners get what is buffered
REFERENCE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=64,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# zero_drive: one DriveCommand (values 0, the plant's sender_id) for each sample the plant drove
# zero without a drive (a controller fault); rare, kept for late joiners
ZERO_DRIVE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10_000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
STATUS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
# the plant's /clock, and the raster generator's subscription to it: transient-local, so a generator
# that starts while a loop runs gets the newest /clock at once and knows where the loop stands
# (volatile subscribers, such as the recorder's or a use_sim_time node's, still match)
CLOCK_STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


WAIT_LOG_FIRST_S, WAIT_LOG_EVERY_S = 2.0, 5.0  # a waiting loop says so after 2 s, then every 5 s
