"""The ``htv`` command line: parse, call the library, print.

Every subcommand lives in its own module under ``tools/`` and registers itself in
COMMANDS.  Errors of the htv family (bad config, bad log, dead transport, bad flag)
print one line on stderr, ``htv SUBCOMMAND: error: …``, and exit with status 2 — never
a traceback.  Output into a closed pipe (``htv inspect LOG | head -1``) ends quietly,
as it does for other Unix tools.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import select
import sys

from htv_ctrl.errors import HtvError

#: subcommand → module defining ``add_arguments(parser)`` and ``run(args) -> int``
COMMANDS: dict[str, str] = {
    "paper": "tools.paper_cmd",
    "inspect": "tools.inspect_cmd",
    "log": "tools.log_cmd",
    "ride": "tools.ride_cmd",
    "play": "tools.play_cmd",
    "sim-device": "tools.sim_device_cmd",
    "bench": "tools.bench_cmd",
    "replay": "tools.replay_cmd",
    "identify": "tools.identify_cmd",
    "tune": "tools.tune_cmd",
    "sweep": "tools.sweep_cmd",
}

#: the exit status of a command whose output pipe closed (128 + SIGPIPE, as a shell reports it)
BROKEN_PIPE_STATUS = 141


class _Parser(argparse.ArgumentParser):
    """argparse with exit status 2 and a one-line message for bad flags (its default),
    prefixed with the (sub)command's own name (``htv ride: error: …``)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse hook
        self.exit(2, f"{self.prog}: error: {message}\n")


class _Version(argparse.Action):
    """``--version``: the package version and, from a git checkout, ``git describe``
    (computed only when asked: it runs git)."""

    def __init__(self, option_strings, dest, **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print the htv version and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from replay.format import software_version

        version = software_version()
        print(f"htv {version['htv']}" + (f" (git {version['git']})" if version["git"] else ""))
        parser.exit(0)


#: a Sphinx role (:class:`~replay.vehicle.excitation.Excitation`, :func:`x <y>`) and a literal (``x``)
_ROLE = re.compile(r":[a-z]+:`(?:~?([^`<]*?)\s*<[^`]*>|~([\w.]*\.)?([^`]*)|([^`]*))`")
_LITERAL = re.compile(r"``([^`]*)``")


def plain(text: str) -> str:
    """A docstring without reStructuredText markup, for --help: ``x`` → x,
    :class:`~a.b.C` → C, :mod:`a.b` → a.b, :func:`text <target>` → text."""
    text = _ROLE.sub(lambda m: m.group(1) or m.group(3) or m.group(4) or "", text)
    return _LITERAL.sub(r"\1", text)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or with the subcommand ``only`` alone (whose
    module alone is then imported: ``htv inspect`` need not load the controller and
    the simulator, which take most of a second)."""
    parser = _Parser(prog="htv", description="Self-balancing two-wheeled transporter: ride, log, replay, tune.")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)
        doc = plain(module.__doc__)
        cmd = sub.add_parser(name, help=doc.strip().splitlines()[0], description=doc)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def command_name(args: argparse.Namespace) -> str:
    """``htv SUBCOMMAND`` (with the action of ``log`` and ``bench``), as errors begin."""
    action = getattr(args, "log_command", None) or getattr(args, "bench", None)
    return f"htv {args.command}" + (f" {action}" if action else "")


def _stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has gone (and not some other pipe of the
    command, such as a transport's, which is a real error)."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poller.poll(0))
    except (OSError, ValueError):
        return False


def _quiet_broken_pipe() -> int:
    """Stdout's reader has gone: point stdout at /dev/null so that the interpreter's
    final flush says nothing, and end with the status of a process killed by SIGPIPE."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return BROKEN_PIPE_STATUS


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``htv`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    # a known subcommand first: build its parser alone; anything else (--help, a typo)
    # gets the whole parser, which lists them all
    try:
        args, unknown = build_parser(argv[0] if argv and argv[0] in COMMANDS else None).parse_known_args(argv)
    except BrokenPipeError:  # --help into a closed pipe
        if _stdout_closed():
            return _quiet_broken_pipe()
        raise
    except SystemExit as done:  # --help, --version, or a flag refused (its line is printed): a status, not a raise
        return done.code if isinstance(done.code, int) else 0
    if unknown:  # reported by the subcommand, not by the top-level parser
        print(f"{command_name(args)}: error: unrecognized arguments: {' '.join(unknown)}", file=sys.stderr)
        return 2
    try:
        status = int(args._run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
        return status
    except BrokenPipeError as err:
        if _stdout_closed():
            return _quiet_broken_pipe()
        print(f"{command_name(args)}: error: {err}", file=sys.stderr)
        return 2
    except HtvError as err:
        print(f"{command_name(args)}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{command_name(args)}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
