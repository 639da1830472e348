"""Benchmark of the float reference: `python3 -m host.bench [--variants N]`.

Prints the wall time of paper-terrain (131,000 control steps) and the per-variant cost of
a batch of N paper-stabilize variants against one-by-one runs, measured in the same
process so the ratio holds on a noisy machine.
"""
from __future__ import annotations

import argparse
import time

from host.scenario import load_scenario
from host.sim import simulate, simulate_batch


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m host.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=1000)
    ap.add_argument("--single", type=int, default=10, help="one-by-one runs timed for the comparison")
    args = ap.parse_args(argv)
    terrain = load_scenario("paper-terrain")
    t_terrain = _best(lambda: simulate(terrain), 3)
    print(f"paper-terrain, {terrain.n_steps} control steps: {t_terrain:.3f} s wall (best of 3), "
          f"{terrain.n_steps / t_terrain:,.0f} steps/s")
    stab = load_scenario("paper-stabilize")
    t_one = _best(lambda: [simulate(stab) for _ in range(args.single)], 1) / args.single
    t0 = time.perf_counter()
    simulate_batch(stab, args.variants, spread=0.1, seed=1)
    t_batch = time.perf_counter() - t0
    per = t_batch / args.variants
    print(f"paper-stabilize one by one: {1e3 * t_one:.1f} ms per variant")
    print(f"paper-stabilize batch of {args.variants}: {t_batch:.2f} s, {1e3 * per:.2f} ms per variant, "
          f"{t_one / per:.1f}x faster per variant")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
