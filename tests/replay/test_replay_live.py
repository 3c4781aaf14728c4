"""replay.log.live: the --live address rules, the player's playback controls (pause, speed,
seek), and the Foxglove layout kept in docs/ names only real fields of the log's channels."""

import json
import os
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from htv_ctrl.errors import ConfigError
from replay import format as lf
from replay.log.live import DEFAULT_HOST, Player, check_address, parse_address

ROOT = Path(__file__).resolve().parents[2]
LAYOUT = ROOT / "docs" / "foxglove-layout.json"
DATA = ROOT / "tests" / "data"


@pytest.mark.parametrize("text, address", [("8765", (DEFAULT_HOST, 8765)), ("0", (DEFAULT_HOST, 0)),
                                           ("localhost:9000", ("localhost", 9000)), ("[::1]:80", ("::1", 80)),
                                           ("0.0.0.0:8765", ("0.0.0.0", 8765))])
def test_addresses(text, address):
    assert parse_address(text) == address


@pytest.mark.parametrize("text", ["", "x", "65536", ":80", "host:", "host:-1", "1.2.3.4:8765:9", "::1"])
def test_bad_addresses(text):
    with pytest.raises(ConfigError, match=r"\[HOST:\]PORT"):
        parse_address(text)


def test_only_loopback_without_public():
    for host in ("127.0.0.1", "127.1.2.3", "::1", "localhost"):
        assert check_address(host, False) is None
    for host in ("0.0.0.0", "192.168.1.5", "::", "vehicle.local"):
        with pytest.raises(ConfigError, match="--live-public"):
            check_address(host, False)
        assert "warning" in check_address(host, True)


def _field(schema: dict, path: list[str]) -> dict:
    for name in path:
        schema = schema["properties"][name]
    return schema


def _leaves(node) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def test_the_layout_names_real_fields_and_shows_every_panel():
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)
    kinds = {panel_id.split("!")[0] for panel_id in panels}
    assert kinds == {"Plot", "StateTransitions", "RosOut"}
    paths = [series["value"] for config in panels.values() for series in config.get("paths", [])]
    for path in paths:
        topic, *fields = path.split(".")
        assert _field(lf.CHANNEL_BY_TOPIC[topic].schema, fields)["type"] in ("number", "string"), path
    for wanted in ("/htv/estimate.theta", "/htv/estimate.delta", "/htv/regulator.pitch.kp_hat",
                   "/htv/regulator.yaw.kd_hat", "/htv/command.duty_left", "/htv/supervisor.mode"):
        assert wanted in paths
    (log_panel,) = [c for k, c in panels.items() if k.startswith("RosOut!")]
    assert lf.CHANNEL_BY_TOPIC[log_panel["topicToRender"]].schema_name == "foxglove.Log"


def test_player_pauses_seeks_and_ends():
    with Player(DATA / "fmt2-faults.mcap", "127.0.0.1", 0, 4.0) as player:
        c = player.controls
        assert c.request(True, None, c.last + 10**12) == (True, c.last, 4.0, True)  # a seek is clamped to the log
        assert c.request(True, 8.0, c.first) == (True, c.first, 8.0, True)
        c.subscribed.set()   # as a client's subscription does
        done = threading.Thread(target=player.run)
        done.start()
        time.sleep(1.0)
        playing, paused_at, speed, did_seek = c.request(False, None, None)
        assert not playing and not did_seek and speed == 8.0 and c.first < paused_at < c.last
        time.sleep(0.5)
        assert c.position == paused_at   # paused: nothing more sent
        sent_before_seek = dict(player.sent)
        c.request(True, 50.0, c.first)   # back to the start, faster
        done.join(30)
        assert not done.is_alive() and player.seeks == 2
    with open(DATA / "fmt2-faults.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    in_log = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    # the whole log after the second seek, and the part before it played once already
    assert player.sent == {t: in_log[t] + sent_before_seek.get(t, 0) for t in in_log}


class _BrokenLive:
    """A live view whose SDK fails on the second message."""

    def __init__(self):
        self.sent, self.stopped = 0, False

    def send(self, topic, data, log_time_ns):
        self.sent += 1
        if self.sent == 2:
            raise RuntimeError("socket gone")

    def stop(self):
        self.stopped = True


def test_a_failing_live_view_ends_and_the_log_goes_on(tmp_path):
    from htv_ctrl.config import ControllerConfig
    from htv_hw.devices import DeviceSet
    from replay.log.writer import _LogWriter

    path = tmp_path / "log.mcap"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    writer = _LogWriter(fd, lf.metadata_records(ControllerConfig(), DeviceSet(), {"backend": "test"}))
    writer.live = broken = _BrokenLive()
    for k in range(5):
        writer.add(lf.TOPIC_SUPERVISOR, k * 1000, {"mode": "RUNNING", "reason": str(k), "flags": 0})
    writer.finish()
    os.close(fd)
    assert broken.sent == 2 and broken.stopped and writer.live is None
    with open(path, "rb") as f:
        messages = [(c.topic, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages()]
    assert [m["reason"] for t, m in messages if t == lf.TOPIC_SUPERVISOR] == ["0", "1", "2", "3", "4"]
    assert [m["message"] for t, m in messages if t == lf.TOPIC_EVENTS] == ["live view stopped: RuntimeError: socket gone"]
