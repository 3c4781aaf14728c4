"""The fallback over a real pty: the host process is stopped (SIGSTOP) for 2 s mid-ride.

`htv sim-device --serial pty` plays the microcontroller in real time; `htv ride
--backend serial:/dev/pts/N` is the host.  While the host is stopped its commands stop,
the device's watchdog trips and its own law brings the vehicle to rest; the device's
truth (--truth-out, written on exit) says where the vehicle ended.  The device stops
serving before the host's ride would end, so the host's closing disarm (which ends a
fallback's standing time: docs/protocol.md) does not come into it."""

import json
import math
import signal
import subprocess
import sys
import time

RIDE_BEFORE_STOP_S = 8.0    # host wall time before SIGSTOP: the vehicle rides at ~1.3 m/s from 5.5 s
STOPPED_S = 2.0
SERVE_S = 19.0              # the device's whole life: stop + 2 s + about 7 s to come to rest and stand


def test_a_host_stopped_for_2_s_mid_ride_leaves_the_vehicle_at_rest_upright(tmp_path):
    truth_path = tmp_path / "truth.json"
    device = subprocess.Popen([sys.executable, "-m", "tools.cli", "sim-device", "--serial", "pty",
                               "--samples", str(int(SERVE_S * 200)), "--truth-out", str(truth_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    host = None
    try:
        path = device.stdout.readline().strip()
        assert path.startswith("/dev/pts/"), device.stderr.read()
        host = subprocess.Popen([sys.executable, "-m", "tools.cli", "ride", "--backend", f"serial:{path}",
                                 "--duration", "60", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(RIDE_BEFORE_STOP_S)
        host.send_signal(signal.SIGSTOP)
        time.sleep(STOPPED_S)
        host.send_signal(signal.SIGCONT)
        device.wait(timeout=SERVE_S + 20)
    finally:
        for proc in (device, host):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(5)
    assert device.returncode == 0, device.stderr.read()
    truth = json.loads(truth_path.read_text())
    state = truth["state"]
    assert state["x"] > 3.0                                  # it did ride
    assert not state["fallen"] and abs(state["pitch"]) < math.radians(15.0)   # upright
    assert truth["watchdog_trips"] >= 1
    # balanced by the device to rest (STANDING), or taken back by the host once it heard it
    # again (ARMED: the handover; the host then rides on as the scenario's rider leans)
    assert truth["mcu_phase"] in ("STANDING", "ARMED")
    if truth["mcu_phase"] == "STANDING":
        assert abs(state["speed"]) < 0.1
