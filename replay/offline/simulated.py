"""Simulated rides and the closed-loop what-if on an identified plant.

The what-if (:func:`what_if`) runs the full simulator — nonlinear plant, drive, sensors —
with its rider fitted so that the simulator's linearisation equals the identified plant
(:func:`rider_for`); :func:`what_if_change` rides it before and after a configuration change.
:func:`simulate_ride` is one closed-loop ride on the simulator, as the controller saw it
(:class:`~replay.offline.identify.RideArrays`) and as it really went (:class:`SimTruth`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.optimize

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.metrics import control_effort, iae
from htv_ctrl.model import Chassis, Rider, linearise, rider_preset, vehicle_params
from htv_hw.sim.hal import SimHal
from htv_hw.sim.scenario import Scenario
from htv_hw.sim.vehicle import SimVehicle
from replay.offline.identify import Identification, IdentificationError, RideArrays
from replay.offline.whatif import config_differences
from replay.vehicle.excitation import Excitation
from replay.vehicle.pipeline import PipelineOutput
from replay.vehicle.excitation import ride_pipeline
from replay.vehicle.ride import ride as run_ride


@dataclass(frozen=True, eq=False)
class SimTruth:
    """The simulator's true state per cycle: ``t`` [s of simulated time], chassis
    ``pitch`` θ [rad], ``speed`` v [m/s], ``yaw_error`` δ − δ_ref [rad], rider ``lean``
    λ [rad]."""

    t: np.ndarray
    pitch: np.ndarray
    speed: np.ndarray
    yaw_error: np.ndarray
    lean: np.ndarray


@dataclass(frozen=True, eq=False)
class SimulatedRide:
    """A ride on the simulator: the controller's view (``arrays``), the ``truth`` and the
    ride loop's ``summary``."""

    arrays: RideArrays
    truth: SimTruth
    summary: dict


def simulate_ride(config: ControllerConfig, rider: str | Rider = "85", scenario: str | Scenario = "lean-and-turn",
                  duration_s: float | None = None, seed: int = 0, excitation: Excitation | None = None,
                  chassis: Chassis = Chassis()) -> SimulatedRide:
    """Ride the simulated vehicle (``rider`` on ``chassis``, ``scenario``, noise ``seed``)
    closed-loop with ``config`` for ``duration_s`` [s] (default: the scenario's); with
    ``excitation`` the ride is an identification ride (:class:`ExcitedPipeline`)."""
    vehicle = SimVehicle(rider=rider, scenario=scenario, seed=seed, rate_hz=config.rate_hz, chassis=chassis)
    duration_s = vehicle.scenario.duration_s if duration_s is None else duration_s
    loop = ride_pipeline(config, excitation)
    times, outputs, truth = [], [], []

    def record(t_ns: int, out: PipelineOutput) -> None:
        s = vehicle.state()
        times.append(t_ns)
        outputs.append(out)
        truth.append((s.t, s.pitch, s.speed, s.yaw - s.yaw_ref, s.lean))

    summary = run_ride(SimHal(vehicle), loop, duration_s, record, stop_timeout_s=0.0)  # a measurement: no stop
    if not outputs:
        raise IdentificationError("the simulated ride produced no cycles")
    return SimulatedRide(RideArrays.from_outputs(times, outputs, config.rate_hz),
                         SimTruth(*np.array(truth, dtype=float).T), summary)


def rider_for(identification: Identification, chassis: Chassis = Chassis(), tolerance: float = 1e-3) -> Rider:
    """The rider on ``chassis`` — mass, height and yaw radius of gyration fitted, the
    pitch radius of gyration nominal — whose exact linearisation (:func:`~htv_ctrl.model.
    linearise`) has the identified A43, B4 and B6, each within ``tolerance`` (relative).
    A66 follows from the chassis' friction and the fitted yaw inertia.  IdentificationError
    when no rider of 20–200 kg and 1.0–2.3 m gives the plant."""
    target = np.array([identification.a43, identification.b4, identification.b6])
    if not (target[0] > 0 and target[1] < 0 and target[2] > 0):
        raise IdentificationError(f"no rider gives A43 = {target[0]:.4g}, B4 = {target[1]:.4g}, "
                                  f"B6 = {target[2]:.4g} (a rider needs A43 > 0, B4 < 0, B6 > 0)")
    nominal = rider_preset("85")

    def rider(p: np.ndarray) -> Rider:
        return Rider(float(p[0]), float(p[1]), pitch_gyration=nominal.pitch_gyration, yaw_gyration=float(p[2]))

    def mismatch(p: np.ndarray) -> np.ndarray:
        model = linearise(vehicle_params(rider(p), chassis))
        return np.array([model.pitch.a_pos, model.pitch.b, model.yaw.b]) / target - 1.0

    fit = scipy.optimize.least_squares(mismatch, [nominal.mass, nominal.height, nominal.yaw_gyration],
                                       bounds=([20.0, 1.0, 1e-3], [200.0, 2.3, 0.5]), x_scale=[10.0, 0.1, 0.01])
    worst = float(np.max(np.abs(fit.fun)))
    if worst > tolerance:
        raise IdentificationError(f"no rider of 20-200 kg and 1.0-2.3 m on this chassis gives A43 = {target[0]:.4g}, "
                                  f"B4 = {target[1]:.4g}, B6 = {target[2]:.4g} (the closest misses by "
                                  f"{100.0 * worst:.1f} %): the simulator cannot represent this plant")
    best = rider(fit.x)
    return replace(best, name=f"identified ({best.mass:.1f} kg, {best.height:.2f} m)")


@dataclass(frozen=True, eq=False)
class WhatIf:
    """A closed-loop rerun on the identified plant: the ``rider`` fitted to it, the
    simulated ``ride``, and ``metrics`` (:mod:`htv_ctrl.metrics`): ``pitch_iae`` ∫|θ| dt and
    ``yaw_iae`` ∫|δ − δ_ref| dt [rad·s], ``pitch_effort`` ∫Cθ² dt and ``yaw_effort``
    ∫Cδ² dt [N²·m²·s], ``max_abs_pitch_deg`` [°], the ride's ``faults`` (a fall ends it) and
    the supervisor's ``final_mode``."""

    rider: Rider
    ride: SimulatedRide
    metrics: dict


def what_if(identification: Identification, config: ControllerConfig, duration_s: float,
            scenario: str | Scenario = "lean-and-turn", seed: int = 0, chassis: Chassis = Chassis()) -> WhatIf:
    """How the vehicle would have moved with ``config``: the full simulator with its rider
    fitted to the identified plant (:func:`rider_for`) riding ``scenario`` for
    ``duration_s`` [s], sensor noise ``seed``.  The rider's inputs (lean, handlebar) come
    from the scenario: a log does not hold them."""
    rider = rider_for(identification, chassis)
    sim = simulate_ride(config, rider, scenario, duration_s, seed, chassis=chassis)
    t, truth, arrays = sim.truth.t, sim.truth, sim.arrays
    metrics = {
        "pitch_iae": iae(t, truth.pitch),
        "yaw_iae": iae(t, truth.yaw_error),
        "pitch_effort": control_effort(t, arrays.c_theta),
        "yaw_effort": control_effort(t, arrays.c_delta),
        "max_abs_pitch_deg": float(np.degrees(np.max(np.abs(truth.pitch)))),
        "faults": list(sim.summary["faults"]),
        "final_mode": sim.summary["final_mode"],
    }
    return WhatIf(rider, sim, metrics)


def what_if_change(identification: Identification, original: ControllerConfig, changed: ControllerConfig,
                   duration_s: float, scenario: str | Scenario = "lean-and-turn", seed: int = 0) -> dict:
    """Before and after a configuration change, closed loop on the identified plant:
    :func:`what_if` with ``original`` and with ``changed`` (same rider, scenario, noise
    ``seed``, ``duration_s`` [s]).  Plain data: the fitted ``rider`` (mass [kg], height
    [m], yaw radius of gyration as a fraction of the height), the ``changed`` keys {dotted key: [original,
    changed]}, and the ``before`` and ``after`` metrics of :class:`WhatIf`."""
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"what-if duration must be > 0 s, got {duration_s}")
    before = what_if(identification, original, duration_s, scenario, seed)
    after = what_if(identification, changed, duration_s, scenario, seed)
    rider = before.rider
    return {"rider": {"name": rider.name, "mass_kg": rider.mass, "height_m": rider.height,
                      "yaw_gyration": rider.yaw_gyration},
            "changed": {key: list(pair) for key, pair in config_differences(original, changed).items()},
            "duration_s": duration_s, "scenario": scenario if isinstance(scenario, str) else scenario.name,
            "seed": seed, "before": before.metrics, "after": after.metrics}
