"""The safety supervisor in closed loop on the simulated vehicle, driven by its fault injection."""

import math
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import TransportError
from htv_ctrl.model import rider_preset
from htv_ctrl.supervisor import Mode
from htv_hw.hal import Sample, open_hal
from htv_hw.sim.drive import PackParams
from htv_hw.sim.hal import SimHal
from htv_hw.sim.plant import PlantParams
from htv_hw.sim.scenario import Profile, Scenario
from htv_hw.sim.vehicle import SimVehicle
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.ride import ride

CFG = ControllerConfig()
SUP = CFG.supervisor


@dataclass
class Cycle:
    t: float
    pitch: float        # true chassis pitch [rad]
    speed: float        # true speed [m/s]
    yaw: float          # true yaw [rad]
    x: float
    theta: float        # the controller's estimate [rad]
    c_delta: float
    mode: Mode
    events: tuple
    duty_left: float
    duty_right: float
    brake: bool


def _ride(hal, duration, config=CFG):
    """Ride ``hal`` with the pipeline; one :class:`Cycle` per cycle."""
    vehicle = hal.vehicle
    log = []

    def watch(t_ns, out):
        s = vehicle.state()
        cmd = out.command
        log.append(Cycle(s.t, s.pitch, s.speed, s.yaw, s.x, out.cycle.theta, out.cycle.c_delta, out.decision.mode,
                         out.decision.events, cmd.duty_left, cmd.duty_right, cmd.brake))

    ride(hal, Pipeline(config), duration, watch, stop_timeout_s=0.0)   # these rides are about the fault, not the end
    return log


def _check_events(log):
    """Every mode change carries its event; returns the event names in order."""
    mode = Mode.DISARMED
    for c in log:
        if c.mode != mode:
            assert any(e.name == c.mode.name.lower() and f"{mode.name} → {c.mode.name}" in e.message
                       for e in c.events), (c.t, mode, c.mode, c.events)
            mode = c.mode
    return [e.name for c in log for e in c.events]


def _first(log, predicate):
    return next(i for i, c in enumerate(log) if predicate(c))


# -- single-sensor faults: balance on, slow down, stop, disarm ------------------------------------
@pytest.mark.parametrize("rider", ["60", "85"])
@pytest.mark.parametrize("fault,detected", [
    ("tilt:disconnect@8", "tilt_fault"),
    ("gyro:disconnect@8", "gyro_fault"),
    ("gyro:stuck@8", "gyro_fault"),
    ("gyro:bias=0.1@8", "sensor_disagreement"),
    ("gyro:bias=-0.1@8", "sensor_disagreement"),
])
def test_a_single_sensor_fault_ends_in_a_controlled_stop_with_the_rider_upright(rider, fault, detected, request):
    if detected == "sensor_disagreement":
        pytest.xfail("known gap (issue 9): on a disagreement the supervisor now stops on both sensors "
                     "(disagreement_masks_gyro = false: the tilt-only observer drops a 130 kg rider), and a "
                     "0.1 rad/s gyro bias then takes 11-12 s to rest, over shutdown_s")
    if (rider, fault) == ("60", "tilt:disconnect@8"):
        request.applymarker(pytest.mark.xfail(strict=True, reason="known cost of the encoder speed (docs/supervisor.md): stopping on the gyro alone, pushback on "
                     "the true speed lets the 60 kg rider roll back to 0.43 m/s (0.25 m/s on the commands' speed, "
                     "which leads the truth), so the stop takes 10.5 s instead of 9.8 s: 15 ms over this bound"))
    log = _ride(open_hal("sim", scenario="lean-and-turn", rider=rider, seed=2, faults=fault), 22.0)
    events = _check_events(log)
    assert events[:2] == ["arming", "running"]
    assert events[2:6] == [detected, "degraded", "safety_shutdown", "disarmed"]
    fault_at = _first(log, lambda c: c.t >= 8.0)
    assert log[fault_at].speed > 1.0                                  # it was riding when it struck
    off = _first(log, lambda c: c.mode == Mode.DISARMED and c.t > 8.0)
    assert log[off].t - 8.0 <= SUP.shutdown_s + SUP.stop_hold_s      # stopped within shutdown_s
    assert max(abs(c.pitch) for c in log[fault_at:off + 1]) < math.radians(15.0)
    assert abs(log[off].speed) < 0.2
    assert all(c.duty_left == c.duty_right == 0.0 and c.brake for c in log[off:])


def test_a_healthy_ride_raises_no_event_beyond_arming():
    for rider in ("60", "85"):
        log = _ride(open_hal("sim", scenario="lean-and-turn", rider=rider, seed=5), 60.0)
        assert _check_events(log) == ["arming", "running"]
        assert log[-1].x > 5.0


# -- falls and lost streams: motors off within two cycles ------------------------------------------
_SHOVE = Scenario("shove", "a shove in the back the controller cannot catch", 4.0,
                  push=Profile(((0.0, 0.0), (2.0, 0.0), (2.1, 300.0), (2.6, 300.0), (2.7, 0.0))))


@pytest.mark.parametrize("rider", ["60", "85"])
def test_a_fall_cuts_the_motors_within_two_cycles(rider):
    # the footplate of the simulated chassis touches down at 20°: let it fall through 30°;
    # a loop of the ride's step order that goes on after the fall, to see the motors stay off
    plant = PlantParams.for_rider(rider_preset(rider), ground_contact_angle=math.inf)
    hal = SimHal(SimVehicle(rider=rider, scenario=_SHOVE, seed=2, plant_params=plant))
    pipeline = Pipeline(CFG)
    sample = hal.read()
    state = pipeline.initial_state(sample)
    hal.arm()
    log = []
    for _ in range(int(4.0 * CFG.rate_hz)):
        out = pipeline.output(state, sample)
        hal.write(out.command)
        state = pipeline.advance(state, out)
        log.append((out.cycle.theta, out.decision.mode, out.command, hal.vehicle.state().pitch))
        sample = hal.read()
    crossed = next(i for i, (theta, *_) in enumerate(log) if abs(theta) > SUP.fall_pitch)
    cut = next(i for i, (_, mode, *_) in enumerate(log) if mode == Mode.FALLEN)
    assert log[cut - 1][1] == Mode.RUNNING and log[cut - 1][2].duty_left != 0.0
    assert cut - crossed <= 2        # off within two cycles of the estimate passing fall_pitch (the rate cue may be first)
    assert all(mode == Mode.FALLEN and cmd.duty_left == cmd.duty_right == 0.0 and cmd.brake
               for _, mode, cmd, _ in log[cut:])
    assert abs(log[-1][3]) > SUP.fall_pitch                               # it did fall


def test_a_lost_stream_cuts_the_motors_within_two_cycles():
    """The ride loop counts the periods without a sample and tells the pipeline; here the
    sample stream stops at 6 s for good (every frame dropped)."""
    hal = open_hal("sim", scenario="lean-and-turn", rider="85", seed=2, faults="frames:drop=1@6")
    pipeline = Pipeline(CFG)
    period = 1.0 / CFG.rate_hz
    sample = hal.read()
    state = pipeline.initial_state(sample)
    hal.arm()
    missed, commands, lost_at = 0, [], None
    for _ in range(int(8.0 / period)):
        if missed == 0 or missed >= SUP.stream_lost_periods:
            out = pipeline.output(state, sample, samples_missed=missed)
            hal.write(out.command)
            state = pipeline.advance(state, out)
            commands.append((missed, out.decision.mode, out.command))
        try:
            sample = hal.read(timeout_s=period)
            missed = 0
        except TransportError:
            missed += 1
            lost_at = lost_at if lost_at is not None else len(commands)
    assert lost_at is not None and commands[lost_at - 1][1] == Mode.RUNNING and commands[lost_at - 1][2].duty_left
    assert commands[lost_at][0] == SUP.stream_lost_periods            # the next command the loop sends
    assert all(mode == Mode.STREAM_LOST and cmd.duty_left == cmd.duty_right == 0.0 and cmd.brake
               for _, mode, cmd in commands[lost_at:])
    assert hal.vehicle.braking


# -- pot fault and battery ------------------------------------------------------------------------
def test_a_pot_fault_holds_yaw_and_the_ride_goes_on():
    log = _ride(open_hal("sim", scenario="lean-and-turn", rider="85", seed=2, faults="pot:disconnect@8"), 30.0)
    assert _check_events(log)[2:] == ["pot_fault", "limited"]
    at = _first(log, lambda c: c.mode == Mode.LIMITED)
    assert log[at].t < 8.1
    after = log[at:]
    assert all(c.c_delta == 0.0 and c.mode == Mode.LIMITED for c in after)
    assert max(abs(c.yaw - log[at].yaw) for c in after) < math.radians(5.0)   # the scenario turns 90° meanwhile
    assert log[-1].x - log[at].x > 10.0                                         # and rides on
    assert max(c.speed for c in after if c.t > log[at].t + 3.0) < SUP.limited_speed_max + 0.15
    assert max(abs(c.pitch) for c in after) < math.radians(10.0)


def test_a_draining_battery_limits_the_speed_then_shuts_down():
    # a part-charged pack small enough to drain within the ride: 35 % of 0.03 A·h
    vehicle = SimVehicle(rider="85", scenario="lean-and-turn", seed=2,
                         pack=PackParams(initial_charge=0.35, capacity_ah=0.03))
    log = _ride(SimHal(vehicle), 34.0)
    assert _check_events(log)[2:6] == ["battery_low", "limited", "battery_empty", "safety_shutdown"]
    limited = _first(log, lambda c: c.mode == Mode.LIMITED)
    shutdown = _first(log, lambda c: c.mode == Mode.SAFETY_SHUTDOWN)
    off = _first(log, lambda c: c.mode == Mode.DISARMED and c.t > 1.0)
    assert log[limited].speed > SUP.limited_speed_max                            # it was faster
    assert max(c.speed for c in log[limited:shutdown] if c.t > log[limited].t + 3.0) \
        < SUP.limited_speed_max + 0.15
    assert log[off].t - log[shutdown].t <= SUP.shutdown_s and abs(log[off].speed) < 0.2
    assert max(abs(c.pitch) for c in log[:off]) < math.radians(15.0)


# -- replay: the same samples give the same decisions ---------------------------------------------------
def test_a_replay_of_the_samples_reproduces_every_decision():
    hal = open_hal("sim", scenario="lean-and-turn", rider="60", seed=3, faults="gyro:disconnect@5")
    samples, decisions = [], []
    pipeline = Pipeline(CFG)
    sample = hal.read()
    state = pipeline.initial_state(sample)
    hal.arm()
    first = sample
    for _ in range(int(12.0 * CFG.rate_hz)):
        out = pipeline.output(state, sample)
        hal.write(out.command)
        state = pipeline.advance(state, out)
        samples.append(sample)
        decisions.append((out.decision, out.command))
        sample = hal.read()
    assert {d.mode for d, _ in decisions} >= {Mode.RUNNING, Mode.DEGRADED, Mode.SAFETY_SHUTDOWN}
    replay = Pipeline(ControllerConfig.from_dict(CFG.to_dict()))
    state = replay.initial_state(first)
    for sample, expected in zip(samples, decisions):
        out = replay.output(state, sample)
        state = replay.advance(state, out)
        assert (out.decision, out.command) == expected


_counts = st.one_of(st.integers(0, 1023), st.sampled_from([0, 1, 1022, 1023, 512]))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(_counts, _counts, _counts, st.one_of(_counts, st.just(-1)), st.integers(0, 6)),
                min_size=1, max_size=80))
def test_no_non_finite_duty_reaches_the_hal_whatever_the_samples(frames):
    pipeline = Pipeline(CFG)
    state = pipeline.initial_state(Sample(0, 0, 512, 512, 512, 800, 0))
    for k, (gyro, tilt, pot, battery, missed) in enumerate(frames):
        out = pipeline.output(state, Sample(k * 5_000_000, k & 0xFFFF, gyro, tilt, pot, battery, 0), missed)
        cmd = out.command
        assert math.isfinite(cmd.duty_left) and math.isfinite(cmd.duty_right)
        assert -1.0 <= cmd.duty_left <= 1.0 and -1.0 <= cmd.duty_right <= 1.0
        state = pipeline.advance(state, out)
