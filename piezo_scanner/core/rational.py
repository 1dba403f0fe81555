"""A rational model in z at the loop rate, G(z) = B(z^-1) / A(z^-1): what `identify` fits to a
closed loop and the feed-forward (54) can invert (``scan.ff_model: fitted``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezo_scanner.core.errors import PiezoScannerError


@dataclass
class RationalZ:
    """G(z) = B(z^-1) / A(z^-1) at the loop rate: a fitted model whose response is evaluated at
    any w."""

    b: np.ndarray
    a: np.ndarray
    dt: float
    quality: dict = field(default_factory=dict)

    def response(self, w: np.ndarray) -> np.ndarray:
        q = np.exp(-1j * np.asarray(w, float) * self.dt)
        return np.polyval(self.b[::-1], q) / np.polyval(self.a[::-1], q)

    @property
    def dc_gain(self) -> float:
        return float(np.sum(self.b) / np.sum(self.a))

    def poles(self) -> np.ndarray:
        return np.roots(self.a)

    def as_dict(self) -> dict:
        return {
            "b": self.b.tolist(),
            "a": self.a.tolist(),
            "dt_s": self.dt,
            "form": "B(z^-1)/A(z^-1)",
            "quality": self.quality,
        }

    @staticmethod
    def from_dict(d: dict) -> "RationalZ":
        try:
            b, a, dt = np.asarray(d["b"], float), np.asarray(d["a"], float), float(d["dt_s"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PiezoScannerError(
                f"parameter 'ff_fit_file': not a fitted model ({exc}; accepted: the "
                "'closed_loop_G_dx' object written by `piezo-scanner identify --json`)"
            ) from None
        if a.size < 1 or a[0] != 1.0 or not np.all(np.isfinite(np.r_[a, b])) or dt <= 0:
            raise PiezoScannerError(
                "parameter 'ff_fit_file': a model needs a monic A, finite coefficients and dt_s > 0"
            )
        return RationalZ(b, a, dt, d.get("quality", {}))
