"""Closed-loop lockstep steps/s (and latency) of the whole harness over a given link.

    python3 -m hil.bench_hil --link virtual:bench            # responder thread on the same bus
    python3 -m hil.uml -- python3 -m hil.bench_hil --link socketcan:vcan0
    python3 -m hil.bench_hil --link serial:socket://127.0.0.1:4444 --no-responder   # a real device
    python3 -m hil.bench_hil --link reference                # in-process: harness cost only
    python3 -m hil.uml -- python3 -m hil.bench_hil --link socketcan:vcan0 --dut host [--fd]
    python3 -m hil.uml -- python3 -m hil.bench_hil --table  # ping-pong vs classic vs FD (docs/hil-bench.md)

``--dut host`` runs the real firmware (the host port, built from a freshly generated law)
instead of the responder thread, with the bit-exact cffi check on; ``--fd`` sends one
STATE_FD frame per step instead of the five classic frames. All checks stay on, so the
number is what `hil run` achieves, not a raw ping-pong.
"""
from __future__ import annotations

import argparse
import contextlib
import sys

from host.errors import UserError


def bench_host(link_spec: str, scenario_name: str = "paper-stabilize", steps: int = 2000,
               fd: bool = False, law_dir=None, profile: str = "full") -> dict:
    """Lockstep steps/s against the host-port firmware on ``link_spec`` (a CAN link)."""
    import tempfile
    from pathlib import Path

    from hil import dut_host
    from hil.links import parse_link
    from hil.runner import RunOptions, Runner, load_law
    from host.scenario import load_scenario

    sc = load_scenario(scenario_name)
    with contextlib.ExitStack() as stack:
        if law_dir is None:
            from codegen.generate import generate

            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="uprise-bench-"))
            law_dir = generate(sc.config, Path(tmp) / "law")
        law, reason = load_law(str(law_dir), "auto", sc.config)
        opts = RunOptions(steps=steps, deadline=1.0, progress=False, check_cffi=law.claw is not None,
                          cffi_reason=reason, tolerance=law.tolerance if law.tolerance is not None else 1e-3,
                          profile=profile)
        spec = stack.enter_context(dut_host.launch(link=link_spec, law_dir=law_dir, config=sc.config, fd=fd))
        link = stack.enter_context(parse_link(spec, fd=fd))
        return Runner(sc, link, law, opts, label="bench").run()


def table(channel: str = "vcan0", steps: int = 5000, pings: int = 5000) -> list[dict]:
    """One run of: python-can ping-pong (thread and process), classic and FD closed loop
    against the host-port firmware; each with its ratio to the process ping-pong."""
    import os

    from hil.bench_vcan import ping_pong

    rows = []
    for mode in ("thread", "process"):
        r = ping_pong(channel, pings, mode, fd=False)
        rows.append({"what": f"python-can ping-pong, 1 classic frame each way, echo in a {mode}",
                     "per_s": r["round_trips_per_s"], "p50_ms": r["median_us"] / 1e3,
                     "p99_ms": r["p99_us"] / 1e3, "ok": r["lost"] == 0, "note": f"lost {r['lost']}"})
    base = rows[1]["per_s"]
    with contextlib.ExitStack() as stack:
        import tempfile
        from pathlib import Path

        from codegen.generate import generate
        from host.scenario import load_scenario

        tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="uprise-bench-"))
        law_dir = generate(load_scenario("paper-stabilize").config, Path(tmp) / "law")
        for fd, prof, what in [
                (False, "compact", "closed loop, host-port firmware, classic CAN compact (1 SENSE out, 1 TORQUE_C back)"),
                (False, "full", "closed loop, host-port firmware, classic CAN full precision (6 frames out, 1 back)"),
                (True, "full", "closed loop, host-port firmware, CAN FD (1 STATE_FD out, 1 TORQUE back)")]:
            rep = bench_host(f"socketcan:{channel}", steps=steps, fd=fd, law_dir=law_dir, profile=prof)
            lat = rep["latency_ms"]
            rows.append({"what": what, "per_s": rep["steps_per_s"], "p50_ms": lat["p50"], "p99_ms": lat["p99"],
                         "ok": rep["pass"], "note": "all checks pass" if rep["pass"] else "; ".join(rep["failures"])})
    for r in rows:
        r["ratio"] = r["per_s"] / base
    rows.append({"where": os.environ.get("UPRISE_VCAN_GUEST", "native")})
    return rows


def print_table(rows: list[dict], steps: int, pings: int) -> None:
    where = rows[-1]["where"]
    print(f"| case ({where}; {pings} ping-pongs, {steps} closed-loop steps) | per s | p50 ms | p99 ms | "
          f"ratio to process ping-pong | checks |")
    print("| --- | ---: | ---: | ---: | ---: | --- |")
    for r in rows[:-1]:
        print(f"| {r['what']} | {r['per_s']:,.0f} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | "
              f"{100 * r['ratio']:.0f} % | {r['note']} |")


def bench(link_spec: str, scenario_name: str = "paper-stabilize", steps: int = 2000,
          responder: bool | None = None, fd: bool = False) -> dict:
    from hil.codec import Codec
    from hil.links import parse_link
    from hil.links.reference import ReferenceLink, ReferenceResponder
    from hil.runner import Law, RunOptions, Runner, default_qformats
    from host.controller import make_controller
    from host.scenario import load_scenario

    sc = load_scenario(scenario_name)
    qf, src = default_qformats(sc.config)
    codec = Codec(qf)
    ctl = make_controller(sc.config, "tss")
    opts = RunOptions(steps=steps, deadline=1.0, progress=False)
    with contextlib.ExitStack() as stack:
        if link_spec == "reference":
            link = stack.enter_context(ReferenceLink(codec, ctl))
        else:
            is_can = link_spec.split(":", 1)[0] in ("virtual", "socketcan", "can")
            if responder is None:
                responder = is_can
            if responder and not is_can:
                raise UserError("--responder works on CAN links only; a serial link needs a real device")
            if responder and (fd or link_spec.endswith(",fd")):
                raise UserError("the responder thread answers classic steps only; "
                                "benchmark CAN FD against the firmware: --dut host --fd")
            if responder:
                stack.enter_context(ReferenceResponder(parse_link(link_spec, fd=fd), codec, ctl))
            link = stack.enter_context(parse_link(link_spec, fd=fd))
        rep = Runner(sc, link, Law(qf, source=src), opts, label="bench").run()
    return rep


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m hil.bench_hil", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--link", default="virtual:uprise-bench")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--scenario", default="paper-stabilize")
    p.add_argument("--fd", action="store_true")
    p.add_argument("--profile", choices=("full", "compact"), default="full", help="with --dut host (docs/protocol.md)")
    p.add_argument("--responder", action=argparse.BooleanOptionalAction, default=None,
                   help="answer with the reference device in a thread (default: on for CAN links)")
    p.add_argument("--dut", choices=("responder", "host"), default="responder",
                   help="host: the host-port firmware on --link (a CAN link), cffi check on")
    p.add_argument("--table", action="store_true",
                   help="ping-pong, classic and FD against the host port on --channel, as a markdown table")
    p.add_argument("--channel", default="vcan0", help="CAN interface for --table")
    p.add_argument("--pings", type=int, default=5000, help="ping-pong round trips per case for --table")
    a = p.parse_args(argv)
    try:
        if a.table:
            rows = table(a.channel, a.steps, a.pings)
            print_table(rows, a.steps, a.pings)
            return 0 if all(r.get("ok", True) for r in rows) else 1
        if a.dut == "host":
            rep = bench_host(a.link, a.scenario, a.steps, a.fd, profile=a.profile)
        else:
            rep = bench(a.link, a.scenario, a.steps, a.responder, a.fd)
    except UserError as exc:
        print(f"bench_hil: error: {exc}", file=sys.stderr)
        return 2
    lat = rep["latency_ms"]
    print(f"{a.link}: {rep['steps']} lockstep steps, {rep['steps_per_s']:.0f} steps/s, "
          f"latency ms p50 {lat['p50']} p99 {lat['p99']} max {lat['max']}, "
          f"{'ok' if rep['pass'] else 'FAIL: ' + '; '.join(rep['failures'])}")
    return 0 if rep["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
