"""The ROS 2 parameters of each node: names, defaults, descriptions and accepted ranges (pure, no
rclpy).

The physics defaults come from the package's own ``config/voltage.yaml`` and ``config/charge.yaml``,
so a node started without a params file is the paper's voltage-driven tube. Ranges are enforced by
ROS 2 (parameter descriptors) and again by the core's checks.
"""

from __future__ import annotations

import functools
import os

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR, load_params
from piezo_scanner.instrument import injection
from piezo_scanner.scan import params as scan_params

# name: (description with unit, low, high, read_only). Numbers without an entry get no range. The
# scan's parameters (scan.*, controller.*, perturb) come from scan/params.py.
SPECS: dict[str, tuple[str, float | None, float | None, bool]] = {
    "drive": ("voltage | charge: Table I or Table II", None, None, True),
    "loop_rate_hz": ("loop rate, Hz (paper: 20 kHz)", 1000.0, 1.0e6, True),
    "timeout_s": (
        "wall time the plant waits for a drive before it drives zero and flags a fault (the "
        "controller: for a measurement or a reference before it flags a fault), s; while the loop "
        "runs: at least 0.05 s and 2 x retransmit_s (docs/parameters.md)",
        0.001,
        3600.0,
        False,
    ),
    "retransmit_s": (
        "wall time after which an unanswered message is sent again, s; while the loop runs: at "
        "least 0.01 s and at most timeout_s / 2 (docs/parameters.md)",
        0.001,
        60.0,
        False,
    ),
    "max_samples": (
        "stop after this many samples (0: at the reference's last block); fixed while the node "
        "runs (a change from outside would cut the scan short unseen)",
        0,
        2**62,
        True,
    ),
    "wait_timeout_s": (
        "replay: wall time to wait for wait_for_subscribers on every replayed topic before it "
        "gives up, s (0: wait for ever); it logs what it waits for every 5 s",
        0.0,
        86400.0,
        True,
    ),
    "log_time": (
        "wall | simulated: recorder: the log time of each message (ros2 bag play paces by it). "
        "wall: the recorder's wall-clock receive time, ns since the Unix epoch (the pace the graph "
        "ran); simulated: the message's simulated stamp, ns (a reference block: its first sample's "
        "time), as a use_sim_time recorder stamps it (the instrument's real pace)",
        None,
        None,
        True,
    ),
    "queue_depth": (
        "recorder: the depth of its queue of each per-sample topic, messages (2,000,000: 100 s of "
        "samples at 20 kHz). Fast DDS stores and acknowledges what arrives as it arrives, so a "
        "publisher never waits and nothing is lost while the backlog of messages not yet written "
        "stays below it; memory grows with the backlog only (~0.3 kB a message)",
        1000,
        100_000_000,
        True,
    ),
    "max_bag_duration_s": (
        "recorder: split the recording into files of this much simulated time each, s, counted "
        "in windows from the first sample's stamp: output DIR/NAME.mcap becomes the directory "
        "DIR/NAME/ of NAME_0.mcap, NAME_1.mcap, ... and rosbag2's metadata.yaml; a new file "
        "begins before the first drive or measurement of the next window (docs/design.md: split "
        "recordings); 0: no split",
        0.0,
        1.0e6,
        True,
    ),
    "max_bag_size_mb": (
        "recorder: split the recording into files of this size, MB (10^6 bytes), as rosbag2's "
        "--max-bag-size: a new file begins before the next message once the file on disk reaches "
        "it (over it by at most a chunk and the summary; at least one chunk a file); the layout "
        "of max_bag_duration_s; 0: no split",
        0.0,
        1.0e6,
        True,
    ),
    "learn_parameters": (
        "recorder: ask every node of its namespace for its parameters (parameter services) and "
        "record their changes (/parameter_events), so that a recording made without a params file "
        "still says how the instrument and the scan were set (piezo-scanner analyze reads them)",
        None,
        None,
        True,
    ),
    "clock_every": (
        "publish /clock every this many samples; at most 1000, a block: the generator keeps its "
        "blocks ahead of /clock, and a rarer /clock would stall the loop at its lead; fixed while "
        "the node runs",
        1,
        1000,
        True,
    ),
    "status_period_s": ("wall time between status messages, s", 0.01, 3600.0, False),
    **{
        f"senders.{role}_id": (
            f"the {role}'s sender_id (docs/protocol.md: senders), 1 to 2^63 - 1: the {role} puts "
            "it into every message it sends, and the other loop nodes follow that sender only, "
            "from the start (a rogue, even one that comes first, is never followed); 0: the "
            f"{role} draws a random one, and the others follow the first they hear. The same "
            "for every node of the graph (a params file's /** section; run --processes and the "
            "launch file set all three)",
            0,
            2**63 - 1,
            True,
        )
        for role in ("plant", "controller", "generator")
    },
    "min_subscribers": (
        "the loop starts once this many subscribers hear the node's per-sample topic "
        "(2 with a recorder)",
        1,
        100,
        True,
    ),
    "start_settle_s": (
        "before the loop starts: once min_subscribers hear the per-sample topic and every "
        "subscriber the graph shows is matched, wait this long more for subscribers still being "
        "discovered (a recorder started before the loop hears sample 0), s; 0: start at once",
        0.0,
        60.0,
        True,
    ),
    "end_with_scan": (
        "recorder: finish the file and exit once the scan has ended (every sample up to the last "
        "reference block's end recorded, or 3 s after a loop node's 'finished' status); false: "
        "record until stopped",
        None,
        None,
        True,
    ),
    "min_clock_subscribers": (
        "plant: the loop starts once this many nodes hear /clock (the raster generator paces "
        "its reference blocks by it; 0: do not wait)",
        0,
        100,
        True,
    ),
    "cpu_wake_latency_us": (
        "Linux PM QoS request held while the loop runs (/dev/cpu_dma_latency): no CPU takes "
        "longer than this to wake, us; 0: idle cores poll, which cuts a hop between processes "
        "from ~100 us to ~25 us on a VM that halts idle cores; -1: leave the machine as it is",
        -1,
        1_000_000,
        True,
    ),
    "spin_wait_us": (
        "before the node's loop blocks waiting for a message, it tries to take one for up to this "
        "long, yielding the CPU between tries, us: between processes the answer then finds it "
        "awake instead of a halted core woken through the kernel and the hypervisor; it blocks "
        "once nothing came for this long (an idle graph costs no CPU); 0: block at once",
        0,
        100_000,
        True,
    ),
    "cpu_core": (
        "pin the node's process (all its threads) to this CPU core, as taskset -c does; -1: leave "
        "it to the scheduler (one process per node: 13,500 samples/s with plant and controller on "
        "different cores, 7,200 unpinned)",
        -1,
        4095,
        True,
    ),
    "hysteresis.enabled": (
        "hysteresis of the electrode voltage on (config/voltage.yaml)",
        None,
        None,
        True,
    ),
    "hysteresis.form": (
        "preisach: relays from threshold_min_V, threshold_max_V, preisach_gain, lens | bump: play "
        "operators from operators, threshold_min_V, threshold_max_V, peak_gain | list: "
        "thresholds_V and weights as given",
        None,
        None,
        True,
    ),
    "hysteresis.operators": ("bump: number of play operators", 2, 500, True),
    "hysteresis.threshold_min_V": (
        "preisach: the smallest switch-up voltage; bump: the smallest threshold; V (> 0; "
        "linear below it)",
        0.0,
        1.0e4,
        True,
    ),
    "hysteresis.threshold_max_V": (
        "preisach: the largest switch-up voltage; bump: the largest threshold "
        "(incremental gain 1 above it); V (> threshold_min_V)",
        0.0,
        1.0e4,
        True,
    ),
    "hysteresis.preisach_gain": (
        "preisach: the peak of the switch-up density s(alpha) (the first-loading "
        "incremental gain is 1 + s(v) times 0.78 to 1 for lens 3)",
        0.0,
        100.0,
        True,
    ),
    "hysteresis.lens": (
        "preisach: the exponent k of the switch-down profile (1 - beta / threshold_max_V)^k, "
        "an integer: 0 uniform in [-alpha, alpha] (straight flanks), more: the wide relays weigh "
        "more (flanks bent into a lens)",
        0,
        8,
        True,
    ),
    "hysteresis.peak_gain": (
        "bump: the largest extra incremental gain dv_eff/dv - 1 on first loading",
        0.0,
        100.0,
        True,
    ),
    "hysteresis.thresholds_V": (
        "list: the play thresholds, V (> 0); default: those of the package's bump",
        None,
        None,
        True,
    ),
    "hysteresis.weights": (
        "list: one weight per threshold; default: those of the package's bump",
        None,
        None,
        True,
    ),
    **{p.name: (p.description, p.low, p.high, not p.settable) for p in scan_params.PARAMS},
    # the plant's injected imperfections (instrument/injection.py; docs/injection.md)
    **{
        p.name: (
            p.text if not p.choices else f"{' | '.join(p.choices)}: {p.text}",
            p.low,
            p.high,
            not p.settable,
        )
        for p in injection.PARAMS
    },
}

# the node settings; the scan's parameters with their defaults from scan/params.py
NODE_DEFAULTS = {
    "timeout_s": 1.0,
    "retransmit_s": 0.25,
    "max_samples": 0,
    "clock_every": 200,
    "status_period_s": 0.5,
    "min_subscribers": 1,
    "start_settle_s": 0.5,
    "min_clock_subscribers": 1,
    "cpu_wake_latency_us": 0,
    "spin_wait_us": 0,
    "cpu_core": -1,
    "senders.plant_id": 0,
    "senders.controller_id": 0,
    "senders.generator_id": 0,
    **scan_params.defaults(),
    **injection.DEFAULTS,
}

PHYSICS = (
    "drive",
    "loop_rate_hz",
    "plant.",
    "coupling.",
    "sensor.",
    "voltage_amplifier.",
    "charge_amplifier.",
    "hysteresis.",
)
LOOP_NODE_CPU = (
    "senders.",
    "min_subscribers",
    "start_settle_s",
    "cpu_wake_latency_us",
    "spin_wait_us",
    "cpu_core",
)
# The one table of the loop's nodes: the parameters each declares ("declares"; a name ending with a
# dot is a prefix) and those of them `piezo-scanner run` passes to it ("overrides",
# run_graph.overrides). The law.* parameters are the law's own: a node declares them once it knows
# the law (node_params.declare_law). The scan's length is the generator's alone
# (scan.duration_s): its last reference block ends the scan for the plant and the controller.
NODES = {
    "plant_emulator": {
        "declares": PHYSICS
        + (
            "perturb",
            "timeout_s",
            "retransmit_s",
            "max_samples",
            "clock_every",
            "status_period_s",
            "min_clock_subscribers",
            "inject.",
        )
        + LOOP_NODE_CPU,
        "overrides": ("perturb", "min_clock_subscribers", "inject.") + LOOP_NODE_CPU,
    },
    "pvpf_controller": {
        "declares": PHYSICS
        + ("controller.", "law", "law.", "retransmit_s", "timeout_s", "status_period_s")
        + LOOP_NODE_CPU,
        "overrides": ("controller.", "law", "law.") + LOOP_NODE_CPU,
    },
    "raster_generator": {
        "declares": PHYSICS
        + ("controller.", "law", "law.", "scan.", "status_period_s", "senders."),
        "overrides": ("controller.", "law", "law.", "scan.", "senders."),
    },
}
NODE_PARAMS = {node: t["declares"] for node, t in NODES.items()}
NODE_OVERRIDES = {node: t["overrides"] for node, t in NODES.items()}

# the recorder's and the replay node's parameters (they declare these), and rclpy's own: a params
# file's shared '/**' section may set them
RECORDER_DEFAULTS = {
    "output": "bags/recording.mcap",
    "force": False,
    "discover": False,
    "topics": [
        "drive",
        "measurement",
        "reference",
        "status",
        "clock",
        "zero_drive",
        "lost_measurement",
        "/diagnostics",
    ],
    "compression": "zstd",
    "chunk_size": 1 << 20,
    "max_bag_duration_s": 0.0,
    "max_bag_size_mb": 0.0,
    "log_time": "wall",
    "queue_depth": 2_000_000,
    "loop_rate_hz": 20000.0,
    "config_file": "",
    "run_info": "",
    "run_info_file": "",
    "learn_parameters": True,
    "end_with_scan": True,
    "senders.plant_id": 0,
    "senders.controller_id": 0,
    "senders.generator_id": 0,
}
LOG_TIMES = ("wall", "simulated")  # the recorder's log_time choices
REPLAY_DEFAULTS = {
    "file": "",
    "rate": 1.0,
    "loop": False,
    "topics": [""],
    "wait_for_subscribers": 0,
    "wait_timeout_s": 30.0,
}
# (law.: a prefix, the parameters of the law in force, which the nodes that take the law check)
OTHER_NODE_PARAMS = tuple(
    dict.fromkeys(("use_sim_time", *RECORDER_DEFAULTS, *REPLAY_DEFAULTS, "law."))
)

# the live view's parameters (ros/live_view_node.py): defaults and specs; loop_rate_hz has its entry
# above
LIVE_VIEW_DEFAULTS = {
    "rate_hz": 1000.0,
    "port": 8765,
    "host": "127.0.0.1",
    "rms_window_s": 0.025,
    "serve_topics": ["measurement", "reference", "status"],
    "loop_rate_hz": 20000.0,
}
SPECS.update(
    {
        "rate_hz": (
            "live view: per-sample topics (drive, measurement) and the derived series are served "
            "at this rate of simulated time, every (loop_rate_hz / rate_hz)-th sample, Hz; must "
            "divide loop_rate_hz",
            1.0,
            1.0e6,
            True,
        ),
        "port": (
            "live view: TCP port of the Foxglove WebSocket server (0: a free port, named in the "
            "log)",
            0,
            65535,
            True,
        ),
        "host": (
            "live view: address the Foxglove WebSocket server binds to (127.0.0.1: this machine "
            "only; 0.0.0.0: every interface)",
            None,
            None,
            True,
        ),
        "rms_window_s": (
            "live view: the running RMS of the tracking error is over the served samples of this "
            "much simulated time, s (0.025 s: one period of the 40 Hz scan; `run --live` sets the "
            "scan's period)",
            1.0e-4,
            3600.0,
            True,
        ),
        "serve_topics": (
            "live view: the graph's topics it serves, of drive, measurement, reference, status "
            "(measurement, reference: also the derived series); each per-sample topic adds a "
            "reader the loop delivers every sample to, which is most of the live view's cost to "
            "the loop: drive is left out by default",
            None,
            None,
            True,
        ),
    }
)
OTHER_NODE_PARAMS += tuple(k for k in LIVE_VIEW_DEFAULTS if k not in OTHER_NODE_PARAMS)


def takes(name: str, names) -> bool:
    """Whether the parameter ``name`` is one of ``names`` (a name ending with a dot: a prefix)."""
    return name in names or any(name.startswith(p) for p in names if p.endswith("."))


def read_only(name: str) -> bool:
    """Whether ``name`` is fixed while a node runs (the physics and the law's parameters always
    are)."""
    if name.startswith("law."):
        return True
    spec = SPECS.get(name)
    return (
        spec[3]
        if spec is not None
        else name.split(".")[0]
        in ("plant", "coupling", "sensor", "voltage_amplifier", "charge_amplifier", "hysteresis")
    )


def settable(names) -> set[str]:
    """Those of ``names`` that may be set while the loop runs."""
    return {n for n in names if not read_only(n)}


def package_defaults() -> dict:
    """Every parameter with its default: the voltage config, the charge-only keys, and the node
    settings."""
    return dict(_package_defaults())


@functools.lru_cache(maxsize=1)
def _package_defaults() -> dict:
    # the package's own files: read once per process (every node declares from them, twice)
    v = load_params(os.path.join(PACKAGE_CONFIG_DIR, "voltage.yaml"))
    q = load_params(os.path.join(PACKAGE_CONFIG_DIR, "charge.yaml"))
    out = dict(v)
    for k, val in q.items():
        out.setdefault(k, val)
    out.update(NODE_DEFAULTS)
    # the controller's design: the voltage config's (charge.yaml has its own)
    out["controller.shift_rad_s"] = v.get(
        "controller.shift_rad_s", NODE_DEFAULTS["controller.shift_rad_s"]
    )
    # hysteresis.form list reads thresholds_V and weights: declared, by default with the operators
    # of the bump (form bump of the same keys, whatever the form of the file)
    if "hysteresis.thresholds_V" not in out:
        from piezo_scanner.instrument.hysteresis import hysteresis_from_params

        h = hysteresis_from_params({**out, "hysteresis.enabled": True, "hysteresis.form": "bump"})
        out["hysteresis.thresholds_V"] = list(h.thresholds_V)
        out["hysteresis.weights"] = list(h.weights)
    out["controller.type"] = v.get("controller.type", "pvpf")
    return out


def node_defaults(node: str) -> dict:
    """The parameters ``node`` declares, with their defaults."""
    return {k: v for k, v in package_defaults().items() if takes(k, NODE_PARAMS[node])}
