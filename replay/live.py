"""The live view: a ride (or a log played back) served over the Foxglove WebSocket
protocol (subprotocol ``foxglove.websocket.v1``) with the ``foxglove-sdk`` package.

The channels are the log's: the same topics, schema names and JSON Schemas
(:mod:`replay.logformat`), JSON messages with the very bytes the log holds, at the
log's times (the wall clock of :data:`~replay.logformat.META_CLOCK`); events on
``/htv/events`` are ``foxglove.Log`` and show in Foxglove's Log panel.

Read-only.  The server advertises no capability that lets a client send anything to it
(no ClientPublish, Services, Parameters or ConnectionGraph), registers no service, and
a ride's server has no listener: a client's advertise, publish, service call or parameter
request is refused by the SDK and reaches nothing.  ``htv play`` alone listens, for the
playback controls (play, pause, speed, seek) of the log it streams.

Cost.  A ride's server runs in the recorder's writer process (:mod:`replay.recorder`),
on CPU time nothing else wants, fed from the records the control thread put into the
ring; each client has its own queue of :data:`CLIENT_BACKLOG` messages, and a client that
does not keep up loses its own oldest messages, nothing else.
"""

from __future__ import annotations

import ipaddress
import threading
import time

from htv_ctrl.errors import ConfigError
from replay import logformat as lf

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
    code's channels reach it).  ``playback_range`` (first, last log time [ns]) and
    ``listener`` (a ``foxglove.websocket.ServerListener``) are for playing a log back;
    without them the server only sends.  Raises :class:`~htv_ctrl.errors.ConfigError`
    when the port cannot be served."""

    def __init__(self, host: str, port: int, playback_range: tuple[int, int] | None = None,
                 listener=None) -> None:
        import foxglove

        self._foxglove = foxglove
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=SERVER_NAME, host=host, port=port, capabilities=[], server_listener=listener,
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
        """The channel of the log topic ``topic``, with its schema of :mod:`replay.logformat`."""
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
class _Controls:
    """The playback state a client's playback controls set (a ServerListener's calls come
    from the SDK's threads): playing or paused, speed, a pending seek."""

    def __init__(self, speed: float) -> None:
        self.lock = threading.Lock()
        self.changed = threading.Event()
        self.playing = True
        self.speed = speed
        self.seek_ns: int | None = None
        self.request_id: str | None = None
        self.subscribed = threading.Event()

    def listener(self):
        from foxglove.websocket import PlaybackCommand, ServerListener

        controls = self

        class _Listener(ServerListener):
            def on_subscribe(self, client, channel):
                controls.subscribed.set()

            def on_playback_control_request(self, request):
                with controls.lock:
                    controls.playing = request.playback_command == PlaybackCommand.Play
                    if request.playback_speed and request.playback_speed > 0:
                        controls.speed = float(request.playback_speed)
                    if request.seek_time is not None:
                        controls.seek_ns = int(request.seek_time)
                    controls.request_id = request.request_id
                controls.changed.set()
                return None  # the state is broadcast by the player

        return _Listener()


def play(path, host: str, port: int, speed: float, on_ready=None, stop: threading.Event | None = None) -> dict:
    """Stream the MCAP log ``path`` (a ride or a what-if log: its own channels and schemas)
    over a :class:`LiveServer` on ``host``:``port`` at ``speed`` times its own pace, with
    the protocol's playback controls (play, pause, speed, seek) for a client.  Playing
    starts :data:`START_DELAY_S` after a client's first subscription and ends at the end
    of the log, or when ``stop`` is set.  ``on_ready(server)`` is called once the port
    is open.  Returns ``{"port", "messages": {topic: sent}, "seeks"}``.  Raises
    :class:`~htv_ctrl.errors.LogFormatError` for a log without a summary (see
    ``htv log recover``) and :class:`~htv_ctrl.errors.ConfigError` for the port."""
    from foxglove.websocket import PlaybackState, PlaybackStatus
    from mcap.reader import make_reader

    from htv_ctrl.errors import LogFormatError
    from replay.logreader import open_file

    stop = stop or threading.Event()
    controls = _Controls(speed)
    with open_file(path) as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except Exception as err:  # mcap raises several kinds for a damaged file
            raise LogFormatError(f"{path}: not a readable MCAP log: {err}") from None
        if summary is None or summary.statistics is None:
            raise LogFormatError(f"{path}: the log has no summary (an interrupted ride?): "
                                 "run htv log recover on it first")
        first, last = summary.statistics.message_start_time, summary.statistics.message_end_time
        server = LiveServer(host, port, playback_range=(first, last), listener=controls.listener())
        sent: dict[str, int] = {}
        seeks = 0
        try:
            for channel in summary.channels.values():
                schema = summary.schemas.get(channel.schema_id)
                server.channel(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                               schema.data if schema else b"", channel.message_encoding)
            if on_ready is not None:
                on_ready(server)
            while not controls.subscribed.wait(0.1):
                if stop.is_set():
                    return {"port": server.port, "messages": sent, "seeks": seeks}
            stop.wait(START_DELAY_S)

            def state(status, now_ns: int, did_seek: bool = False) -> None:
                with controls.lock:
                    request_id, controls.request_id = controls.request_id, None
                    rate = controls.speed
                server.server.broadcast_playback_state(PlaybackState(status, now_ns, rate, did_seek, request_id))

            position, did_seek = first, False
            done_at_position = 0   # messages at log time `position` already sent
            while not stop.is_set():
                controls.changed.clear()
                with controls.lock:
                    rate, playing = controls.speed, controls.playing
                if not playing:
                    state(PlaybackStatus.Paused, position)
                    controls.changed.wait(0.25)
                    continue
                state(PlaybackStatus.Playing, position, did_seek)
                did_seek = False
                anchor_wall, anchor_log = time.monotonic(), position
                interrupted = False
                skip = done_at_position
                for schema, channel, message in reader.iter_messages(start_time=position, log_time_order=True):
                    if skip and message.log_time == position:
                        skip -= 1
                        continue
                    due = anchor_wall + (message.log_time - anchor_log) / 1e9 / rate
                    while (wait := due - time.monotonic()) > 0 and not controls.changed.is_set() \
                            and not stop.is_set():
                        time.sleep(min(wait, 0.05))
                    if controls.changed.is_set() or stop.is_set():
                        interrupted = True
                        break
                    server.channel(channel.topic, "", "", b"").log(message.data, log_time=message.log_time)
                    sent[channel.topic] = sent.get(channel.topic, 0) + 1
                    done_at_position = done_at_position + 1 if message.log_time == position else 1
                    position = message.log_time
                if not interrupted:
                    state(PlaybackStatus.Ended, last)
                    break
                with controls.lock:
                    if controls.seek_ns is not None:
                        position, controls.seek_ns, did_seek = min(max(controls.seek_ns, first), last), None, True
                        done_at_position = 0
                        seeks += 1
        finally:
            server.stop()
    return {"port": server.port, "messages": sent, "seeks": seeks}
