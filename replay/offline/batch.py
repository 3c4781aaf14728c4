"""Batch replay: many ride logs, each one job, on one core, a process pool or a Dask cluster.

One job (:func:`replay_log`) is what ``htv replay`` does for one file: load the log,
apply the what-if settings (:func:`replay.offline.whatif.whatif_config`), rerun it
(:func:`replay.offline.engine.replay`), then ``--check`` it (:func:`replay.offline.engine.compare`)
and/or compare the commands (:func:`replay.offline.whatif.compare_commands`), writing the
what-if MCAP file and the report when asked.  It returns a small picklable dict, the
JSON object ``htv replay`` prints for one log, with ``status`` added (0 exact / no
check, 1 mismatches, 2 a log that cannot be read or stops early) and, for status 2,
``error`` (one line).  A log that cannot be read gives ``{"path", "status": 2,
"error"}`` instead of raising, so one bad log never stops a batch.

:func:`plan` turns the command line into one :class:`ReplayTask` per log; with several
logs, ``--out`` and ``--report`` name directories and each log's outputs are named
after it (:func:`output_paths`).  The runners — :func:`run_serial` (jobs = 1),
:func:`run_pool` (:class:`concurrent.futures.ProcessPoolExecutor`) and
:func:`run_dask` (a ``dask.distributed`` scheduler; the optional ``[cluster]`` extra)
— call the same job function and return the results in input order, so they agree
except for the wall-clock ``timing`` and ``report_s`` values.  A bar across the logs
(:mod:`replay.offline.progress`) advances as each completes.  The runners take any other
picklable job too (``job``, a module-level function of one task returning a picklable
result, and ``label``, the bar's description and unit): ``htv sweep`` runs its rides on them
(:mod:`replay.offline.sweep`).
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from htv_ctrl.errors import ConfigError, HtvError
from replay.offline.progress import bar

#: seconds :func:`run_dask` waits for the scheduler to answer
CONNECT_TIMEOUT_S = 5.0
#: the what-if MCAP file of log ``NAME.mcap`` in an ``--out`` directory
WHATIF_SUFFIX = ".whatif.mcap"
#: what ``--scheduler`` without Dask says
DASK_MISSING = "--scheduler needs Dask distributed: pip install 'htv[cluster]'"
#: the progress bar's description and unit for a batch of logs
LOG_BAR = ("replay", "log")


@dataclass(frozen=True)
class ReplayTask:
    """One log's job: the ``log`` path; ``check`` (bit-for-bit comparison); the what-if
    ``settings`` ("KEY=VALUE") and ``filter_kind``; the ``out`` MCAP file and the
    ``report`` directory (None: not written); ``force`` (overwrite ``out``)."""

    log: str
    check: bool = False
    settings: tuple[str, ...] = ()
    filter_kind: str | None = None
    out: str | None = None
    report: str | None = None
    force: bool = False

    @property
    def whatif(self) -> bool:
        """A what-if comparison is asked for (any setting, filter or output)."""
        return bool(self.settings or self.filter_kind is not None or self.out is not None
                    or self.report is not None)

    @property
    def assignments(self) -> list[str]:
        """The configuration changes as written into the what-if file."""
        from replay.offline.whatif import assignments

        return assignments(self.settings, self.filter_kind)


def output_paths(logs: list[str], out_dir: str | None, report_dir: str | None) -> list[tuple[str | None, str | None]]:
    """(what-if file, report directory) of each of several ``logs``: ``OUT/NAME.whatif.mcap``
    and ``REPORT/NAME/`` for ``NAME.mcap``.  Raises :class:`ConfigError` when two logs
    share a name or ``out_dir`` / ``report_dir`` is an existing file."""
    stems: dict[str, str] = {}
    for log in logs:
        stem = Path(log).stem
        if stem in stems:
            raise ConfigError(f"logs {stems[stem]} and {log} share the name {stem!r}: their outputs would collide")
        stems[stem] = log
    for label, directory in (("--out", out_dir), ("--report", report_dir)):
        if directory is not None and Path(directory).exists() and not Path(directory).is_dir():
            raise ConfigError(f"{label} {directory} is a file: with several logs it names a directory")
    return [(None if out_dir is None else str(Path(out_dir) / f"{stem}{WHATIF_SUFFIX}"),
             None if report_dir is None else str(Path(report_dir) / stem)) for stem in stems]


def plan(logs: list[str], check: bool = False, settings=(), filter_kind: str | None = None,
         out: str | None = None, report: str | None = None, force: bool = False) -> list[ReplayTask]:
    """One :class:`ReplayTask` per log, in order.  ``out`` and ``report`` are the file
    and directory of a single log, directories for several (:func:`output_paths`; the
    ``out`` directory is created).  Raises :class:`ConfigError` when there is nothing
    to do, no log, or outputs that would collide."""
    if not logs:
        raise ConfigError("no ride log given")
    tasks = [ReplayTask(str(log), check, tuple(settings), filter_kind, out, report, force) for log in logs]
    if not (check or tasks[0].whatif):
        raise ConfigError("nothing to do: give --check, --set, --filter, --out or --report")
    if len(logs) == 1:
        return tasks
    paths = output_paths([t.log for t in tasks], out, report)
    if out is not None:
        try:
            Path(out).mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"cannot create --out directory {out}: {err.strerror or err}") from None
    return [ReplayTask(t.log, check, t.settings, filter_kind, o, r, force) for t, (o, r) in zip(tasks, paths)]


# -- one job --------------------------------------------------------------------------------
def replay_log(task: ReplayTask, show_progress: bool | None = False) -> dict:
    """Do ``task`` (see the module docstring); its result dict.  ``show_progress``: a
    bar over the cycles (None: when stderr is a terminal)."""
    try:
        return _replay_log(task, show_progress)
    except HtvError as err:
        return {"path": task.log, "status": 2, "error": str(err)}


def _replay_log(task: ReplayTask, show_progress: bool | None) -> dict:
    from replay.offline import engine, report, whatif
    from replay.log.reader import RideLog

    started = time.perf_counter()
    log = RideLog.open(task.log)
    ride = engine.load_ride(log)
    config = whatif.whatif_config(ride.config, task.settings, task.filter_kind) if task.whatif else ride.config
    if config.rate_hz != ride.config.rate_hz:
        raise ConfigError(f"--set rate_hz={config.rate_hz:g} contradicts the log, recorded at {ride.config.rate_hz:g} "
                          "Hz: a replay runs at the rate of its samples")
    if ride.start is not None and task.report is not None:
        raise ConfigError(f"--report: ride log {ride.path} replays from its checkpoint at cycle {ride.first_cycle} "
                          "(its start is lost), where the report's run of the other filter cannot start (the "
                          "checkpoint holds the logged filter's state only)")
    loaded = time.perf_counter()
    # the report's extra filter runs replay in forked workers while this replay runs
    filter_runs = report.start_filter_runs(ride, config) if task.report is not None else None
    result = engine.replay(ride, config, show_progress=show_progress)
    replayed = time.perf_counter()
    summary = None  # the what-if comparison
    if task.whatif:
        comparison = whatif.compare_commands(ride, result, config)
        written = 0 if task.out is None else whatif.write_whatif(log, ride, result, config, task.out,
                                                                 task.assignments, force=task.force)
        summary = {**comparison.to_dict(), "out": task.out, "messages_written": written}
    if task.check:
        checked = engine.compare(ride, result)
        done = time.perf_counter()
        ride_s = checked.cycles / ride.config.rate_hz
        outcome = {**checked.to_dict(), "timing": {"ride_s": ride_s, "load_s": loaded - started,
                                                   "replay_s": replayed - loaded, "compare_s": done - replayed,
                                                   "speedup": ride_s / max(done - started, 1e-9)},
                   "status": 0 if checked.exact else 1}
        if summary is not None:
            outcome["whatif"] = summary
    else:
        outcome = summary
        outcome["status"] = 0
    if task.report is not None:  # after the check, so its timing leaves the report out
        report_started = time.perf_counter()
        files = report.write_report(ride, config, result, task.report, filter_runs)["files"]
        summary["report"] = {"dir": task.report, "files": files, "report_s": time.perf_counter() - report_started}
    if ride.gaps:  # a recovered log: the ride replays one stretch; --check the others from their checkpoints
        outcome["stretches"] = [_stretch_result(ride, stretch, config, checked if task.check else None)
                                for stretch in ride.stretches]
        outcome["gaps"] = [{**gap.to_dict(), "text": str(gap)} for gap in ride.gaps]
        if task.check and not all(s.get("exact", True) for s in outcome["stretches"]):
            outcome["exact"], outcome["status"] = False, max(outcome["status"], 1)
    if ride.truncated_at is not None:
        outcome["status"] = 2
        outcome["error"] = (f"ride log {ride.path} stops early, replayed up to cycle {ride.cycles}: "
                            f"{ride.truncated_at}")
    return outcome


def _stretch_result(ride, stretch, config, checked) -> dict:
    """A recovered log's ``stretch`` as JSON.  The ride's own stretch is ``replayed``;
    when the ride starts at a checkpoint (the log's start lost) it says so
    (``from_cycle``) and, with the ride's CheckReport ``checked`` (None without
    --check), carries that check as a later one's.  With ``checked``, a later stretch
    that has a usable checkpoint is replayed from it and compared (``replayed``,
    ``checked_from_cycle``, ``cycles_checked``, ``exact``, ``mismatches``,
    ``first_mismatch``, ``findings``)."""
    from replay.offline import engine

    out = stretch.to_dict(stretch is ride.stretch)
    if stretch is ride.stretch:
        if not ride.first_cycle:
            return out
        out["from_cycle"] = ride.first_cycle
        report = checked
    else:
        restart = ride.restarts.get(stretch.first_cycle)
        if restart is None:
            return out
        if checked is None:
            out["why_not"] = (f"a what-if replays the stretch from cycle {ride.first_cycle} only (--check checks "
                              "this one from its checkpoint)")
            return out
        try:
            report = engine.compare(restart, engine.replay(restart, config))
        except ConfigError as err:  # the changed configuration cannot start from its checkpoint
            out["why_not"] = str(err)
            return out
    if report is not None:
        out.update({"replayed": True, "checked_from_cycle": report.first_cycle, "cycles_checked": report.cycles,
                    "exact": report.exact, "mismatches": report.mismatches,
                    "first_mismatch": report.first_mismatch.to_dict() if report.first_mismatch else None,
                    "findings": [f.to_dict() for f in report.findings]})
    return out


# -- runners --------------------------------------------------------------------------------
#: called with each task's index in the batch and its result as soon as it is done (in the
#: order they finish)
OnResult = Callable[[int, object], None]


def ignore(index: int, result: object) -> None:
    """The default OnResult: nothing to do with a result until the batch is over."""


def run_serial(tasks: list, show: bool | None = None, job=replay_log,
               label: tuple[str, str] = LOG_BAR, on_result: OnResult = ignore) -> list:
    """Every task in this process, in order (a single log gets a bar over its cycles,
    several tasks a bar over the tasks)."""
    if len(tasks) == 1 and job is replay_log:
        results = [replay_log(tasks[0], show)]
        on_result(0, results[0])
        return results
    logs = bar(len(tasks), *label, show)
    results = []
    try:
        for task in tasks:
            results.append(job(task))
            logs.update(1)
            on_result(len(results) - 1, results[-1])
    finally:
        logs.close()
    return results


def _gather(futures: list, completed, show: bool | None, label: tuple[str, str] = LOG_BAR,
            on_result: OnResult = ignore) -> list:
    """The results of ``futures`` in their order, collected as ``completed(futures)``
    yields them (each handed to ``on_result`` then), with a bar over the tasks
    (``label``: its description and unit)."""
    index = {future: i for i, future in enumerate(futures)}
    results: list = [None] * len(futures)
    logs = bar(len(futures), *label, show)
    try:
        for future in completed(futures):
            i = index[future]
            results[i] = future.result()
            logs.update(1)
            on_result(i, results[i])
    finally:
        logs.close()
    return results


def run_pool(tasks: list, jobs: int, show: bool | None = None, job=replay_log,
             label: tuple[str, str] = LOG_BAR, on_result: OnResult = ignore) -> list:
    """Every task in a pool of ``jobs`` worker processes; results in task order."""
    with ProcessPoolExecutor(max_workers=min(jobs, len(tasks))) as pool:
        return _gather([pool.submit(job, task) for task in tasks], as_completed, show, label, on_result)


def check_scheduler_address(address: str) -> str:
    """``address`` if it is ``tcp://HOST:PORT``; else :class:`ConfigError`."""
    host, colon, port = address.removeprefix("tcp://").rpartition(":")
    if not address.startswith("tcp://") or not colon or not host or not port.isdigit():
        raise ConfigError(f"scheduler address {address!r} is not tcp://HOST:PORT")
    return address


def run_dask(tasks: list, address: str, show: bool | None = None, timeout_s: float = CONNECT_TIMEOUT_S,
             job=replay_log, label: tuple[str, str] = LOG_BAR, on_result: OnResult = ignore) -> list:
    """Every task on the Dask distributed scheduler at ``address`` (``tcp://HOST:PORT``);
    results in task order.  The workers open the logs and write the outputs by the
    paths given, so on a cluster those must be paths every worker can reach (absolute,
    on a shared filesystem), and the workers need htv installed.  Raises
    :class:`ConfigError` without Dask (:data:`DASK_MISSING`), for a malformed address, or
    when the scheduler does not answer within ``timeout_s`` [s]."""
    check_scheduler_address(address)
    try:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
    except ImportError:
        raise ConfigError(DASK_MISSING) from None
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, ValueError) as err:
        message = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(f"cannot reach the Dask scheduler at {address}: {message}") from None
    try:
        # pure=False: the same log given twice is two jobs (two futures, two results)
        return _gather(client.map(job, tasks, pure=False),
                       lambda futures: dask_completed(futures, loop=client.loop), show, label, on_result)
    finally:
        client.close()


def run_batch(tasks: list, jobs: int = 1, scheduler: str | None = None, show: bool | None = None,
              job=replay_log, label: tuple[str, str] = LOG_BAR, on_result: OnResult = ignore) -> list:
    """``tasks`` (of ``job``, default :func:`replay_log`) on the Dask ``scheduler`` when
    given, else in ``jobs`` processes (1: this one); ``on_result`` gets each task's
    (index, result) as it finishes.  Raises :class:`ConfigError` for ``jobs`` < 1 or both
    ``jobs`` > 1 and a scheduler."""
    if jobs < 1:
        raise ConfigError(f"--jobs {jobs}: give at least 1")
    if scheduler is not None:
        if jobs != 1:
            raise ConfigError("--jobs and --scheduler exclude each other (the cluster's workers set the parallelism)")
        return run_dask(tasks, scheduler, show, job=job, label=label, on_result=on_result)
    if jobs == 1 or len(tasks) == 1:
        return run_serial(tasks, show, job, label, on_result)
    return run_pool(tasks, jobs, show, job, label, on_result)


def totals(results: list[dict]) -> dict:
    """The batch's totals: ``logs``, ``failed`` (status 2), ``mismatched`` (status 1),
    ``cycles`` and ``mismatches`` (summed), ``max_abs_diff`` (the largest over the
    checked logs; inf as "inf"), ``status`` (the worst)."""
    done = [r for r in results if "cycles" in r]
    diffs = [float(r["max_abs_diff"]) for r in done if "mismatches" in r]
    largest = max(diffs, default=0.0)
    return {"logs": len(results), "failed": sum(r["status"] == 2 for r in results),
            "mismatched": sum(r["status"] == 1 for r in results),
            "cycles": sum(r["cycles"] for r in done), "mismatches": sum(r.get("mismatches", 0) for r in done),
            "max_abs_diff": largest if largest != float("inf") else "inf",
            "status": max((r["status"] for r in results), default=0)}
