"""`hil` command line: a thin layer over the hil and host libraries.

Each subcommand lives in its own module exposing ``add_parser(subparsers)`` (which
registers the subcommand and sets ``func``) so this file only lists them.
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = [
    "hil.commands.sim",       # hil sim: the float reference alone
    "hil.commands.run",       # hil run: closed loop against a device under test
    "hil.commands.vcan_run",  # hil vcan-run: a command with a working SocketCAN vcan0
    "hil.commands.campaign",  # hil campaign: a scenario over plant variations
]


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class Terminated(KeyboardInterrupt):
    """SIGTERM: unwinds like Ctrl-C, so every started device is stopped and reaped and every
    temporary folder removed by the context managers that own them."""


def _on_sigterm(signum, frame):
    raise Terminated()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    import signal
    import threading

    from host.errors import one_line_warnings

    one_line_warnings("hil")
    parser = build_parser()
    args = parser.parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args) or 0)
    except Terminated:
        print("hil: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:          # `hil run ... | head`: the reader left, not an error of ours
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 -- every user error becomes one line
        from host.errors import UserError
        from hil.uml import VcanError

        if isinstance(exc, (UserError, CliError, VcanError)):
            print(f"hil: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
