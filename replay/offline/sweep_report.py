"""The report of an ``htv sweep`` (:mod:`replay.offline.sweep`): ``sweep.md``, ``sweep.json`` and two figures.

``sweep.md`` holds the totals, a table per fault and per controller, the rider-to-rider
spread beside the closed-loop ωn/ξ deviations (a row per scenario × height, the
controllers side by side) and one row per ride; ``iae.png`` the true-pitch IAE against rider mass;
``faults.png`` the falls, rides driven on the ground and cuts at speed per fault, and
the longest time to rest.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from htv_ctrl.errors import ConfigError
from replay.offline.sweep import CUT_SPEED_MPS, DEVIATIONS

REPORT_FILES = ("sweep.md", "sweep.json", "iae.png", "faults.png")


def _cell(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def kinds_text(by_kind: dict) -> str:
    """A count per kind (``falls_by_kind``, ``cuts_at_speed_by_cause``) as "driven 2,
    motors off at rest 1" ("-" for none)."""
    return ", ".join(f"{kind} {n}" for kind, n in by_kind.items()) or "-"


def percent(x) -> str:
    """A fraction as "12.3%" ("-" for None)."""
    return "-" if x is None else f"{x:.1%}"


#: the comparison's columns per controller: (heading, the field of its totals)
COMPARED = (("spread", "spread"), *zip(("wn dev", "xi dev", "yaw wn dev", "yaw xi dev"), DEVIATIONS),
            ("no wn", "no_omega_n"))


def comparison(totals: dict) -> tuple[list[str], list[str], dict[str, dict[str, dict]]]:
    """(controllers, SCENARIO/HEIGHT groups, figures): ``figures[group][controller]`` the
    group's ``spread`` (if two riders rode) and its ``closed_loop_deviation`` entry,
    from the ``CONTROLLER/SCENARIO/HEIGHT`` keys of ``totals``."""
    figures: dict[str, dict[str, dict]] = defaultdict(lambda: defaultdict(dict))
    for key, entry in totals["closed_loop_deviation"].items():
        controller, group = key.split("/", 1)
        figures[group][controller] |= {**entry, "spread": totals["spread"].get(key)}
    controllers = list(dict.fromkeys(c for by_controller in figures.values() for c in by_controller))
    return controllers, list(figures), figures


def _comparison_table(totals: dict) -> list[str]:
    controllers, groups, figures = comparison(totals)
    header = ["scenario/height"] + [f"{c} {heading}" for c in controllers for heading, _ in COMPARED]
    rows = [[group] + [percent(figures[group][c].get(name)) if name != "no_omega_n"
                       else figures[group][c].get(name, "-")
                       for c in controllers for _, name in COMPARED]
            for group in groups]
    return _table(header, rows)


def _table(header: list[str], rows: list[list]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows])


def markdown(result: dict) -> str:
    """The sweep as Markdown: totals, per fault, spread, then one row per ride."""
    t = result["totals"]
    lines = ["# htv sweep", "",
             f"{t['rides']} rides ({t['errors']} errors): {t['falls']} falls, {t['driven_on_ground']} driven on the "
             f"ground, {t['cuts_at_speed']} motor cuts above {t['cut_speed_threshold_mps']:g} m/s on a vehicle "
             f"that had not fallen (falls: {kinds_text(t['falls_by_kind'])}); {t['simulated_s']:.0f} s "
             f"simulated in {t['wall_s']:.1f} s."]
    counts = ["rides", "falls", "driven_on_ground", "cuts_at_speed", "max_cut_speed_mps", "never_at_rest",
              "max_time_to_rest_s", "max_abs_pitch_at_rest_deg"]
    header = ["rides", "falls", "driven on ground", "cuts at speed", "max cut speed [m/s]", "never at rest",
              "max time to rest [s]", "max abs pitch at rest [deg]", "falls by kind", "cuts at speed by cause"]
    for title, groups in (("fault", t["by_fault"]), ("controller", t["by_controller"])):
        lines += ["", f"## Per {title}", ""]
        lines += _table([title, *header], [[name] + [c[k] for k in counts]
                                           + [kinds_text(c["falls_by_kind"]), kinds_text(c["cuts_at_speed_by_cause"])]
                                           for name, c in groups.items()])
    lines += ["", "## Rider-to-rider spread and closed-loop deviation (no fault)", "",
              "spread: (max - min)/mean over the riders of the true-pitch IAE (each rider's mean over its seeds; "
              "'-' with one rider); wn dev, xi dev: the largest |closed-loop / reference - 1| over the rides of "
              "the closed-loop natural frequency and damping of the rider's true linearised plant with the gains "
              "at the end (pitch, then yaw); no wn: rides whose pitch or yaw loop has none (unstable).", ""]
    lines += _comparison_table(t)
    lines += ["", "## Rides", ""]
    lines += _table(["rider [kg]", "height [m]", "scenario", "fault", "seed", "controller", "fell at [s]",
                     "fall kind", "driven on ground [s]", "max cut speed [m/s]", "final mode", "time to rest [s]",
                     "pitch at rest [deg]", "max abs pitch [deg]", "pitch IAE [rad*s]", "pitch wn [rad/s]", "pitch xi",
                     "yaw wn [rad/s]", "yaw xi", "error"],
                    [[r["rider_kg"], r["height_m"], r["scenario"], r["fault"], r["seed"], r["controller"]]
                     + ([r["fell_at_s"], r["fall_kind"], r["driven_on_ground_s"], r["max_cut_speed_mps"],
                         r["final_mode"], r["time_to_rest_s"], r["pitch_at_rest_deg"], r["max_abs_true_pitch_deg"],
                         r["true_pitch_iae"], r["closed_loop_omega_n"], r["closed_loop_xi"],
                         r["yaw_closed_loop_omega_n"], r["yaw_closed_loop_xi"], None]
                        if r["error"] is None else [None] * 13 + [r["error"]])
                     for r in result["rides"]])
    return "\n".join(lines) + "\n"


def _iae_figure(rows: list[dict], path: Path) -> None:
    """True-pitch IAE against rider mass, a line per controller/scenario/height/fault
    (each rider's mean over its seeds)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    lines: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        lines[f"{r['controller']}/{r['scenario']}/{r['height_m']:g} m/{r['fault']}"][r["rider_kg"]].append(
            r["true_pitch_iae"])
    fig = Figure(figsize=(9, 5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for name, by_mass in sorted(lines.items()):
        masses = sorted(by_mass)
        ax.plot(masses, [np.mean(by_mass[m]) for m in masses], marker="o", label=name)
    ax.set_xlabel("rider mass [kg]")
    ax.set_ylabel("true-pitch IAE [rad*s]")
    ax.set_title("true-pitch IAE per rider (mean over seeds)")
    if lines:
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=90)


def _faults_figure(by_fault: dict, path: Path) -> None:
    """Per fault: falls, rides driven on the ground and cuts at speed (bars), and the
    longest time to rest."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(by_fault)
    x = np.arange(len(names))
    fig = Figure(figsize=(max(6, 1.2 * len(names) + 3), 7))
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for i, (key, label) in enumerate((("falls", "falls"), ("driven_on_ground", "driven on the ground"),
                                      ("cuts_at_speed", f"cuts > {CUT_SPEED_MPS:g} m/s"))):
        top.bar(x + (i - 1) * 0.25, [by_fault[n][key] for n in names], width=0.25, label=label)
    top.set_ylabel("rides")
    top.legend(fontsize=8)
    bottom.bar(x, [by_fault[n]["max_time_to_rest_s"] or 0.0 for n in names], width=0.5)
    bottom.set_ylabel("max time to rest [s]")
    bottom.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=90)


def check_report(out_dir, force: bool = False) -> Path:
    """``out_dir`` as a Path if a report may be written there (checked before the
    rides, so a long sweep never fails at its end); ConfigError when it is a file or
    holds a report file and not ``force``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--report {out} is a file, not a directory")
    existing = [name for name in REPORT_FILES if (out / name).exists()]
    if existing and not force:
        raise ConfigError(f"--report {out} already holds {existing[0]} (use --force to overwrite it)")
    return out


def write_report(result: dict, out_dir, force: bool = False) -> list[str]:
    """:data:`REPORT_FILES` in ``out_dir`` (created; :func:`check_report`); ConfigError
    when the directory cannot be made.  Returns the paths written."""
    out = check_report(out_dir, force)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot create report directory {out}: {err.strerror or err}") from None
    done = [r for r in result["rides"] if r["error"] is None]
    (out / "sweep.md").write_text(markdown(result))
    (out / "sweep.json").write_text(json.dumps(result, indent=1))
    _iae_figure(done, out / "iae.png")
    _faults_figure(result["totals"]["by_fault"], out / "faults.png")
    return [str(out / name) for name in REPORT_FILES]
