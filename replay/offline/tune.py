"""Gain tuning on the identified plant: search the regulators' design parameters, keep
the vehicle within its safety limits, write the tuned configuration.

What is simulated (docs/tuning.md): each channel's identified linear plant — pitch (5)
θ̈P = Â43·θP + B̂4·(Cθ + f̄θ), yaw (4) δ̈ = Â66·δ̇ + B̂6·(Cδ + f̄δ) (:meth:`~replay.offline.identify.
Identification.to_plants`, an unidentified coefficient from the configuration) — under
the digital adaptive robust regulator (30)–(33) of each candidate, over the
identification window of the ride, from the logged initial state, regulating to zero
(the paper's references: upright, and the handlebar's yaw error).  The disturbance
f̄(k) [N·m] is reconstructed from the log: the torque that, added to the logged command,
takes the identified model from the logged state X(k) to X(k+1) (least squares on the
two rows of the zero-order hold) — the rider's lean, the handlebar, the excitation and
whatever the model lacks.

A candidate varies ωn, ξ, γ and γ_r of both channels (eight numbers); its initial gains
are the model-matching gains (8) on the identified plant (when the configuration says
"matched").  It is rejected (:class:`TuneLimits`) unless the digital closed loop of its
initial and of its final gains is stable, its peak |θP| stays below the tilt limit,
each channel's peak torque below what the drive delivers, and the duty's torque share
below ``limits.duty_max``.  Objectives (:data:`OBJECTIVES`), each channel's value
divided by the original configuration's so that the original scores 2: ``iae`` ∫|e| dt
(:func:`htv_ctrl.metrics.iae`), ``effort`` ∫u² dt (:func:`~htv_ctrl.metrics.control_effort`),
``mixed`` their mean.  The search is scipy's differential evolution with the whole
population as the candidate axis of :mod:`replay.offline.candidates`, seeded, the original's
parameters in its first population; the original itself is kept when nothing beats it,
so the result is never worse than the original.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.optimize

from htv_ctrl.closedloop import SampledSignal, simulate_digital, zero_order_hold
from htv_ctrl.config import ControllerConfig
from htv_ctrl.controller import build_regulator
from htv_ctrl.errors import ConfigError, HtvError
from htv_ctrl.metrics import control_effort, iae
from htv_ctrl.model import PlantChannel
from replay.offline.candidates import Candidates, ChannelInputs, closed_loop_radius, simulate
from replay.offline.engine import data_ends, load_ride
from replay.offline.identify import Identification, RideArrays, identify_log
from replay.log.reader import RideLog
from replay.offline.progress import bar

OBJECTIVES = ("iae", "effort", "mixed")
CHANNELS = ("pitch", "yaw")
PARAMETERS = ("omega_n", "xi", "gamma", "gamma_robust")
#: objective of a rejected candidate: above any feasible one, lower the nearer it is to the limits
PENALTY = 1e3


class TuneError(HtvError):
    """The ride cannot be tuned on (too short a window, non-finite data, an identified
    plant the regulators cannot have)."""


class NoSafeCandidate(TuneError):
    """The search found no candidate within the limits."""


@dataclass(frozen=True)
class TuneLimits:
    """What a candidate must keep to: ``max_tilt`` peak |θP| [rad]; ``torque_max`` peak
    |Cθ| and |Cδ| [N·m] (what the drive delivers: ``tilt_observer.torque_max``);
    ``duty_max`` for the duty's torque share (|Cθ| + |Cδ|)/(2·C_stall), peaks of the
    two channels added (an upper bound of each wheel's; ``stall_torque`` C_stall [N·m],
    0 = no duty check); ``max_radius``: spectral radius of the digital closed loop of
    the PD gains, initial and final (< 1: stable)."""

    max_tilt: float
    torque_max: float
    duty_max: float
    stall_torque: float
    max_radius: float = 1.0

    @classmethod
    def from_config(cls, config: ControllerConfig, max_tilt: float | None = None) -> "TuneLimits":
        """From ``config``: ``max_tilt`` [rad] defaults to half the supervisor's fall
        cut-off (15° by default), a margin below the angle that cuts the motors."""
        tilt = 0.5 * config.supervisor.fall_pitch if max_tilt is None else max_tilt
        if not 0.0 < tilt < config.supervisor.fall_pitch:
            raise ConfigError(f"tune: max tilt must be between 0 and the supervisor's fall_pitch "
                              f"({math.degrees(config.supervisor.fall_pitch):g} deg), got {math.degrees(tilt):g} deg")
        return cls(tilt, config.tilt_observer.torque_max, config.limits.duty_max, config.drive.stall_torque)


@dataclass(frozen=True)
class SearchSpace:
    """Bounds (low, high) per (channel, parameter) searched; the others stay fixed."""

    bounds: dict[tuple[str, str], tuple[float, float]] = field(default_factory=dict)

    @classmethod
    def around(cls, config: ControllerConfig, factor: float = 2.0, gamma_factor: float = 10.0) -> "SearchSpace":
        """ωn within ``factor`` of the configured value, ξ in [0.4, 1.5] (widened to
        hold the configured ξ), γ and γ_r from 0 to ``gamma_factor`` × the configured
        value (their sign: Theorems 1, 2); a γ configured 0 stays 0."""
        bounds = {}
        for channel in CHANNELS:
            cfg = getattr(config, channel)
            bounds[channel, "omega_n"] = (cfg.omega_n / factor, min(cfg.omega_n * factor, 200.0))
            bounds[channel, "xi"] = (min(0.4, cfg.xi), max(1.5, cfg.xi))
            for key in ("gamma", "gamma_robust"):
                value = getattr(cfg, key)
                if value:
                    bounds[channel, key] = tuple(sorted((0.0, gamma_factor * value)))
        return cls(bounds)

    @property
    def keys(self) -> list[tuple[str, str]]:
        """The searched (channel, parameter) pairs, in the search vector's order."""
        return [(c, p) for c in CHANNELS for p in PARAMETERS if (c, p) in self.bounds]


def reconstruct_disturbance(plant: PlantChannel, period_s: float, x: np.ndarray, xdot: np.ndarray,
                            u: np.ndarray) -> np.ndarray:
    """f̄(k) [N·m], k = 0 … n−2: the torque that added to u(k) best takes the model
    (exact zero-order hold) from (x, ẋ)(k) to (x, ẋ)(k+1), least squares on both rows:
    f̄ = bdᵀ(X(k+1) − Ad·X(k))/(bdᵀbd) − u(k)."""
    ad, bd = zero_order_hold(plant, period_s)
    states = np.vstack([x, xdot])
    residual = states[:, 1:] - ad @ states[:, :-1]
    return (bd @ residual) / (bd @ bd) - u[:-1]


def _window(arrays: RideArrays, window: tuple[float, float]) -> np.ndarray:
    """Cycle indices of ``window`` [s of ride time] with finite channels."""
    inside = (arrays.t >= window[0]) & (arrays.t <= window[1])
    index = np.nonzero(inside)[0]
    if index.size < 10:
        raise TuneError(f"the tuning window {window[0]:g}-{window[1]:g} s holds only {index.size} cycles")
    signals = (arrays.theta, arrays.omega, arrays.c_theta, arrays.delta, arrays.delta_dot, arrays.c_delta)
    if not all(np.all(np.isfinite(s[index])) for s in signals):
        raise TuneError(f"the log has non-finite estimates or commands in {window[0]:g}-{window[1]:g} s")
    return index


def channel_inputs(arrays: RideArrays, plants: tuple[PlantChannel, PlantChannel],
                   window: tuple[float, float]) -> tuple[dict[str, ChannelInputs], dict[str, np.ndarray]]:
    """Each channel's :class:`~replay.offline.candidates.ChannelInputs` from the ride — the
    reconstructed disturbance over ``window``, the logged state at its start, r = 0 —
    and the logged x (θ̂P, δ) at the same steps, to compare the model's rerun with."""
    index = _window(arrays, window)
    period = 1.0 / arrays.rate_hz
    inputs, logged = {}, {}
    for channel, plant, (x, xdot, u) in zip(CHANNELS, plants, ((arrays.theta, arrays.omega, arrays.c_theta),
                                                               (arrays.delta, arrays.delta_dot, arrays.c_delta))):
        f = reconstruct_disturbance(plant, period, x[index], xdot[index], u[index])
        inputs[channel] = ChannelInputs(plant, period, f, np.zeros(f.size), (float(x[index[0]]), float(xdot[index[0]])))
        logged[channel] = x[index[:-1]]
    return inputs, logged


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Per candidate: each channel's :class:`~replay.offline.candidates.CandidateRun` in ``runs``,
    ``radius`` {channel: (initial, final)} spectral radii, the peak ``duty`` torque share,
    ``violation`` (0 = within every limit; else the summed relative excess), ``feasible``
    and ``objective``."""

    runs: dict
    radius: dict
    duty: np.ndarray
    violation: np.ndarray
    feasible: np.ndarray
    objective: np.ndarray


@dataclass(frozen=True, eq=False)
class TuneProblem:
    """One tuning problem: the original ``config``, the ``plants`` (identified: simulated,
    and the design plants of the model-matching gains), the channels' ``inputs``, the
    ``limits``, the ``space``, the ``objective``, and the ``logged`` x per channel over
    the same steps (:func:`channel_inputs`)."""

    config: ControllerConfig
    plants: tuple[PlantChannel, PlantChannel]
    inputs: dict[str, ChannelInputs]
    limits: TuneLimits
    space: SearchSpace
    objective: str
    logged: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"unknown objective {self.objective!r}: expected one of {', '.join(OBJECTIVES)}")
        object.__setattr__(self, "templates", {        # the design plant's regulators, built once
            c: Candidates.from_config(c, self.config, *(float(getattr(getattr(self.config, c), p)) for p in PARAMETERS),
                                      design_plant=d) for c, d in zip(CHANNELS, self.plants)})
        original = self.evaluate_config(self.config, normalise=False)
        object.__setattr__(self, "reference", {c: (float(original.runs[c].iae[0]), float(original.runs[c].effort[0]))
                                               for c in CHANNELS})

    def vector(self, config: ControllerConfig) -> np.ndarray:
        """The search vector of ``config``'s values."""
        return np.array([getattr(getattr(config, c), p) for c, p in self.space.keys])

    def parameters(self, vectors: np.ndarray) -> dict[tuple[str, str], np.ndarray]:
        """Every (channel, parameter) as an (S,) array from search vectors (N, S)."""
        vectors = np.atleast_2d(vectors)
        size = vectors.shape[1]
        out = {(c, p): np.full(size, float(getattr(getattr(self.config, c), p))) for c in CHANNELS for p in PARAMETERS}
        for row, key in enumerate(self.space.keys):
            out[key] = vectors[row]
        return out

    def evaluate_config(self, config: ControllerConfig, normalise: bool = True) -> Evaluation:
        """:meth:`evaluate` of one whole configuration (its own nominal plants for the
        model-matching gains, as a ride would use them)."""
        params = {(c, p): np.array([float(getattr(getattr(config, c), p))]) for c in CHANNELS for p in PARAMETERS}
        return self._evaluate(params, config, normalise)

    def evaluate(self, vectors: np.ndarray) -> Evaluation:
        """The candidates of search vectors (N, S) on the design plants."""
        return self._evaluate(self.parameters(vectors), None, True)

    def _evaluate(self, params: dict, config: ControllerConfig | None, normalise: bool) -> Evaluation:
        runs, radius = {}, {}
        violation = 0.0
        for channel, plant in zip(CHANNELS, self.plants):
            values = [params[channel, p] for p in PARAMETERS]
            if config is None:
                t = self.templates[channel]
                cands = Candidates(t.template, *values, t.kp_matched, t.kd_matched, t.derivative)
            else:
                cands = Candidates.from_config(channel, config, *values)
            run = simulate(cands, self.inputs[channel])
            kp0, kd0 = cands.initial_gains()
            period = self.inputs[channel].period_s
            radius[channel] = (closed_loop_radius(plant, period, kp0, kd0, cands.derivative),
                               closed_loop_radius(plant, period, run.kp, run.kd, cands.derivative))
            runs[channel] = run
            violation = violation + _excess(run.peak_abs_u, self.limits.torque_max)
            violation = violation + sum(_excess(r, self.limits.max_radius) for r in radius[channel])
        violation = violation + _excess(runs["pitch"].peak_abs_e, self.limits.max_tilt)
        duty = ((runs["pitch"].peak_abs_u + runs["yaw"].peak_abs_u) / (2.0 * self.limits.stall_torque)
                if self.limits.stall_torque > 0 else np.zeros_like(runs["pitch"].iae))
        if self.limits.stall_torque > 0:
            violation = violation + _excess(duty, self.limits.duty_max)
        finite = runs["pitch"].finite & runs["yaw"].finite
        violation = np.where(finite, violation, np.inf)
        feasible = finite & (violation == 0.0)
        objective = self._objective(runs) if normalise else np.zeros_like(duty)
        objective = np.where(feasible, objective, PENALTY * (1.0 + np.minimum(violation, 1e6)))
        return Evaluation(runs, radius, duty, violation, feasible, objective)

    def _objective(self, runs: dict) -> np.ndarray:
        total = 0.0
        for channel in CHANNELS:
            iae0, effort0 = self.reference[channel]
            scaled_iae = runs[channel].iae / iae0 if iae0 > 0 else runs[channel].iae
            scaled_effort = runs[channel].effort / effort0 if effort0 > 0 else runs[channel].effort
            total = total + {"iae": scaled_iae, "effort": scaled_effort,
                             "mixed": 0.5 * (scaled_iae + scaled_effort)}[self.objective]
        return total

    def config_for(self, vector: np.ndarray) -> ControllerConfig:
        """The tuned configuration of search vector ``vector``: the original with the
        searched parameters and, per channel, the design plant as its nominal plant."""
        settings = [f"{c}.{p}={float(v)!r}" for (c, p), v in zip(self.space.keys, vector)]
        for channel, design in zip(CHANNELS, self.plants):
            settings += [f"{channel}.a_pos={design.a_pos!r}", f"{channel}.a_vel={design.a_vel!r}",
                         f"{channel}.b={design.b!r}"]
        return self.config.with_settings(settings)


def _excess(value: np.ndarray, limit: float) -> np.ndarray:
    """max(0, value/limit − 1): the relative excess over a limit (inf for NaN)."""
    with np.errstate(invalid="ignore"):
        excess = np.maximum(np.asarray(value, dtype=float) / limit - 1.0, 0.0)
    return np.where(np.isnan(excess), np.inf, excess)


def build_problem(arrays: RideArrays, identification: Identification, config: ControllerConfig,
                  objective: str = "iae", limits: TuneLimits | None = None, space: SearchSpace | None = None,
                  window: tuple[float, float] | None = None) -> TuneProblem:
    """The tuning problem of a ride (``arrays``) and its ``identification``, with the
    ride's ``config``; ``window`` [s] defaults to the identification's."""
    if config.regulator != "adaptive":
        raise ConfigError(f"htv tune tunes the adaptive regulators, but the log's regulator is {config.regulator!r}")
    nominal = (PlantChannel(config.pitch.a_pos, config.pitch.a_vel, config.pitch.b),
               PlantChannel(config.yaw.a_pos, config.yaw.a_vel, config.yaw.b))
    plants = identification.to_plants(nominal)
    if not (plants[0].b < 0 and plants[1].b > 0):
        raise TuneError(f"the identified plant has B4 = {plants[0].b:.4g}, B6 = {plants[1].b:.4g}: the regulators "
                        "need B4 < 0 and B6 > 0 (Theorems 1, 2)")
    inputs, logged = channel_inputs(arrays, plants, identification.window if window is None else window)
    return TuneProblem(config, plants, inputs, limits or TuneLimits.from_config(config),
                       space or SearchSpace.around(config), objective, logged)


#: how near a bound of the search box a tuned parameter counts as on it (TuneResult.on_bounds)
BOUND_SHARE = 0.01


@dataclass(frozen=True, eq=False)
class TuneResult:
    """The ``problem``, the ``tuned`` configuration, ``before``/``after`` summaries
    (:func:`summarise`), the search's ``generations`` and ``evaluations``; for a
    recovered log, where its data starts and ends (``data_ends``, :func:`replay.offline.engine.data_ends`)."""

    problem: TuneProblem
    tuned: ControllerConfig
    before: dict
    after: dict
    generations: int
    evaluations: int
    data_ends: dict | None = None

    def document(self) -> dict:
        """Plain data (JSON ready) for the report."""
        p = self.problem
        lim = p.limits
        return {
            "objective": p.objective,
            "window_steps": p.inputs["pitch"].steps, "period_s": p.inputs["pitch"].period_s,
            "plants": {c: {"a_pos": pl.a_pos, "a_vel": pl.a_vel, "b": pl.b} for c, pl in zip(CHANNELS, p.plants)},
            "limits": {"max_tilt_deg": math.degrees(lim.max_tilt), "torque_max": lim.torque_max,
                       "duty_max": lim.duty_max, "stall_torque": lim.stall_torque, "max_radius": lim.max_radius},
            "search": {f"{c}.{k}": list(b) for (c, k), b in p.space.bounds.items()},
            "generations": self.generations, "evaluations": self.evaluations,
            "model_rerun": model_rerun(p),
            "before": self.before, "after": self.after,
            "on_bounds": self.on_bounds(),
            "data_ends": self.data_ends,
        }

    def on_bounds(self, share: float = BOUND_SHARE) -> list[dict]:
        """The tuned parameters that sit on a bound of the search box: within ``share``
        of the bound (relative to the bound's size, or to the box's width when that is
        larger — a bound at 0).  Each as {"parameter", "value", "bound", "side"}; an
        optimum there may lie outside the box."""
        found = []
        for (channel, key), (low, high) in self.problem.space.bounds.items():
            value = getattr(getattr(self.tuned, channel), key)
            for side, bound in (("lower", low), ("upper", high)):
                if abs(value - bound) <= share * max(abs(bound), high - low):
                    found.append({"parameter": f"{channel}.{key}", "value": value, "bound": bound, "side": side})
        return found


def summarise(problem: TuneProblem, config: ControllerConfig, scalar: bool = True) -> dict:
    """One configuration on the problem: its parameters, the vectorised evaluation
    (objective, feasibility, radii, duty) and — ``scalar`` — each channel rerun by the
    scalar path (:func:`~htv_ctrl.closedloop.simulate_digital`), scored with
    :mod:`htv_ctrl.metrics`."""
    ev = problem.evaluate_config(config)
    out = {"objective": float(ev.objective[0]) if ev.feasible[0] else None, "feasible": bool(ev.feasible[0]),
           "violation": float(ev.violation[0]), "duty_torque_share": float(ev.duty[0])}
    for channel in CHANNELS:
        cfg, run = getattr(config, channel), ev.runs[channel]
        ch = {p: float(getattr(cfg, p)) for p in PARAMETERS}
        ch.update({"a_pos": cfg.a_pos, "a_vel": cfg.a_vel, "b": cfg.b,
                   "iae": float(run.iae[0]), "effort": float(run.effort[0]),
                   "peak_abs_error_deg": math.degrees(float(run.peak_abs_e[0])),
                   "peak_abs_torque": float(run.peak_abs_u[0]),
                   "radius_initial": float(ev.radius[channel][0][0]), "radius_final": float(ev.radius[channel][1][0]),
                   "final_gains": {"kp": float(run.kp[0]), "kd": float(run.kd[0]), "k_robust": float(run.k_robust[0])}})
        if scalar:
            resp = scalar_response(problem, config, channel)
            ch["scalar_iae"] = iae(resp.t, resp.error)
            ch["scalar_effort"] = control_effort(resp.t, resp.u)
        out[channel] = ch
    return out


def model_rerun(problem: TuneProblem) -> dict:
    """How well the model reproduces the ride: per channel the original configuration's
    simulated x against the logged one over the window — rms of the difference and of
    the logged x [deg], and their correlation."""
    out = {}
    for channel in CHANNELS:
        logged = problem.logged.get(channel)
        if logged is None or logged.size != problem.inputs[channel].steps:
            continue
        x = scalar_response(problem, problem.config, channel).x
        out[channel] = {"rms_difference_deg": math.degrees(float(np.sqrt(np.mean((x - logged) ** 2)))),
                        "rms_logged_deg": math.degrees(float(np.sqrt(np.mean(logged ** 2)))),
                        "correlation": float(np.corrcoef(x, logged)[0, 1])}
    return out


def scalar_response(problem: TuneProblem, config: ControllerConfig, channel: str):
    """``config``'s ``channel`` on the problem by the scalar path: its regulator (as the
    controller builds it) in :func:`~htv_ctrl.closedloop.simulate_digital`."""
    inputs = problem.inputs[channel]
    cfg = getattr(config, channel)
    reg = build_regulator(channel, cfg, config)
    T = inputs.period_s
    return simulate_digital(reg, inputs.plant, SampledSignal(inputs.reference, T), SampledSignal(inputs.disturbance, T),
                            (inputs.steps - 1) * T, T, inputs.x0, cfg.derivative)


def tune(problem: TuneProblem, seed: int = 0, maxiter: int = 30, popsize: int = 16,
         show_progress: bool | None = None) -> TuneResult:
    """Differential evolution (scipy, ``seed``, ``maxiter`` generations of ``popsize`` ×
    dimensions candidates, the original's parameters in the first population) over the
    problem's search space, each generation one vectorised evaluation; the original
    configuration itself when nothing beats it.  NoSafeCandidate when no candidate is
    within the limits."""
    keys = problem.space.keys
    if not keys:
        raise ConfigError("tune: the search space is empty")
    if maxiter < 1 or popsize < 2:
        raise ConfigError(f"tune: maxiter must be >= 1 and popsize >= 2, got {maxiter}, {popsize}")
    bounds = [problem.space.bounds[k] for k in keys]
    x0 = np.clip(problem.vector(problem.config), [b[0] for b in bounds], [b[1] for b in bounds])
    evaluations = [0]
    progress = bar(maxiter, desc="tune", unit="gen", show=show_progress)

    def on_generation(intermediate_result) -> None:
        progress.update(1)

    def cost(x: np.ndarray) -> np.ndarray:
        evaluations[0] += x.shape[1] if x.ndim == 2 else 1
        return problem.evaluate(x.reshape(len(keys), -1)).objective

    try:  # tol 0: every generation runs (scipy's 1 % spread test stopped a search still improving)
        result = scipy.optimize.differential_evolution(
            cost, bounds, maxiter=maxiter, popsize=popsize, rng=np.random.default_rng(seed), polish=False,
            vectorized=True, updating="deferred", x0=x0, tol=0.0, callback=on_generation)
    finally:
        progress.close()
    best = problem.evaluate(result.x[:, None])
    if not best.feasible[0]:
        raise NoSafeCandidate("no candidate keeps within the limits (stable loop, tilt, torque and duty): "
                              f"the least violating exceeds them by {float(best.violation[0]):.3g} (relative)")
    tuned = problem.config_for(result.x)
    before, after = summarise(problem, problem.config), summarise(problem, tuned)
    if before["feasible"] and after["objective"] > before["objective"]:
        tuned, after = problem.config, before          # never worse than the original
    return TuneResult(problem, tuned, before, after, int(result.nit), evaluations[0])


def tune_log(path, objective: str = "iae", seed: int = 0, maxiter: int = 30, popsize: int = 16,
             max_tilt: float | None = None, show_progress: bool | None = None) -> TuneResult:
    """:func:`tune` on a ride log of an identification ride (``htv ride --excite``):
    identified by :func:`replay.offline.identify.identify_log`, its logged configuration the
    original.  ``max_tilt`` [rad] as :meth:`TuneLimits.from_config`."""
    if objective not in OBJECTIVES:
        raise ConfigError(f"unknown objective {objective!r}: expected one of {', '.join(OBJECTIVES)}")
    ride = load_ride(RideLog.open(path))
    identification = identify_log(ride)
    problem = build_problem(RideArrays.from_log(ride), identification, ride.config, objective,
                            TuneLimits.from_config(ride.config, max_tilt))
    return replace(tune(problem, seed, maxiter, popsize, show_progress), data_ends=data_ends(ride))


# -- the report -------------------------------------------------------------------------------
def bounds_sentence(on_bounds: list[dict]) -> str | None:
    """One sentence naming the parameters of :meth:`TuneResult.on_bounds`, or None."""
    if not on_bounds:
        return None
    return ("On a bound of the search box (the optimum may lie outside it): "
            + ", ".join(f"{b['parameter']} {b['value']:.4g} ({b['side']} bound {b['bound']:.4g})" for b in on_bounds)
            + ".")


def markdown(result: TuneResult) -> str:
    """The before/after report as Markdown."""
    doc = result.document()
    lines = [f"# htv tune: objective {doc['objective']}", "",
             f"Identified plant, simulated over {doc['window_steps']} cycles of {doc['period_s'] * 1e3:g} ms: "
             + ", ".join(f"{c} a_pos {p['a_pos']:.4g}, a_vel {p['a_vel']:.4g}, b {p['b']:.4g}"
                         for c, p in doc["plants"].items()) + ".", "",
             f"Limits: peak tilt {doc['limits']['max_tilt_deg']:.3g} deg, "
             f"torque {doc['limits']['torque_max']:.3g} N*m, "
             f"duty torque share {doc['limits']['duty_max']:.3g}, closed-loop spectral radius < "
             f"{doc['limits']['max_radius']:g}. Search: {doc['generations']} generations, {doc['evaluations']} "
             "candidates.", "",
             "The model rerun with the original configuration against the log: "
             + ", ".join(f"{c} rms difference {m['rms_difference_deg']:.3g} deg (logged rms {m['rms_logged_deg']:.3g} "
                         f"deg), correlation {m['correlation']:.3f}" for c, m in doc["model_rerun"].items()) + ".", "",
             *([f"The ride log is a recovered one: its {doc['data_ends']['text']}.", ""] if doc["data_ends"] else []),
             "| | before | after |", "|---|---|---|"]
    on_bounds = bounds_sentence(doc["on_bounds"])
    if on_bounds is not None:
        lines[-2:-2] = [on_bounds, ""]
    b, a = doc["before"], doc["after"]

    def fmt(v) -> str:
        return "-" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v)

    lines.append(f"| objective | {fmt(b['objective'])} | {fmt(a['objective'])} |")
    lines.append(f"| within limits | {b['feasible']} | {a['feasible']} |")
    lines.append(f"| duty torque share | {fmt(b['duty_torque_share'])} | {fmt(a['duty_torque_share'])} |")
    for channel in CHANNELS:
        for key in ("omega_n", "xi", "gamma", "gamma_robust", "a_pos", "a_vel", "b", "iae", "effort",
                    "peak_abs_error_deg", "peak_abs_torque", "radius_initial", "radius_final"):
            lines.append(f"| {channel}.{key} | {fmt(b[channel][key])} | {fmt(a[channel][key])} |")
    return "\n".join(lines) + "\n"


def figure(result: TuneResult, path) -> None:
    """PNG: each channel's simulated error and torque, before and after (scalar path)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 8.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    for col, channel in enumerate(CHANNELS):
        for label, config in (("before", result.problem.config), ("after", result.tuned)):
            resp = scalar_response(result.problem, config, channel)
            axes[0, col].plot(resp.t, np.degrees(resp.error), lw=0.7, label=label)
            axes[1, col].plot(resp.t, resp.u, lw=0.7, label=label)
        axes[0, col].set_title(f"{channel}: error [deg]")
        axes[1, col].set_title(f"{channel}: torque [N*m]")
        axes[1, col].set_xlabel("time in window [s]")
        axes[0, col].legend(loc="upper right", fontsize=8)
    fig.savefig(path, format="png", dpi=90)


def write_report(result: TuneResult, out_dir) -> dict:
    """``tune.md``, ``tune.json`` and ``tune.png`` in ``out_dir``; returns their paths."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot create report directory {out}: {err.strerror}") from None
    paths = {"markdown": out / "tune.md", "json": out / "tune.json", "figure": out / "tune.png"}
    paths["markdown"].write_text(markdown(result))
    paths["json"].write_text(json.dumps(result.document(), indent=2))
    figure(result, paths["figure"])
    return {k: str(v) for k, v in paths.items()}
