"""hil vcan-run: run a command with a working SocketCAN vcan0 (a UML guest if need be).

The machinery is hil.uml; this module is only its command line.
"""
from __future__ import annotations

import argparse
import sys

from hil.uml import DEFAULT_MEM, VcanError, run

def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cwd", help="working folder of CMD (default: current folder)")
    p.add_argument("--rw", action="append", default=[], metavar="DIR",
                   help="extra host folder to mount writable in the guest (repeatable)")
    p.add_argument("--mode", choices=("auto", "native", "uml"), default="auto",
                   help="auto: native vcan0 if the kernel has it, else UML (default)")
    p.add_argument("--mem", default=DEFAULT_MEM, help="guest memory (default %(default)s)")
    p.add_argument("--timeout", type=float, help="kill the guest after this many seconds")
    p.add_argument("--cpu", type=int, help="host CPU to pin UML to (default: the idlest; -1: do not pin)")
    p.add_argument("--keep", action="store_true", help="keep the per-run folder (logs)")
    p.add_argument("-v", "--verbose", action="store_true", help="print mode and boot time")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD ARGS...")


def _run_args(args: argparse.Namespace) -> int:
    cmd = list(args.cmd)
    if cmd[:1] == ["--"]:
        cmd = cmd[1:]
    # A native run uses only the timeout; the other knobs shape the UML guest.
    res = run(cmd, args.cwd, mode=args.mode, stdout=sys.stdout.buffer,
              stderr=sys.stderr.buffer, rw_dirs=args.rw, mem=args.mem, timeout=args.timeout,
              cpu=args.cpu, keep=args.keep)
    if args.verbose:
        boot = f", guest ready in {res.boot_s:.2f} s" if res.boot_s is not None else ""
        kept = f", run folder {res.run_dir}" if res.run_dir else ""
        print(f"vcan-run: {res.mode}{boot}, total {res.total_s:.2f} s, exit {res.returncode}"
              f"{kept}", file=sys.stderr)
    return res.returncode


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``vcan-run`` on the ``hil`` command line."""
    p = subparsers.add_parser("vcan-run", help="run a command with a working SocketCAN vcan0",
                              description="run a command with a working SocketCAN vcan0")
    _configure(p)
    p.set_defaults(func=_run_args)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hil vcan-run", description="run a command with a working SocketCAN vcan0")
    _configure(parser)
    args = parser.parse_args(argv)
    try:
        return _run_args(args)
    except VcanError as exc:
        print(f"hil vcan-run: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hil vcan-run: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
