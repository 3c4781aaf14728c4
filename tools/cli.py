"""The ``htv`` command line: parse, call the library, print.

Every subcommand lives in its own module under ``tools/`` and registers itself in
:data:`COMMANDS`.  Errors of the htv family (bad config, bad log, dead transport, bad
flag) print one line on stderr and exit with status 2 — never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from htv_ctrl.errors import HtvError

#: subcommand → module defining ``add_arguments(parser)`` and ``run(args) -> int``
COMMANDS: dict[str, str] = {
    "paper": "tools.paper_cmd",
    "inspect": "tools.inspect_cmd",
    "log": "tools.log_cmd",
    "ride": "tools.ride_cmd",
    "sim-device": "tools.sim_device_cmd",
    "bench": "tools.bench_cmd",
    "replay": "tools.replay_cmd",
    "identify": "tools.identify_cmd",
    "tune": "tools.tune_cmd",
    "sweep": "tools.sweep_cmd",
}


class _Parser(argparse.ArgumentParser):
    """argparse with exit status 2 and a one-line message for bad flags (its default)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse hook
        self.exit(2, f"htv: error: {message}\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or with the subcommand ``only`` alone (whose
    module alone is then imported: ``htv inspect`` need not load the controller and
    the simulator, which take most of a second)."""
    parser = _Parser(prog="htv", description="Self-balancing two-wheeled transporter: ride, log, replay, tune.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)
        cmd = sub.add_parser(name, help=module.__doc__.strip().splitlines()[0],
                             description=module.__doc__)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``htv`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    # a known subcommand first: build its parser alone; anything else (--help, a typo)
    # gets the whole parser, which lists them all
    args = build_parser(argv[0] if argv and argv[0] in COMMANDS else None).parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except HtvError as err:
        print(f"htv {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"htv {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
