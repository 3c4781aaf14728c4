"""Run the `htv` command line in a subprocess, as a user would (shared by the tests)."""

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor


def htv(*args, timeout=120):
    """`htv ARGS…` with captured text output."""
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def htv_all(argvs, timeout=120, workers=4):
    """`htv ARGV` for each of ``argvs``, ``workers`` at a time, in their order; output
    decoded with replacement (a command may print bytes that are not UTF-8), stdin
    empty.  A command still running after ``timeout`` [s] is killed and its result has
    status -1 and stderr "HUNG …"."""
    def run(argv):
        try:
            return subprocess.run([sys.executable, "-m", "tools.cli", *argv], capture_output=True, text=True,
                                  errors="replace", timeout=timeout, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired as err:
            return subprocess.CompletedProcess(err.cmd, -1, "", f"HUNG for {err.timeout} s")

    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(run, argvs))
