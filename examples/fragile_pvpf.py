"""A deliberately fragile control law (docs/laws.md, docs/injection.md): PVPF placed four times
as far left as the paper's (8,000 rad/s instead of 2,000). On the nominal tube, and under a
drifting resonance, it damps and tracks as well as the paper's design; but its high gain leaves no
room for phase lag, and a measurement two samples late (config/scenario_noisy_sensor.yaml) makes
the loop unstable:

    piezo-scanner check-controller --scenarios --law examples/fragile_pvpf.py:FragilePVPF
"""

from piezo_scanner.core.controller import PVPFLaw
from piezo_scanner.core.law import Parameter


class FragilePVPF(PVPFLaw):
    PARAMETERS = {"shift": Parameter(8000.0, "pole shift, rad/s (eq. 52)", 1.0, 1.0e5)}

    def __init__(self, cfg, shift):
        super().__init__(cfg, shift_rad_s=shift)

    def step(self, v, r):  # the interface's step (LinearLaw binds its unrolled one per instance)
        return self._step2(v, r)
