"""Ping-pong benchmark over a SocketCAN interface with python-can (``socketcan``).

An echo side answers every PING frame (id 0x100) with a PONG (id 0x101) carrying the same
payload; the pinger sends one frame at a time and times each round trip. The echo runs in
a second thread or a second process (``--mode``). Run it where vcan0 exists, e.g.::

    python3 -m hil.uml -- python3 -m hil.bench_vcan
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import struct
import sys
import threading
import time

PING, PONG, STOP = 0x100, 0x101, 0x1FF


def _bus(channel: str, ids: tuple[int, ...], fd: bool):
    import can

    return can.Bus(interface="socketcan", channel=channel, fd=fd,
                   can_filters=[{"can_id": i, "can_mask": 0x7FF} for i in ids])


def _echo(channel: str, fd: bool, ready) -> None:
    import can

    bus = _bus(channel, (PING, STOP), fd)
    try:
        ready.set()
        while True:
            msg = bus.recv(5.0)
            if msg is None or msg.arbitration_id == STOP:
                return
            bus.send(can.Message(arbitration_id=PONG, data=msg.data, is_extended_id=False,
                                 is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch))
    finally:
        bus.shutdown()


def ping_pong(channel: str = "vcan0", n: int = 2000, mode: str = "thread", fd: bool = False,
              warmup: int = 100) -> dict:
    """Round-trip statistics of ``n`` ping-pongs (after ``warmup`` untimed ones)."""
    import can

    if mode == "thread":
        ready = threading.Event()
        peer = threading.Thread(target=_echo, args=(channel, fd, ready), daemon=True)
    elif mode == "process":
        ctx = mp.get_context("fork")
        ready = ctx.Event()
        peer = ctx.Process(target=_echo, args=(channel, fd, ready), daemon=True)
    else:
        raise ValueError(f"mode must be thread or process, not {mode!r}")
    bus = _bus(channel, (PONG,), fd)
    size = 64 if fd else 8
    rtts: list[int] = []
    lost = 0
    try:
        peer.start()
        if not ready.wait(10):
            raise RuntimeError("echo side did not start")
        t_start = None
        for i in range(warmup + n):
            if i == warmup:
                t_start = time.perf_counter()
            data = struct.pack("<I", i) + bytes(size - 4)
            t0 = time.perf_counter_ns()
            bus.send(can.Message(arbitration_id=PING, data=data, is_extended_id=False,
                                 is_fd=fd, bitrate_switch=fd))
            while True:
                msg = bus.recv(1.0)
                if msg is None:
                    lost += 1
                    break
                if bytes(msg.data[:4]) == data[:4]:
                    break
            if msg is not None and i >= warmup:
                rtts.append(time.perf_counter_ns() - t0)
        elapsed = time.perf_counter() - t_start
        bus.send(can.Message(arbitration_id=STOP, data=b"", is_extended_id=False))
        peer.join(5)
    finally:
        bus.shutdown()
    rtts.sort()
    q = statistics.quantiles(rtts, n=100) if len(rtts) >= 2 else [float("nan")] * 99
    return {
        "channel": channel, "mode": mode, "fd": fd, "frames": n, "lost": lost,
        "round_trips_per_s": len(rtts) / elapsed,
        "median_us": statistics.median(rtts) / 1e3, "p99_us": q[98] / 1e3,
        "max_us": rtts[-1] / 1e3 if rtts else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m hil.bench_vcan", description=__doc__.splitlines()[0])
    p.add_argument("--channel", default="vcan0")
    p.add_argument("-n", type=int, default=2000, help="timed round trips per case")
    p.add_argument("--mode", choices=("thread", "process", "both"), default="both")
    p.add_argument("--fd", action="store_true", help="also run 64-byte CAN FD frames")
    p.add_argument("--json", action="store_true", help="print one JSON object per case")
    args = p.parse_args(argv)
    if args.n < 2:
        print("bench_vcan: error: -n must be at least 2", file=sys.stderr)
        return 2
    if not os.path.exists(f"/sys/class/net/{args.channel}"):
        print(f"bench_vcan: error: no interface {args.channel} here "
              "(run it under: python3 -m hil.uml -- python3 -m hil.bench_vcan)", file=sys.stderr)
        return 2
    where = os.environ.get("UPRISE_VCAN_GUEST", "native")
    modes = ("thread", "process") if args.mode == "both" else (args.mode,)
    cases = [(m, False) for m in modes] + ([(m, True) for m in modes] if args.fd else [])
    for mode, fd in cases:
        r = ping_pong(args.channel, args.n, mode, fd)
        r["where"] = where
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            kind = "FD 64 B" if fd else "classic 8 B"
            print(f"{args.channel} ({where}) {mode:7s} {kind:11s}: {r['round_trips_per_s']:7.0f} "
                  f"round trips/s, median {r['median_us']:6.1f} us, p99 {r['p99_us']:6.1f} us, "
                  f"max {r['max_us']:7.1f} us, lost {r['lost']}/{args.n}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
