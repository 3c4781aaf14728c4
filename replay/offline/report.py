"""Replay reports: ``htv replay RIDE.mcap [--set …] [--filter …] --report DIR``.

Four runs of one ride log, all open loop on the logged samples (:mod:`replay.offline.whatif`):

* ``original`` — the logged outputs, read from the log;
* ``replayed`` — the pipeline rerun with the what-if configuration (``--set``/``--filter``);
* ``lpf`` and ``kalman`` — rerun with ``filter.kind`` = lpf / kalman, everything else as
  logged: first-order versus Kalman estimates, like the paper's figures.

A run whose configuration equals the logged one takes the logged outputs (the log *is*
that run; ``htv replay --check`` shows a rerun equals it bit for bit), and one whose
configuration equals the what-if one takes the what-if replay, so each distinct
configuration is replayed once.  :func:`start_filter_runs` replays the filter runs that
need a replay of their own in forked worker processes, while the caller replays the
what-if configuration: on two cores the report then costs one replay, not two.

:func:`write_report` writes PNG figures (:data:`FIGURES`: :data:`WORKER_FIGURES` drawn by
a worker forked for them and :data:`FILTER_FIGURES` by the filter run's, while it draws the
others) and the metrics table
:data:`METRICS_MD` (Markdown, angles in degrees) and :data:`METRICS_JSON` (SI units), of
:func:`run_metrics`.  Long logs are decimated for plotting (:func:`envelope`: the minimum
and maximum of each of at most :data:`PLOT_BUCKETS` buckets, so spikes stay visible).
"""

from __future__ import annotations

import gc
import io
import json
import math
import multiprocessing
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from htv_ctrl.errors import ConfigError
from htv_ctrl.metrics import control_effort, iae
from replay.offline import engine
from replay.offline.engine import LoggedRide, ReplayResult
from replay.offline.progress import tqdm
from replay.offline.whatif import config_differences

#: the runs of a report, in table order
RUN_NAMES: tuple[str, ...] = ("original", "replayed", "lpf", "kalman")
#: per channel: (the regulated state — regulated to 0 —, its control torque), as :data:`replay.offline.engine.FIELDS`
CHANNEL_FIELDS: dict[str, tuple[str, str]] = {"pitch": ("estimate.theta", "c_theta"),
                                              "yaw": ("estimate.delta", "c_delta")}
#: the duty fields whose largest |value| is reported (the duties handed to the HAL) [1]
DUTY_FIELDS: tuple[str, ...] = ("duty_left", "duty_right")
#: the keys of each channel's metrics and of each run's, in :data:`METRICS_JSON`
CHANNEL_METRIC_KEYS: tuple[str, ...] = ("iae", "peak_abs", "rms", "control_effort")
RUN_METRIC_KEYS: tuple[str, ...] = ("max_abs_duty", "mode_changes")
#: the figures written, in order
FIGURES: tuple[str, ...] = ("pitch.png", "yaw.png", "gains.png", "commands.png", "filters.png")
METRICS_MD = "metrics.md"
METRICS_JSON = "metrics.json"
#: at most this many min/max buckets per plotted series
PLOT_BUCKETS = 2000
_PLOTTED = ("estimate.theta", "estimate.omega", "estimate.delta", "c_theta", "c_delta", "duty_left", "duty_right",
            "regulator.pitch.kp_hat", "regulator.pitch.kd_hat", "regulator.pitch.k_robust",
            "regulator.yaw.kp_hat", "regulator.yaw.kd_hat", "regulator.yaw.k_robust")


@dataclass(frozen=True)
class Run:
    """One run of a report: ``name`` (one of :data:`RUN_NAMES`), ``source`` ("log" or
    "replay"), its ``config`` (ControllerConfig), ``values`` {field: float array per
    cycle} of the fields the report uses, and ``mode_changes`` (supervisor mode changes
    after the first cycle) [1]."""

    name: str
    source: str
    config: object
    values: dict[str, np.ndarray]
    mode_changes: int


def _columns(values: dict[str, tuple]) -> dict[str, np.ndarray]:
    return {name: np.asarray(values[name], dtype=float) for name in _PLOTTED}


def _logged_run(name: str, ride: LoggedRide) -> Run:
    return Run(name, "log", ride.config, _columns(ride.values), sum(1 for k in ride.supervisor if k > 0))


def _replayed_run(name: str, config, result: ReplayResult) -> Run:
    modes = result.modes
    return Run(name, "replay", config, _columns(result.values),
               sum(1 for k in range(1, len(modes)) if modes[k] != modes[k - 1]))


def _filter_configs(ride: LoggedRide) -> dict[str, object]:
    """{kind: the logged configuration with ``filter.kind`` = kind} of the filter runs."""
    return {kind: ride.config.with_settings([f"filter.kind={kind}"]) for kind in ("lpf", "kalman")}


_inherited = None  # a forked worker's job: what its parent handed to _fork_pool (not sent, inherited)


def _inherit(job) -> None:
    """A forked worker's start: keep ``job``, and give the progress bars a lock of their
    own (the parent's bar-monitor thread, which is not here, may have held theirs)."""
    global _inherited
    _inherited = job
    tqdm.set_lock(threading.RLock())


def _forkable() -> bool:
    """Worker processes can be forked here (not on a platform without fork, nor from a
    daemon process — a dask worker's — which may not have children)."""
    return "fork" in multiprocessing.get_all_start_methods() and not multiprocessing.current_process().daemon


def _fork_pool(workers: int, job) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes, forked on its first task, whose tasks find ``job``
    in ``_inherited`` (:func:`_inherit`)."""
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"), initializer=_inherit,
                               initargs=(job,))


def _filter_run(kind: str, config, draw: bool) -> tuple[Run, dict[str, bytes]]:
    """In a worker: the filter run ``kind`` of the inherited ride, replayed with
    ``config``; with ``draw`` also :data:`FILTER_FIGURES` of it and the logged run (the
    other filter kind's) {name: PNG bytes}, drawn while the caller draws the others."""
    ride = _inherited
    run = _replayed_run(kind, config, engine.replay(ride, config))
    if not draw:
        return run, {}
    runs = {**{other: _logged_run(other, ride) for other in _filter_configs(ride)}, kind: run}
    with _collector_frozen():
        return run, {name: _save(*_DRAW[name](_time_grid(ride), runs), io.BytesIO()).getvalue()
                     for name in FILTER_FIGURES}


def start_filter_runs(ride: LoggedRide, config) -> dict[str, Future]:
    """Start replaying the filter runs of ``ride`` whose configuration equals neither the
    logged nor the what-if one ``config`` (:func:`build_runs`), each in a worker process
    forked now, which inherits ``ride`` (nothing is sent to it) and replays while the
    caller replays ``config``; {kind: Future of its :class:`Run` and the figures drawn with
    it (:func:`_filter_run`: when the other filter run is the logged one)}, for
    :func:`build_runs`.  Empty where none is needed or the platform cannot fork
    (:func:`build_runs` then replays them itself)."""
    configs = {kind: c for kind, c in _filter_configs(ride).items() if c != ride.config and c != config}
    if not configs or not _forkable():
        return {}
    draw = len(configs) == 1 and all(kind in configs or c == ride.config for kind, c in _filter_configs(ride).items())
    pool = _fork_pool(len(configs), ride)
    started = {kind: pool.submit(_filter_run, kind, c, draw) for kind, c in configs.items()}
    pool.shutdown(wait=False)  # the workers exit when their run is done
    return started


def _time_grid(ride: LoggedRide) -> np.ndarray:
    """The time of each cycle of ``ride`` since its first [s]."""
    t_ns = np.asarray([s.t_ns for s in ride.samples], dtype=np.int64)
    return (t_ns - t_ns[0]) * 1e-9


def _pair_runs(ride: LoggedRide, config, result: ReplayResult) -> dict[str, Run]:
    """The original and the what-if (``replayed``) runs."""
    return {"original": _logged_run("original", ride), "replayed": _replayed_run("replayed", config, result)}


def _with_filter_runs(ride: LoggedRide, config, runs: dict[str, Run],
                      started: dict[str, Future] | None) -> tuple[dict[str, Run], dict[str, bytes]]:
    """``runs`` (:func:`_pair_runs`) with the lpf and kalman runs added (:func:`build_runs`),
    and the figures their workers drew {name: PNG bytes}."""
    runs, started, drawn = dict(runs), started or {}, {}
    for kind, kind_config in _filter_configs(ride).items():
        if kind_config == ride.config:
            runs[kind] = replace(runs["original"], name=kind)
        elif kind_config == config:
            runs[kind] = replace(runs["replayed"], name=kind)
        elif kind in started:
            runs[kind], figures = started[kind].result()
            drawn.update(figures)
        else:
            runs[kind] = _replayed_run(kind, kind_config, engine.replay(ride, kind_config))
    return runs, drawn


def build_runs(ride: LoggedRide, config, result: ReplayResult,
               started: dict[str, Future] | None = None) -> dict[str, Run]:
    """{name: :class:`Run`} of :data:`RUN_NAMES` for ``ride`` and its what-if replay
    ``result`` (made with ``config``); the lpf and kalman runs are replayed unless their
    configuration equals the logged or the what-if one (module docstring) — or taken
    from ``started`` (:func:`start_filter_runs`), waiting for them."""
    return _with_filter_runs(ride, config, _pair_runs(ride, config, result), started)[0]


def _finite_or_name(x: float):
    """``x``, or its name ("nan", "inf") where JSON has no number for it."""
    return x if math.isfinite(x) else str(x)


def run_metrics(t_s: np.ndarray, run: Run) -> dict:
    """The metrics of one run on the time grid ``t_s`` [s]: per channel of
    :data:`CHANNEL_FIELDS`, ``iae`` ∫|x| dt [rad·s], ``peak_abs`` max |x| [rad], ``rms``
    [rad] of the regulated state x (θ̂ for pitch, δ for yaw; reference 0 — the
    supervisor's pushback setpoint is not in the log) and ``control_effort`` ∫u² dt
    [N²·m²·s] of its torque (Cθ, Cδ); per run ``max_abs_duty`` {duty_left, duty_right} [1]
    and ``mode_changes`` [1].  A non-finite value (a cycle without estimates) makes its
    metric NaN."""
    out = {}
    for channel, (state_field, torque_field) in CHANNEL_FIELDS.items():
        x, u = run.values[state_field], run.values[torque_field]
        out[channel] = {"iae": iae(t_s, x), "peak_abs": float(np.max(np.abs(x))),
                        "rms": float(np.sqrt(np.mean(x * x))), "control_effort": control_effort(t_s, u)}
    out["max_abs_duty"] = {name: float(np.max(np.abs(run.values[name]))) for name in DUTY_FIELDS}
    out["mode_changes"] = run.mode_changes
    return out


def metrics_document(ride: LoggedRide, runs: dict[str, Run], t_s: np.ndarray) -> dict:
    """The :data:`METRICS_JSON` object: ``log``, ``cycles``, ``first_cycle`` (0, or the
    checkpoint a recovered log whose start is lost replays from), ``duration_s``, ``changed``
    {dotted key: [logged, what-if]}, ``units``, and ``runs`` {name: {``source``,
    ``filter``, ``configuration`` (:func:`configuration_label`), ``pitch``, ``yaw``, ``max_abs_duty``, ``mode_changes``}} (non-finite
    numbers as their names)."""
    def clean(node):
        if isinstance(node, dict):
            return {k: clean(v) for k, v in node.items()}
        return _finite_or_name(node) if isinstance(node, float) else node

    replayed = runs["replayed"].config
    return {"log": ride.path, "cycles": ride.cycles, "first_cycle": ride.first_cycle, "duration_s": float(t_s[-1] - t_s[0]) if t_s.size else 0.0,
            "changed": {key: list(pair) for key, pair in config_differences(ride.config, replayed).items()},
            "units": {"iae": "rad*s", "peak_abs": "rad", "rms": "rad", "control_effort": "N^2*m^2*s",
                      "max_abs_duty": "1", "mode_changes": "1"},
            "runs": {name: {"source": run.source, "filter": run.config.filter.kind,
                            "configuration": configuration_label(ride.config, run.config),
                            **clean(run_metrics(t_s, run))} for name, run in runs.items()}}


def configuration_label(logged, config) -> str:
    """Which configuration a run uses, in words: "as logged", or the keys where it
    differs from the ``logged`` one (``pitch.omega_n=6, filter.kind=lpf``)."""
    changes = config_differences(logged, config)
    return ", ".join(f"{key}={new!r}" for key, (_, new) in changes.items()) or "as logged"


def metrics_markdown(document: dict) -> str:
    """:data:`METRICS_MD`: two Markdown tables of ``document`` (:func:`metrics_document`),
    one row per run and channel and one per run; angles in degrees."""
    def number(x, scale: float = 1.0) -> str:
        return f"{x * scale:.4g}" if isinstance(x, (int, float)) else str(x)

    deg = math.degrees(1.0)
    changed = ", ".join(f"{k} {a!r} → {b!r}" for k, (a, b) in document["changed"].items()) or "nothing"
    start = f" from cycle {document['first_cycle']} (the first checkpoint after the log's lost start)" \
        if document["first_cycle"] else ""
    lines = [f"# Replay report: {document['log']}", "",
             f"{document['cycles']} cycles{start}, {document['duration_s']:.3f} s; what-if changed: {changed}", "",
             "| run | filter | channel | IAE [deg·s] | peak abs [deg] | RMS [deg] | ∫u²dt [N²·m²·s] |",
             "|---|---|---|---:|---:|---:|---:|"]
    for name, run in document["runs"].items():
        for channel in CHANNEL_FIELDS:
            m = run[channel]
            lines.append(f"| {name} | {run['filter']} | {channel} | {number(m['iae'], deg)} | "
                         f"{number(m['peak_abs'], deg)} | {number(m['rms'], deg)} | {number(m['control_effort'])} |")
    lines += ["", "| run | source | configuration | max abs duty left | max abs duty right | mode changes |",
              "|---|---|---|---:|---:|---:|"]
    for name, run in document["runs"].items():
        duty = run["max_abs_duty"]
        lines.append(f"| {name} | {run['source']} | {run['configuration']} | {number(duty['duty_left'])} | "
                     f"{number(duty['duty_right'])} | {run['mode_changes']} |")
    return "\n".join(lines) + "\n"


def envelope(t: np.ndarray, y: np.ndarray, buckets: int = PLOT_BUCKETS) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` decimated for plotting: unchanged up to 2·``buckets`` points, else the
    minimum and the maximum of each of ``buckets`` equal runs of samples, at the run's
    first time (a NaN in a run makes both NaN)."""
    n = t.size
    if n <= 2 * buckets:
        return t, y
    size = -(-n // buckets)
    pad = size * math.ceil(n / size) - n
    grid = np.concatenate([y, np.repeat(y[-1:], pad)]).reshape(-1, size)
    lo, hi = grid.min(axis=1), grid.max(axis=1)
    starts = t[::size]
    return np.repeat(starts, 2), np.column_stack([lo, hi]).ravel()


def _pyplot():
    """matplotlib.pyplot on the Agg (file-only) backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot(ax, t_s: np.ndarray, runs: dict[str, Run], names, field: str, scale: float = 1.0, ylabel: str = "") -> None:
    for name in names:
        ax.plot(*envelope(t_s, runs[name].values[field] * scale), lw=0.8, label=name)
    ax.set_ylabel(ylabel)
    ax.legend(loc="best", fontsize=7)


_PAIR = ("original", "replayed")


def _state_figure(t_s: np.ndarray, runs: dict[str, Run], field: str, label: str):
    """pitch.png / yaw.png: the regulated state ``field`` of the original and replayed
    runs and their difference [deg]."""
    deg = math.degrees(1.0)
    fig, axes = _pyplot().subplots(2, 1, figsize=(8, 5), sharex=True)
    _plot(axes[0], t_s, runs, _PAIR, field, deg, f"{label} [deg]")
    difference = runs["replayed"].values[field] - runs["original"].values[field]
    axes[1].plot(*envelope(t_s, difference * deg), lw=0.8, color="C2")
    axes[1].set_ylabel(f"{label} replayed − original [deg]")
    return fig, axes


def _gains_figure(t_s: np.ndarray, runs: dict[str, Run]):
    """gains.png: both regulators' adapted and robust gains, original and replayed."""
    fig, grid = _pyplot().subplots(3, 2, figsize=(10, 7), sharex=True)
    for col, channel in enumerate(CHANNEL_FIELDS):
        symbol = "θ" if channel == "pitch" else "δ"
        for row, (key, label) in enumerate((("kp_hat", f"K̂P{symbol}"), ("kd_hat", f"K̂D{symbol}"),
                                            ("k_robust", f"K{symbol}"))):
            _plot(grid[row, col], t_s, runs, _PAIR, f"regulator.{channel}.{key}", ylabel=label)
    return fig, grid[:, 0]


def _commands_figure(t_s: np.ndarray, runs: dict[str, Run]):
    """commands.png: the torques and duties, original and replayed."""
    fig, axes = _pyplot().subplots(4, 1, figsize=(8, 8), sharex=True)
    for ax, (field, label) in zip(axes, (("c_theta", "Cθ [N·m]"), ("c_delta", "Cδ [N·m]"),
                                         ("duty_left", "duty left"), ("duty_right", "duty right"))):
        _plot(ax, t_s, runs, _PAIR, field, ylabel=label)
    return fig, axes


def _filters_figure(t_s: np.ndarray, runs: dict[str, Run]):
    """filters.png: the first-order (lpf) against the Kalman estimates of θP and ωP."""
    fig, axes = _pyplot().subplots(2, 1, figsize=(8, 5), sharex=True)
    deg = math.degrees(1.0)
    _plot(axes[0], t_s, runs, ("lpf", "kalman"), "estimate.theta", deg, "θ̂P [deg]")
    _plot(axes[1], t_s, runs, ("lpf", "kalman"), "estimate.omega", deg, "ω̂P [deg/s]")
    axes[0].set_title("first-order versus Kalman estimates", fontsize=9)
    return fig, axes


#: how each of :data:`FIGURES` is drawn: (figure, the axes the time label goes under) of (t_s, runs)
_DRAW = {"pitch.png": lambda t_s, runs: _state_figure(t_s, runs, "estimate.theta", "θ̂P"),
         "yaw.png": lambda t_s, runs: _state_figure(t_s, runs, "estimate.delta", "δ"),
         "gains.png": _gains_figure, "commands.png": _commands_figure, "filters.png": _filters_figure}
#: the figures that need the lpf and kalman runs (the others: the original and replayed ones)
FILTER_FIGURES: tuple[str, ...] = ("filters.png",)
#: the figures :func:`write_report` has a forked worker draw while it draws the others:
#: half the drawing (8 of the 16 axes)
WORKER_FIGURES: tuple[str, ...] = ("gains.png", "yaw.png")


def _save(fig, axes, path):
    """Save the figure ``fig`` (the time label under ``axes[-1]``) as a PNG file to
    ``path`` (a path or a binary file); ``path``."""
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    # tight_layout leaves a placeholder layout engine, for which savefig lays the figure out
    # once more (a draw without rendering); without one it saves the same pixels at once
    fig.set_layout_engine(None)
    fig.savefig(path, dpi=100)
    _pyplot().close(fig)
    return path


def write_figures(names, t_s: np.ndarray, runs: dict[str, Run], out_dir: Path) -> list[Path]:
    """The figures ``names`` (of :data:`FIGURES`) of ``runs`` on the time grid ``t_s`` [s]
    into ``out_dir``; their paths."""
    return [_save(*_DRAW[name](t_s, runs), out_dir / name) for name in names]


def _draw_figures(names: tuple[str, ...]) -> list[Path]:
    """In a worker: :func:`write_figures` of the inherited job."""
    return write_figures(names, *_inherited)   # (t_s, runs, out_dir)


def _start_figures(t_s: np.ndarray, runs: dict[str, Run], out_dir: Path) -> Future | None:
    """Start drawing :data:`WORKER_FIGURES` of ``runs`` into ``out_dir`` in a worker
    process forked now, which inherits them (and matplotlib, when imported); the Future
    of their paths, or None where no worker can fork."""
    if not _forkable():
        return None
    pool = _fork_pool(1, (t_s, runs, out_dir))
    drawn = pool.submit(_draw_figures, WORKER_FIGURES)
    pool.shutdown(wait=False)  # the worker exits when they are drawn
    return drawn


@contextmanager
def _collector_frozen():
    """Every object made so far — the ride and its runs — out of the cyclic garbage
    collector's sight while figures are drawn, and back after: matplotlib makes much
    cyclic garbage, and each full collection would traverse a long log's millions of
    objects again (and in a forked worker copy their memory pages)."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def write_report(ride: LoggedRide, config, result: ReplayResult, out_dir,
                 started: dict[str, Future] | None = None) -> dict:
    """Write the report of ``ride`` and its what-if replay ``result`` (made with
    ``config``; ``started`` the filter runs :func:`start_filter_runs` started, else it
    starts them here and draws the other figures meanwhile; :data:`WORKER_FIGURES` are
    drawn in a forked worker at the same time, :data:`FILTER_FIGURES` if they can be by the
    filter run's) into the
    directory ``out_dir`` (created if missing): :data:`FIGURES`,
    :data:`METRICS_MD`, :data:`METRICS_JSON`.  Returns the metrics document
    (:func:`metrics_document`) with ``files`` added.  Raises
    :class:`~htv_ctrl.errors.ConfigError` for an ``out_dir`` that cannot be made."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"cannot create report directory {out}: {err.strerror or err}") from None
    started = start_filter_runs(ride, config) if started is None else started
    t_s = _time_grid(ride)
    runs = _pair_runs(ride, config, result)
    with _collector_frozen():
        _pyplot()  # imported before the figure worker forks, which inherits it
        elsewhere = _start_figures(t_s, runs, out)  # the Future of WORKER_FIGURES' paths, or None
        mine = [name for name in FIGURES
                if name not in FILTER_FIGURES + (WORKER_FIGURES if elsewhere is not None else ())]
        write_figures(mine, t_s, runs, out)  # while the filter runs may still replay
        runs, drawn_with_runs = _with_filter_runs(ride, config, runs, started)
        for name, png in drawn_with_runs.items():
            (out / name).write_bytes(png)
        write_figures([name for name in FILTER_FIGURES if name not in drawn_with_runs], t_s, runs, out)
        if elsewhere is not None:
            elsewhere.result()  # its figures are written (and its errors raised here)
    document = metrics_document(ride, runs, t_s)
    (out / METRICS_JSON).write_text(json.dumps(document, indent=2, ensure_ascii=False) + "\n")
    (out / METRICS_MD).write_text(metrics_markdown(document))
    return {**document, "files": [*FIGURES, METRICS_MD, METRICS_JSON]}
