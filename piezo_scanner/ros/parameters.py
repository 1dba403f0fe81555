"""The ROS 2 parameters of each node: names, defaults, descriptions and accepted ranges (pure, no
rclpy).

The physics defaults come from the package's own ``config/voltage.yaml`` and ``config/charge.yaml``,
so a node started without a params file is the paper's voltage-driven tube. Ranges are enforced by
ROS 2 (parameter descriptors) and again by the core's checks.
"""

from __future__ import annotations

import functools
import os

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR, get_float, load_params
from piezo_scanner.core.node_param import NodeParam
from piezo_scanner.instrument import injection
from piezo_scanner.scan import params as scan_params

# The described parameters by name: the nodes' settings, the hysteresis, the scan's (scan.*,
# controller.*, perturb: scan/params.py), the injected imperfections' (inject.*) and the live
# view's; the rest of the physics is described by config/voltage.yaml. A number without low and
# high gets no range.
SPECS: dict[str, NodeParam] = {
    p.name: p
    for p in (
        NodeParam(name="drive", text="voltage | charge: Table I or Table II"),
        NodeParam(
            name="loop_rate_hz", text="loop rate, Hz (paper: 20 kHz)", low=1000.0, high=1.0e6
        ),
        NodeParam(
            name="timeout_s",
            text="wall time the plant waits for a drive before it drives zero and flags a fault "
            "(the controller: for a measurement or a reference before it flags a fault), s; while "
            "the loop runs: at least 0.05 s and 2 x retransmit_s (docs/parameters.md)",
            low=0.001,
            high=3600.0,
            settable=True,
        ),
        NodeParam(
            name="retransmit_s",
            text="wall time after which an unanswered message is sent again, s; while the loop "
            "runs: at least 0.01 s and at most timeout_s / 2 (docs/parameters.md)",
            low=0.001,
            high=60.0,
            settable=True,
        ),
        NodeParam(
            name="max_samples",
            text="stop after this many samples (0: at the reference's last block); fixed while the "
            "node runs (a change from outside would cut the scan short unseen)",
            low=0,
            high=2**62,
        ),
        NodeParam(
            name="wait_timeout_s",
            text="replay: wall time to wait for wait_for_subscribers on every replayed topic "
            "before it gives up, s (0: wait for ever); it logs what it waits for every 5 s",
            low=0.0,
            high=86400.0,
        ),
        NodeParam(
            name="log_time",
            text="wall | simulated: recorder: the log time of each message (ros2 bag play paces by "
            "it). wall: the recorder's wall-clock receive time, ns since the Unix epoch (the pace "
            "the graph ran); simulated: the message's simulated stamp, ns (a reference block: its "
            "first sample's time), as a use_sim_time recorder stamps it (the instrument's real "
            "pace)",
        ),
        NodeParam(
            name="queue_depth",
            text="recorder: the depth of its queue of each per-sample topic, messages (2,000,000: "
            "100 s of samples at 20 kHz). Fast DDS stores and acknowledges what arrives as it "
            "arrives, so a publisher never waits and nothing is lost while the backlog of messages "
            "not yet written stays below it; memory grows with the backlog only (~0.3 kB a "
            "message)",
            low=1000,
            high=100_000_000,
        ),
        NodeParam(
            name="max_bag_duration_s",
            text="recorder: split the recording into files of this much simulated time each, s, "
            "counted in windows from the first sample's stamp: output DIR/NAME.mcap becomes the "
            "directory DIR/NAME/ of NAME_0.mcap, NAME_1.mcap, ... and rosbag2's metadata.yaml; a "
            "new file begins before the first drive or measurement of the next window "
            "(docs/design.md: split recordings); 0: no split",
            low=0.0,
            high=1.0e6,
        ),
        NodeParam(
            name="max_bag_size_mb",
            text="recorder: split the recording into files of this size, MB (10^6 bytes), as "
            "rosbag2's --max-bag-size: a new file begins before the next message once the file on "
            "disk reaches it (over it by at most a chunk and the summary; at least one chunk a "
            "file); the layout of max_bag_duration_s; 0: no split",
            low=0.0,
            high=1.0e6,
        ),
        NodeParam(
            name="learn_parameters",
            text="recorder: ask every node of its namespace for its parameters (parameter "
            "services) and record their changes (/parameter_events), so that a recording made "
            "without a params file still says how the instrument and the scan were set "
            "(piezo-scanner analyze reads them)",
        ),
        NodeParam(
            name="clock_every",
            text="publish /clock every this many samples; at most 1000, a block: the generator "
            "keeps its blocks ahead of /clock, and a rarer /clock would stall the loop at its "
            "lead; fixed while the node runs",
            low=1,
            high=1000,
        ),
        NodeParam(
            name="status_period_s",
            text="wall time between status messages, s",
            low=0.01,
            high=3600.0,
            settable=True,
        ),
        *(
            NodeParam(
                name=f"senders.{role}_id",
                text=f"the {role}'s sender_id (docs/protocol.md: senders), 1 to 2^63 - 1: the "
                f"{role} puts it into every message it sends, and the other loop nodes follow that "
                "sender only, from the start (a rogue, even one that comes first, is never "
                f"followed); 0: the {role} draws a random one, and the others follow the first "
                "they hear. The same for every node of the graph (a params file's /** section; run "
                "--processes and the launch file set all three)",
                low=0,
                high=2**63 - 1,
            )
            for role in ("plant", "controller", "generator")
        ),
        NodeParam(
            name="min_subscribers",
            text="the loop starts once this many subscribers hear the node's per-sample topic "
            "(2 with a recorder)",
            low=1,
            high=100,
        ),
        NodeParam(
            name="start_settle_s",
            text="before the loop starts: once min_subscribers hear the per-sample topic and every "
            "subscriber the graph shows is matched, wait this long more for subscribers still "
            "being discovered (a recorder started before the loop hears sample 0), s; 0: start at "
            "once",
            low=0.0,
            high=60.0,
        ),
        NodeParam(
            name="end_with_scan",
            text="recorder: finish the file and exit once the scan has ended (every sample up to "
            "the last reference block's end recorded, or 3 s after a loop node's 'finished' "
            "status); false: record until stopped",
        ),
        NodeParam(
            name="min_clock_subscribers",
            text="plant: the loop starts once this many nodes hear /clock (the raster generator "
            "paces its reference blocks by it; 0: do not wait)",
            low=0,
            high=100,
        ),
        NodeParam(
            name="cpu_wake_latency_us",
            text="Linux PM QoS request held while the loop runs (/dev/cpu_dma_latency): no CPU "
            "takes longer than this to wake, us; 0: idle cores poll, which cuts a hop between "
            "processes from ~100 us to ~25 us on a VM that halts idle cores; -1: leave the machine "
            "as it is",
            low=-1,
            high=1_000_000,
        ),
        NodeParam(
            name="spin_wait_us",
            text="before the node's loop blocks waiting for a message, it tries to take one for up "
            "to this long, yielding the CPU between tries, us: between processes the answer then "
            "finds it awake instead of a halted core woken through the kernel and the hypervisor; "
            "it blocks once nothing came for this long (an idle graph costs no CPU); 0: block at "
            "once",
            low=0,
            high=100_000,
        ),
        NodeParam(
            name="cpu_core",
            text="pin the node's process (all its threads) to this CPU core, as taskset -c does; "
            "-1: leave it to the scheduler (one process per node: 13,500 samples/s with plant and "
            "controller on different cores, 7,200 unpinned)",
            low=-1,
            high=4095,
        ),
        NodeParam(
            name="hysteresis.enabled",
            text="hysteresis of the electrode voltage on (config/voltage.yaml)",
        ),
        NodeParam(
            name="hysteresis.form",
            text="preisach: relays from threshold_min_V, threshold_max_V, preisach_gain, lens | "
            "bump: play operators from operators, threshold_min_V, threshold_max_V, peak_gain | "
            "list: thresholds_V and weights as given",
        ),
        NodeParam(
            name="hysteresis.operators", text="bump: number of play operators", low=2, high=500
        ),
        NodeParam(
            name="hysteresis.threshold_min_V",
            text="preisach: the smallest switch-up voltage; bump: the smallest threshold; V (> 0; "
            "linear below it)",
            low=0.0,
            high=1.0e4,
        ),
        NodeParam(
            name="hysteresis.threshold_max_V",
            text="preisach: the largest switch-up voltage; bump: the largest threshold "
            "(incremental gain 1 above it); V (> threshold_min_V)",
            low=0.0,
            high=1.0e4,
        ),
        NodeParam(
            name="hysteresis.preisach_gain",
            text="preisach: the peak of the switch-up density s(alpha) (the first-loading "
            "incremental gain is 1 + s(v) times 0.78 to 1 for lens 3)",
            low=0.0,
            high=100.0,
        ),
        NodeParam(
            name="hysteresis.lens",
            text="preisach: the exponent k of the switch-down profile (1 - beta / "
            "threshold_max_V)^k, an integer: 0 uniform in [-alpha, alpha] (straight flanks), more: "
            "the wide relays weigh more (flanks bent into a lens)",
            low=0,
            high=8,
        ),
        NodeParam(
            name="hysteresis.peak_gain",
            text="bump: the largest extra incremental gain dv_eff/dv - 1 on first loading",
            low=0.0,
            high=100.0,
        ),
        NodeParam(
            name="hysteresis.thresholds_V",
            text="list: the play thresholds, V (> 0); default: those of the package's bump",
        ),
        NodeParam(
            name="hysteresis.weights",
            text="list: one weight per threshold; default: those of the package's bump",
        ),
        *scan_params.PARAMS,
        # the plant's injected imperfections (instrument/injection.py; docs/injection.md)
        *injection.PARAMS,
        NodeParam(
            name="watch_rate_hz",
            text="composed graph (`piezo-scanner run`): the most messages a second of wall time "
            "of each per-sample topic that subscribers outside its process (ros2 topic echo, "
            "Foxglove) are sent, spread evenly over the samples, the newest included, 1/s; 0: "
            "every message the watch mirror can write (a watcher then takes a core of a 2-core "
            "machine from the loop)",
            low=0.0,
            high=1.0e7,
        ),
        # the live view's (ros/live_view_node.py); loop_rate_hz has its row above
        NodeParam(
            name="rate_hz",
            text="live view: per-sample topics (drive, measurement) and the derived series are "
            "served at this rate of simulated time, every (loop_rate_hz / rate_hz)-th sample, Hz; "
            "must divide loop_rate_hz",
            low=1.0,
            high=1.0e6,
        ),
        NodeParam(
            name="port",
            text="live view: TCP port of the Foxglove WebSocket server (0: a free port, named in "
            "the log)",
            low=0,
            high=65535,
        ),
        NodeParam(
            name="host",
            text="live view: address the Foxglove WebSocket server binds to (127.0.0.1: this "
            "machine only; 0.0.0.0: every interface)",
        ),
        NodeParam(
            name="rms_window_s",
            text="live view: the running RMS of the tracking error is over the served samples of "
            "this much simulated time, s (0.025 s: one period of the 40 Hz scan; `run --live` sets "
            "the scan's period)",
            low=1.0e-4,
            high=3600.0,
        ),
        NodeParam(
            name="serve_topics",
            text="live view: the graph's topics it serves, of drive, measurement, reference, "
            "status (measurement, reference: also the derived series); each per-sample topic adds "
            "a reader the loop delivers every sample to, which is most of the live view's cost to "
            "the loop: drive is left out by default",
        ),
    )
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
# the watch mirror's (ros/watch_mirror.py, started by the composed graph)
MIRROR_DEFAULTS = {"watch_rate_hz": 1000.0}
# (law.: a prefix, the parameters of the law in force, which the nodes that take the law check)
OTHER_NODE_PARAMS = tuple(
    dict.fromkeys(("use_sim_time", *RECORDER_DEFAULTS, *REPLAY_DEFAULTS, *MIRROR_DEFAULTS, "law."))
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
OTHER_NODE_PARAMS += tuple(k for k in LIVE_VIEW_DEFAULTS if k not in OTHER_NODE_PARAMS)


def watch_rate(params) -> float:
    """The watch mirror's ``watch_rate_hz`` from a config's parameters (its default if they have
    none), or a ConfigError naming it and the accepted range."""
    spec = SPECS["watch_rate_hz"]
    return get_float(
        {**MIRROR_DEFAULTS, **params}, "watch_rate_hz", low=spec.low, high=spec.high, unit="1/s"
    )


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
        spec.read_only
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
