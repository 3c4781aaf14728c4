"""The live view: a ride (or a log played back) served over the Foxglove WebSocket
protocol with the ``foxglove-sdk`` package (0.30 speaks subprotocol ``foxglove.sdk.v1``,
the successor of ``foxglove.websocket.v1``, which it no longer accepts).

The channels are the log's: the same topics, schema names and JSON Schemas
(:mod:`replay.format`), JSON messages with the very bytes the log holds, at the
log's times (the wall clock of :data:`~replay.format.META_CLOCK`); events on
``/htv/events`` are ``foxglove.Log`` and show in Foxglove's Log panel.

Read-only.  The server advertises no capability that lets a client send anything to it
(no ClientPublish, Services, Parameters or ConnectionGraph), registers no service, and
a ride's server has no listener: a client's advertise, publish, service call or parameter
request is refused by the SDK and reaches nothing.  ``htv play`` alone listens, for the
playback controls (play, pause, speed, seek) of the log it streams.

Cost.  A ride's server runs in the recorder's writer process (:mod:`replay.vehicle.recorder`),
on CPU time nothing else wants, fed from the records the control thread put into the
ring; each client has its own queue of :data:`CLIENT_BACKLOG` messages, and a client that
does not keep up loses its own oldest messages, nothing else.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time

from htv_ctrl.errors import ConfigError
from replay import format as lf

#: the port a bare ``--live`` host or the README uses [1]
DEFAULT_PORT = 8765
#: the host a ``--live PORT`` binds to: loopback only
DEFAULT_HOST = "127.0.0.1"
#: messages queued per client before its oldest are dropped [1]: about a second of a 1 kHz ride
CLIENT_BACKLOG = 8192
#: the server's name in the client's connection info
SERVER_NAME = "htv"
#: ``htv play`` starts this long after a client's first subscription, so that the rest of
#: its subscriptions (a layout's panels subscribe one after another) see the log's start [s]
START_DELAY_S = 0.5
#: how long the port stays open after the last message, so that clients get it [s]
LINGER_S = 0.5


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); host :data:`DEFAULT_HOST` when not given, port
    0–65535 (0: the system picks one).  Raises :class:`~htv_ctrl.errors.ConfigError`."""
    host, sep, port = str(text).rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535 or (sep and not host) \
            or (":" in host and not _is_ipv6(host)):
        raise ConfigError(f"--live takes [HOST:]PORT with PORT 0..65535 (an IPv6 HOST in brackets), got {text!r}")
    return host, int(port)


def _is_ipv6(host: str) -> bool:
    try:
        return isinstance(ipaddress.ip_address(host), ipaddress.IPv6Address)
    except ValueError:
        return False


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_address(host: str, public: bool) -> str | None:
    """A host other than loopback needs ``public`` (``--live-public``): the warning to
    print then, None for loopback.  Raises :class:`~htv_ctrl.errors.ConfigError`."""
    if is_loopback(host):
        return None
    if not public:
        raise ConfigError(f"--live {host}: serving beyond this machine needs --live-public "
                          "(anyone who can reach the port sees the ride)")
    return (f"warning: the live view on {host} is open to every machine that reaches it, unauthenticated "
            "and unencrypted (read-only: clients can watch, not command)")


class LiveServer:
    """A Foxglove WebSocket server on ``host``:``port`` with its own SDK context (no other
    code's channels reach it).  ``playback_range`` (first, last log time [ns]),
    ``listener`` (a ``foxglove.websocket.ServerListener``) and ``capabilities`` (the Time
    capability) are for playing a log back; without them the server only sends.  Raises :class:`~htv_ctrl.errors.ConfigError`
    when the port cannot be served."""

    def __init__(self, host: str, port: int, playback_range: tuple[int, int] | None = None,
                 listener=None, capabilities: list | None = None) -> None:
        import foxglove

        # what the SDK says about one client's connection (it logs each refused message of a
        # hostile client as an ERROR) is that client's business, not the rider's terminal's
        logging.getLogger("foxglove.websocket.connected_client").setLevel(logging.CRITICAL)
        self._foxglove = foxglove
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=SERVER_NAME, host=host, port=port, capabilities=capabilities or [], server_listener=listener,
                context=self._context, playback_time_range=playback_range, message_backlog_size=CLIENT_BACKLOG)
        except Exception as err:  # the SDK raises its own (Rust) error type
            raise ConfigError(f"cannot serve the live view on {host}:{port}: {err}") from None
        self.host = host
        #: the port served (the system's choice for port 0)
        self.port = self.server.port
        self._channels: dict[str, object] = {}

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema: bytes,
                message_encoding: str = lf.MESSAGE_ENCODING):
        """The channel of ``topic`` (advertised to clients), made on first use."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._foxglove.Channel(
                topic, message_encoding=message_encoding, context=self._context,
                schema=self._foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema))
            self._channels[topic] = channel
        return channel

    def log_channel(self, topic: str):
        """The channel of the log topic ``topic``, with its schema of :mod:`replay.format`."""
        channel = self._channels.get(topic)
        if channel is None:
            spec = lf.CHANNEL_BY_TOPIC[topic]
            channel = self.channel(topic, spec.schema_name, lf.SCHEMA_ENCODING, spec.schema_bytes())
        return channel

    def send(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Send the encoded message ``data`` on the log topic ``topic`` at ``log_time_ns`` [ns]."""
        self.log_channel(topic).log(data, log_time=log_time_ns)

    def stop(self) -> None:
        """Close the port, :data:`LINGER_S` after the last message was handed over (idempotent)."""
        time.sleep(LINGER_S)
        self.server.stop()


# -- htv play ------------------------------------------------------------------------------
class Controls:
    """The playback state of ``htv play`` that a client's playback controls set (the SDK
    calls its listener from its own threads): playing or paused, the speed, a pending
    seek, and the log time reached, within the log's ``first`` … ``last`` log times [ns]."""

    def __init__(self, speed: float, first: int, last: int) -> None:
        self.lock = threading.Lock()
        #: set by every request; the player clears it when it has taken the request in
        self.changed = threading.Event()
        #: set by a client's first subscription
        self.subscribed = threading.Event()
        self.playing = True
        self.speed = speed
        self.first, self.last = first, last
        self.seek_ns: int | None = None
        #: log time of the last message sent [ns]
        self.position = first

    def request(self, play: bool, speed: float | None, seek_ns: int | None) -> tuple[bool, int, float, bool]:
        """A client's request: ``play`` or pause, the ``speed`` (ignored unless > 0), a seek
        to ``seek_ns`` [ns, clamped to the log] or None; the state to answer with:
        (playing, position [ns], speed, whether it seeks)."""
        with self.lock:
            self.playing = bool(play)
            if speed is not None and speed > 0:
                self.speed = float(speed)
            if seek_ns is not None:
                self.seek_ns = min(max(int(seek_ns), self.first), self.last)
            answer = (self.playing, self.position if seek_ns is None else self.seek_ns, self.speed,
                      seek_ns is not None)
        self.changed.set()
        return answer

    def listener(self):
        """The ServerListener that passes a client's subscriptions and playback control
        requests on to these controls."""
        from foxglove.websocket import PlaybackCommand, PlaybackState, PlaybackStatus, ServerListener

        controls = self

        class _Listener(ServerListener):
            def on_subscribe(self, client, channel):
                controls.subscribed.set()

            def on_playback_control_request(self, request):
                playing, position, speed, did_seek = controls.request(
                    request.playback_command == PlaybackCommand.Play, request.playback_speed, request.seek_time)
                return PlaybackState(status=PlaybackStatus.Playing if playing else PlaybackStatus.Paused,
                                     current_time=position, playback_speed=speed, did_seek=did_seek,
                                     request_id=request.request_id)

        return _Listener()


class Player:
    """``htv play``: the MCAP log ``path`` (a ride or a what-if log: its own channels and
    schemas) served on ``host``:``port`` (:class:`LiveServer`, the Time and
    PlaybackControl capabilities) at ``speed`` times its own pace; :attr:`controls` are
    what a client's playback controls (play, pause, speed, seek) set.  Raises
    :class:`~htv_ctrl.errors.LogFormatError` for a log without a summary (see ``htv log
    recover``) and :class:`~htv_ctrl.errors.ConfigError` for the port."""

    def __init__(self, path, host: str, port: int, speed: float) -> None:
        from foxglove import Capability
        from mcap.reader import make_reader

        from htv_ctrl.errors import LogFormatError
        from replay.log.reader import open_file

        self._file = open_file(path)
        try:
            self._reader = make_reader(self._file)
            try:
                summary = self._reader.get_summary()
            except Exception as err:  # mcap raises several kinds for a damaged file
                raise LogFormatError(f"{path}: the log's summary cannot be read ({err}); if the ride was "
                                     "interrupted, run htv log recover on it first") from None
            if summary is None or summary.statistics is None:
                raise LogFormatError(f"{path}: the log has no summary (an interrupted ride?): "
                                     "run htv log recover on it first")
            first, last = summary.statistics.message_start_time, summary.statistics.message_end_time
            self.controls = Controls(speed, first, last)
            self.live = LiveServer(host, port, playback_range=(first, last), listener=self.controls.listener(),
                                   capabilities=[Capability.Time])
        except BaseException:
            self._file.close()
            raise
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            self.live.channel(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                              schema.data if schema else b"", channel.message_encoding)
        #: messages sent per topic [1]
        self.sent: dict[str, int] = {}
        #: seeks done [1]
        self.seeks = 0

    def run(self, stop: threading.Event | None = None) -> None:
        """Play: from :data:`START_DELAY_S` after a client's first subscription to the end
        of the log (or until ``stop`` is set), obeying the controls."""
        from foxglove.websocket import PlaybackState, PlaybackStatus

        stop = stop or threading.Event()
        c = self.controls
        while not c.subscribed.wait(0.1):
            if stop.is_set():
                return
        stop.wait(START_DELAY_S)
        done_at_position = 0   # messages at log time c.position already sent
        while not stop.is_set():
            with c.lock:
                c.changed.clear()
                if c.seek_ns is not None:
                    c.position, c.seek_ns, done_at_position = c.seek_ns, None, 0
                    self.seeks += 1
                rate, playing, start = c.speed, c.playing, c.position
            if not playing:
                c.changed.wait(0.25)
                continue
            anchor_wall, skip, now = time.monotonic(), done_at_position, None
            for _, channel, message in self._reader.iter_messages(starting_at=start, log_time_order=True):
                if skip and message.log_time == start:
                    skip -= 1
                    continue
                due = anchor_wall + (message.log_time - start) / 1e9 / rate
                while (wait := due - time.monotonic()) > 0 and not c.changed.is_set() and not stop.is_set():
                    time.sleep(min(wait, 0.05))
                if c.changed.is_set() or stop.is_set():
                    break
                if message.log_time != now:
                    now = message.log_time
                    self.live.server.broadcast_time(now)
                self.live.channel(channel.topic, "", "", b"").log(message.data, log_time=message.log_time)
                self.sent[channel.topic] = self.sent.get(channel.topic, 0) + 1
                with c.lock:
                    done_at_position = done_at_position + 1 if message.log_time == c.position else 1
                    c.position = message.log_time
            else:  # the end of the log
                self.live.server.broadcast_playback_state(PlaybackState(
                    status=PlaybackStatus.Ended, current_time=c.last, playback_speed=rate, did_seek=False,
                    request_id=None))
                return

    def close(self) -> None:
        """Close the port and the log."""
        self.live.stop()
        self._file.close()

    def __enter__(self) -> "Player":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
