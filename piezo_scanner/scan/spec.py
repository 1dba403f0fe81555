"""What a scan is: the waveform, its amplitude and rate, the controller and the feed-forward
(:class:`ScanSpec`), checked against the loop rate and the rails.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from piezo_scanner.core.controller import MODES
from piezo_scanner.core.errors import ConfigError, refuse
from piezo_scanner.scan.excitation import Excitation

FEEDFORWARDS = ("none", "open-loop", "closed-loop")


WAVEFORMS = ("triangle", "sine", "sweep", "multisine")


EXCITATIONS = (
    "sweep",
    "multisine",
)  # frequency-response experiments (:mod:`piezo_scanner.scan.excitation`)


FF_MODELS = ("sampled", "continuous", "fitted")


MAX_DURATION_S = 600.0  # the longest scan ScanSpec.check accepts by default, s


@dataclass
class ScanSpec:
    """What to run. Amplitudes in the drive's unit (V, or uC under charge drive)."""

    amplitude: float = 30.0
    frequency_hz: float = 40.0
    duration_s: float = 0.25
    waveform: str = "triangle"
    y_amplitude: float = 0.0  # slow y ramp, from -y_amplitude to +y_amplitude per frame
    frame_s: float | None = None  # y ramp period; default: the duration
    controller: str = "pvpf"  # off | pvpf | ppf | irc, or a law's class MODULE:CLASS, FILE.py:CLASS
    feedforward: str = "none"
    ff_model: str = "sampled"
    shift_rad_s: float = 2000.0
    perturb: float = 1.0
    # frequency-response experiments (waveform sweep | multisine): amplitude is then the peak drive
    band_low_hz: float = 100.0
    band_high_hz: float = 5000.0
    excite: str = "x"  # x | y | xy (xy: the multisine only, on alternate lines)
    period_samples: int = 8192  # the excitation's period; FRF lines every rate / period_samples Hz
    # ff_model 'fitted': JSON of `piezo-scanner identify` (its closed_loop_G_dx)
    ff_fit_file: str = ""
    # feed-forward: odd harmonics in the finite sum of eq. (7); 0: all below Nyquist
    harmonics: int = 0
    # the law's parameters law.NAME, by NAME (those of controller.* are fields: shift_rad_s)
    law_params: dict = field(default_factory=dict)
    # the plant's inject.* values over the config's (instrument/injection.py)
    inject: dict = field(default_factory=dict)

    @property
    def is_excitation(self) -> bool:
        return self.waveform in EXCITATIONS

    def excitation(self, rate_hz: float):

        return Excitation(
            self.waveform,
            float(self.amplitude),
            float(self.band_low_hz),
            float(self.band_high_hz),
            int(self.period_samples),
            self.excite,
            rate_hz,
        )

    def check(self, rate_hz: float, rail: float, max_duration_s: float = MAX_DURATION_S) -> None:
        for name, v in (("amplitude", self.amplitude), ("y_amplitude", self.y_amplitude)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 10 * rail):
                refuse(name, v, f"[0, {10 * rail:g}] in the drive's unit")
        if not (math.isfinite(self.frequency_hz) and 0 < self.frequency_hz <= rate_hz / 4):
            refuse("frequency", self.frequency_hz, f"(0, {rate_hz / 4:g}] Hz")
        per = rate_hz / self.frequency_hz
        if abs(per - round(per)) > 1e-9 * per:
            refuse(
                "frequency",
                self.frequency_hz,
                f"a frequency that divides the loop rate {rate_hz:g} Hz "
                "(an integer number of samples per period)",
            )
        if not (
            math.isfinite(self.duration_s)
            and 1.0 / self.frequency_hz <= self.duration_s <= max_duration_s
        ):
            refuse(
                "duration",
                self.duration_s,
                f"[{1.0 / self.frequency_hz:g}, {max_duration_s:g}] s: at least one period",
            )
        if self.frame_s is not None and not (math.isfinite(self.frame_s) and self.frame_s > 0):
            refuse("frame", self.frame_s, "a duration > 0 s")
        if self.waveform not in WAVEFORMS:
            refuse("waveform", self.waveform, " | ".join(WAVEFORMS))
        if not isinstance(self.controller, str) or (
            self.controller not in MODES and ":" not in self.controller
        ):
            refuse(
                "controller",
                self.controller,
                " | ".join(MODES) + ", or a law's class MODULE:CLASS / FILE.py:CLASS",
            )
        if self.controller not in ("off", "pvpf", "ppf"):  # irc or a law's class: its parameters
            from piezo_scanner.core.controller import law_class, values_of
            from piezo_scanner.core.law import law_values

            cls = law_class(self.controller)
            law_values(cls, values_of(cls, self.shift_rad_s, self.law_params), self.controller)
        elif self.law_params:
            name = next(iter(self.law_params))
            raise ConfigError(
                f"law.{name}",
                f"given with the controller {self.controller!r}, which has no law.* parameters",
                "law.* parameters with a law that has them (irc, or a law's class)",
            )
        if self.feedforward not in FEEDFORWARDS:
            refuse("feedforward", self.feedforward, " | ".join(FEEDFORWARDS))
        if not (
            isinstance(self.harmonics, int)
            and not isinstance(self.harmonics, bool)
            and self.harmonics >= 0
        ):
            refuse(
                "harmonics",
                self.harmonics,
                "a whole number >= 0 (0: every odd harmonic below Nyquist)",
            )
        if self.ff_model not in FF_MODELS:
            refuse("ff_model", self.ff_model, " | ".join(FF_MODELS))
        if self.feedforward == "closed-loop" and self.controller == "off":
            refuse(
                "feedforward",
                self.feedforward,
                "'closed-loop' needs a controller (pvpf, ppf, irc or a law's class)",
            )
        if self.feedforward != "none" and self.waveform != "triangle":
            refuse(
                "feedforward",
                self.feedforward,
                f"'none' with a {self.waveform}; shaping is for the triangle",
            )
        if self.ff_model == "fitted" and self.feedforward != "none" and not self.ff_fit_file:
            refuse(
                "ff_fit_file",
                self.ff_fit_file,
                "the JSON written by `piezo-scanner identify --json` of a "
                "closed-loop recording, with ff_model 'fitted'",
            )
        if self.is_excitation:
            if self.y_amplitude:
                refuse(
                    "y_amplitude",
                    self.y_amplitude,
                    f"0 with a {self.waveform}: the excitation drives both axes",
                )
            self.excitation(rate_hz).check()


def excitation_summary(spec: ScanSpec, rate_hz: float) -> dict:
    ex = spec.excitation(rate_hz)
    return {
        "waveform": ex.kind,
        "excite": ex.excite,
        "amplitude": ex.amplitude,
        "band_hz": [ex.band_low_hz, ex.band_high_hz],
        "period_samples": ex.period_samples,
        "line_spacing_hz": ex.line_spacing_hz,
        "lines": int(len(ex.lines())),
    }
