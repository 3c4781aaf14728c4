"""Benchmarks that print numbers (and JSON): htv bench sim, htv bench loop, htv bench replay.

sim — the simulated vehicle's speed: simulated seconds per wall second at its plant
rate, with no controller in the loop.
loop — the real-time loop on the in-process simulated vehicle, paced to the wall clock,
with recording on (with --live also served live): latency from sample arrival to PWM
written (against 10 % of T), the recorder's cost on the control thread, overruns and
drops per channel; optionally with the log writer stopped (SIGSTOP) for a while mid-run
and busy processes beside the loop.
replay — ``htv replay --check`` of a 10-minute 200 Hz simulated log (made once and kept,
or --log), end to end and split into load, rerun and compare, as a multiple of real
time; and the vectorised candidates' throughput (:mod:`replay.offline.bench`).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys

from htv_ctrl.errors import ConfigError
from tools.options import count, number
from tools.paths import Output, check_outputs

#: the fastest plant integration rate ``bench sim`` runs [Hz] (50 times the default 400 Hz)
PLANT_RATE_MAX_HZ = 20_000.0
#: the most busy processes ``bench loop --load`` starts [1]
LOAD_MAX = 64
#: a busy process of ``bench loop --load``: spins until its parent (argv[1]) is gone
_BUSY = ("import os, sys\nparent = int(sys.argv[1])\nwhile os.getppid() == parent:\n"
         "    for _ in range(1_000_000):\n        pass\n")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    sim = sub.add_parser("sim", help="simulator speed, as a multiple of real time",
                         description="The simulated vehicle's speed: simulated seconds per wall second at its "
                                     "plant rate, with no controller in the loop.")
    sim.add_argument("--seconds", type=number(0.0, 3600.0, lo_exclusive=True, unit="s"), default=60.0,
                     help="simulated seconds (default 60)")
    sim.add_argument("--plant-rate", type=number(1.0, PLANT_RATE_MAX_HZ, unit="Hz"), metavar="HZ",
                     help="plant integration rate, a whole multiple of the 200 Hz sample rate (default 400)")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    loop = sub.add_parser("loop", help="real-time loop latency with recording on",
                          description="The real-time loop on the in-process simulated vehicle, paced to the wall "
                                      "clock, with recording on: latency from sample arrival to PWM written, the "
                                      "recorder's cost on the control thread, overruns and drops per channel.")
    loop.add_argument("--rate", type=number(0.0, 10_000.0, lo_exclusive=True, unit="Hz"), default=1000.0,
                      help="loop rate in Hz (default 1000)")
    loop.add_argument("--cycles", type=count(1, 10_000_000), default=20000, help="cycles to run (default 20000)")
    loop.add_argument("--out", metavar="RIDE.mcap", help="keep the log here (default: a temporary file)")
    loop.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    loop.add_argument("--wait", choices=("spin", "sleep"), default="spin",
                      help="how the loop waits for its next sample: spin (busy-wait, a core of its own; "
                           "default) or sleep")
    loop.add_argument("--stall-writer", type=number(0.0, 86400.0, lo_exclusive=True, unit="s"), metavar="SECONDS",
                      help="stop the log writer (SIGSTOP) for this long in the middle of the run, then let it go on "
                           "(SIGCONT); shorter than the run")
    loop.add_argument("--load", type=count(0, LOAD_MAX), default=0, metavar="N",
                      help="N busy processes beside the loop for the whole run (default 0)")
    loop.add_argument("--live", metavar="[HOST:]PORT",
                      help="serve the run live from the log writer as htv ride --live does (loopback only), to "
                           "measure its cost with clients attached")
    loop.add_argument("--json", action="store_true", help="print one JSON object")
    rep = sub.add_parser("replay", help="htv replay --check speed, as a multiple of real time",
                         description="htv replay --check of a 10-minute 200 Hz simulated log (made once and kept, "
                                     "or --log), end to end and split into load, rerun and compare, as a multiple "
                                     "of real time; and the vectorised candidates' throughput.")
    rep.add_argument("--log", metavar="RIDE.mcap", help="time this log (default: a simulated one, made once)")
    rep.add_argument("--out", metavar="RIDE.mcap",
                     help="make (or reuse) the simulated log here (default: in the temporary directory)")
    rep.add_argument("--seconds", type=number(0.0, 86400.0, lo_exclusive=True, unit="s"), default=600.0,
                     help="length of the simulated log (default 600)")
    rep.add_argument("--candidates", type=count(1, 10_000_000), metavar="N",
                     help="candidates of the throughput measurement")
    rep.add_argument("--candidate-steps", type=count(2, 10_000_000), metavar="N",
                     help="cycles of the throughput measurement")
    rep.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    return {"sim": run_sim, "loop": run_loop, "replay": run_replay}[args.bench](args)


def run_replay(args: argparse.Namespace) -> int:
    from replay.offline.bench import bench_replay

    if args.log is not None and args.out is not None:
        raise ConfigError("give --log (a log to time) or --out (where to make one), not both")
    result = bench_replay(args.log, args.out, seconds=args.seconds, n_candidates=args.candidates,
                          candidate_steps=args.candidate_steps)
    if args.json:
        print(json.dumps(result))
        return 0
    made = f", made in {result['make_s']:.1f} s" if result["made_log"] else ""
    print(f"{result['log']}: {result['cycles']} cycles, {result['log_duration_s']:.1f} s of ride{made}")
    print(f"replay --check: {result['check_s']:.3f} s ({result['speedup']:.0f}x real time; load "
          f"{result['load_s']:.3f} s, pipeline {result['replay_s']:.3f} s, compare {result['compare_s']:.3f} s), "
          + ("exact" if result["exact"] else f"{result['mismatches']} MISMATCHES"))
    c = result["candidates"]
    print(f"candidates: {result['candidate_steps_per_s']:.3g} candidate-steps per second "
          f"({c['n_candidates']} {c['channel']} candidates x {c['steps']} steps in {c['seconds']:.2f} s)")
    return 0


class _WriterStall:
    """An ``on_cycle`` hook: SIGSTOP the log writer ``pid`` at cycle ``start``, SIGCONT it
    ``cycles`` cycles later (or at :meth:`resume`)."""

    def __init__(self, pid: int, start: int, cycles: int) -> None:
        self.pid, self.start, self.end = pid, start, start + cycles
        self.cycle = 0
        self.stopped = False

    def __call__(self, t_ns: int, out) -> None:
        self.cycle += 1
        if self.cycle == self.start:
            os.kill(self.pid, signal.SIGSTOP)
            self.stopped = True
        elif self.cycle == self.end:
            self.resume()

    def resume(self) -> None:
        if self.stopped:
            os.kill(self.pid, signal.SIGCONT)
            self.stopped = False


def run_loop(args: argparse.Namespace) -> int:
    import tempfile
    import time

    from htv_ctrl.config import ControllerConfig
    from htv_hw.hal import open_hal
    from replay.vehicle.pipeline import Pipeline
    from replay.vehicle.recorder import Recorder
    from replay.vehicle.ride import RideLoop

    check_outputs([Output("--out", args.out)], [], args.force)
    run_s = args.cycles / args.rate
    if args.stall_writer is not None and args.stall_writer >= run_s:
        raise ConfigError(f"--stall-writer {args.stall_writer:g} s must be shorter than the run "
                          f"({run_s:g} s: --cycles / --rate)")
    live = None
    if args.live is not None:
        from replay.log.live import is_loopback, parse_address

        live = parse_address(args.live)
        if not is_loopback(live[0]):
            raise ConfigError(f"--live {live[0]}: bench loop serves on loopback only")
    config = ControllerConfig().with_settings([f"rate_hz={args.rate}"])
    pipeline = Pipeline(config)
    load = []
    with tempfile.TemporaryDirectory() as tmp:
        path = args.out or os.path.join(tmp, "bench.mcap")
        with open_hal("sim:stand", rate_hz=config.rate_hz, paced=True, wait=args.wait) as hal:
            recorder = Recorder(path, {"config": config, "devices": pipeline.devices,
                                       "scenario": {"backend": "sim", "bench": "loop"}}, force=args.force,
                                live=live)
            if live is not None:
                print(f"htv bench loop: live view on ws://{live[0]}:{recorder.live_port}", file=sys.stderr,
                      flush=True)
            stall = None
            if args.stall_writer is not None:
                stalled = max(1, round(args.stall_writer * config.rate_hz))
                stall = _WriterStall(recorder.writer_pid, max(1, (args.cycles - stalled) // 2), stalled)
            try:
                load = [subprocess.Popen([sys.executable, "-c", _BUSY, str(os.getpid())]) for _ in range(args.load)]
                summary = RideLoop(hal, pipeline, recorder, stop_timeout_s=0.0, on_cycle=stall).run(run_s)
            finally:
                if stall is not None:
                    stall.resume()
                for proc in load:
                    proc.kill()
                    proc.wait()
                closing = time.perf_counter()
                recorder.close()
                close_s = time.perf_counter() - closing
        size = os.path.getsize(path)
    lost = recorder.drops_by_channel
    result = {"rate_hz": config.rate_hz, "wait": args.wait, "cycles": summary["cycles"],
              "stall_writer_s": args.stall_writer, "load": args.load, "deadline_us": summary["deadline_us"],
              "latency_us": summary["latency_us"], "recorder_us": summary["recorder_us"],
              "overruns": summary["overruns"], "drops": summary["drops"], "drops_by_channel": lost,
              "log_errors": summary["log_errors"], "ring_bytes": recorder.queue_bytes,
              "ring_peak": recorder.ring_peak, "close_s": close_s,
              "live_port": recorder.live_port, "log_bytes": size, "log_bytes_per_minute": size / (summary["cycles"] / config.rate_hz) * 60.0}
    if args.json:
        print(json.dumps(result))
    else:
        lat = result["latency_us"]
        stalled = f", writer stopped for {args.stall_writer:g} s" if args.stall_writer else ""
        served = f", served live on port {recorder.live_port}" if live else ""
        print(f"{result['cycles']} cycles at {result['rate_hz']:.0f} Hz ({args.wait} between samples{stalled}, "
              f"{args.load} busy processes{served}), deadline {result['deadline_us']:.0f} us")
        print(f"latency sample -> PWM: p50 {lat['p50']:.1f} us, p99 {lat['p99']:.1f} us, "
              f"p99.9 {lat['p999']:.1f} us, max {lat['max']:.1f} us")
        print(f"recorder on the control thread: mean {result['recorder_us']['mean']:.1f} us, "
              f"p99 {result['recorder_us']['p99']:.1f} us; ring at most {result['ring_peak']:.1%} full "
              f"(of {result['ring_bytes'] / 1e6:.0f} MB), closed in {close_s:.1f} s")
        missing = [f"{topic} {n}" for topic, n in lost.items() if n]
        print(f"overruns {result['overruns']}, drops " + (", ".join(missing) if missing else "0 on every channel")
              + f", log errors {result['log_errors']}, log {result['log_bytes_per_minute'] / 1e6:.2f} MB "
              "per minute at this rate")
    return 0


def run_sim(args: argparse.Namespace) -> int:
    from htv_hw.sim.bench import bench_sim

    result = bench_sim(args.seconds, plant_rate_hz=args.plant_rate)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"simulated {result['simulated_s']:.0f} s in {result['wall_s']:.2f} s wall: "
              f"{result['realtime_factor']:.0f}x real time at a {result['plant_rate_hz']:.0f} Hz plant rate "
              f"({result['us_per_sample']:.1f} us per {result['rate_hz']:.0f} Hz sample)")
    return 0
