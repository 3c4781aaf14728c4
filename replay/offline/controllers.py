"""The named controller configurations (``htv sweep --controllers``, ``htv paper``).

Each name is a tuple of ``--set`` assignments applied to the default
:class:`~htv_ctrl.config.ControllerConfig` (:func:`controller_config`), so a named
configuration is data that a ride log records like any other.  One table,
:data:`CONTROLLERS`, read by the sweep and by the paper's reproduction:

* ``default`` — the default configuration, whatever law it holds;
* ``paper`` — the paper's law as printed (§3, the digital form (30)–(33), the experiments'
  tuning of §4.4), every law key pinned so it stays that law when the default changes;
* ``fixed`` — the default with every adaptation rate zero: the same start gains, no adaptation;
* ``lqr`` — the state-feedback baseline the paper compares against (Figs 9–10), an LQR
  designed once on the nominal 85 kg plant by Bryson's rule (docs/baseline.md);
* ``state_feedback`` — the configuration's own ``baseline`` design (pole placement).
"""

from __future__ import annotations

import math

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError

#: the paper's law (§3): the reference models, rates and robust term of the experiments (§4.4:
#: γ1 = −4.3, γ3 = 2.34, ωn1 = 5, ωn2 = 10 rad/s, ξ1 = ξ2 = 0.707), the smooth robust term
#: tanh((a + b·t)·s) of (28)/(29), the model-matching start gains (8), no projection, no
#: leakage, no dead-zone, no bound on K.  The paper leaves γ2, γ4, a, b open: the project's
#: values of them (paper-notes.md, "Left open").  The nominal plant (a_pos, a_vel, b) is not
#: pinned: it is the vehicle's, shared by every controller.
_PAPER_TUNING = {"pitch": {"omega_n": 5.0, "xi": 0.707, "gamma": -4.3, "gamma_robust": -20.0},
                 "yaw": {"omega_n": 10.0, "xi": 0.707, "gamma": 2.34, "gamma_robust": 2.0}}
_PAPER_FORM = {"kp_init": "matched", "kd_init": "matched", "k_robust_init": 0.0, "robust": "tanh",
               "tanh_a": 500.0, "tanh_b": 50.0, "tanh_cap": 5000.0, "derivative": "filtered",
               "projection_ratio": 0.0, "k_robust_max": 0.0, "leakage": 0.0, "dead_zone": 0.0}
PAPER_LAW: tuple[str, ...] = ("regulator=adaptive", *(
    f"{channel}.{key}={value}" for channel, tuning in _PAPER_TUNING.items()
    for key, value in {**tuning, **_PAPER_FORM}.items()))
#: the sensing the ``paper`` configuration rides with: the paper's first-order filters on θP
#: and ωP (§4.1.2), at 20 Hz, with the acceleration compensation (beyond the paper) bounded to
#: 1 m/s² — the only first-order setting measured to keep 45, 85 and 130 kg riders upright on the
#: simulated vehicle (docs/filters.md §6: without the compensation every rider falls in 4-7 s)
PAPER_SENSING: tuple[str, ...] = ("filter.kind=lpf", "filter.theta_cutoff_hz=20", "filter.omega_cutoff_hz=20",
                                  "filter.accel_compensation=true", "filter.accel_compensation_max=1")

#: Bryson's rule for the LQR baseline (docs/baseline.md): the largest acceptable pitch [rad]
#: (2°, inside the arming limit of 3°) and pitch rate [rad/s] (20°/s, supervisor.nis_rate_max) ...
LQR_PITCH_MAX = (math.radians(2.0), math.radians(20.0))
#: ... the largest acceptable yaw error [rad] (2°, supervisor.steer_error_max) and its rate [rad/s]
#: (20°/s, the lean-and-turn heading's peak rate is 22.5°/s) ...
LQR_YAW_MAX = (math.radians(2.0), math.radians(20.0))
#: ... and the drive's torque [N·m] for either channel: both drivers at their 30 A limit
#: (tilt_observer.torque_max; by (2), |Cθ| + |Cδ| ≤ 2 × 24.5 N·m)
LQR_TORQUE_MAX = ControllerConfig().tilt_observer.torque_max


def bryson(channel: str, x_max: float, rate_max: float, u_max: float) -> tuple[str, ...]:
    """The ``--set`` assignments of an LQR design for ``channel`` by Bryson's rule:
    q_pos = 1/x_max² [1/rad²], q_vel = 1/rate_max² [s²/rad²], r = 1/u_max² [1/(N·m)²]."""
    return (f"baseline.{channel}.method=lqr", f"baseline.{channel}.q_pos={1.0 / x_max ** 2!r}",
            f"baseline.{channel}.q_vel={1.0 / rate_max ** 2!r}", f"baseline.{channel}.r={1.0 / u_max ** 2!r}")


#: named controller configurations: the ``--set`` assignments that make each from the default
CONTROLLERS: dict[str, tuple[str, ...]] = {
    "default": (),
    "paper": PAPER_LAW + PAPER_SENSING,
    # the default with no adaptation: every rate γ of (13)/(16)/(23)/(26) zero, the same start gains
    "fixed": ("pitch.gamma=0", "pitch.gamma_robust=0", "yaw.gamma=0", "yaw.gamma_robust=0"),
    "lqr": ("regulator=state_feedback", *bryson("pitch", *LQR_PITCH_MAX, LQR_TORQUE_MAX),
            *bryson("yaw", *LQR_YAW_MAX, LQR_TORQUE_MAX)),
    "state_feedback": ("regulator=state_feedback",),
}


def controller_config(name: str, settings=()) -> ControllerConfig:
    """The configuration of the named controller (:data:`CONTROLLERS`) with the
    ``settings`` ("KEY=VALUE") applied after its own (a setting may override one of them)."""
    try:
        own = CONTROLLERS[name]
    except KeyError:
        raise ConfigError(f"unknown controller {name!r}: expected one of {', '.join(CONTROLLERS)}") from None
    return ControllerConfig().with_settings(list(own)).with_settings(list(settings))
