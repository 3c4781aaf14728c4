"""The replay benchmark (``htv bench replay``): how fast ``htv replay --check`` runs.

:func:`bench_replay` times the exact check of a ride log end to end — open, load
(:func:`replay.offline.engine.load_ride`), rerun (:func:`replay.offline.engine.replay`) and compare
(:func:`replay.offline.engine.compare`): ``htv replay LOG --check``'s own job,
:func:`replay.offline.batch.replay_log` — and splits that time into its three parts.
``speedup`` is the log's duration over the end-to-end time (the "× real time"
``htv replay --check`` prints).  It also reports
the vectorised candidates' throughput, candidate-steps per second, of
:func:`replay.offline.candidates.measure_throughput`.

Without a log it makes one: :data:`LOG_SECONDS` of the simulated vehicle at
:data:`LOG_RATE_HZ` (lean-and-turn, 85 kg rider, seed 0), unpaced — as fast as the
host goes — and recorded as ``htv ride --fast --out`` records it.  The log is kept (in
the temporary directory, or where the caller says) and reused while the software that
made it is unchanged: its scenario record carries a digest of the sources a recorded
ride runs (:func:`source_digest`).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from pathlib import Path

from htv_ctrl.errors import ConfigError, LogFormatError
from replay.log.reader import RideLog

#: the benchmark log's length [s] and rate [Hz]: 10 minutes at 200 Hz
LOG_SECONDS = 600.0
LOG_RATE_HZ = 200.0
#: the sources a recorded simulated ride runs (packages and files): their digest keys the kept log
_RIDE_SOURCES = ("htv_ctrl", "htv_hw", "replay/vehicle", "replay/log/writer.py", "replay/format.py",
                 "replay/offline/bench.py")


def default_log_path(seconds: float = LOG_SECONDS, rate_hz: float = LOG_RATE_HZ) -> Path:
    """Where the benchmark log is kept without ``--out``: in the temporary directory."""
    return Path(tempfile.gettempdir()) / f"htv-bench-replay-{seconds:g}s-{rate_hz:g}hz.mcap"


def source_digest() -> str:
    """SHA-256 of the sources of :data:`_RIDE_SOURCES` (every ``.py`` file, with its path)."""
    root = Path(__file__).resolve().parents[2]
    digest = hashlib.sha256()
    for source in _RIDE_SOURCES:
        paths = [root / source] if source.endswith(".py") else sorted((root / source).rglob("*.py"))
        for path in paths:
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _scenario(seconds: float, rate_hz: float) -> dict:
    """The scenario record of a benchmark log made now."""
    return {"backend": "sim", "bench": "replay", "rider": "85", "scenario": "lean-and-turn", "seed": 0,
            "duration_s": seconds, "rate_hz": rate_hz, "paced": False, "sources": source_digest()}


def make_log(path, seconds: float = LOG_SECONDS, rate_hz: float = LOG_RATE_HZ) -> dict:
    """Ride the simulated vehicle unpaced for ``seconds`` [s] at ``rate_hz`` [Hz] and
    record it to ``path`` (overwritten); the ride loop's summary."""
    from htv_ctrl.config import ControllerConfig
    from htv_hw.hal import open_hal
    from replay.vehicle.pipeline import Pipeline
    from replay.vehicle.recorder import Recorder
    from replay.vehicle.ride import RideLoop

    config = ControllerConfig().with_settings([f"rate_hz={rate_hz}"])
    pipeline = Pipeline(config)
    scenario = _scenario(seconds, rate_hz)
    with open_hal("sim", rate_hz=config.rate_hz, paced=False, rider=scenario["rider"],
                  scenario=scenario["scenario"], seed=scenario["seed"]) as hal:
        # unpaced and lossless: the writer keeps the normal priority, as no real-time loop needs the CPU first
        recorder = Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": scenario},
                            force=True, background=False, lossless=True)
        try:
            return RideLoop(hal, pipeline, recorder, stop_timeout_s=0.0).run(seconds)  # a benchmark: no stop
        finally:
            recorder.close()


def _reusable(path: Path, seconds: float, rate_hz: float) -> bool:
    """``path`` is a closed benchmark log of this length and rate made by these sources."""
    try:
        log = RideLog.open(path)
    except LogFormatError:
        return False
    return log.indexed and log.scenario == _scenario(seconds, rate_hz)


def time_check(path) -> dict:
    """Time ``htv replay PATH --check`` — its very job, :func:`replay.offline.batch.replay_log`
    (wall clock; and the CPU time of this process): ``load_s`` (open and
    :func:`~replay.offline.engine.load_ride`), ``replay_s`` (the pipeline rerun), ``compare_s``,
    ``check_s`` (all three) and ``check_cpu_s`` [s]; ``cycles``, ``log_duration_s``
    (cycles over the logged rate) [s], ``speedup`` (``log_duration_s`` / ``check_s``),
    ``exact`` and ``mismatches``.  Raises :class:`~htv_ctrl.errors.LogFormatError` for a
    log that cannot be checked (unreadable, or stopping early)."""
    from replay.offline.batch import ReplayTask, replay_log

    cpu0 = time.process_time()
    outcome = replay_log(ReplayTask(str(path), check=True))
    cpu = time.process_time() - cpu0
    if outcome["status"] == 2:
        raise LogFormatError(outcome["error"])
    timing = outcome["timing"]
    check = timing["load_s"] + timing["replay_s"] + timing["compare_s"]
    return {"cycles": outcome["cycles"], "log_duration_s": timing["ride_s"], "load_s": timing["load_s"],
            "replay_s": timing["replay_s"], "compare_s": timing["compare_s"], "check_s": check, "check_cpu_s": cpu,
            "speedup": timing["speedup"], "exact": outcome["exact"], "mismatches": outcome["mismatches"]}


def candidate_throughput(n_candidates: int | None = None, steps: int | None = None) -> dict:
    """``candidate_steps_per_s`` of :func:`replay.offline.candidates.measure_throughput` (its
    defaults unless ``n_candidates`` / ``steps`` are given) with its measurement as
    ``candidates``."""
    from replay.offline.candidates import measure_throughput

    options = {key: value for key, value in (("n_candidates", n_candidates), ("steps", steps)) if value is not None}
    measured = measure_throughput(**options)
    return {"candidate_steps_per_s": measured["candidate_steps_per_s"], "candidates": measured}


def bench_replay(log_path=None, out=None, seconds: float = LOG_SECONDS, rate_hz: float = LOG_RATE_HZ,
                 n_candidates: int | None = None, candidate_steps: int | None = None) -> dict:
    """The benchmark (module docstring): :func:`time_check` of ``log_path``, or of a
    simulated log of ``seconds`` [s] at ``rate_hz`` [Hz] kept at ``out`` (default
    :func:`default_log_path`) and made when there is no reusable one, plus
    :func:`candidate_throughput`.  Adds ``log`` (its path), ``log_bytes``, ``made_log``
    and ``make_s`` [s] (the time it took to make it, None when reused or given).
    Raises :class:`~htv_ctrl.errors.ConfigError` for bad lengths or rates,
    :class:`~htv_ctrl.errors.LogFormatError` for a log that cannot be read."""
    if not 0.0 < seconds <= 86400.0:
        raise ConfigError(f"benchmark log length must be between 0 and 86400 s, got {seconds}")
    if not 0.0 < rate_hz <= 10000.0:
        raise ConfigError(f"benchmark log rate must be between 0 and 10000 Hz, got {rate_hz}")
    made_s = None
    if log_path is None:
        log_path = Path(out) if out is not None else default_log_path(seconds, rate_hz)
        if log_path.is_dir():
            raise ConfigError(f"benchmark log {log_path} is a directory")
        if not _reusable(log_path, seconds, rate_hz):
            started = time.perf_counter()
            make_log(log_path, seconds, rate_hz)
            made_s = time.perf_counter() - started
    timing = time_check(log_path)
    return {"log": str(log_path), "log_bytes": os.path.getsize(log_path), "made_log": made_s is not None,
            "make_s": made_s, **timing, **candidate_throughput(n_candidates, candidate_steps)}
