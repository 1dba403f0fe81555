"""One run, designed once (:class:`RunPlan`): the config, the scan, the controller's law, the linear
loop it closes and the path the reference is shaped for, handed down to whatever runs the scan.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from piezo_scanner.core.law import ControlLaw
from piezo_scanner.core.plant import StateSpace
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.instrument.linear import closed_loop_of, loop_law
from piezo_scanner.scan.paths import PathModel, path_model_of, settle_time_of, stepped_path_of
from piezo_scanner.scan.reference import ReferenceGenerator, References, make_references
from piezo_scanner.scan.spec import ScanSpec


@dataclass(frozen=True)
class RunPlan:
    """A run of ``spec`` on ``cfg``, its controller designed once (:meth:`build`)."""

    cfg: InstrumentConfig
    spec: ScanSpec
    # the law of spec.controller, designed (for PVPF eqs. 29-38, poles of eq. 52) and at rest;
    # never stepped: each axis of the loop steps a copy (:meth:`axis_laws`). None: 'off'
    law: ControlLaw | None
    # r (2) -> the linear chain's outputs, closed by the law (instrument.linear.closed_loop_of);
    # None for a law without a linear form
    loop: StateSpace | None
    # the path the reference's shaping inverts and the desired d_x scales with (eqs. 7, 54): the
    # open loop for feed-forward 'open-loop', else the loop's own
    path: PathModel
    settle_s: float  # the time the loop takes to settle (scan.paths.settle_time_of), s

    @classmethod
    def build(cls, cfg: InstrumentConfig, spec: ScanSpec) -> RunPlan:
        """The plan of ``spec`` (checked already) on ``cfg``: the law designed once, the rest
        derived from it."""
        law = loop_law(cfg, spec.controller, spec.shift_rad_s, spec.law_params)
        loop = closed_loop_of(cfg, law)
        stepped = None  # (DC gain, settling time) of a law without a linear form, stepped
        if law is not None and law.linear_form() is None:
            stepped = stepped_path_of(cfg, law, spec.controller)
        shaped_for = None if spec.feedforward == "open-loop" else law
        path = path_model_of(cfg, shaped_for, stepped)
        return cls(cfg, spec, law, loop, path, settle_time_of(cfg, loop, stepped))

    def axis_laws(self):
        """The loop's laws (x, y): each a copy of the designed law, at rest; None for 'off'."""
        if self.law is None:
            return None
        return copy.deepcopy(self.law), copy.deepcopy(self.law)

    def reference(self) -> ReferenceGenerator:
        """The scan's reference generator, on this plan's path."""
        return ReferenceGenerator(self.cfg, self.spec, self.path)

    def references(self) -> References:
        """The scan's whole reference (:func:`~piezo_scanner.scan.reference.make_references`)."""
        return make_references(self.cfg, self.spec, self.path)
