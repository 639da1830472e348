"""A sharper proof of the law's error bound: the interval/error pass replayed over sub-boxes.

The generator's own pass (codegen/numeric.py) bounds every node over the whole envelope at
once. That is what the Q formats need (no overflow anywhere), but for the torque error it
decorrelates: the Hoelder error of |e3|^gamma is large only where e3 = theta - theta_d(phi)
is ~0, i.e. on a curve theta ~ theta_d(phi), and there psi = theta + phi, hence
det(psi) / |D(psi)|, is far from its worst case. Here the same operation graph (each node's
op, operands and state-independent rounding/approximation error, recorded by the Builder)
is re-evaluated over boxes of (theta, phi) (the other inputs over their whole range), and
the worst box is split until ``max_boxes`` boxes: the bound is the maximum over a cover of
the envelope, so it is a proof however the boxes were chosen.

Value intervals are mpmath ``iv`` (outward-rounded interval arithmetic); the error terms
are sums and products of non-negative float64 numbers, inflated by 2^-40 at the end
(far above their accumulated rounding, ~100 ulp).
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

from mpmath import iv, mp

from codegen.numeric import Design, Node, tau_round_err

iv.prec = 53
INFLATE = 1.0 + 2.0 ** -40
SPLIT_DIMS = ("th", "ph")
FINAL_BOXES = 200      # the generated law's bound (manifest error_bound_tau)


def _hi(v) -> float:
    return float(v.b)


def _lo(v) -> float:
    return float(v.a)


def _mag(v) -> float:
    return max(abs(float(v.a)), abs(float(v.b)))


def _mono(f, v):
    """Enclosure of an increasing f (written in iv arithmetic) over the interval v."""
    lo, hi = f(iv.mpf(v.a)), f(iv.mpf(v.b))
    return iv.mpf([lo.a, hi.b])


def _tanh(x):
    return 1 - 2 / (iv.exp(2 * x) + 1)


def _theta_d(ratio: float):
    """theta_d(phi) = asin(ratio sin phi), increasing: its endpoints in 100-bit mpmath, widened
    by 2^-80 relative (mpmath's iv context has no asin/atan)."""
    def ends(v):
        out = []
        with mp.workprec(100):
            for p, s in ((v.a, -1), (v.b, 1)):
                t = mp.asin(mp.mpf(ratio) * mp.sin(mp.mpf(p)))
                out.append(t + s * (abs(t) * mp.mpf(2) ** -80 + mp.mpf(2) ** -200))
        return iv.mpf([out[0], out[1]])
    return ends


def _spow(gam: float):
    g = iv.mpf(gam)

    def f(x):
        if x.b <= 0:
            return -((-x) ** (1 + g))
        return x ** (1 + g) if x.a >= 0 else -((-x) ** (1 + g))
    return f


def _abs(v):
    lo, hi = v.a, v.b
    if lo >= 0:
        return v
    if hi <= 0:
        return -v
    return iv.mpf([0, max(-lo, hi)])


class Replay:
    """Evaluates the design's graph over one box of the inputs (name -> (lo, hi))."""

    def __init__(self, d: Design) -> None:
        from host.model import Coeffs

        self.d = d
        self.exact = {"sin_psi": iv.sin, "cos_psi": iv.cos, "sin_th": iv.sin, "sin_ph": iv.sin,
                      "theta_d": _theta_d(Coeffs.of(d.cfg.plant).slope_ratio)}

    def node(self, n: Node, box: dict, memo: dict):
        key = id(n)
        if key in memo:
            return memo[key]
        a = [self.node(x, box, memo) for x in n.args]
        op = n.op
        if op == "in":
            V, E = iv.mpf(list(box[n.name])), n.err      # wire inputs: exact; state-derived params: their rounding
        elif op == "const":
            V, E = iv.mpf(n.const), 0.0
        elif op in ("add", "sub"):
            (Va, Ea), (Vb, Eb) = a
            V = Va + Vb if op == "add" else Va - Vb
            E = Ea + Eb + n.rnd
        elif op == "mul":
            (Va, Ea), (Vb, Eb) = a
            x, y = n.args
            V = Va ** 2 if (x is y or (x.name == y.name and y.const is None)) else Va * Vb
            eb = n.info.get("cerr", 0.0) if y.const is not None else Eb
            E = _mag(Va) * eb + _mag(Vb) * Ea + Ea * eb + n.rnd
        elif op == "spow":
            (Va, Ea), _u = a
            gam = n.info["gamma"]
            V = _mono(_spow(gam), Va)
            m = _mag(Va)
            E = (1 + gam) * (m + Ea) ** gam * Ea + (m + Ea) * n.info["approx"] + n.rnd
        elif op == "abs":
            V, E = _abs(a[0][0]), a[0][1]
        elif op == "neg":
            V, E = -a[0][0], a[0][1]
        elif op == "requant":
            V, E = a[0][0], a[0][1] + n.rnd
        elif op == "maxc":
            Va, Ea = a[0]
            v = n.info["v"]
            V = iv.mpf([max(Va.a, v), max(Va.b, v)])
            E = Ea + n.rnd
        elif op == "copysign":
            (Vm, Em), (Vs, Es) = a
            m = _hi(Vm)
            V = iv.mpf([-m, m])
            smin = 0.0 if Vs.a <= 0 <= Vs.b else min(abs(_lo(Vs)), abs(_hi(Vs)))
            E = Em + (0.0 if smin > Es else 2.0 * Es ** n.info["rho"])
        elif op == "sign":
            V, E = iv.mpf([-1, 1]), 0.0
        elif op == "call":
            V, E = self._call(n, *a[0])
        else:
            raise ValueError(f"proof: unknown op {op!r} at {n.name}")
        if "poly" in n.info:
            V = self.exact[n.info["poly"]](self.node(n.info["x"], box, memo)[0])
        memo[key] = (V, E)
        return V, E

    def _call(self, n: Node, Va, Ea):
        kind = n.info["kind"]
        if kind == "pow":
            gam, dom = n.info["gamma"], n.info["dom_lo"]
            ulo = max(_lo(Va), dom, 0.0)
            uhi = max(_hi(Va), dom)
            g = iv.mpf(gam)
            ends = [iv.mpf(ulo) ** g if ulo > 0 else iv.mpf(0), iv.mpf(uhi) ** g]
            V = iv.mpf([min(e.a for e in ends), max(e.b for e in ends)])
            d = Ea
            if d == 0:
                perr = 0.0
            elif 0 < gam < 1:
                perr = d ** gam
                if ulo - d > 0:
                    perr = min(perr, gam * (ulo - d) ** (gam - 1) * d)
            elif gam >= 1:
                perr = gam * (uhi + d) ** (gam - 1) * d
            else:
                perr = abs(gam) * max(dom, ulo - d) ** (gam - 1) * d
            return V, n.info["approx"] + perr
        if kind == "tanh":
            V = _mono(_tanh, Va)
            smin = 0.0 if Va.a <= 0 <= Va.b else min(abs(_lo(Va)), abs(_hi(Va)))
            x = max(0.0, smin - Ea)
            return V, n.info["approx"] + Ea / math.cosh(x) ** 2
        if kind == "recip":
            dmin = _lo(Va)
            if dmin - Ea <= 0:
                raise ValueError("proof: |D| not away from zero on a box")
            V = 1 / Va
            return V, n.info["approx"] / (dmin - Ea) + Ea / (dmin - Ea) ** 2
        raise ValueError(f"proof: unknown call {kind!r}")

    def tau_bound(self, box: dict) -> float:
        """Bound on |tau_C - tau_exact| (both clipped) for every input in the box."""
        d = self.d
        memo: dict = {}
        N, R = d.out_nodes
        VN, EN = self.node(N, box, memo)
        VR, ER = self.node(R, box, memo)
        rmin = _lo(VR)
        r_part = min(_mag(VN) * ER + EN * ER, d.limit * ER / rmin)
        e = r_part + _hi(VR) * EN + tau_round_err(d.limit, d.tau_limit_raw, d.q_tau)
        return e * INFLATE


def full_box(d: Design) -> dict:
    return {name: (n.lo, n.hi) for name, n in {**d.inputs, **d.params}.items()}


@dataclass
class Proof:
    bound: float               # max over the cover
    whole: float               # the replay over the whole envelope as one box
    boxes: int
    worst_box: dict


def prove(d: Design, max_boxes: int = FINAL_BOXES, dims: tuple[str, ...] = SPLIT_DIMS) -> Proof:
    """Branch and bound: split the box with the largest bound (along its widest dimension,
    relative to the envelope) until max_boxes leaves; the bound is the largest leaf's."""
    if d.arith != "fixed":
        raise ValueError("proof: fixed-point designs only")
    rp = Replay(d)
    root = full_box(d)
    width = {k: root[k][1] - root[k][0] for k in dims}
    whole = rp.tau_bound(root)
    heap = [(-whole, 0, root)]
    n = 1
    while len(heap) < max_boxes:
        negb, _i, box = heapq.heappop(heap)
        k = max(dims, key=lambda k: (box[k][1] - box[k][0]) / width[k])
        lo, hi = box[k]
        mid = 0.5 * (lo + hi)
        for part in ((lo, mid), (mid, hi)):
            child = dict(box)
            child[k] = part
            heapq.heappush(heap, (-rp.tau_bound(child), n, child))
            n += 1
    negb, _i, worst = heap[0]
    return Proof(bound=-negb, whole=whole, boxes=len(heap), worst_box=worst)


def main(argv: list[str] | None = None) -> int:
    """python3 -m codegen.proof [--config FILE] [--tau-error E] [--boxes N]: the numbers the
    docs quote (|D| interval, approximations, bounds), regenerated."""
    import argparse

    from codegen.generate import choose, design
    from host.config import load_config

    ap = argparse.ArgumentParser(prog="python3 -m codegen.proof", description=main.__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--tau-error", type=float, default=None)
    ap.add_argument("--boxes", type=int, default=FINAL_BOXES)
    a = ap.parse_args(argv)
    cfg = load_config(a.config)
    plan, _b = choose(cfg, tau_error=a.tau_error)
    d = design(cfg, plan=plan)
    nodes = {n.name: n for n in d.nodes}
    dm = nodes.get("Dm", nodes["D"])
    print(f"plan: {d.plan.describe()}")
    print(f"|D| in [{min(abs(dm.lo), abs(dm.hi)):.4g}, {max(abs(dm.lo), abs(dm.hi)):.4g}] over the envelope "
          f"(+-{dm.err:.2g} computed)")
    for p in d.polys:
        print(f"{p.what}: degree {p.degree} on [{p.lo:.6g}, {p.hi:.6g}], max error {p.approx_err:.2e}")
    for p in d.pows:
        print(f"|u|^({p.gamma_text}) {p.name}: {1 << p.seg_bits} segments, degree {p.degree}, "
              f"max abs error {p.approx_err:.2e}")
    if d.tanh is not None:
        print(f"tanh: {d.tanh.nseg} segments of 2^-{d.tanh.w}, degree {d.tanh.degree}, max error {d.tanh.approx_err:.2e}")
    if d.recip is not None:
        print(f"1/|D|: {'udiv + Newton' if d.recip.newton else 'one udiv'}, relative error {d.recip.approx_err:.2e}")
    pr = prove(d, a.boxes)
    print(f"bound on |tau_C - tau_exact|: interval pass {d.err_bound:.3e} N m, replay over the whole envelope "
          f"{pr.whole:.3e}, by subdivision ({pr.boxes} boxes) {pr.bound:.3e} N m")
    print(f"worst box: " + ", ".join(f"{k} [{lo:.6g}, {hi:.6g}]" for k, (lo, hi) in pr.worst_box.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
