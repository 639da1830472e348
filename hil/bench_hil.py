"""Closed-loop lockstep steps/s (and latency) of the whole harness over a given link.

    python3 -m hil.bench_hil --link virtual:bench            # responder thread on the same bus
    python3 -m hil.vcan -- python3 -m hil.bench_hil --link socketcan:vcan0
    python3 -m hil.bench_hil --link serial:socket://127.0.0.1:4444 --no-responder   # a real device
    python3 -m hil.bench_hil --link reference                # in-process: harness cost only

All checks stay on, so the number is what `hil run` achieves, not a raw ping-pong.
"""
from __future__ import annotations

import argparse
import contextlib
import sys

from host.errors import UserError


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
    p.add_argument("--responder", action=argparse.BooleanOptionalAction, default=None,
                   help="answer with the reference device in a thread (default: on for CAN links)")
    a = p.parse_args(argv)
    try:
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
