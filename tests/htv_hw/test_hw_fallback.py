"""The microcontroller's fallback law (htv_hw/fallback.py) on the plant, light to heavy riders.

The closed loop of (F5) on eq (3) linearised for each rider; the simulated vehicle caught
by the fallback alone; and a silent host in lean-and-turn, measured from the simulator's
truth.  The host there is a stand-in made of the law's own functions, riding at a speed
reference, so that every rider reaches about 1.3 m/s whatever the host controller's
tuning; tests/replay/test_replay_ride_fallback.py does the same with the real host.
"""

import math

import numpy as np
import pytest

from htv_ctrl.model import Rider, linearise, vehicle_params
from htv_hw import fallback as fb
from htv_hw.hal import PwmCommand, Status
from htv_hw.sim.hal import SimHal
from htv_hw.sim.scenario import Scenario
from htv_hw.sim.vehicle import SimVehicle

PARAMS = SimVehicle().fallback_params()
REST_SPEED = 0.1                 # m/s: at rest, the bound
UPRIGHT = math.radians(15.0)     # rad: upright, the bound


def closed_loop(mass: float, height: float, integral: bool) -> np.ndarray:
    """Eigenvalues of eq (3) (v, θ, ω; with ξ = ∫v while standing) under (F5)."""
    model = linearise(vehicle_params(Rider(mass, height)))
    a3 = model.A[np.ix_([1, 2, 3], [1, 2, 3])]
    b3 = model.B[[1, 2, 3], 0:1]
    gains = np.array([[PARAMS.k_speed, PARAMS.k_theta, PARAMS.k_omega]])
    if not integral:
        return np.linalg.eigvals(a3 + b3 @ gains)
    a = np.zeros((4, 4))
    a[0, 1] = 1.0
    a[1:, 1:] = a3
    b = np.vstack([[0.0], b3])
    return np.linalg.eigvals(a + b @ np.hstack([[[PARAMS.k_integral]], gains]))


@pytest.mark.parametrize("integral", [False, True], ids=["stopping", "standing"])
def test_the_law_balances_the_linearised_plant_of_every_rider(integral):
    for mass in range(45, 131, 5):
        for height in (1.55, 1.75, 1.95):
            poles = closed_loop(mass, height, integral)
            assert poles.real.max() < -0.2, (mass, height, poles)


def caught(mass: float, height: float, pitch_deg: float, seed: int = 0) -> tuple[list, list]:
    """The vehicle released at ``pitch_deg`` and caught by the fallback alone: armed, then
    the host silent from 10 ms.  (samples, true states) over 4 s."""
    scenario = Scenario("release", "released at a pitch, hands off", 4.0, initial_pitch=math.radians(pitch_deg))
    vehicle = SimVehicle(rider=Rider(mass, height), scenario=scenario, seed=seed, faults=["host:silent=100@0.01"])
    hal = SimHal(vehicle)
    hal.arm()
    samples, states = [], []
    for _ in range(800):
        samples.append(hal.read())
        states.append(vehicle.state())
        hal.write(PwmCommand(0, 0.5, 0.5))          # never arrives
    return samples, states


@pytest.mark.parametrize("mass, height", [(45, 1.55), (45, 1.95), (130, 1.55), (130, 1.95)])
def test_the_fallback_catches_light_and_heavy_riders(mass, height):
    samples, states = caught(mass, height, pitch_deg=3.0)
    assert not any(s.fallen for s in states)
    assert max(abs(s.pitch) for s in states) < math.radians(6.0)
    end = states[-200:]                                  # the last second
    assert all(abs(s.speed) < REST_SPEED and abs(s.pitch) < math.radians(2.0) for s in end)
    assert all(s.status & Status.FALLBACK for s in samples[20:])


def test_the_fallback_is_deterministic():
    first, second = caught(85, 1.75, 2.0, seed=4), caught(85, 1.75, 2.0, seed=4)
    assert first == second


def test_the_speed_ramp_ends_at_zero():
    assert fb.speed_reference(PARAMS, 1.3, 0.0) == 1.3
    assert fb.speed_reference(PARAMS, -1.0, 1.0) == pytest.approx(-0.5)
    assert fb.speed_reference(PARAMS, 1.3, 3.0) == 0.0


def test_the_duty_holds_the_wheel_speed_and_adds_the_torque():
    est = fb.FallbackEstimate(0.0, 0.0, 1.0, 5.0)
    no_torque = fb.duties(PARAMS, est, 0.0, 25.0)
    assert no_torque == pytest.approx(PARAMS.back_emf * 5.0 / 25.0)
    more = fb.duties(PARAMS, est, 10.0, 25.0)
    assert more - no_torque == pytest.approx(PARAMS.resistance * 5.0 / PARAMS.torque_constant / 25.0)
    assert fb.duties(PARAMS, est, 1e6, 25.0) == pytest.approx(
        (PARAMS.back_emf * 5.0 + PARAMS.resistance * PARAMS.current_limit) / 25.0)


# -- a silent host in lean-and-turn -------------------------------------------------------
def stand_in_ride(mass: float, height: float = 1.75, silent: str = "host:silent=2@8",
                  duration_s: float = 16.0) -> tuple[list, list]:
    """Lean-and-turn with a stand-in host that rides the law of (F5) at a speed reference
    up to 1.45 m/s (about 1.3 m/s at 8 s with the rider's lean), and ``silent``."""
    vehicle = SimVehicle(rider=Rider(mass, height), scenario="lean-and-turn", faults=[silent])
    hal = SimHal(vehicle)
    p = vehicle.fallback_params()
    hal.read()
    hal.arm()
    est, integral, applied = None, 0.0, (0.0, 0.0)
    samples, states = [], []
    for _ in range(int(duration_s * vehicle.rate_hz)):
        sample = hal.read()
        sense = vehicle.bridge_sense()   # the stand-in reads the driver's sense too
        est = (fb.first_estimate(p, sample.gyro, sample.tilt) if est is None
               else fb.estimate(p, est, sample.gyro, sample.tilt, sense, *applied))
        ref = min(1.45, max(0.0, 0.5 * (vehicle.t - 1.0)))
        integral += (est.speed - ref) * p.period_s
        duty = fb.duties(p, est, fb.torque(p, est, ref, integral), sense.bus_voltage)
        hal.write(PwmCommand(sample.seq, duty, duty))
        applied = (duty, duty)
        samples.append(sample)
        states.append(vehicle.state())
    return samples, states


def rest_after(states: list, t0: float) -> tuple[float, float] | None:
    """(time from ``t0`` [s], true pitch [rad]) of the first sample after which |v| stays
    below REST_SPEED to the end; None if it never does."""
    after = [s for s in states if s.t >= t0]
    for i, s in enumerate(after):
        if all(abs(q.speed) < REST_SPEED for q in after[i:]):
            return s.t - t0, s.pitch
    return None


@pytest.mark.parametrize("mass", [45, 130])
def test_a_host_silent_for_2_s_at_speed_ends_at_rest_upright(mass):
    samples, states = stand_in_ride(mass)
    at_8 = next(s for s in states if s.t >= 8.0)
    assert at_8.speed > 1.0                                       # riding when the host went silent
    assert not any(s.fallen for s in states)
    assert max(abs(s.pitch) for s in states if s.t >= 8.0) < UPRIGHT
    rest = rest_after(states, 8.0)
    assert rest is not None and rest[0] < 10.0 and abs(rest[1]) < UPRIGHT
    assert abs(states[-1].pitch) < math.radians(2.0)
    status = {round(s.t_ns * 1e-9, 3): s.status for s in samples}
    assert status[7.995] == Status.ARMED
    assert status[8.1] == Status.ARMED | Status.WATCHDOG_TRIPPED | Status.FALLBACK
    assert status[12.0] == Status.ARMED | Status.FALLBACK            # heard again, not re-armed
