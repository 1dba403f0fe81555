"""The two-axis tube: x and y, the voltage subsystem V and the capacitive subsystem C (Section II,
Figs. 3-5).

Each axis on its own is the single-mode model of Table I (or II), see
:mod:`piezo_scanner.core.plant`. The paper gives no fits for the cross terms, only what they look
like: negligible off the resonance, significant near it, and not symmetric (``G_yx != G_xy``). Our
assumption, kept in ``config/*.yaml`` under ``coupling``, is the usual mechanism of an eccentric
tube:

* the two bending modes have principal axes turned by ``principal_axis_rad`` from the electrode
  axes, and frequencies split by ``mode_split``: ``omega_{1,2}^2 = omega^2 (1 +- mode_split)``,
  each with Table I's damping ratio and DC gains. Off resonance the two modes add up to the
  single-mode model and their cross terms cancel; near the resonance they do not;
* the electrodes excite the modes along directions a little off the mode axes the sensors see
  (non-collocated actuation and sensing, ``actuation_skew`` = eta): mode 1 is driven along
  ``m1 + eta m2`` and mode 2 is seen along ``m2 - eta m1``. The modes still add up to the
  identity off resonance, but near it ``G_yx`` and ``G_xy`` differ, as Figs. 4, 5, 22, 23 show;
* the force of each electrode is skewed from its axis (``skew_x_rad``, ``skew_y_rad``): a small
  cross term at every frequency (below -30 dB).

With ``coupling.enabled: false`` both axes are exactly Table I (or II).

States: ``[q1, q1dot, q2, q2dot]`` (modal coordinates in the units of eqs. 10-11);
inputs ``[u_x, u_y]`` (the drive of the x+ and y+ electrodes as seen by the linear tube);
outputs ``[V_x-, V_y-, d_x, d_y]`` (V, V, um, um).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from piezo_scanner.core.config import get_float
from piezo_scanner.core.plant import AxisModel, StateSpace


@dataclass(frozen=True)
class Coupling:
    principal_axis_rad: float = 0.0
    mode_split: float = 0.0
    skew_x_rad: float = 0.0
    skew_y_rad: float = 0.0
    actuation_skew: float = 0.0

    @staticmethod
    def from_params(params) -> "Coupling":
        if not params.get("coupling.enabled", False):
            return Coupling()
        return Coupling(
            principal_axis_rad=get_float(
                params, "coupling.principal_axis_rad", low=-math.pi, high=math.pi, unit="rad"
            ),
            mode_split=get_float(params, "coupling.mode_split", low=0.0, high=0.2),
            skew_x_rad=get_float(params, "coupling.skew_x_rad", low=-0.2, high=0.2, unit="rad"),
            skew_y_rad=get_float(params, "coupling.skew_y_rad", low=-0.2, high=0.2, unit="rad"),
            actuation_skew=get_float(params, "coupling.actuation_skew", low=-0.5, high=0.5),
        )


@dataclass(frozen=True)
class TwoAxisTube:
    axis: AxisModel
    coupling: Coupling = Coupling()

    def modes(self) -> tuple[AxisModel, AxisModel]:
        """The two bending modes, ``omega_1,2^2 = omega^2 (1 +- mode_split)``, each with the damping
        ratio and the DC gains of the axis (:meth:`AxisModel.with_frequency_scaled`): the coupling's
        assumption of two modes of one tube, not an added mass."""
        e = self.coupling.mode_split
        return (
            self.axis.with_frequency_scaled(math.sqrt(1.0 + e)),
            self.axis.with_frequency_scaled(math.sqrt(1.0 - e)),
        )

    def state_space(self) -> StateSpace:
        c = self.coupling
        phi = c.principal_axis_rad
        m1 = np.array([math.cos(phi), math.sin(phi)])
        m2 = np.array([-math.sin(phi), math.cos(phi)])
        eta = c.actuation_skew
        f = np.array(
            [
                [math.cos(c.skew_x_rad), -math.sin(c.skew_y_rad)],
                [math.sin(c.skew_x_rad), math.cos(c.skew_y_rad)],
            ]
        )  # columns: electrode force directions
        # sensed mode directions (columns) and actuated ones (rows), with sense @ act = I
        m = np.column_stack([m1, m2 - eta * m1])
        modal_in = np.vstack([m1 + eta * m2, m2]) @ f  # [mode i, input j]
        A = np.zeros((4, 4))
        B = np.zeros((4, 2))
        C = np.zeros((4, 4))
        D = np.zeros((4, 2))
        for i, mode in enumerate(self.modes()):
            ss = mode.state_space()
            s = slice(2 * i, 2 * i + 2)
            A[s, s] = ss.A
            B[s, :] = ss.B @ modal_in[i : i + 1, :]
            # V outputs: Psi2 q_i projected on the axis; d outputs: the G_d state weights projected
            C[0:2, s] = np.outer(m[:, i], ss.C[0])
            C[2:4, s] = np.outer(m[:, i], ss.C[1])
        a = self.axis
        D[0:2, :] = a.d * np.eye(2)
        D[2:4, :] = a.c1 * np.eye(2)
        return StateSpace(A, B, C, D)
