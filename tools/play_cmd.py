"""Play a ride log (or a what-if log) back live over the Foxglove WebSocket protocol.

Serves LOG's channels — the same topics and JSON Schemas as a live ride (``htv ride
--live``) — on --live [HOST:]PORT (HOST 127.0.0.1 unless given; another address needs
--live-public), read-only, at --speed times the ride's own pace.  Playing starts once a
client (Foxglove: Open connection → Foxglove WebSocket → ws://HOST:PORT) has
subscribed, and the client's playback controls pause, resume, change the speed and seek.
Ends at the end of the log (or on Ctrl-C) and prints the messages sent per topic
(``--json``: one object).
"""

from __future__ import annotations

import argparse
import json
import sys

from replay.log.live import Player
from tools.options import number
from tools.ride_cmd import live_address


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG", help="the MCAP log to play")
    p.add_argument("--live", metavar="[HOST:]PORT", required=True,
                   help="serve on this address (HOST defaults to 127.0.0.1; PORT 0 lets the system pick)")
    p.add_argument("--live-public", action="store_true",
                   help="allow --live on an address other than loopback (open to every machine that reaches it)")
    p.add_argument("--speed", type=number(0.0, 1000.0, lo_exclusive=True, unit="x"), default=1.0, metavar="X",
                   help="playback speed as a multiple of the ride's pace (default 1)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def run(args: argparse.Namespace) -> int:
    host, port = live_address(args)

    with Player(args.log, host, port, args.speed) as player:
        print(f"htv play: live view on ws://{host}:{player.live.port}; waiting for a client", file=sys.stderr,
              flush=True)
        player.run()
    result = {"port": player.live.port, "messages": player.sent, "seeks": player.seeks}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"played {sum(result['messages'].values())} messages ({result['seeks']} seeks): "
              + ", ".join(f"{topic} {n}" for topic, n in sorted(result["messages"].items())))
    return 0
