"""Baseline: the fixed-gain state-feedback controller the paper compares against (Figs 9–10).

It runs on the same 2-state subsystems as the adaptive regulators, written in one
generic form ẍ = a_pos·x + a_vel·ẋ + b·u:

* pitch (5): x = θP, a_pos = A43, a_vel = 0,   b = B4, u = Cθ
* yaw (4):   x = δ,  a_pos = 0,   a_vel = A66, b = B6, u = Cδ

i.e. ẋ = A x + B u with A = [[0, 1], [a_pos, a_vel]], B = [0, b]ᵀ, and the law
u = −k_pos·x − k_vel·ẋ.  Two designs:

* ``"lqr"``: minimise ∫(q_pos·x² + q_vel·ẋ² + r·u²) dt; K = R⁻¹BᵀP with P the stabilising
  solution of AᵀP + PA − PBR⁻¹BᵀP + Q = 0 (:func:`scipy.linalg.solve_continuous_are`).
* ``"poles"``: closed loop s² + 2ξωn·s + ωn² (the reference model A_m of (10)), closed
  form k_pos = (a_pos + ωn²)/b, k_vel = (a_vel + 2ξωn)/b — for the nominal plant these are
  the model-matching gains K° of (8), so the baseline is what the adaptive regulator
  converges to when the rider is the nominal one.

Design happens once at build time (numpy/scipy allowed); :meth:`StateFeedback.torque`
is the per-cycle law in plain arithmetic.  Equations: ``docs/filters.md``.
"""

from __future__ import annotations

import cmath
from dataclasses import dataclass, field, fields

import numpy as np
import scipy.linalg

from htv_ctrl.adaptive import model_matching_gains
from htv_ctrl.configio import bounds as _meta
from htv_ctrl.configio import is_finite_number as _finite
from htv_ctrl.errors import ConfigError
from htv_ctrl.model import PlantChannel

METHODS = ("lqr", "poles")
"""The design methods :class:`StateFeedbackDesign` accepts."""




@dataclass(frozen=True, slots=True)
class StateFeedbackDesign:
    """Design parameters of one state-feedback controller.

    ``method`` ``"lqr"`` uses ``q_pos``, ``q_vel``, ``r``; ``"poles"`` uses ``omega_n``,
    ``xi``.  LQR weight units are for the pitch loop (x in rad, u in N·m); only the
    ratios q/r matter.  Defaults: poles at ωn = 10 rad/s, ξ = 0.707 (the paper's
    simulation, §4.1) and LQR weights for the pitch loop (see :data:`DEFAULT_PITCH_DESIGN`,
    :data:`DEFAULT_YAW_DESIGN`).
    """

    method: str = field(default="poles", metadata={
        "choices": METHODS, "doc": "design method: 'lqr' or 'poles'"})
    q_pos: float = field(default=400.0, metadata=_meta(
        0.0, 1e12, "1/rad^2", "LQR weight on x^2", exclusive=True))
    q_vel: float = field(default=4.0, metadata=_meta(
        0.0, 1e12, "s^2/rad^2", "LQR weight on xdot^2"))
    r: float = field(default=1e-5, metadata=_meta(
        0.0, 1e12, "1/(N m)^2", "LQR weight on u^2", exclusive=True))
    omega_n: float = field(default=10.0, metadata=_meta(
        0.0, 1000.0, "rad/s", "natural frequency of the placed closed-loop poles",
        exclusive=True))
    xi: float = field(default=0.707, metadata=_meta(
        0.0, 10.0, "", "damping ratio of the placed closed-loop poles", exclusive=True))

    def __post_init__(self) -> None:
        owner = type(self).__name__
        if self.method not in METHODS:
            raise ConfigError(f"{owner}.method = {self.method!r}: must be one of {METHODS}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "method" and not _finite(value):
                raise ConfigError(f"{owner}.{f.name} = {value!r}: must be a finite number")
        for name in ("q_pos", "r", "omega_n", "xi"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"{owner}.{name} = {getattr(self, name)!r}: must be > 0")
        if self.q_vel < 0.0:
            raise ConfigError(f"{owner}.q_vel = {self.q_vel!r}: must be >= 0")


DEFAULT_PITCH_DESIGN = StateFeedbackDesign()
"""Recommended pitch baseline: poles at ωn = 10 rad/s, ξ = 0.707 (paper §4.1 simulation).
With ``method="lqr"`` its weights (Bryson's rule: 0.05 rad, 0.5 rad/s; r = 1e-5) give
poles −6.8 ± 4.3j rad/s for Table 2's A43 = 7, B4 = −0.0102."""

DEFAULT_YAW_DESIGN = StateFeedbackDesign(r=0.03)
"""Recommended yaw baseline: poles at ωn = 10 rad/s, ξ = 0.707 (paper §4.1 simulation).
With ``method="lqr"`` its weights (0.05 rad, 0.5 rad/s; r = 0.03, scaled by (B6/B4)²)
give poles −6.6 ± 4.7j rad/s for Table 2's A66 = −0.04, B6 = 0.57."""


def _check_plant(a_pos: float, a_vel: float, b: float) -> None:
    """Reject a plant that cannot be designed for: non-finite numbers or b = 0."""
    for name, value in (("a_pos", a_pos), ("a_vel", a_vel), ("b", b)):
        if not _finite(value):
            raise ConfigError(f"plant {name} = {value!r}: must be a finite number")
    if b == 0.0:
        raise ConfigError("plant b = 0.0: the input gain must be non-zero, "
                          "the subsystem is uncontrollable")



def _lqr_gains(a_pos: float, a_vel: float, b: float,
               q_pos: float, q_vel: float, r: float) -> tuple[float, float]:
    """LQR gains (k_pos, k_vel): K = R⁻¹BᵀP, P the stabilising solution of the continuous
    algebraic Riccati equation AᵀP + PA − PBR⁻¹BᵀP + Q = 0, Q = diag(q_pos, q_vel), R = r."""
    a, b_mat = PlantChannel(a_pos, a_vel, b).matrices()
    p = scipy.linalg.solve_continuous_are(a, b_mat, np.diag([q_pos, q_vel]), np.array([[r]]))
    k = (b_mat.T @ p) / r
    return float(k[0, 0]), float(k[0, 1])



@dataclass(frozen=True, slots=True)
class StateFeedback:
    """A built state-feedback controller u = −k_pos·x − k_vel·ẋ for ẍ = a_pos·x + a_vel·ẋ + b·u.

    ``k_pos`` [u-units/rad], ``k_vel`` [u-units·s/rad]; the plant coefficients it was
    designed for are kept so the closed loop can be reported.
    """

    k_pos: float
    k_vel: float
    a_pos: float
    a_vel: float
    b: float

    @classmethod
    def design(cls, design: StateFeedbackDesign, a_pos: float, a_vel: float,
               b: float) -> "StateFeedback":
        """Build from ``design`` for the plant ẍ = a_pos·x + a_vel·ẋ + b·u.

        Raises :class:`ConfigError` for a non-finite coefficient or b = 0 (uncontrollable).
        """
        _check_plant(a_pos, a_vel, b)
        if design.method == "lqr":
            k_pos, k_vel = _lqr_gains(a_pos, a_vel, b, design.q_pos, design.q_vel, design.r)
        else:
            k_pos, k_vel = model_matching_gains(PlantChannel(a_pos, a_vel, b), design.omega_n, design.xi)
        return cls(k_pos, k_vel, float(a_pos), float(a_vel), float(b))

    @classmethod
    def pitch(cls, design: StateFeedbackDesign, a43: float, b4: float) -> "StateFeedback":
        """Pitch baseline on subsystem (5): θ̈P = A43·θP + B4·Cθ."""
        return cls.design(design, a43, 0.0, b4)

    @classmethod
    def yaw(cls, design: StateFeedbackDesign, a66: float, b6: float) -> "StateFeedback":
        """Yaw baseline on subsystem (4): δ̈ = A66·δ̇ + B6·Cδ."""
        return cls.design(design, 0.0, a66, b6)

    def torque(self, x: float, x_dot: float) -> float:
        """Control input u = −k_pos·x − k_vel·ẋ (N·m for Cθ/Cδ; x [rad], ẋ [rad/s])."""
        return -self.k_pos * x - self.k_vel * x_dot

    def closed_loop_poles(self) -> tuple[complex, complex]:
        """Roots [1/s] of s² + (b·k_vel − a_vel)·s + (b·k_pos − a_pos), the closed-loop
        characteristic polynomial det(sI − A + BK)."""
        c1 = self.b * self.k_vel - self.a_vel
        c0 = self.b * self.k_pos - self.a_pos
        root = cmath.sqrt(c1 * c1 - 4.0 * c0)
        return (-c1 + root) / 2.0, (-c1 - root) / 2.0
