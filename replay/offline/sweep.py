"""``htv sweep``: closed-loop simulated rides over a matrix, measured by the simulator's truth.

The matrix is riders (mass × height, or rider files) × scenarios × faults × seeds ×
controllers (named configurations, :data:`replay.offline.controllers.CONTROLLERS`).  Each ride (:func:`run_ride`) is
what ``htv ride --fast`` does on the sim backend: the same :func:`~replay.vehicle.excitation.ride_pipeline`,
the same :class:`~replay.vehicle.ride.RideLoop` (so it ends as a ride ends, with the loop's safe stop),
the same ``open_hal("sim", …, faults=…)`` — any ``--fault`` spec works — on an unpaced
:class:`~htv_hw.sim.hal.SimHal`.  Two taps feed the measure: the vehicle's
:attr:`~htv_hw.sim.vehicle.SimVehicle.on_sample` gives the truth of every simulated sample
(:class:`~htv_hw.sim.vehicle.SampleTruth`), and a :class:`RideTrace` in the recorder's place
gets every cycle (the estimate θ̂, Cθ, Cδ, the mode, the gains) and every event.  Nothing
is measured from the controller's estimates except what says so (``est_*``).  What the
adaptation did is measured on the simulated rider's own linearised plant: the closed-loop
ωn and ξ the gains at the end of the ride give it (:func:`closed_loop`), against the
configured reference model.

Two things a ride log cannot show, the simulator can.  When the supervisor cuts the motors
of a vehicle still off the ground, a twin of the vehicle (a deep copy at that cycle) rides
on for :data:`HOLD_CHECK_S` with the controller's own duties and the supervisor ignored
(:func:`would_hold`): if the twin falls, the vehicle was falling anyway and the cut was
the right answer; if it stays up, the cut dropped an upright rider.  And when the ride
ends on a declared fall (the loop stops at FALLEN, now before the ground), the physics
runs on with the motors as the loop left them, up to :data:`TAIL_S`, so that the ground
contact is seen.

The rides run on :mod:`replay.offline.batch`'s runners (one process, ``--jobs`` processes, or a
Dask ``--scheduler``); a ride that raises becomes a row with ``error`` set, never the end of
the sweep.  :func:`totals` sums the rows; :mod:`replay.offline.sweep_report` writes ``sweep.md``,
``sweep.json`` and two figures.  Definitions of every field: :data:`RESULT_SCHEMA` and
docs/sweep.md.  A new per-ride figure goes into :func:`measure` (and the schema).
"""

from __future__ import annotations

import copy
import math
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from htv_ctrl.closedloop import natural_frequency_damping
from htv_ctrl.errors import ConfigError, DeviceFault
from htv_ctrl.model import Rider, linearise, load_rider, rider_of
from htv_ctrl.supervisor import Fault, Mode
from htv_hw.hal import open_hal
from htv_hw.sim.drive import BridgeMode
from htv_hw.sim.faults import parse_faults
from htv_hw.sim.scenario import scenario_preset
from htv_hw.sim.vehicle import SampleTruth, SimVehicle
from replay.offline import batch
from replay.offline.controllers import controller_config
from replay.vehicle.pipeline import Pipeline, PipelineOutput, PipelineState
from replay.vehicle.excitation import ride_pipeline
from replay.vehicle.ride import RideLoop

#: the fault entry of a ride without a fault
NO_FAULT = "none"
#: |v| below which the vehicle is at rest [m/s] ...
REST_SPEED_MPS = 0.1
#: ... held this long [s]
REST_HOLD_S = 0.5
#: a motor cut faster than this on a vehicle that has not fallen counts in the totals [m/s]
CUT_SPEED_MPS = 0.3
#: events of at least this level are listed per ride (foxglove.LogLevel WARNING) ...
EVENT_LEVEL = 3
#: ... except the loop's deadline overruns: host timing, which an unpaced ride does not keep
#: (counted in ``overruns``)
OVERRUN_EVENT = "deadline overrun"
#: at most this many events (and motor cuts) listed per ride (all are counted)
EVENTS_LISTED = 20
#: how long a twin with the motors left driving must stay off the ground for a cut to count
#: as dropping an upright rider [s] (a vehicle cut at riding speed is on the ground in about 0.5 s)
HOLD_CHECK_S = 1.5
#: after the loop stopped at a declared fall, the physics runs on this long at most [s]
TAIL_S = 1.0
#: the most values one range may give (a typo must not plan a billion rides)
MAX_RANGE = 10_000
#: the progress bar's description and unit
SWEEP_BAR = ("sweep", "ride")
_DRIVE = int(BridgeMode.DRIVE)
_COLUMN = {name: i for i, name in enumerate(SampleTruth._fields)}


# -- the matrix ------------------------------------------------------------------------------
def parse_values(texts, kind=float, what: str = "value") -> list:
    """The values of ``texts`` (strings, each a comma list of numbers and inclusive ranges
    ``START:STOP:STEP``; ``START:STOP`` steps by 1): ``kind`` (float or int) values in
    order.  ConfigError naming ``what`` for a malformed one."""
    values = []
    for text in texts:
        for item in str(text).split(","):
            item = item.strip()
            if not item:
                continue
            try:
                parts = [kind(p) for p in item.split(":")]
            except ValueError:
                raise ConfigError(f"bad {what} {item!r}: expected a number or START:STOP[:STEP]") from None
            if len(parts) == 1:
                values.append(parts[0])
                continue
            if len(parts) > 3:
                raise ConfigError(f"bad {what} range {item!r}: expected START:STOP[:STEP]")
            start, stop, step = parts if len(parts) == 3 else (*parts, kind(1))
            if not (step > 0 and stop >= start and all(map(math.isfinite, (start, stop, step)))):
                raise ConfigError(f"bad {what} range {item!r}: needs STOP >= START and STEP > 0")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            if count > MAX_RANGE:
                raise ConfigError(f"{what} range {item!r} has {count} values: at most {MAX_RANGE}")
            values += [kind(round(start + i * step, 9)) for i in range(count)]
    return values


def riders(specs, heights) -> list[Rider]:
    """The riders of ``specs`` (strings: comma lists of masses [kg] and ranges, each at
    every height of ``heights`` [m], or rider TOML files with their own height)."""
    out: list[Rider] = []
    for text in specs:
        for item in str(text).split(","):
            item = item.strip()
            if item.endswith(".toml"):
                out.append(load_rider(item))
            elif item:
                out += [rider_of(mass, height) for mass in parse_values([item], float, "rider mass")
                        for height in heights]
    if not out:
        raise ConfigError("no rider given")
    return out


def fault_entries(texts) -> list[str]:
    """The fault entries of ``texts`` (each a ``;``-separated list; an entry is any
    ``--fault`` spec, several faults of one ride joined by commas, or ``none``), each
    checked."""
    entries = [part.strip() for text in texts for part in str(text).split(";") if part.strip()]
    for entry in entries:
        if entry != NO_FAULT:
            parse_faults(entry)
    return entries or [NO_FAULT]


@dataclass(frozen=True)
class SweepTask:
    """One ride of the sweep: ``rider`` on ``scenario`` with ``fault`` (a ``--fault``
    spec or ``none``), noise ``seed``, the named ``controller`` with ``settings``
    applied, for ``duration_s`` [s] of samples."""

    rider: Rider
    scenario: str
    fault: str
    seed: int
    controller: str
    duration_s: float
    settings: tuple[str, ...] = ()

    def identity(self) -> dict:
        """The fields that name the ride in its row."""
        return {"rider_kg": self.rider.mass, "height_m": self.rider.height, "rider": self.rider.name,
                "scenario": self.scenario, "fault": self.fault, "seed": self.seed, "controller": self.controller}


def plan(rider_list: list[Rider], scenarios, faults, seeds, controllers, duration_s: float | None = None,
         settings=()) -> list[SweepTask]:
    """Every combination, riders outermost; ``duration_s`` None: each scenario's own
    length.  Checks scenarios, controllers (with ``settings``) and the duration."""
    if duration_s is not None and not 0.0 < duration_s <= 86400.0:
        raise ConfigError(f"--duration must be between 0 and 86400 s, got {duration_s}")
    lengths = {name: scenario_preset(name).duration_s for name in scenarios}
    for name in controllers:
        controller_config(name, settings)
    if not (scenarios and seeds and controllers):
        raise ConfigError("the sweep needs at least one scenario, seed and controller")
    return [SweepTask(rider, scenario, fault, int(seed), controller,
                      lengths[scenario] if duration_s is None else float(duration_s), tuple(settings))
            for rider in rider_list for scenario in scenarios for fault in faults for seed in seeds
            for controller in controllers]


# -- one ride --------------------------------------------------------------------------------
def would_hold(vehicle: SimVehicle, pipeline: Pipeline, before: PipelineState, out: PipelineOutput,
               seconds: float = HOLD_CHECK_S) -> bool | None:
    """Whether ``vehicle``, its motors left driving from this cycle on with the
    controller's own duties — ``out``, computed from ``before`` — shaped by the H-bridge
    adapter and adapted as if engaged, the supervisor ignored, stays off the ground for
    ``seconds``.  Rides a deep copy; ``vehicle`` is untouched.  None when the twin's
    bridges refuse a duty (DeviceFault)."""
    hook, vehicle.on_sample = vehicle.on_sample, None
    try:
        twin = copy.deepcopy(vehicle)
    finally:
        vehicle.on_sample = hook
    state = before
    try:
        for _ in range(int(round(seconds * vehicle.rate_hz))):
            bridge_state, bridge = pipeline.bridge.step(state.bridge, out.cycle.duty_left, out.cycle.duty_right)
            twin.apply(bridge.command(0), armed=True)
            state = PipelineState(pipeline.controller.advance(state.controller, out.cycle, True),
                                  out.supervisor_state, bridge_state, out.encoder_state)
            sample = twin.next_sample()
            if twin.plant.fallen:
                return False
            out = pipeline.output(state, sample)
    except DeviceFault:
        return None
    return True


@dataclass
class RideTrace:
    """What one ride leaves for the measure: the truth of every simulated sample
    (:meth:`truth`, the vehicle's ``on_sample``) and, standing in for the ride loop's
    recorder, every cycle and event.  ``vehicle`` is read after each cycle's command is
    written; with a ``pipeline``, every cycle that cuts the motors of a vehicle still off
    the ground asks :func:`would_hold` (kept in ``holds`` by the cycle's sample time; the
    first :data:`EVENTS_LISTED` cuts)."""

    vehicle: SimVehicle | None
    pipeline: Pipeline | None = None
    truths: list[SampleTruth] = field(default_factory=list)
    cycles: list[tuple] = field(default_factory=list)      # (t_ns, θ̂, Cθ, Cδ, mode, bridge after the write)
    events: list[tuple] = field(default_factory=list)      # (t_ns, level, name, message)
    first_state: PipelineState | None = None
    last_state: PipelineState | None = None
    last_out: PipelineOutput | None = None
    last_bridge: int = int(BridgeMode.COAST)
    holds: dict[int, bool | None] = field(default_factory=dict)
    loop_samples: int = 0   # the truths while the ride loop ran (the rest: the tail after a declared fall)
    # the recorder's counters, which the ride loop reads: nothing is written, nothing lost
    drops: int = 0
    errors: int = 0
    last_error: str = ""

    def truth(self, sample_truth: SampleTruth) -> None:
        """Keep one sample's truth."""
        self.truths.append(sample_truth)

    def record_cycle(self, t_ns, sample, out, timing, state, samples_missed=0, *later, **later_named) -> None:
        """The ride loop's per-cycle call (:meth:`replay.vehicle.recorder.Recorder.record_cycle`;
        ``later``, ``later_named``: the loop's further inputs a newer loop may log, not
        measured here)."""
        c = out.cycle
        bridge = self.vehicle.drive.mode
        self.cycles.append((sample.t_ns, c.theta, c.c_theta, c.c_delta, int(out.decision.mode), bridge))
        if self.first_state is None:
            self.first_state = state
        if (self.pipeline is not None and self.last_bridge == _DRIVE and bridge != _DRIVE
                and not self.vehicle.plant.fallen and len(self.holds) < EVENTS_LISTED):
            self.holds[sample.t_ns] = would_hold(self.vehicle, self.pipeline, self.last_state, out)
        self.last_state, self.last_out = state, out
        self.last_bridge = bridge

    def record_event(self, t_ns: int, level: int, message: str, name: str, file: str = "", line: int = 0,
                     **later_named) -> None:
        """The ride loop's event call."""
        self.events.append((t_ns, level, name, message))

    def record_supervisor(self, t_ns: int, mode: str, reason: str, flags: int, *later, **later_named) -> None:
        """The ride loop's mode-change call: the modes are taken per cycle instead."""


def _gains(state) -> dict:
    """K̂P, K̂D, K of both regulators in ``state`` (a PipelineState)."""
    ctl = state.controller
    return {channel: {"kp_hat": _number(r.kp_hat), "kd_hat": _number(r.kd_hat), "k_robust": _number(r.k_robust)}
            for channel, r in (("pitch", ctl.pitch), ("yaw", ctl.yaw))}


def _number(x: float) -> float | None:
    """``x`` as a JSON number; None for NaN or ±inf."""
    return float(x) if math.isfinite(x) else None


def _at_rest(t: np.ndarray, speed: np.ndarray, pitch: np.ndarray, since_s: float,
             period_s: float) -> tuple[float | None, float | None]:
    """(time [s], true pitch [rad]) of the first moment from ``since_s`` on at which |v|
    stays below :data:`REST_SPEED_MPS` for :data:`REST_HOLD_S`; (None, None) if never."""
    hold = max(1, int(round(REST_HOLD_S / period_s)))
    slow = np.abs(speed) < REST_SPEED_MPS
    if len(slow) < hold:
        return None, None
    run = np.concatenate(([0], np.cumsum(slow)))
    resting = (run[hold:] - run[:-hold]) == hold          # samples k..k+hold-1 all slow
    candidates = np.flatnonzero(resting & (t[:len(resting)] >= since_s))
    if not len(candidates):
        return None, None
    k = candidates[0]
    return float(t[k]), float(pitch[k])


def _driving(truth: np.ndarray, end_bridge: int) -> tuple[np.ndarray, np.ndarray]:
    """(driving, with duty): whether the bridges drove, and drove with a nonzero duty,
    over the period up to each sample and, last, after the last sample (``end_bridge``,
    the bridges after the loop's safe stop): N + 1 values for N samples."""
    driving = np.append(truth[:, _COLUMN["bridge"]], end_bridge) == _DRIVE
    duty = np.append((truth[:, _COLUMN["duty_left"]] != 0.0) | (truth[:, _COLUMN["duty_right"]] != 0.0), False)
    return driving, driving & duty


def _cuts(truth: np.ndarray, driving: np.ndarray, last_bridge: int, loop_last: int, mode_at: dict,
          holds: dict) -> list[dict]:
    """Every motor cut: the bridges stop driving (brake or coast) after driving
    (``driving`` from :func:`_driving`).  A cut at sample k is decided after sample k
    (the bridges change over the next period), at that sample's true speed; ``cause``
    the supervisor's mode at that cycle when its command stopped the bridges (``mode_at``:
    sample time → (mode, bridge after that cycle's command)), ``between cycles`` when
    they stopped with no cycle's command (the ride loop's stop on a lost stream, or the
    microcontroller's own watchdog or fallback), or ``ride end`` (the loop's safe stop
    after sample ``loop_last`` when the last cycle's command, ``last_bridge``, drove);
    ``would_hold`` from ``holds`` (:func:`would_hold`; None: not asked)."""
    cut_at = np.flatnonzero(driving[:-1] & ~driving[1:])   # driving up to sample k, not after it
    cuts = []
    for k in cut_at:
        t_ns = int(truth[k, _COLUMN["t_ns"]])
        if k == loop_last and last_bridge == _DRIVE:
            cause = "ride end"
        elif t_ns in mode_at and mode_at[t_ns][1] != _DRIVE:
            cause = Mode(mode_at[t_ns][0]).name
        else:
            cause = "between cycles"
        cuts.append({"t_s": float(truth[k, _COLUMN["t"]]), "speed_mps": float(truth[k, _COLUMN["speed"]]),
                     "fallen": bool(truth[k, _COLUMN["fallen"]]), "cause": cause, "would_hold": holds.get(t_ns)})
    return cuts


#: how a ride fell (``fall_kind``), from the bridges at the ground contact and the last cut before it
FALL_KINDS = ("driven", "cut while falling", "motors off at speed", "motors off at rest", "never driven")


def _upright(cut: dict) -> bool:
    """A cut of a vehicle neither fallen nor falling anyway (its twin did not fall)."""
    return not cut["fallen"] and cut["would_hold"] is not False


def _dropped(cut: dict) -> bool:
    """A cut faster than :data:`CUT_SPEED_MPS` of an upright vehicle (:func:`_upright`)."""
    return _upright(cut) and abs(cut["speed_mps"]) > CUT_SPEED_MPS


def _fall_kind(truth: np.ndarray, k: int, cuts: list[dict]) -> str:
    """How the vehicle came to fall at sample ``k``: the bridges drove over the period
    that ended there (``driven``); else by the last cut before it: on a vehicle falling
    anyway (``cut while falling``: its twin left driving fell too, :func:`would_hold`),
    or at |v| of at least :data:`REST_SPEED_MPS` (``motors off at speed``) or below
    (``motors off at rest``: a stop whose rider stayed on — the simulated rider never
    steps off); or the motors never drove (``never driven``)."""
    if int(truth[k, _COLUMN["bridge"]]) == _DRIVE:
        return FALL_KINDS[0]
    before = [c for c in cuts if c["t_s"] < truth[k, _COLUMN["t"]]]
    if not before:
        return FALL_KINDS[4]
    if before[-1]["would_hold"] is False:
        return FALL_KINDS[1]
    return FALL_KINDS[2] if abs(before[-1]["speed_mps"]) >= REST_SPEED_MPS else FALL_KINDS[3]


#: the per-ride relative deviations from the reference model (:func:`closed_loop`)
DEVIATIONS = ("omega_n_deviation", "xi_deviation", "yaw_omega_n_deviation", "yaw_xi_deviation")


def closed_loop(task: SweepTask, trace: RideTrace) -> dict:
    """The ``closed_loop_*`` fields of a ride: per channel (pitch unprefixed, yaw ``yaw_``)
    the ωn [rad/s] and ξ [1] of the simulated rider's true linearised plant
    (:func:`htv_ctrl.model.linearise` of the vehicle's own parameters) under the gains
    K̂P, K̂D after the last cycle (:func:`htv_ctrl.closedloop.natural_frequency_damping`;
    None where b·K̂P − a_pos ≤ 0 or no cycle ran), the configured reference model's ωn
    and ξ, and the relative deviations closed-loop/reference − 1 (None with ωn None)."""
    # the ride's own configuration (a made-up trace without a pipeline: the task's, rebuilt)
    config = trace.pipeline.config if trace.pipeline is not None else controller_config(task.controller,
                                                                                         task.settings)
    model = linearise(trace.vehicle.plant.params.vehicle) if trace.last_state is not None else None
    out = {}
    for prefix, channel in (("", "pitch"), ("yaw_", "yaw")):
        reference = getattr(config, channel)
        modes = None
        if model is not None:
            gains = getattr(trace.last_state.controller, channel)
            modes = natural_frequency_damping(getattr(model, channel), gains.kp_hat, gains.kd_hat)
        omega_n, xi = modes or (None, None)
        out |= {f"{prefix}closed_loop_omega_n": omega_n, f"{prefix}closed_loop_xi": xi,
                f"{prefix}reference_omega_n": reference.omega_n, f"{prefix}reference_xi": reference.xi,
                f"{prefix}omega_n_deviation": None if modes is None else omega_n / reference.omega_n - 1.0,
                f"{prefix}xi_deviation": None if modes is None else xi / reference.xi - 1.0}
    return out


def measure(task: SweepTask, trace: RideTrace, summary: dict, end_bridge: int, period_s: float) -> dict:
    """The row of one ride (:data:`RESULT_SCHEMA`) from its ``trace``, the ride loop's
    ``summary``, the bridges' mode after the loop's safe stop and the sample period [s]."""
    truth = np.array(trace.truths, dtype=float)
    col = {name: truth[:, i] for name, i in _COLUMN.items()}
    t, pitch, speed, fallen = col["t"], col["pitch"], col["speed"], col["fallen"] > 0.5
    cycles = np.array([c[:4] for c in trace.cycles], dtype=float).reshape(-1, 4)
    mode_at = {c[0]: (c[4], c[5]) for c in trace.cycles}
    driving, with_duty = _driving(truth, end_bridge)
    cuts = _cuts(truth, driving, trace.last_bridge, (trace.loop_samples or len(truth)) - 1, mode_at, trace.holds)
    driven = with_duty[1:]   # on the ground and driven: a nonzero duty over the period after a fallen sample
    fault_start = (None if task.fault == NO_FAULT
                   else min(spec.t_start for spec in parse_faults(task.fault)))
    rest_t, rest_pitch = (None, None) if fault_start is None else _at_rest(t, speed, pitch, fault_start, period_s)
    theta_hat, c_theta, c_delta = cycles[:, 1], cycles[:, 2], cycles[:, 3]
    finite = np.isfinite(theta_hat)
    index = np.searchsorted(col["t_ns"], cycles[:, 0])      # each cycle's sample in the truth
    error = theta_hat[finite] - pitch[index[finite]]
    torques = np.isfinite(c_theta) & np.isfinite(c_delta)
    # the integrals cover the ride time, the same window for every rider: not the ride-end stop
    # (as long as it takes) nor the tail after a declared fall
    ride_end = task.duration_s + 0.5 * period_s     # the ride's last sample is at duration_s
    riding = t < ride_end
    cycle_riding = finite & (t[np.minimum(index, len(t) - 1)] < ride_end)
    warnings = [e for e in trace.events if e[1] >= EVENT_LEVEL and not e[3].startswith(OVERRUN_EVENT)]
    latched = trace.last_out.supervisor_state.faults if trace.last_out is not None else 0
    return {
        **task.identity(),
        "duration_s": task.duration_s,
        "fell": bool(fallen.any()),
        "fell_at_s": float(t[np.argmax(fallen)]) if fallen.any() else None,
        "fall_kind": _fall_kind(truth, int(np.argmax(fallen)), cuts) if fallen.any() else None,
        "driven_on_ground_s": float(np.count_nonzero(fallen & driven) * period_s),
        "max_cut_speed_mps": max((abs(c["speed_mps"]) for c in cuts if _upright(c)), default=0.0),
        "cuts": cuts[:EVENTS_LISTED],
        "cut_count": len(cuts),
        "final_mode": summary["final_mode"],
        "faults": list(dict.fromkeys(name for _, _, name, _ in warnings)),
        "latched_faults": [f.name for f in Fault if latched & f],
        "ride_faults": summary["faults"],
        "events": [{"t_s": t_ns * 1e-9, "level": level, "name": name, "message": message}
                   for t_ns, level, name, message in warnings[:EVENTS_LISTED]],
        "warning_events": len(warnings),
        "fault_start_s": fault_start,
        "time_to_rest_s": None if rest_t is None else rest_t - fault_start,
        "pitch_at_rest_deg": None if rest_pitch is None else math.degrees(rest_pitch),
        "max_abs_true_pitch_deg": math.degrees(float(np.max(np.abs(pitch)))),
        "true_pitch_iae": float(np.sum(np.abs(pitch[riding])) * period_s),
        "est_pitch_iae": float(np.sum(np.abs(theta_hat[cycle_riding])) * period_s),
        "est_rms_error_deg": _number(math.degrees(math.sqrt(np.mean(error * error)))) if len(error) else None,
        "yaw_iae": float(np.sum(np.abs(col["yaw_error"][riding])) * period_s),
        "effort": float(np.sum(c_theta[torques] ** 2 + c_delta[torques] ** 2) * period_s),
        "gains_start": _gains(trace.first_state) if trace.first_state is not None else None,
        "gains_end": _gains(trace.last_state) if trace.last_state is not None else None,
        **closed_loop(task, trace),
        "cycles": summary["cycles"],
        "overruns": summary["overruns"],
        "simulated_s": float(t[-1]),
    }


def ride_once(task: SweepTask) -> dict:
    """Ride ``task`` as ``htv ride --fast`` would and measure it (:func:`measure`)."""
    started = time.perf_counter()
    config = controller_config(task.controller, task.settings)
    pipeline = ride_pipeline(config)
    faults = () if task.fault == NO_FAULT else task.fault
    with open_hal("sim", rate_hz=config.rate_hz, paced=False, rider=task.rider, scenario=task.scenario,
                  seed=task.seed, faults=faults) as hal:
        vehicle = hal.vehicle
        trace = RideTrace(vehicle, pipeline)
        vehicle.on_sample = trace.truth
        summary = RideLoop(hal, pipeline, trace).run(task.duration_s)   # ends with the loop's safe stop
        trace.loop_samples = len(trace.truths)
        if summary["final_mode"] == Mode.FALLEN.name:   # the tail: see the ground contact
            for _ in range(int(round(TAIL_S * vehicle.rate_hz))):
                if vehicle.plant.fallen:
                    break
                vehicle.next_sample()
        row = measure(task, trace, summary, vehicle.drive.mode, vehicle.period_ns * 1e-9)
    row["wall_s"] = time.perf_counter() - started
    return row


def run_ride(task: SweepTask) -> dict:
    """:func:`ride_once`, or for a ride that raises, its identity with ``error`` (one
    line): one broken ride never stops a sweep."""
    try:
        row = ride_once(task)
    except Exception as err:  # noqa: BLE001 - any failure of one ride is that ride's result
        return {**task.identity(), "error": f"{type(err).__name__}: {err}".splitlines()[0]}
    row["error"] = None
    return row


# -- the result's schema -----------------------------------------------------------------------
def _num(description: str, nullable: bool = False) -> dict:
    return {"type": ["number", "null"] if nullable else "number", "description": description}


def _gain_set(description: str) -> dict:
    channel = {"type": "object", "required": ["kp_hat", "kd_hat", "k_robust"],
               "properties": {"kp_hat": _num("K̂P [N·m/rad]; null if not finite", True),
                              "kd_hat": _num("K̂D [N·m·s/rad]; null if not finite", True),
                              "k_robust": _num("robust gain K [N·m]; null if not finite", True)}}
    return {"type": ["object", "null"], "description": description, "required": ["pitch", "yaw"],
            "properties": {"pitch": channel, "yaw": channel}}


_IDENTITY = {
    "rider_kg": _num("rider mass [kg]"),
    "height_m": _num("rider height [m]"),
    "rider": {"type": "string", "description": "the rider's name"},
    "scenario": {"type": "string", "description": "the scenario preset"},
    "fault": {"type": "string", "description": "the --fault spec of the ride, or none"},
    "seed": {"type": "integer", "description": "the simulated vehicle's seed"},
    "controller": {"type": "string", "description": "the named configuration (replay.offline.controllers.CONTROLLERS)"},
    "error": {"type": ["string", "null"], "description": "why the ride could not be measured (one line); "
                                                         "null for a ride that ran"},
}
_METRICS = {
    "duration_s": _num("ride length asked for [s]"),
    "fell": {"type": "boolean", "description": "the footplate touched the ground (simulator truth)"},
    "fell_at_s": _num("simulated time of the ground contact [s]", nullable=True),
    "fall_kind": {"enum": [*FALL_KINDS, None], "description": "how it fell: the bridges driving at the contact, "
                  "or motors off since a cut at speed or at rest (|v| < 0.1 m/s), or never driven"},
    "driven_on_ground_s": _num("time the bridges drove with a nonzero duty, no brake, after ground contact [s]"),
    "max_cut_speed_mps": _num("largest |true speed| at a motor cut (bridges from driving to brake or off) on "
                              "a vehicle that had not fallen and was not falling anyway (its twin left driving "
                              "did not fall) [m/s]; 0 if none"),
    "cuts": {"type": "array", "description": "the first motor cuts: t_s [s], speed_mps [m/s], fallen, cause (the "
                                             "supervisor's mode, between cycles, or ride end), would_hold (the "
                                             "twin left driving stayed up for 1.5 s; null: not asked)"},
    "cut_count": {"type": "integer", "description": "motor cuts in the ride [1]"},
    "final_mode": {"type": "string", "description": "the supervisor's mode at the end"},
    "faults": {"type": "array", "items": {"type": "string"},
               "description": "names of the events of level >= warning, in order of first occurrence "
                              "(deadline overruns left out)"},
    "latched_faults": {"type": "array", "items": {"type": "string"},
                       "description": "the supervisor's latched faults at the end"},
    "ride_faults": {"type": "array", "items": {"type": "string"},
                    "description": "why the ride loop ended early (its summary's faults)"},
    "events": {"type": "array", "description": "the first events of level >= warning: t_s, level, name, message"},
    "warning_events": {"type": "integer", "description": "events of level >= warning [1]"},
    "fault_start_s": _num("the fault's (earliest) start [s]; null without a fault", nullable=True),
    "time_to_rest_s": _num("from the fault's start to the first moment |v| < 0.1 m/s held 0.5 s [s]; null "
                           "without a fault or never", nullable=True),
    "pitch_at_rest_deg": _num("true pitch at that moment [°]", nullable=True),
    "max_abs_true_pitch_deg": _num("largest |true pitch| [°]"),
    "true_pitch_iae": _num("∫|θ| dt of the true pitch over the ride time (0 to duration_s: not the ride-end "
                           "stop) [rad·s]"),
    "est_pitch_iae": _num("∫|θ̂| dt of the estimate over the ride time [rad·s]"),
    "est_rms_error_deg": _num("rms of θ̂ − θ over the cycles [°]", nullable=True),
    "yaw_iae": _num("∫|δ − δ_ref| dt of the true yaw error over the ride time [rad·s]"),
    "effort": _num("∫(Cθ² + Cδ²) dt of the commanded torques [N²·m²·s]"),
    "gains_start": _gain_set("both regulators' gains after the first cycle (before arming: the start gains)"),
    "gains_end": _gain_set("both regulators' gains after the last cycle"),
    **{f"{prefix}{name}": _num(f"{what} {text}", True)
       for prefix, what in (("", "pitch:"), ("yaw_", "yaw:"))
       for name, text in (
           ("closed_loop_omega_n", "closed-loop natural frequency ωn = √(b·K̂P − a_pos) of the rider's true "
                                   "linearised plant (ẍ = a_pos·x + a_vel·ẋ + b·u) under u = −K̂P·x − K̂D·ẋ with "
                                   "the gains after the last cycle (robust term and derivative filter left out) "
                                   "[rad/s]; null when b·K̂P − a_pos ≤ 0 (a real closed-loop root s ≥ 0: "
                                   "unstable or marginal, not oscillatory) or no cycle ran"),
           ("closed_loop_xi", "closed-loop damping ξ = (b·K̂D − a_vel)/(2ωn) of the same loop [1]; null with ωn"),
           ("reference_omega_n", "the configured reference model's ωn (pitch.omega_n / yaw.omega_n) [rad/s]"),
           ("reference_xi", "the configured reference model's ξ (pitch.xi / yaw.xi) [1]"),
           ("omega_n_deviation", "closed-loop ωn / reference ωn − 1 [1]; null with ωn"),
           ("xi_deviation", "closed-loop ξ / reference ξ − 1 [1]; null with ωn"))},
    "cycles": {"type": "integer", "description": "control cycles run [1]"},
    "overruns": {"type": "integer", "description": "cycles over the deadline (host timing) [1]"},
    "simulated_s": _num("simulated time of the last sample [s]"),
    "wall_s": _num("wall time of the ride [s]"),
}
_DEVIATION_COUNTS = {
    "type": "object", "required": [*DEVIATIONS, "rides", "no_omega_n"],
    "properties": {**{name: _num(f"the largest |{name}| of the group's rides that have one [1]; null if none",
                                 True) for name in DEVIATIONS},
                   "rides": {"type": "integer", "description": "rides of the group [1]"},
                   "no_omega_n": {"type": "integer", "description": "rides of the group whose pitch or yaw loop "
                                                                    "has no ωn (b·K̂P − a_pos ≤ 0) [1]"}}}
_COUNTS = {"type": "object", "required": ["rides", "falls", "driven_on_ground", "cuts_at_speed",
                                           "cuts_at_speed_by_cause", "max_cut_speed_mps",
                                           "never_at_rest", "max_time_to_rest_s", "max_abs_pitch_at_rest_deg"]}
#: the JSON Schema of ``htv sweep --json`` (draft 2020-12)
RESULT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "htv.Sweep",
    "type": "object",
    "required": ["rides", "totals"],
    "properties": {
        "rides": {"type": "array", "items": {
            "type": "object", "properties": {**_IDENTITY, **_METRICS}, "required": list(_IDENTITY),
            "if": {"properties": {"error": {"type": "null"}}},
            "then": {"required": list(_METRICS)}}},
        "totals": {"type": "object",
                   "required": ["rides", "errors", "falls", "driven_on_ground", "cuts_at_speed",
                                "cut_speed_threshold_mps", "by_fault", "by_controller", "spread",
                                "closed_loop_deviation", "wall_s"],
                   "properties": {
                       "by_fault": {"type": "object", "additionalProperties": _COUNTS},
                       "by_controller": {"type": "object", "additionalProperties": _COUNTS},
                       "spread": {"type": "object", "additionalProperties": {"type": "number"},
                                  "description": "(max − min)/mean of the true-pitch IAE over the riders (each "
                                                 "rider's IAE the mean over its seeds), keyed CONTROLLER/SCENARIO/"
                                                 "HEIGHT (HEIGHT [m] as in rider names: 1.75), rides without a "
                                                 "fault; only groups of at least two riders"},
                       "closed_loop_deviation": {
                           "type": "object", "additionalProperties": _DEVIATION_COUNTS,
                           "description": "per CONTROLLER/SCENARIO/HEIGHT (as spread, rides without a fault): "
                                          "the worst deviation of the closed-loop ωn and ξ from the reference "
                                          "model"}}},
    },
}


# -- the sweep -------------------------------------------------------------------------------
def _max(values) -> float | None:
    values = [v for v in values if v is not None]
    return max(values) if values else None


def _fault_totals(rows: list[dict]) -> dict:
    """Falls (by :data:`FALL_KINDS`), rides driven on the ground, cuts at speed, time to
    rest and pitch at rest of ``rows`` (rides that ran)."""
    return {
        "rides": len(rows),
        "falls": sum(r["fell"] for r in rows),
        "falls_by_kind": {kind: n for kind in FALL_KINDS if (n := sum(r["fall_kind"] == kind for r in rows))},
        "driven_on_ground": sum(r["driven_on_ground_s"] > 0 for r in rows),
        "cuts_at_speed": sum(r["max_cut_speed_mps"] > CUT_SPEED_MPS for r in rows),
        "cuts_at_speed_by_cause": dict(Counter(c["cause"] for r in rows for c in r["cuts"] if _dropped(c))),
        "max_cut_speed_mps": _max(r["max_cut_speed_mps"] for r in rows) or 0.0,
        "never_at_rest": sum(r["fault"] != NO_FAULT and r["time_to_rest_s"] is None for r in rows),
        "max_time_to_rest_s": _max(r["time_to_rest_s"] for r in rows),
        "max_abs_pitch_at_rest_deg": _max(None if r["pitch_at_rest_deg"] is None else abs(r["pitch_at_rest_deg"])
                                          for r in rows),
    }


def healthy_groups(rows: list[dict]) -> dict[str, list[dict]]:
    """The rides without a fault of ``rows``, keyed ``CONTROLLER/SCENARIO/HEIGHT`` (the
    height [m] written as in rider names, e.g. ``default/stand/1.75``), in row order."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        if r["fault"] == NO_FAULT:
            groups[f"{r['controller']}/{r['scenario']}/{r['height_m']:g}"].append(r)
    return groups


def spread(rows: list[dict]) -> dict[str, float]:
    """The rider-to-rider spread (max − min)/mean of the true-pitch IAE per
    :func:`healthy_groups` group (each rider's IAE the mean over its seeds); only where
    at least two riders rode."""
    out = {}
    for key, group in healthy_groups(rows).items():
        per_rider: dict[tuple, list[float]] = defaultdict(list)
        for r in group:
            per_rider[(r["rider_kg"], r["rider"])].append(r["true_pitch_iae"])
        if len(per_rider) >= 2:
            iae = [float(np.mean(v)) for v in per_rider.values()]
            out[key] = (max(iae) - min(iae)) / float(np.mean(iae))
    return out


def closed_loop_deviation(rows: list[dict]) -> dict[str, dict]:
    """Per :func:`healthy_groups` group: the largest |deviation| of each of
    :data:`DEVIATIONS` over its rides (None if no ride has one), the rides, and the rides
    whose pitch or yaw loop has no ωn."""
    return {key: {**{name: _max(None if r[name] is None else abs(r[name]) for r in group) for name in DEVIATIONS},
                  "rides": len(group),
                  "no_omega_n": sum(r["closed_loop_omega_n"] is None or r["yaw_closed_loop_omega_n"] is None
                                    for r in group)}
            for key, group in healthy_groups(rows).items()}


def totals(rows: list[dict]) -> dict:
    """The sweep's totals (:data:`RESULT_SCHEMA`): the counts of :func:`_fault_totals` over
    the rides that ran, then per fault and per controller, the rider-to-rider
    :func:`spread` and the :func:`closed_loop_deviation`; ``rides`` counts the error rows too."""
    done = [r for r in rows if r["error"] is None]
    by_fault, by_controller = defaultdict(list), defaultdict(list)
    for r in done:
        by_fault[r["fault"]].append(r)
        by_controller[r["controller"]].append(r)
    walls = [r["wall_s"] for r in done]
    return {
        **_fault_totals(done),
        "rides": len(rows),
        "errors": len(rows) - len(done),
        "cut_speed_threshold_mps": CUT_SPEED_MPS,
        "by_fault": {fault: _fault_totals(group) for fault, group in by_fault.items()},
        "by_controller": {name: _fault_totals(group) for name, group in by_controller.items()},
        "spread": spread(done),
        "closed_loop_deviation": closed_loop_deviation(done),
        "simulated_s": sum(r["simulated_s"] for r in done),
        "ride_wall_s": {"mean": float(np.mean(walls)) if walls else None, "max": _max(walls)},
    }


def sweep(tasks: list[SweepTask], jobs: int = 1, scheduler: str | None = None, show: bool | None = None) -> dict:
    """Ride every task (:mod:`replay.offline.batch`'s runners); ``{"rides": [...], "totals": {...}}``
    with ``wall_s``, the whole sweep's wall time, in the totals."""
    started = time.perf_counter()
    rows = batch.run_batch(tasks, jobs, scheduler, show, job=run_ride, label=SWEEP_BAR)
    result = {"rides": rows, "totals": totals(rows)}
    result["totals"]["wall_s"] = time.perf_counter() - started
    return result
