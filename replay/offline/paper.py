"""``htv paper``: the simulations of §4.2 and the rider experiments of §4.4, reproduced.

Three studies, each on the channel plants (5) and (4):

* **table2** (Figs 7, 8) — the smooth adaptive robust regulators with Table 2's
  parameters (ωn = 10, ξ = 0.707, γ = −4 pitch, 2 yaw) designed for Table 2's plant,
  driving a plant of an *unknown rider* (the 60 kg preset, through the paper's printed
  formulas, so in the paper's own model world) through tilt and yaw command profiles,
  with an external push as disturbance;
* **fixed** (Figs 9, 10) — the same runs with the fixed-gain twin: poles placed at the
  same ωn, ξ on the same nominal plant, no adaptation, no robust term (Table 2's units
  admit no LQR by a real drive's torque limit: its B4 needs gains of 10⁴ N·m/rad);
* **riders** (Figs 14, 15) — the named configurations of :mod:`replay.offline.controllers`:
  ``paper`` (the experiments' law: γ1 = −4.3, γ3 = 2.34, ωn1 = 5, ωn2 = 10, ξ = 0.707),
  its twin ``fixed`` and the LQR baseline ``lqr``, each built as the controller builds it
  (:func:`~htv_ctrl.controller.build_regulator`) for the nominal 85 kg vehicle, in the
  digital form at 200 Hz, driving the 60 kg and 85 kg riders' plants of the same model
  (the exact linearisation of :mod:`htv_ctrl.model`, which the configurations are
  designed on).

And one question the paper leaves open: whether adaptation changes anything at the
paper's γ in SI units — answered by sweeping γ over decades (the γ sweep).

In the table2 study the paper gives a single γ per controller; we use it for both the
gain adaptation and the robust-gain law (γ2 = γ1, γ4 = γ3); the riders study takes the
configuration's γ2, γ4.  The results are written as ``summary.json``
and PNG figures; ``docs/paper-reproduction.md`` discusses them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from htv_ctrl.adaptive import AdaptiveRegulator
from htv_ctrl.closedloop import (PulseDisturbance, Response, StepProfile, fixed_gains, simulate_continuous,
                                 simulate_digital)
from htv_ctrl.controller import build_regulator
from htv_ctrl.metrics import response_metrics
from htv_ctrl.model import (RIDERS, TABLE2_PITCH, TABLE2_YAW, PlantChannel, linearise, printed_linearisation,
                            vehicle_params)
from replay.offline.controllers import controller_config

EXPERIMENT_PERIOD_S = 0.005  # 200 Hz: the paper leaves T open (paper-notes.md)
PITCH_STEP = 0.05            # tilt command [rad] (≈ 2.9°), Fig 8
YAW_STEP = 0.3               # yaw command [rad] (≈ 17°), Fig 7
PITCH_PUSH = 15.0            # f̄4 [N·m]: a 25 N push at 0.6 m for 0.5 s
YAW_PUSH = 3.0               # f̄6 [N·m]
#: the named configurations the riders study compares: the paper's law, its fixed twin, the LQR baseline
RIDER_CONTROLLERS = ("paper", "fixed", "lqr")
RIDERS_STUDIED = ("60", "85")


@dataclass(frozen=True)
class Channel:
    """One channel of one run: its name, the regulator, the true plant, the reference."""

    name: str
    regulator: AdaptiveRegulator
    plant: PlantChannel
    reference: StepProfile
    disturbance: PulseDisturbance
    step: float


def rider_plants(rider: str, printed: bool = True) -> tuple[PlantChannel, PlantChannel]:
    """(pitch, yaw) plants of a rider preset: in the paper's model (``printed``: Table 1 →
    eq (1) by the printed formulas, those that give Table 2 for the nominal rider) or in
    the vehicle's (the exact linearisation, which the configurations are designed on)."""
    lin = (printed_linearisation if printed else linearise)(vehicle_params(RIDERS[rider]))
    return lin.pitch, lin.yaw


def named_regulators(name: str) -> tuple[AdaptiveRegulator, AdaptiveRegulator]:
    """(pitch, yaw) regulators of the named configuration ``name``
    (:data:`replay.offline.controllers.CONTROLLERS`), built as the controller builds them."""
    config = controller_config(name)
    return build_regulator("pitch", config.pitch, config), build_regulator("yaw", config.yaw, config)


def _profile(duration: float, level: float) -> StepProfile:
    """+level, 0, −level, 0 in four equal holds after a short rest (Figs 7, 8)."""
    q = duration / 4.0
    return StepProfile((0.05 * duration, q, 2 * q, 3 * q), (level, 0.0, -level, 0.0))


def _push(duration: float, amplitude: float) -> PulseDisturbance:
    """A push of ``amplitude`` [N·m] for 2.5 % of the run, in the second hold."""
    return PulseDisturbance(amplitude=amplitude, start=0.4 * duration, duration=0.025 * duration)


def _channels(duration: float, pitch_reg: AdaptiveRegulator, yaw_reg: AdaptiveRegulator,
              plants: tuple[PlantChannel, PlantChannel]) -> list[Channel]:
    pitch_plant, yaw_plant = plants
    return [Channel("pitch", pitch_reg, pitch_plant, _profile(duration, PITCH_STEP), _push(duration, PITCH_PUSH),
                    PITCH_STEP),
            Channel("yaw", yaw_reg, yaw_plant, _profile(duration, YAW_STEP), _push(duration, YAW_PUSH), YAW_STEP)]


def _metrics(ch: Channel, resp: Response) -> dict[str, float]:
    t_step, t_next = ch.reference.times[0], ch.reference.times[1]
    m = response_metrics(resp.t, resp.error, resp.u, t_step, ch.step, t_next)
    m["gain_change_kp"] = float(resp.kp_hat[-1] - resp.kp_hat[0])
    m["k_robust_final"] = float(resp.k_robust[-1])
    return m


def _run(channels: list[Channel], duration: float, digital: bool) -> dict[str, Response]:
    out = {}
    for ch in channels:
        if digital:
            out[ch.name] = simulate_digital(ch.regulator, ch.plant, ch.reference, ch.disturbance, duration,
                                            EXPERIMENT_PERIOD_S)
        else:
            out[ch.name] = simulate_continuous(ch.regulator, ch.plant, ch.reference, ch.disturbance, duration)
    return out


def table2_regulators(gamma_scale: float = 1.0) -> tuple[AdaptiveRegulator, AdaptiveRegulator]:
    """Table 2: ωn = 10, ξ = 0.707, γ = −4 (pitch), 2 (yaw), smooth robust terms."""
    return (AdaptiveRegulator.matched("pitch", TABLE2_PITCH, 10.0, 0.707, -4.0 * gamma_scale, -4.0 * gamma_scale),
            AdaptiveRegulator.matched("yaw", TABLE2_YAW, 10.0, 0.707, 2.0 * gamma_scale, 2.0 * gamma_scale))


def reproduce(duration: float = 20.0) -> tuple[dict, dict]:
    """Run every study; returns (summary, responses) — responses keyed by run name."""
    results, responses = [], {}

    def record(study, controller, rider, channels, resp):
        responses[(study, controller, rider)] = (channels, resp)
        results.append({"study": study, "controller": controller, "rider": rider,
                        **{ch.name: _metrics(ch, resp[ch.name]) for ch in channels}})

    pitch, yaw = table2_regulators()
    for controller, (p, y) in (("adaptive", (pitch, yaw)), ("fixed", (fixed_gains(pitch), fixed_gains(yaw)))):
        chans = _channels(duration, p, y, rider_plants("60"))
        record("table2", controller, "60", chans, _run(chans, duration, digital=False))
    for controller in RIDER_CONTROLLERS:
        p, y = named_regulators(controller)
        for rider in RIDERS_STUDIED:
            chans = _channels(duration, p, y, rider_plants(rider, printed=False))
            record("riders", controller, rider, chans, _run(chans, duration, digital=True))
    sweep = gamma_sweep(duration)
    summary = {"results": results, "gamma_sweep": sweep, "claims": claims(results, sweep),
               "settings": {"duration_s": duration, "experiment_period_s": EXPERIMENT_PERIOD_S,
                            "pitch_step_rad": PITCH_STEP, "yaw_step_rad": YAW_STEP,
                            "pitch_push_nm": PITCH_PUSH, "yaw_push_nm": YAW_PUSH,
                            "unknown_rider": "60", "robust": "tanh((a + b t) s), a = 500, b = 50, cap 5000",
                            "rider_controllers": list(RIDER_CONTROLLERS),
                            "rider_model": "exact linearisation (htv_ctrl.model.linearise)"}}
    return summary, responses


GAMMA_SCALES = (1.0, 1e2, 1e3, 1e4, 1e5, 1e6)
SWEEP_KINDS = ("adaptation", "robust")


def _swept(kind: str, scale: float) -> tuple[AdaptiveRegulator, AdaptiveRegulator]:
    """Table 2's regulators with only the gain adaptation (13)/(23) or only the robust
    gain law (16)/(26) + tanh term on, its rate scaled by ``scale``."""
    pitch, yaw = (fixed_gains(r) for r in table2_regulators())
    if kind == "adaptation":
        return replace(pitch, gamma=-4.0 * scale), replace(yaw, gamma=2.0 * scale)
    return (replace(pitch, gamma_robust=-4.0 * scale, robust="tanh"),
            replace(yaw, gamma_robust=2.0 * scale, robust="tanh"))


def gamma_sweep(duration: float) -> list[dict]:
    """Table 2 runs (digital, 200 Hz, unknown 60 kg rider): first with adaptation and
    robust term off (``kind`` "off"), then each of :data:`SWEEP_KINDS` with its rate
    scaled by each of :data:`GAMMA_SCALES`.  A run is ``stable`` when its error stays
    finite and below ten times the command step."""
    rows = []
    runs = [("off", 0.0, tuple(fixed_gains(r) for r in table2_regulators()))]
    runs += [(kind, scale, _swept(kind, scale)) for kind in SWEEP_KINDS for scale in GAMMA_SCALES]
    for kind, scale, (pitch, yaw) in runs:
        chans = _channels(duration, pitch, yaw, rider_plants("60"))
        with np.errstate(all="ignore"):  # the unstable runs overflow on purpose
            resp = _run(chans, duration, digital=True)
            row = {"kind": kind, "gamma_scale": scale}
            for ch in chans:
                m = _metrics(ch, resp[ch.name])
                m["stable"] = bool(np.all(np.isfinite(resp[ch.name].x)) and m["peak_abs_error"] < 10 * ch.step)
                row[ch.name] = {k: (v if np.isfinite(v) else None) if isinstance(v, float) else v
                                for k, v in m.items()}
        rows.append(row)
    return rows


def _find(results, study, controller, rider):
    return next(r for r in results if (r["study"], r["controller"], r["rider"]) == (study, controller, rider))


def claims(results: list[dict], sweep: list[dict]) -> list[dict]:
    """The paper's claims, each with what we measured and whether it reproduces."""
    ad, sf = _find(results, "table2", "adaptive", "60"), _find(results, "table2", "fixed", "60")
    sse_gap = sf["pitch"]["steady_state_error"] - ad["pitch"]["steady_state_error"]
    out = [{
        "claim": "Fig 9: adaptive pitch has a smaller error than state feedback (here its fixed twin), by 0.0004 rad",
        "measured": {"adaptive_sse_rad": ad["pitch"]["steady_state_error"],
                     "fixed_sse_rad": sf["pitch"]["steady_state_error"], "difference_rad": sse_gap,
                     "adaptive_iae": ad["pitch"]["iae"], "fixed_iae": sf["pitch"]["iae"]},
        "reproduces": bool(sse_gap > 0 and abs(sse_gap - 0.0004) < 0.0002),
    }, {
        "claim": "Fig 10: adaptive yaw responds better than state feedback (here its fixed twin)",
        "measured": {"adaptive_iae": ad["yaw"]["iae"], "fixed_iae": sf["yaw"]["iae"]},
        "reproduces": bool(ad["yaw"]["iae"] < 0.99 * sf["yaw"]["iae"]),
    }]
    spread = {}
    for controller in RIDER_CONTROLLERS:
        a, b = (_find(results, "riders", controller, rider) for rider in RIDERS_STUDIED)
        spread[controller] = {ch: abs(a[ch]["iae"] - b[ch]["iae"]) / b[ch]["iae"] for ch in ("pitch", "yaw")}
    out.append({
        "claim": "§4.4: performance is not affected by different riders (60 kg vs 85 kg)",
        "measured": {"relative_iae_difference": spread},
        "reproduces": bool(all(v < 0.05 for v in spread["paper"].values())),
    })
    iae = {controller: {rider: {ch: _find(results, "riders", controller, rider)[ch]["iae"] for ch in ("pitch", "yaw")}
                        for rider in RIDERS_STUDIED} for controller in ("paper", "lqr")}
    out.append({
        "claim": "Figs 9-10: the adaptive law outperforms a state-feedback baseline (an LQR designed on the nominal "
                 "rider), for every rider",
        "measured": {"iae": iae},
        "reproduces": bool(all(iae["paper"][rider][ch] < iae["lqr"][rider][ch]
                               for rider in RIDERS_STUDIED for ch in ("pitch", "yaw"))),
    })
    off = sweep[0]
    paper = next(r for r in sweep if r["kind"] == "adaptation" and r["gamma_scale"] == 1.0)
    change = {ch: (off[ch]["iae"] - paper[ch]["iae"]) / off[ch]["iae"] for ch in ("pitch", "yaw")}
    helpful = {ch: [(r["kind"], r["gamma_scale"]) for r in sweep[1:]
                    if r[ch]["stable"] and r[ch]["iae"] < 0.9 * off[ch]["iae"]] for ch in ("pitch", "yaw")}
    out.append({
        "claim": "adaptation improves regulation at the paper's γ (in SI units)",
        "measured": {"iae_improvement_vs_no_adaptation": change,
                     "pitch_kp_change": paper["pitch"]["gain_change_kp"],
                     "sweeps_improving_iae_by_10pct": helpful},
        "reproduces": bool(change["pitch"] > 0.01 or change["yaw"] > 0.01),
    })
    return out


def write_figures(responses: dict, sweep: list[dict], out_dir: Path) -> list[Path]:
    """PNG figures like the paper's Figs 7–10 and 14–15, the gains, and the γ sweep."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    for name, channel, unit in (("fig07_yaw_tracking.png", "yaw", "yaw δ"), ("fig08_tilt_regulation.png", "pitch",
                                                                             "pitch θP")):
        chans, resp = responses[("table2", "adaptive", "60")]
        r = resp[channel]
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        ax1.plot(r.t, np.degrees(r.r), "k--", label="command")
        ax1.plot(r.t, np.degrees(r.x), label="adaptive (Table 2, unknown 60 kg rider)")
        ax1.set_ylabel(f"{unit} [deg]")
        ax1.legend(loc="best", fontsize=8)
        ax2.plot(r.t, r.u)
        ax2.set_ylabel("torque [N·m]")
        ax2.set_xlabel("time [s]")
        save(fig, name)
    for name, channel, unit in (("fig09_pitch_vs_state_feedback.png", "pitch", "pitch error"),
                                ("fig10_yaw_vs_state_feedback.png", "yaw", "yaw error")):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for controller in ("adaptive", "fixed"):
            r = responses[("table2", controller, "60")][1][channel]
            ax.plot(r.t, np.degrees(r.error), label=controller.replace("_", " "))
        ax.set_ylabel(f"{unit} [deg]")
        ax.set_xlabel("time [s]")
        ax.legend(fontsize=8)
        save(fig, name)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for ax, channel in zip(axes, ("pitch", "yaw")):
        for controller in ("paper", "lqr"):
            for rider in RIDERS_STUDIED:
                r = responses[("riders", controller, rider)][1][channel]
                ax.plot(r.t, np.degrees(r.x), label=f"{controller}, {rider} kg")
        ax.plot(r.t, np.degrees(r.r), "k--", label="command")
        ax.set_ylabel(f"{channel} [deg]")
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    save(fig, "fig14_15_riders.png")
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    r = responses[("table2", "adaptive", "60")][1]["pitch"]
    for ax, series, label in zip(axes, (r.kp_hat, r.kd_hat, r.k_robust), ("K̂Pθ", "K̂Dθ", "Kθ")):
        ax.plot(r.t, series)
        ax.set_ylabel(label)
    axes[-1].set_xlabel("time [s]")
    save(fig, "gains_pitch.png")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for ax, channel in zip(axes, ("pitch", "yaw")):
        for kind in SWEEP_KINDS:
            rows = [r for r in sweep if r["kind"] == kind and r[channel]["stable"]]
            ax.loglog([r["gamma_scale"] for r in rows], [r[channel]["iae"] / sweep[0][channel]["iae"] for r in rows],
                      "o-", label=f"{kind} only")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_title(channel)
        ax.set_xlabel("rate / paper's γ")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("IAE / IAE without adaptation (stable runs)")
    save(fig, "gamma_sweep.png")
    return paths


def run_paper(out_dir: str | Path, duration: float = 20.0) -> dict:
    """Reproduce, write ``summary.json`` and the figures into ``out_dir``; returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary, responses = reproduce(duration)
    figures = write_figures(responses, summary["gamma_sweep"], out)
    summary["figures"] = [p.name for p in figures]
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
