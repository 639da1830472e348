"""`codegen` command line: generate the law, build it for the host (cffi + firmware host port)
or for an STM32 board.

    codegen generate [--config FILE] [--out DIR] [--arith fixed|float32] [--rounding nearest|symmetric]
                     [--tau-error E]
    codegen build --target host|stm32 [--board NAME] [--config FILE] [--out DIR] [--arith ...]

Every user error is one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from host.errors import UserError

DEFAULT_OUT = Path("out/law")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="codegen", description="HSMC-TSS law code generator (uprise)")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", default=None, help="TOML configuration (default: host/config/paper.toml)")
        p.add_argument("--out", default=None, help=f"output folder (default: {DEFAULT_OUT})")
        p.add_argument("--arith", default="fixed", choices=("fixed", "float32"))
        p.add_argument("--rounding", default="nearest", choices=("nearest", "symmetric"),
                       help="internal rounding: nearest (fast) or symmetric (exactly odd, slower)")
        p.add_argument("--tau-error", default=None, metavar="E",
                       help="torque error budget in N m: synthesise the cheapest fixed-point law proven to meet it "
                            "(overrides the configuration's codegen.tau_error; default: the shipped precision)")

    g = sub.add_parser("generate", help="render uprise_law.[ch], uprise_fix.h, uprise_proto.h, uprise.dbc, manifest.json")
    common(g)
    b = sub.add_parser("build", help="generate, then compile for the host or an STM32 board")
    common(b)
    b.add_argument("--target", required=True, choices=("host", "stm32"))
    b.add_argument("--board", default=None, help="STM32 board (see codegen/firmware.py), e.g. f405")
    s = sub.add_parser("signals", help="print the law's signal contract (host/signals.py) with this config's Q formats")
    s.add_argument("--config", default=None, help="TOML configuration (default: host/config/paper.toml)")
    return ap


def _signals(a) -> None:
    from codegen.numeric import wire_formats
    from host.config import load_config
    from host.signals import markdown_table

    print(markdown_table(wire_formats(load_config(a.config))))


def _generate(a) -> Path:
    from codegen.generate import generate
    from host.config import load_config

    from host.config import check_tau_error

    tau_error = None
    if a.tau_error is not None:
        try:
            v = float(a.tau_error)
        except ValueError:
            v = a.tau_error
        tau_error = check_tau_error(v)
        if a.arith != "fixed":
            raise UserError("--tau-error: only with --arith fixed (the float32 law has no proven bound)")
    cfg = load_config(a.config)
    out = Path(a.out) if a.out else DEFAULT_OUT
    return generate(cfg, out, a.arith, rounding=a.rounding, tau_error=tau_error)


def _check_tools(a) -> None:
    """Before anything is written: the compilers the target needs, a board that exists."""
    from codegen import firmware

    if a.cmd != "build":
        return
    if a.target == "host":
        if a.board:
            raise UserError(f"--board {a.board}: only with --target stm32")
        if shutil.which("gcc") is None:
            raise UserError("gcc not found: install Debian package gcc")
    else:
        if a.board and a.board not in firmware.BOARDS:
            raise UserError(f"unknown board {a.board!r}: choose one of {', '.join(firmware.BOARDS)}")
        if shutil.which("arm-none-eabi-gcc") is None:
            raise firmware.ToolchainMissing(
                "arm-none-eabi-gcc not found: install Debian packages gcc-arm-none-eabi libnewlib-arm-none-eabi")


def main(argv: list[str] | None = None) -> int:
    from host.errors import one_line_warnings

    one_line_warnings("codegen")
    a = _parser().parse_args(argv)
    try:
        if a.cmd == "signals":
            _signals(a)
            return 0
        _check_tools(a)
        law_dir = _generate(a)
        print(f"generated {law_dir}")
        if a.cmd == "build" and a.target == "host":
            from codegen.firmware import build_hostport
            from codegen.claw import build

            print(f"cffi module {build(law_dir)}")
            print(f"host port {build_hostport(law_dir, law_dir / 'hostport')}")
        elif a.cmd == "build":
            from codegen.firmware import build_stm32

            rep = build_stm32(law_dir, law_dir / "stm32", board=a.board or "f405")
            print(rep.summary())
            print(f"  images: {rep.elf} {rep.bin} {rep.hex}; map {rep.map}; report {rep.report}")
    except UserError as exc:
        print(f"codegen: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
