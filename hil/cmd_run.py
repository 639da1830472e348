"""`hil run SCENARIO`: the closed loop against a device under test, every torque checked.

--dut reference  no device: the Python controller answers (a baseline)
--dut board      the user's device on --link (nothing is started)
--dut host|qemu  started by hil/dut_host.py / hil/dut_qemu.py, which yield the link to use
--dut emu        the STM32 ELF of --board in the instruction-level emulator (hil/dut_emu.py)

Exit status 0 = pass, 1 = a check failed (wrong/stale/late/missing reply, fault), 2 = bad input.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import sys
from pathlib import Path

from hil.cmd_sim import _writable, plot_dir
from host.errors import UserError

DUTS = ("host", "qemu", "emu", "board", "reference")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("run", help="closed loop against a device under test",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    configure(p)
    p.set_defaults(func=run_command)
    return p


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario name (e.g. paper-stabilize) or TOML path")
    p.add_argument("--dut", choices=DUTS, default="reference", help="device under test (default: reference)")
    p.add_argument("--board", choices=("f405", "f103", "f100"), default="f405",
                   help="STM32 image for --dut emu|qemu (default f405)")
    p.add_argument("--link", help="socketcan:vcan0 | virtual:NAME | serial:PATH[@BAUD] | serial:socket://HOST:PORT")
    p.add_argument("--fd", action="store_true",
                   help="CAN FD on a CAN link: one 48-byte STATE_FD frame per step (same as a ',fd' link suffix); "
                        "--dut host starts the host port with --fd")
    p.add_argument("--law", metavar="DIR", help="generated law folder (manifest.json: Q formats, error bound; cffi build)")
    p.add_argument("--cffi", choices=("auto", "on", "off"), default="auto",
                   help="bit-exact check against the cffi build of the law (auto: when --law is given and it builds)")
    p.add_argument("--tolerance", type=float, help="N*m, float reference check (default: manifest bound or 1e-3)")
    p.add_argument("--realtime", action="store_true", help="pace steps at the control rate; count missed deadlines")
    p.add_argument("--deadline-ms", type=float, help="a reply later than this after the step start is late (default: one control period with --realtime, else the device timeout limits.timeout_ms; none for --dut reference|qemu in lockstep)")
    p.add_argument("--max-missed", type=int, default=None,
                   help="with --realtime: fail when more control periods than this are missed (default: report only)")
    p.add_argument("--timeout-ms", type=float, default=None,
                   help="no reply within this is a missing reply (default 250; --dut emu 5000: only a liveness bound there)")
    p.add_argument("--steps", type=int, help="run only the first N steps")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.add_argument("--log", metavar="FILE", help="log all traffic (.log = candump -L, .asc, .blf, .csv)")
    p.add_argument("--plot", metavar="DIR", help="write plots of the run")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress line on stderr (default: when stderr is a terminal)")


@contextlib.contextmanager
def open_dut(args, codec, controller):
    """Yield an open Link to the device under test (starting it when --dut host|qemu)."""
    from hil.links import parse_link
    from hil.links.reference import ReferenceLink

    if args.dut == "reference":
        if args.link:
            raise UserError("--dut reference runs in-process: drop --link")
        with ReferenceLink(codec, controller, log=args.log) as link:
            yield link
        return
    if args.dut == "board":
        if not args.link:
            raise UserError("--dut board needs --link (e.g. socketcan:can0 or serial:/dev/ttyUSB0@115200)")
        with parse_link(args.link, log=args.log, fd=args.fd) as link:
            yield link
        return
    # host / qemu: a launcher starts the device and tells us where it listens
    modname = f"hil.dut_{args.dut}"
    try:
        mod = importlib.import_module(modname)
    except ImportError as exc:
        raise UserError(f"--dut {args.dut}: launcher {modname} not available ({exc}); start the device "
                        f"yourself and use --dut board --link ...") from None
    launch = getattr(mod, "launch", None)
    if launch is None:
        raise UserError(f"--dut {args.dut}: {modname} has no launch(link=, law_dir=, config=)")
    kw = {}
    if args.fd or (args.link or "").endswith(",fd"):
        if args.dut != "host":
            raise UserError(f"--fd: --dut {args.dut} talks serial; CAN FD needs --dut host or board with a CAN link")
        kw["fd"] = True
    if args.dut in ("emu", "qemu"):
        kw["board"] = args.board
    if args.dut == "emu" and args.realtime:
        raise UserError("--realtime: --dut emu runs on its own emulated clock (lockstep only; its timing is in the report)")
    with launch(link=args.link, law_dir=args.law, config=controller.cfg, **kw) as spec:
        with parse_link(spec, log=args.log, fd=args.fd) as link:
            link.dut_profile = getattr(spec, "profile", None)  # --dut emu: cycles, stack (report "device_profile")
            yield link


def _deadline(args, cfg) -> float | None:
    """Seconds after a step's start by which its reply must be in; None = one control period.

    Real time: one control period. Lockstep: the device's own timeout (limits.timeout_ms):
    a device slower than that could not run the loop at all. QEMU (an emulator keeps no
    time: its replies take 1-50 ms) has no deadline in lockstep, the in-process reference
    none at all; both keep the reply timeout. Missed periods are counted in real time anyway.
    """
    if args.deadline_ms is not None:
        if args.deadline_ms <= 0:
            raise UserError(f"--deadline-ms must be positive, got {args.deadline_ms}")
        return args.deadline_ms / 1e3
    if args.dut == "reference":          # in-process: any delay is this process's own pause
        return float("inf")
    if args.realtime:
        return None
    if args.dut in ("qemu", "emu"):   # emulated devices: their time is their own
        return float("inf")
    return cfg.limits.timeout_ms / 1e3


def _generate_law(dut: str, cfg) -> Path:
    """No --law: generate the law the device will be built from, so the harness checks the
    device against exactly that C (cffi) and knows its Q formats and error bound."""
    import tempfile

    from codegen.generate import generate

    if dut == "qemu":
        from hil.dut_qemu import QEMU_TIMEOUT_MS

        if cfg.limits.timeout_ms < QEMU_TIMEOUT_MS:
            cfg = cfg.replace(limits={"timeout_ms": QEMU_TIMEOUT_MS})
    out = Path(tempfile.mkdtemp(prefix="uprise-law-"))
    return generate(cfg, out)


def run_command(args) -> int:
    from host.scenario import load_scenario

    if args.steps is not None and args.steps <= 0:
        raise UserError(f"--steps must be positive, got {args.steps}")
    if args.tolerance is not None and not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        raise UserError(f"--tolerance must be a finite number >= 0, got {args.tolerance}")
    if args.timeout_ms is None:
        args.timeout_ms = 5000.0 if args.dut == "emu" else 250.0
    if not (math.isfinite(args.timeout_ms) and args.timeout_ms > 0):
        raise UserError(f"--timeout-ms must be positive, got {args.timeout_ms}")
    if args.max_missed is not None and args.max_missed < 0:
        raise UserError(f"--max-missed must be >= 0, got {args.max_missed}")
    # output paths are checked before the run, not after it
    if args.json:
        _writable(args.json, "--json")
    if args.plot:
        plot_dir(args.plot)
    scenario = load_scenario(args.scenario)
    if args.law is None and args.dut in ("host", "qemu", "emu"):
        import shutil

        args.law = str(_generate_law(args.dut, scenario.config))
        try:
            return _run(args, scenario)
        finally:
            shutil.rmtree(args.law, ignore_errors=True)
    return _run(args, scenario)


def _run(args, scenario) -> int:
    from hil.codec import Codec
    from hil.runner import RunOptions, Runner, load_law, plot_run, summary_lines
    from host.controller import make_controller

    want = args.cffi
    if args.dut == "reference" and want == "auto":
        want = "off"
    law, reason = load_law(args.law, want, scenario.config)
    if args.dut == "reference" and args.cffi == "auto":
        reason = "reference DUT is the float controller, not the C law"
    if args.tolerance is not None:
        tol, tsrc = args.tolerance, "--tolerance"
    elif law.tolerance is not None:
        tol, tsrc = law.tolerance, law.source
    else:
        from hil.runner import DEFAULT_TOLERANCE

        tol, tsrc = DEFAULT_TOLERANCE, "default (no error bound in a manifest)"
    opts = RunOptions(steps=args.steps, realtime=args.realtime, reply_timeout=args.timeout_ms / 1e3, max_missed=args.max_missed,
                      deadline=_deadline(args, scenario.config),
                      tolerance=tol, tolerance_source=tsrc, check_cffi=law.claw is not None,
                      cffi_reason=reason, progress=args.progress, keep_trace=bool(args.plot))
    if args.law is None and args.dut != "reference":
        print(f"hil run: no --law given: Q formats from {law.source}; the device must use the same",
              file=sys.stderr)
    codec = Codec(law.qformats)
    controller = make_controller(scenario.config, "tss")
    with open_dut(args, codec, controller) as link:
        runner = Runner(scenario, link, law, opts, label=f"{args.dut} {scenario.name}")
        rep = runner.run()
        if callable(getattr(link, "dut_profile", None)):
            rep["device_profile"] = link.dut_profile()
    rep["dut"] = args.dut
    for line in summary_lines(rep):
        print(line)
    if "device_profile" in rep:
        from hil.dut_emu import profile_lines

        for line in profile_lines(rep["device_profile"]):
            print(line)
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
        except OSError as exc:
            raise UserError(f"--json {args.json}: cannot write ({exc.strerror or exc})") from None
    if args.plot:
        from host.plots import plot_scenario
        from host.sim import simulate

        paths = plot_run(runner, args.plot)
        if runner.loop.done:   # the paper's figures of this closed loop, next to the float run
            traces = {f"HIL {args.dut}": runner.loop.trace(), "float reference": simulate(scenario)}
            paths += plot_scenario(scenario, traces, Path(args.plot) / f"{args.dut}-{scenario.name}")
        for p in paths:
            print(f"  plot: {p}")
    return 0 if rep["pass"] else 1


def main(argv: list[str] | None = None) -> int:
    """`hil run ARGS` from Python (tests) or `python3 -m hil.cmd_run ARGS`."""
    from hil.cli import main as hil_main

    return hil_main(["run", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
