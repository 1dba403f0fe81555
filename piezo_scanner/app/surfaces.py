"""Synthetic AFM samples: heights in m as functions of (x_m, y_m) arrays, added with ``+``
(:mod:`afm_image`).

:class:`Flat`, :class:`Step` (one straight edge, diagonal by default, so that every scan line
crosses it at another x), :class:`Grating` (calibration ridges or pillars), :class:`Particles`;
:func:`calibration_sample` is a grating and three particles sized to a scan range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.errors import refuse


class Surface:
    """A sample: ``surface(x_m, y_m)`` gives the height (m) at those points (arrays broadcast). Add
    surfaces with ``+``."""

    def __call__(self, x_m, y_m) -> np.ndarray:
        raise NotImplementedError

    def __add__(self, other: "Surface") -> "Surface":
        if not isinstance(other, Surface):
            return NotImplemented
        return Sum(_parts(self) + _parts(other))

    def __radd__(self, other):  # sum([...]) starts from 0
        if isinstance(other, (int, float)) and other == 0:
            return self
        return NotImplemented


def _parts(s: Surface) -> tuple:
    return s.parts if isinstance(s, Sum) else (s,)


@dataclass(frozen=True)
class Sum(Surface):
    """The sum of surfaces."""

    parts: tuple = ()

    def __call__(self, x_m, y_m) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float))
        out = np.zeros(x.shape)
        for p in self.parts:
            out = out + p(x, y)
        return out


@dataclass(frozen=True)
class Flat(Surface):
    """A flat sample at ``height_m``."""

    height_m: float = 0.0

    def __call__(self, x_m, y_m) -> np.ndarray:
        x, _ = np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float))
        return np.full(x.shape, float(self.height_m))


@dataclass(frozen=True)
class Step(Surface):
    """A single sharp step of ``height_m``; its edge is the straight line through ``point_m`` at
    ``angle_rad`` from the x axis (default pi/4, a diagonal: every scan line crosses it at a
    different x). The high side is on the right of the edge's direction, i.e. at larger x when 0 <
    angle < pi."""

    height_m: float = 20e-9
    point_m: tuple[float, float] = (0.0, 0.0)
    angle_rad: float = math.pi / 4

    def _side(self, x, y):
        x0, y0 = self.point_m
        return (x - x0) * math.sin(self.angle_rad) - (y - y0) * math.cos(self.angle_rad)

    def __call__(self, x_m, y_m) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float))
        return np.where(self._side(x, y) > 0, float(self.height_m), 0.0)

    def edge_x_m(self, y_m) -> np.ndarray:
        """The x of the edge at ``y_m``; needs an edge that scan lines cross (sin(angle) != 0)."""
        s = math.sin(self.angle_rad)
        if abs(s) < 1e-9:
            refuse(
                "angle_rad", self.angle_rad, "an edge that the x scan lines cross: sin(angle) != 0"
            )
        x0, y0 = self.point_m
        return x0 + (np.asarray(y_m, float) - y0) * math.cos(self.angle_rad) / s


@dataclass(frozen=True)
class Grating(Surface):
    """A calibration grating: square ridges of ``height_m``, ``period_m`` and ``duty`` (ridge width
    / period), ridges along y (each scan line crosses them); ``two_d``: square pillars on a square
    lattice instead. The lattice is turned by ``angle_rad`` about ``origin_m`` (a sample is rarely
    mounted square)."""

    period_m: float = 1e-6
    height_m: float = 20e-9
    duty: float = 0.5
    two_d: bool = False
    origin_m: tuple[float, float] = (0.0, 0.0)
    angle_rad: float = 0.0

    def __post_init__(self):
        if not (self.period_m > 0 and math.isfinite(self.period_m)):
            refuse("period_m", self.period_m, "a period > 0 m")
        if not (0.0 < self.duty < 1.0):
            refuse("duty", self.duty, "(0, 1)")

    def __call__(self, x_m, y_m) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float))
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        u = (x - self.origin_m[0]) * c + (y - self.origin_m[1]) * s
        on = np.mod(u / self.period_m, 1.0) < self.duty
        if self.two_d:
            v = -(x - self.origin_m[0]) * s + (y - self.origin_m[1]) * c
            on &= np.mod(v / self.period_m, 1.0) < self.duty
        return np.where(on, float(self.height_m), 0.0)


@dataclass(frozen=True)
class Particles(Surface):
    """Round bumps of ``height_m`` at ``centres_m`` [(x, y), ...]: ``shape`` 'gaussian'
    (``radius_m`` is the standard deviation) or 'cap', a spherical cap of base radius ``radius_m``.
    Overlaps take the highest."""

    centres_m: tuple = ((0.0, 0.0),)
    radius_m: float = 100e-9
    height_m: float = 20e-9
    shape: str = "gaussian"

    def __post_init__(self):
        if self.shape not in ("gaussian", "cap"):
            refuse("shape", self.shape, "gaussian | cap")
        if not (self.radius_m > 0 and math.isfinite(self.radius_m)):
            refuse("radius_m", self.radius_m, "a radius > 0 m")

    def __call__(self, x_m, y_m) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x_m, float), np.asarray(y_m, float))
        out = np.zeros(x.shape)
        h, r = abs(float(self.height_m)), float(self.radius_m)
        if h == 0:
            return out
        R = (r * r + h * h) / (2.0 * h)  # the cap's sphere: through the rim and the top
        for cx, cy in self.centres_m:
            rho2 = (x - cx) ** 2 + (y - cy) ** 2
            if self.shape == "gaussian":
                z = h * np.exp(-rho2 / (2.0 * r * r))
            else:
                z = np.where(rho2 < r * r, np.sqrt(np.maximum(R * R - rho2, 0.0)) - (R - h), 0.0)
            out = np.maximum(out, z)
        return out if self.height_m > 0 else -out  # a negative height: pits


DIAGONAL_STEP = Step(
    height_m=20e-9, point_m=(0.0, 0.0), angle_rad=math.pi / 4
)  # the edge-ripple probe


def calibration_sample(range_m: float, height_m: float = 20e-9) -> Surface:
    """A sample for a scan of ``range_m`` (full width, centred on 0): a 2-D pillar grating of four
    periods across the range, turned by 10 degrees so that its edges run across the rows, and three
    particles."""
    if not (range_m > 0 and math.isfinite(range_m)):
        refuse("range_m", range_m, "a scan range > 0 m")
    L = float(range_m)
    grating = Grating(
        period_m=L / 4,
        height_m=height_m,
        duty=0.5,
        two_d=True,
        origin_m=(-L / 2, -L / 2),
        angle_rad=math.radians(10.0),
    )
    dots = Particles(
        centres_m=((-0.22 * L, 0.27 * L), (0.18 * L, -0.2 * L), (0.31 * L, 0.33 * L)),
        radius_m=L / 30,
        height_m=1.5 * height_m,
        shape="gaussian",
    )
    return Flat(0.0) + grating + dots
