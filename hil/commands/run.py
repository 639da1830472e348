"""`hil run SCENARIO`: the closed loop against a device under test, every torque checked.

--dut reference  no device: the Python controller answers (a baseline)
--dut board      the user's device on --link (nothing is started)
--dut host|qemu  started by hil/dut_host.py / hil/dut_qemu.py, which yield the link to use
--dut emu        the STM32 ELF of --board in the instruction-level emulator (hil/dut_emu.py)

The loop runs in the compiled engine (hil/engine) whenever the link has a file descriptor
(serial tty/pty/socket, SocketCAN); lockstep judges correctness only and reports latency,
--realtime paces steps at the control rate under SCHED_FIFO when permitted.

Exit status 0 = pass, 1 = a check failed (wrong/stale/missing reply, fault, a device or link
lost mid-run, late replies in real time), 2 = bad input. The --json report is written before
the summary is printed, and also when the run ends early.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import sys
from pathlib import Path

from hil.commands.sim import _writable, plot_dir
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
    p.add_argument("--profile", choices=("auto", "full", "compact"), default="auto",
                   help="what one step sends: compact = SENSE + TORQUE_C (the bus-budgeted classic CAN profile: "
                        "48 %% of 500 kbit/s), full = the law's inputs at full precision (5 frames + COMMIT, or "
                        "STATE_FD with --fd); auto: compact on a classic CAN link without --inject, else full "
                        "(docs/protocol.md)")
    p.add_argument("--law", metavar="DIR", help="generated law folder (manifest.json: Q formats, error bound; cffi build)")
    p.add_argument("--cffi", choices=("auto", "on", "off"), default="auto",
                   help="bit-exact check against the cffi build of the law (auto: when --law is given and it builds)")
    p.add_argument("--tolerance", type=float, help="N*m, float reference check (default: manifest bound or 1e-3)")
    p.add_argument("--realtime", action="store_true", help="pace steps at the control rate; late replies fail, missed periods are counted")
    p.add_argument("--deadline-ms", type=float, help="a reply later than this after it was sent is late (default: one control period with --realtime; in lockstep late replies are only reported, against the device timeout limits.timeout_ms)")
    p.add_argument("--max-missed", type=int, default=None,
                   help="with --realtime: fail when more control periods than this are missed (default: report only)")
    p.add_argument("--timeout-ms", type=float, default=None,
                   help="no reply within this is a missing reply (default 1000 in lockstep, 250 with --realtime; --dut emu 5000: only a liveness bound there)")
    p.add_argument("--bitrate", type=int, default=None,
                   help="CAN (nominal) bit rate for the bus-load figures (default 500000); serial: the baud rate")
    p.add_argument("--data-bitrate", type=int, default=None,
                   help="CAN FD data-phase bit rate for the bus-load figures (default 2000000)")
    p.add_argument("--engine", choices=("auto", "on", "off"), default="auto",
                   help="compiled loop (auto: when the link has a file descriptor; off: the Python loop)")
    p.add_argument("--rt-priority", type=int, default=50,
                   help="with --realtime: SCHED_FIFO priority of the loop and of a started device (0: none; "
                        "refused without CAP_SYS_NICE: a warning, the run goes on)")
    p.add_argument("--rt-kworkers", action="store_true",
                   help="raise the kernel's workqueue threads (which carry every pty byte) to SCHED_FIFO 60 for "
                        "the run, above the loop and the device; restored afterwards (needs CAP_SYS_NICE; "
                        "docs/hil.md, 'Real time over a pty')")
    p.add_argument("--steps", type=int, help="run only the first N steps")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.add_argument("--log", metavar="FILE", help="log all traffic (.log = candump -L, .asc, .blf, .csv)")
    p.add_argument("--plot", metavar="DIR", help="write plots of the run")
    p.add_argument("--inject", metavar="SPEC",
                   help="fault injection, e.g. drop=0.01,corrupt=0.001,silence=5.0s+0.1 (classes: drop duplicate "
                        "reorder corrupt delay silence envelope nonfinite kill; docs/faults.md); each fault's "
                        "expected firmware reaction is checked instead of failing the run")
    p.add_argument("--inject-seed", type=int, default=0, metavar="N", help="seed of every injected choice (default 0)")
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
    if args.dut == "host" and args.realtime and args.rt_priority > 0:
        kw["rt"] = (args.rt_priority, _cpus()[0])
    plan = getattr(args, "inject_plan", None)
    if plan is not None and "kill" in plan.classes:
        if args.dut != "host":
            raise UserError("--inject kill: needs --dut host (the harness must be able to restart the device)")
        with mod.launch_controlled(link=args.link, law_dir=args.law, config=controller.cfg, **kw) as (spec, control):
            args.device_control = control
            with parse_link(spec, log=args.log, fd=args.fd) as link:
                yield link
        return
    if args.dut in ("emu", "qemu"):
        kw["board"] = args.board
    if args.dut == "emu" and args.realtime:
        raise UserError("--realtime: --dut emu runs on its own emulated clock (lockstep only; its timing is in the report)")
    with launch(link=args.link, law_dir=args.law, config=controller.cfg, **kw) as spec:
        with parse_link(spec, log=args.log, fd=args.fd) as link:
            link.dut_profile = getattr(spec, "profile", None)  # --dut emu: cycles, stack (report "device_profile")
            yield link


def choose_profile(args, link) -> str:
    """--profile auto: the compact profile on a classic CAN link (what a real bus can carry),
    the full-precision one elsewhere and with --inject (whose faults act on its frames)."""
    from hil.links.can_link import CanLink

    if args.profile != "auto":
        if args.profile == "compact" and getattr(link, "fd", False):
            raise UserError("--profile compact is a classic CAN profile: drop --fd (CAN FD sends STATE_FD)")
        if args.profile == "compact" and args.inject_plan is not None:
            raise UserError("--inject acts on the full-precision profile's frames: use --profile full")
        return args.profile
    if isinstance(link, CanLink) and not getattr(link, "fd", False) and args.inject_plan is None:
        return "compact"
    return "full"


def bus_load(link, codec, cfg, args, profile: str = "full") -> dict | None:
    """Bits per step of the request and reply frames on this link, and the load they make at
    the control rate (hil/busload.py); None for the in-process reference. Compact profile:
    one SENSE and one TORQUE_C per step (the REF frames, sent on change, are counted after
    the run)."""
    from hil import busload, framing
    from hil.links.can_link import CanLink
    from hil.links.serial_link import SerialLink

    raw = dict.fromkeys(codec.qformats, 0)
    fd = bool(getattr(link, "fd", False))
    if profile == "compact":
        req = [(codec.ids["SENSE"], bytes(codec.message("SENSE").length))]
        torque = (codec.ids["TORQUE_C"], bytes(codec.message("TORQUE_C").length))
    else:
        req = codec.request_frames({k: 0 for k in raw}, 1, fd=fd)
        torque = codec.torque_frame(1, 0)
    hz = cfg.rate.control_hz
    if isinstance(link, CanLink):
        rep = busload.step_report("can", hz, args.bitrate or 500000,
                                  (args.data_bitrate or 2000000) if fd else None,
                                  request=[(len(d), len(d) > 8) for _, d in req], reply=[(len(torque[1]), False)])
        rep["profile"] = profile
        return rep
    if isinstance(link, SerialLink):
        per_packet = framing.CRC_LEN + 2             # COBS code byte + 0x00 delimiter, no 254-byte block here
        req_bytes = sum(framing.RECORD_HEADER + len(d) for _, d in req) + per_packet
        rep_bytes = framing.RECORD_HEADER + len(torque[1]) + per_packet
        if args.bitrate:
            baud = args.bitrate
        elif args.dut in ("emu", "qemu"):          # the image's USART1, not the pty's nominal 115200
            from codegen.firmware import uart_baud

            baud = uart_baud()
        else:
            baud = int(link.ser.baudrate)
        rep = busload.step_report("serial", hz, baud,
                                  serial_bytes=req_bytes + rep_bytes)
        url = str(link.url)
        rep["pty"] = url.startswith("/dev/pts/")   # no line: the figure is for a real UART
        rep["line"] = not (rep["pty"] or "://" in url)   # a tty device, not a pty / TCP socket / loop://
        rep["profile"] = profile
        return rep
    return None


def add_event_traffic(bus: dict, rep: dict, codec, hz: float) -> None:
    """After a compact run: the REF frames it sent, per step and as load on top of SENSE + TORQUE_C."""
    from hil import busload

    c = rep.get("compact")
    if not c or bus.get("kind") != "can" or not c["steps"]:
        return
    per_step = c["ref_frames"] / c["steps"]
    nom, worst = busload.classic_bits(codec.message("REF_TRAJ").length)
    bus["ref_frames"] = c["ref_frames"]
    bus["ref_frames_per_step"] = round(per_step, 5)
    bus["load_with_ref_pct"] = round(bus["load_pct"] + 100 * per_step * nom * hz / bus["bitrate"], 2)
    bus["load_worst_with_ref_pct"] = round(bus["load_worst_pct"] + 100 * per_step * worst * hz / bus["bitrate"], 2)


def refuse_overload(bus: dict | None) -> None:
    """A configuration a real bus or line could not carry is refused before the run."""
    if bus and bus["load_worst_pct"] > 100 and bus.get("line", True):
        hint = ("--profile compact or a higher --bitrate" if bus["kind"] == "can" and bus.get("profile") != "compact"
                else "a higher --bitrate")
        raise UserError(f"the {bus.get('profile', 'full')} profile needs {bus['load_worst_pct']:.1f} % of the "
                        f"{'bus' if bus['kind'] != 'serial' else 'line'} worst case ({_bus_text(bus)}); "
                        f"use {hint} (docs/protocol.md, \"Bus load\")")


def _bus_text(bus: dict) -> str:
    if bus["kind"] == "serial":
        return (f"{bus['bytes_per_step']} bytes per step at {bus['baud']} baud (8N1): "
                f"{bus['load_pct']:.1f} % of the line" + (" (a pty or socket has no line: this is for a real UART)"
                                                         if not bus.get("line", True) else ""))
    rate = f"{bus['bitrate'] / 1e3:g} kbit/s" + (f" / {bus['data_bitrate'] / 1e6:g} Mbit/s data" if bus["data_bitrate"] else "")
    text = (f"{bus['frames_per_step']} frames per step ({'+'.join(map(str, bus['frame_bytes']))} bytes), "
            f"{bus['bits_per_step_nominal']} bits nominal / {bus['bits_per_step_worst']} worst-case stuffed: "
            f"{bus['load_pct']:.1f} % / {bus['load_worst_pct']:.1f} % of {rate}")
    if "ref_frames" in bus:
        text += (f"; plus {bus['ref_frames']} REF frames ({bus['ref_frames_per_step']:.4f} per step): "
                 f"{bus['load_with_ref_pct']:.1f} % / {bus['load_worst_with_ref_pct']:.1f} % on average")
    return text


def _cpus() -> tuple[int | None, int | None]:
    """(device CPU, loop CPU) for real time: the first and the last we may use, or none on one CPU."""
    import os

    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[0], cpus[-1]) if len(cpus) >= 2 else (None, None)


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
        args.timeout_ms = 5000.0 if args.dut == "emu" else 250.0 if args.realtime else 1000.0
    if not (math.isfinite(args.timeout_ms) and args.timeout_ms > 0):
        raise UserError(f"--timeout-ms must be positive, got {args.timeout_ms}")
    for name in ("bitrate", "data_bitrate"):
        v = getattr(args, name)
        if v is not None and v <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be a positive integer (bit/s), got {v}")
    if not 0 <= args.rt_priority <= 99:
        raise UserError(f"--rt-priority must be in 0..99, got {args.rt_priority}")
    if args.max_missed is not None and args.max_missed < 0:
        raise UserError(f"--max-missed must be >= 0, got {args.max_missed}")
    args.inject_plan = None
    if args.inject is not None:
        from hil.inject import parse_inject

        args.inject_plan = parse_inject(args.inject, args.inject_seed)
        if args.realtime:
            raise UserError("--inject: runs in lockstep (its pauses would break real-time pacing); drop --realtime")
        if args.dut == "reference":
            raise UserError("--inject: the reference DUT has no firmware to react; use --dut host|qemu|board")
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
    accept = ()
    if args.dut in ("qemu", "emu"):  # an image may be built with the longer QEMU TIMEOUT (hil/dut_qemu.py)
        from hil.dut_qemu import QEMU_TIMEOUT_MS

        if scenario.config.limits.timeout_ms < QEMU_TIMEOUT_MS:
            accept = (scenario.config.replace(limits={"timeout_ms": QEMU_TIMEOUT_MS}).digest(),)
    law, reason = load_law(args.law, want, scenario.config, also_accept=accept)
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
                      cffi_reason=reason, progress=args.progress,
                      engine=args.engine, rt_priority=args.rt_priority, rt_cpu=_cpus()[1],
                      rt_kworkers=args.rt_kworkers)
    from dataclasses import replace
    if args.law is None and args.dut != "reference":
        print(f"hil run: no --law given: Q formats from {law.source}; the device must use the same",
              file=sys.stderr)
    codec = Codec(law.qformats)
    controller = make_controller(scenario.config, "tss")
    with open_dut(args, codec, controller) as link:
        profile = choose_profile(args, link)
        opts = replace(opts, profile=profile)
        bus = bus_load(link, codec, scenario.config, args, profile)
        refuse_overload(bus)
        if args.inject_plan is not None:
            link = _injecting(args, link, codec, law, scenario)
            from hil.inject import make_runner

            runner = make_runner(scenario, link, law, opts, label=f"{args.dut} {scenario.name}")
        else:
            runner = Runner(scenario, link, law, opts, label=f"{args.dut} {scenario.name}")
        rep = runner.run()          # a link lost mid-run is in the report (aborted), not raised
        if callable(getattr(link, "dut_profile", None)):
            rep["device_profile"] = link.dut_profile()     # --dut emu: cycles, stack
        rep["dut"] = args.dut
        if bus:
            add_event_traffic(bus, rep, codec, scenario.config.rate.control_hz)
        rep["bus"] = bus
    # the report first: a reader that stops after the first line (| head) still gets the file
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
        except OSError as exc:
            raise UserError(f"--json {args.json}: cannot write ({exc.strerror or exc})") from None
    for line in summary_lines(rep):
        print(line)
    if "injection" in rep:
        from hil.inject import summary_lines as inject_lines

        for line in inject_lines(rep["injection"]):
            print(line)
    if "device_profile" in rep:
        from hil.dut_emu import profile_lines

        for line in profile_lines(rep["device_profile"]):
            print(line)
    if rep.get("bus"):
        print(f"  bus: {_bus_text(rep['bus'])}")
    if args.plot:
        from host.plots import plot_scenario
        from host.sim import paper_law_beside, simulate

        paths = plot_run(runner, args.plot)
        if runner.done:   # the paper's figures of this closed loop, next to the float run (and the paper law)
            traces = {f"HIL {args.dut}": runner.trace.columns(scenario), "float reference": simulate(scenario),
                      **paper_law_beside(scenario)}
            paths += plot_scenario(scenario, traces, Path(args.plot) / f"{args.dut}-{scenario.name}")
        for p in paths:
            print(f"  plot: {p}")
    return 0 if rep["pass"] else 1


def _injecting(args, link, codec, law, scenario):
    """issue 11: wrap the open link in hil.inject.InjectingLink (faults out, reactions recorded)."""
    from hil.inject import InjectingLink
    from hil.links import parse_link

    env = None
    if law.manifest is not None:     # the inputs the law checks (phi_ahead only with a preview), and x_err
        env = {k: v for k, v in law.manifest.envelope_raw.items() if k in (*law.manifest.inputs_checked, "x_err")}
    timeout_ms = law.timeout_ms if law.timeout_ms is not None else scenario.config.limits.timeout_ms
    return InjectingLink(link, args.inject_plan, codec, dt=scenario.config.rate.control_dt,
                         device_timeout=timeout_ms / 1e3, envelope_raw=env,
                         control=getattr(args, "device_control", None),
                         reopen=lambda spec: parse_link(spec, fd=args.fd))


def main(argv: list[str] | None = None) -> int:
    """`hil run ARGS` from Python (tests) or `python3 -m hil.commands.run ARGS`."""
    from hil.cli import main as hil_main

    return hil_main(["run", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
