"""The ROS 2 parameters of each node: names, defaults, descriptions and accepted ranges (pure, no rclpy).

The physics defaults come from the package's own ``config/voltage.yaml`` and ``config/charge.yaml``,
so a node started without a params file is the paper's voltage-driven tube. Ranges are enforced by
ROS 2 (parameter descriptors) and again by the core's checks.
"""
from __future__ import annotations

import functools
import os

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR, load_params

# name: (description with unit, low, high, read_only). Numbers without an entry get no range.
SPECS: dict[str, tuple[str, float | None, float | None, bool]] = {
    "drive": ("voltage | charge: Table I or Table II", None, None, True),
    "loop_rate_hz": ("loop rate, Hz (paper: 20 kHz)", 1000.0, 1.0e6, True),
    "perturb": ("added mass: resonance frequency times this factor (Figs. 9, 17)", 0.5, 1.5, True),
    "timeout_s": ("wall time the plant waits for a drive before it drives zero and flags a fault (the controller: "
                  "for a measurement or a reference before it flags a fault), s; while the loop runs: at least 0.05 s and "
                  "2 x retransmit_s (docs/parameters.md)", 0.001, 3600.0,
                  False),
    "retransmit_s": ("wall time after which an unanswered message is sent again, s; while the loop runs: at least "
                     "0.01 s and at most timeout_s / 2 (docs/parameters.md)", 0.001, 60.0, False),
    "max_samples": ("stop after this many samples (0: run until stopped)", 0, 2 ** 62, False),
    "clock_every": ("publish /clock every this many samples", 1, 1_000_000, False),
    "status_period_s": ("wall time between status messages, s", 0.01, 3600.0, False),
    "min_subscribers": ("the loop starts once this many subscribers hear the node's per-sample topic "
                        "(2 with a recorder)", 1, 100, True),
    "min_clock_subscribers": ("plant: the loop starts once this many nodes hear /clock (the raster generator paces "
                              "its reference blocks by it; 0: do not wait)", 0, 100, True),
    "cpu_wake_latency_us": ("Linux PM QoS request held while the loop runs (/dev/cpu_dma_latency): no CPU takes "
                            "longer than this to wake, us; 0: idle cores poll, which cuts a hop between processes "
                            "from ~100 us to ~25 us on a VM that halts idle cores; -1: leave the machine as it is",
                            -1, 1_000_000, True),
    "cpu_core": ("pin the node's process (all its threads) to this CPU core, as taskset -c does; -1: leave it to "
                 "the scheduler (one process per node: 13,500 samples/s with plant and controller on different "
                 "cores, 7,200 unpinned)", -1, 4095, True),
    "controller.type": ("off | pvpf | ppf: the controller designed at start", None, None, True),
    "controller.shift_rad_s": ("PVPF: open-loop poles shifted left by this much, as a double pair, rad/s (eq. 52)",
                               1.0, 1.0e5, True),
    "controller.enabled": ("controller in the loop (switchable at run time, at a sample boundary)", None, None, False),
    "scan.amplitude": ("x triangle amplitude, V (uC under charge drive); a run-time change is refused when the "
                       "drive it needs would reach the rails (docs/parameters.md)", 0.0, 2000.0, False),
    "scan.frequency_hz": ("x scan frequency, Hz; must divide the loop rate", 0.01, 5000.0, True),
    "scan.y_amplitude": ("slow y axis: ramps between -A and +A, up then down, from 0, V (uC); a run-time change is "
                         "refused when the drive would reach the rails", 0.0, 2000.0, False),
    "scan.frame_s": ("period of the slow y axis (a frame up and a frame down), s (0: the duration)", 0.0, 1.0e6, True),
    "scan.duration_s": ("scan length, s (0: scan until stopped)", 0.0, 1.0e6, True),
    "scan.waveform": ("triangle | sine | sweep | multisine (the last two: FRF experiments, no ramp)", None, None,
                      True),
    "scan.band_low_hz": ("sweep/multisine: lowest frequency, Hz", 0.0, 1.0e6, True),
    "scan.band_high_hz": ("sweep/multisine: highest frequency, Hz (at most half the loop rate)", 0.0, 1.0e6, True),
    "scan.excite": ("sweep/multisine: the electrodes driven, x | y | xy (xy: multisine, alternate lines)", None,
                    None, True),
    "scan.period_samples": ("sweep/multisine: period in samples; FRF lines every loop rate / period Hz", 64,
                            4194304, True),
    "scan.ff_fit_file": ("ff_model fitted: JSON of `piezo-scanner identify` with the closed-loop G_dx (eq. 54)",
                         None, None, True),
    "scan.feedforward": ("none | open-loop | closed-loop: input shaping (eqs. 7, 54); switchable at run time (refused "
                         "when the drive would reach the rails)",
                         None, None, False),
    "scan.ff_model": ("sampled | continuous | fitted: the model the shaping inverts (fitted: scan.ff_fit_file)",
                      None, None, True),
    "scan.harmonics": ("feed-forward: odd harmonics in the finite sum of eq. (7) (0: all below Nyquist)", 0,
                       100000, True),
    "scan.block_size": ("samples per reference block", 16, 100000, True),
    "scan.lead_blocks": ("blocks published ahead of the loop", 2, 1000, True),
    "hysteresis.enabled": ("hysteresis of the electrode voltage on (config/voltage.yaml)", None, None, True),
    "hysteresis.form": ("preisach: relays from threshold_min_V, threshold_max_V, preisach_gain, lens | bump: play "
                        "operators from operators, threshold_min_V, threshold_max_V, peak_gain | list: "
                        "thresholds_V and weights as given", None, None, True),
    "hysteresis.operators": ("bump: number of play operators", 2, 500, True),
    "hysteresis.threshold_min_V": ("preisach: the smallest switch-up voltage; bump: the smallest threshold; V (> 0; "
                                   "linear below it)", 0.0, 1.0e4, True),
    "hysteresis.threshold_max_V": ("preisach: the largest switch-up voltage; bump: the largest threshold "
                                   "(incremental gain 1 above it); V (> threshold_min_V)", 0.0, 1.0e4, True),
    "hysteresis.preisach_gain": ("preisach: the peak of the switch-up density s(alpha) (the first-loading "
                                 "incremental gain is 1 + s(v) times 0.78 to 1 for lens 3)", 0.0, 100.0, True),
    "hysteresis.lens": ("preisach: the exponent k of the switch-down profile (1 - beta / threshold_max_V)^k, "
                        "an integer: 0 uniform in [-alpha, alpha] (straight flanks), more: the wide relays weigh "
                        "more (flanks bent into a lens)", 0, 8, True),
    "hysteresis.peak_gain": ("bump: the largest extra incremental gain dv_eff/dv - 1 on first loading", 0.0, 100.0,
                             True),
    "hysteresis.thresholds_V": ("list: the play thresholds, V (> 0); default: those of the package's bump", None,
                                None, True),
    "hysteresis.weights": ("list: one weight per threshold; default: those of the package's bump", None, None, True),
}

NODE_DEFAULTS = {
    "timeout_s": 1.0, "retransmit_s": 0.25, "max_samples": 0, "clock_every": 200, "status_period_s": 0.5,
    "perturb": 1.0, "min_subscribers": 1, "min_clock_subscribers": 1,
    "cpu_wake_latency_us": 0, "cpu_core": -1, "controller.type": "pvpf", "controller.enabled": True,
    "scan.amplitude": 30.0, "scan.frequency_hz": 40.0, "scan.y_amplitude": 0.0, "scan.frame_s": 0.0,
    "scan.duration_s": 0.0, "scan.waveform": "triangle", "scan.feedforward": "none", "scan.ff_model": "sampled",
    "scan.ff_fit_file": "", "scan.band_low_hz": 100.0, "scan.band_high_hz": 5000.0, "scan.excite": "x",
    "scan.period_samples": 8192, "scan.harmonics": 0,
    "scan.block_size": 1000, "scan.lead_blocks": 4,
}

# which parameters each node declares (prefixes end with a dot)
PHYSICS = ("drive", "loop_rate_hz", "plant.", "coupling.", "sensor.", "voltage_amplifier.", "charge_amplifier.",
           "hysteresis.")
NODE_PARAMS = {
    "plant_emulator": PHYSICS + ("perturb", "timeout_s", "retransmit_s", "max_samples", "clock_every",
                                 "status_period_s", "min_subscribers", "min_clock_subscribers", "cpu_wake_latency_us", "cpu_core"),
    "pvpf_controller": PHYSICS + ("controller.", "retransmit_s", "timeout_s", "status_period_s", "min_subscribers",
                                  "cpu_wake_latency_us", "cpu_core"),
    "raster_generator": PHYSICS + ("controller.", "scan.", "status_period_s"),
}


def package_defaults() -> dict:
    """Every parameter with its default: the voltage config, the charge-only keys, and the node settings."""
    return dict(_package_defaults())


@functools.lru_cache(maxsize=1)
def _package_defaults() -> dict:
    # the package's own files: read once per process (every node declares from them, twice)
    v = load_params(os.path.join(PACKAGE_CONFIG_DIR, "voltage.yaml"))
    q = load_params(os.path.join(PACKAGE_CONFIG_DIR, "charge.yaml"))
    out = dict(v)
    for k, val in q.items():
        out.setdefault(k, val)
    out.pop("controller.shift_rad_s", None)
    out["controller.shift_rad_s"] = v.get("controller.shift_rad_s", 2000.0)
    out.update(NODE_DEFAULTS)
    # hysteresis.form list reads thresholds_V and weights: declared, by default with the operators of the bump
    # (form bump of the same keys, whatever the form of the file)
    if "hysteresis.thresholds_V" not in out:
        from piezo_scanner.instrument.hysteresis import hysteresis_from_params

        h = hysteresis_from_params({**out, "hysteresis.enabled": True, "hysteresis.form": "bump"})
        out["hysteresis.thresholds_V"] = list(h.thresholds_V)
        out["hysteresis.weights"] = list(h.weights)
    out["controller.type"] = v.get("controller.type", "pvpf")
    return out


def node_defaults(node: str) -> dict:
    prefixes = NODE_PARAMS[node]
    return {k: v for k, v in package_defaults().items()
            if any(k == p or (p.endswith(".") and k.startswith(p)) for p in prefixes)}
