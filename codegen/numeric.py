"""Numeric design of the generated law: Q formats, interval/error pass, statement list.

The law is written once (``build_law``) against a tiny expression builder. In fixed mode
every node carries

* ``lo, hi``: an interval containing the exact real value of the node for every input in the
  declared envelope (interval arithmetic),
* ``err``: a bound on |computed - exact| (rounding, approximation, propagated input error),
* ``q``: the fraction bits of its int32 container, the largest with
  ``max(|lo|, |hi|) + err`` fitting (with a few LSBs of margin): that *is* the proof that
  the container cannot overflow. Additions align operands by shifts; products are int64
  (32x32->64, one ``smull`` on Cortex-M3) rounded back to int32.

If an operation could not be proven (its format would have fewer fraction bits than the
node's ``min_q``), it is emitted as a saturating operation that sets UPRISE_FLAG_OVERFLOW;
``Design.saturating`` lists them (empty for the shipped configuration).

In float32 mode the same calls emit float expressions (same polynomials and tables, no
libm) and the interval pass is only used to choose the polynomial domains.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from codegen import approx
from codegen.approx import fit_q

from host import signals

WIRE = signals.NAMES   # the law inputs in uprise_law_in_t order (host/signals.py)


def c_int(v: int) -> str:
    if v == -(1 << 31):
        return "INT32_MIN"
    return f"INT32_C({v})"


def c_float(v: float) -> str:
    s = f"{float(v):.9e}"
    return f"{s}f"


@dataclass
class Node:
    name: str
    lo: float
    hi: float
    err: float
    q: int
    doc: str = ""
    const: float | None = None     # constants are folded into products/additions
    pend: tuple | None = None      # lazy product (a, b) not yet emitted: folded into the add that uses it
    emitted: bool = True
    # for the proof by subdivision (codegen/proof.py): the operation, its operands, the part of
    # err that does not depend on the state (rounding, approximation) and op-specific data
    op: str = "in"
    args: tuple = ()
    rnd: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def mag(self) -> float:
        return max(abs(self.lo), abs(self.hi)) + self.err


@dataclass
class Stmt:
    ctype: str
    name: str
    expr: str
    doc: str
    node: "Node | None" = None

    @property
    def comment(self) -> str:
        """The C comment, from the node's final interval and error (the same numbers as the
        header's signal table: a poly's range and error are completed after its emission)."""
        n = self.node
        if n is None:
            return self.doc
        rng = f"[{n.lo:.6g}, {n.hi:.6g}] +-{n.err:.2g} Q{n.q}"
        return f"{self.doc}  {rng}".strip()


def _spow_err(gam: float, m: float, d: float, approx_u: float) -> float:
    """Error of e_C |e_C|^gam (computed as e_C u_C, |u_C - |e_C|^gam| <= approx_u) against
    e |e|^gam with |e| <= m, |e_C - e| <= d: mean value theorem plus the approximation."""
    return (1.0 + gam) * (m + d) ** gam * d + (m + d) * approx_u


def _imul(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    ps = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    return min(ps), max(ps)


class Builder:
    def __init__(self, arith: str, prefix: str = "", rounding: str = "nearest", trunc: bool = False,
                 slack: int = 2) -> None:
        assert arith in ("fixed", "float32")
        assert rounding in ("nearest", "symmetric")
        self.arith = arith
        self.sym = rounding == "symmetric"
        # trunc: products and right shifts floor (one-sided error < 1 LSB, 2 instructions less
        # than a rounding product on ARMv7-M); slack: bits of a result's format given up to make
        # a product the high word of smull (shift 32: one instruction)
        self.trunc = trunc and not self.sym
        self.slack = slack
        self.mul_fn = "uq_mul_s" if self.sym else "uq_mul"
        self.shr_fn = "uq_shr_s" if self.sym else "uq_shr"
        self._cse: dict[tuple[str, str], Node] = {}
        self.fixed = arith == "fixed"
        self.stmts: list[Stmt] = []
        self.nodes: list[Node] = []
        self.saturating: list[str] = []
        self.prefix = prefix
        self._n = 0

    # -- plumbing --------------------------------------------------------------------
    def _emit(self, node: Node, expr: str, comment: str = "") -> Node:
        if self.fixed:
            self.stmts.append(Stmt("int32_t", node.name, expr, comment, node))
        else:
            self.stmts.append(Stmt("float", node.name, expr, comment))
        self.nodes.append(node)
        return node

    def _node(self, name: str, lo: float, hi: float, err: float, min_q: int | None = None) -> tuple[Node, bool]:
        q = fit_q(max(abs(lo), abs(hi)) + err)
        sat = False
        if min_q is not None and q < min_q:
            q, sat = min_q, True
        return Node(self.prefix + name, lo, hi, err, q), sat

    def param(self, name: str, lo: float, hi: float, q: int, err: float = 0.0, c_name: str | None = None) -> Node:
        n = Node(c_name or name, lo, hi, err, q)
        self.nodes.append(n)
        return n

    def const(self, v: float) -> Node:
        return Node(repr(v), v, v, 0.0, fit_q(abs(v)), const=float(v), op="const")

    def _align(self, a: Node, q: int) -> tuple[str, float]:
        """Expression of a in Q q and the rounding error added."""
        if a.const is not None:
            raw = int(round(a.const * 2.0 ** q))
            return c_int(raw), abs(raw / 2.0 ** q - a.const)
        if a.pend is not None and not a.emitted:
            return self._product_expr(a, q)
        if a.q == q:
            return a.name, 0.0
        if a.q > q:
            if self.trunc:
                return f"({a.name} >> {a.q - q})", 2.0 ** -q
            return f"{self.shr_fn}({a.name}, {a.q - q}u)", 0.5 * 2.0 ** -q
        k = q - a.q
        return (f"uq_shl({a.name}, {k}u)" if k <= 30 else f"uq_shl64({a.name}, {k}u)"), 0.0

    def _fl(self, a: Node) -> str:
        return c_float(a.const) if a.const is not None else self.use(a).name

    def _flx(self, a: Node) -> str:
        """Float operand of an addition: a pending product is written inline."""
        if a.pend is not None and not a.emitted:
            return self._product_expr(a, 0)[0]
        return self._fl(a)

    # -- arithmetic ------------------------------------------------------------------
    def add(self, a: Node, b: Node, name: str, sub: bool = False, doc: str = "", min_q: int | None = None,
            force_q: int | None = None) -> Node:
        blo, bhi = (-b.hi, -b.lo) if sub else (b.lo, b.hi)
        lo, hi = a.lo + blo, a.hi + bhi
        n, sat = self._node(name, lo, hi, a.err + b.err, min_q)
        op = "-" if sub else "+"
        if not self.fixed:
            n.op, n.args = ("sub" if sub else "add"), (a, b)
            return self._emit(n, f"{self._flx(a)} {op} {self._flx(b)}", doc)
        q = n.q
        if not sat:
            for o in (a, b):
                if o.const is None:
                    q = min(q, fit_q(o.mag))
            for o in (a, b):
                if o.const is None and self._hi_q(o, q) != q:
                    q = self._hi_q(o, q)
                    break
            if force_q is not None and force_q <= q:
                q = force_q
            n.q = q
        ea, ra = self._align(a, q)
        eb, rb = self._align(b, q)
        # re-read the operands' errors: folding a pending product fixes its constant's format
        # and adds that quantisation error to the product (< 1/4 LSB of this sum: in the margin)
        n.err = a.err + b.err + ra + rb
        n.op, n.args, n.rnd = ("sub" if sub else "add"), (a, b), ra + rb
        if sat:
            self.saturating.append(n.name)
            fn = "uq_sub_sat" if sub else "uq_add_sat"
            return self._emit(n, f"{fn}({ea}, {eb}, &ovf)", doc + " (saturating: not proven)")
        return self._emit(n, f"{ea} {op} {eb}", doc)

    def sub(self, a: Node, b: Node, name: str, doc: str = "", min_q: int | None = None) -> Node:
        return self.add(a, b, name, sub=True, doc=doc, min_q=min_q)

    def mul(self, a: Node, b: Node, name: str, doc: str = "", min_q: int | None = None, lazy: bool = True,
            spow: tuple[float, Node] | None = None) -> Node:
        """a * b. Lazy (default): the product is emitted inside the one addition that uses it,
        rounded straight to the sum's format (no extra shift); any other use emits it.

        spow = (gamma, u): a is e and b is u = |e|^gamma computed from this same e, so a * b is
        the signed power e |e|^gamma, Lipschitz with constant (1+gamma) |e|^gamma: its error is
        (1+gamma) (M+d)^gamma d + (M+d) approx(u), not the product rule's M * err(u), which holds
        the Hoelder error of u at e ~ 0 against the largest |e| (decorrelated)."""
        if a.const is not None and b.const is None:
            a, b = b, a
        self.use(a)
        if b.const is None:
            self.use(b)
        key = (a.name, b.name if b.const is None else repr(b.const))
        if key in self._cse:
            n = self._cse[key]
            self.use(n)
            return n
        if a is b or (a.name == b.name and b.const is None):
            m = max(abs(a.lo), abs(a.hi))
            lo, hi = (0.0 if a.lo <= 0 <= a.hi else min(a.lo * a.lo, a.hi * a.hi)), m * m
        else:
            lo, hi = _imul((a.lo, a.hi), (b.lo, b.hi))
        ma, mb = max(abs(a.lo), abs(a.hi)), max(abs(b.lo), abs(b.hi))
        eb = b.err
        if b.const is not None:
            qb = fit_q(abs(b.const))
            eb = abs(int(round(b.const * 2.0 ** qb)) / 2.0 ** qb - b.const)
        err = ma * eb + mb * a.err + a.err * eb
        if spow is not None:
            gam, u = spow
            mlo = 0.0 if a.lo <= 0 <= a.hi else min(abs(a.lo), abs(a.hi))
            lo, hi = (a.lo * abs(a.lo) ** gam if a.lo < 0 else mlo ** (1 + gam)), a.hi * abs(a.hi) ** gam
            err = _spow_err(gam, ma, a.err, u.info["approx"])
        n, sat = self._node(name, lo, hi, err, min_q)
        n.op, n.args = ("spow" if spow else "mul"), (a, b)
        n.info = {"cerr": eb if b.const is not None else 0.0}
        if spow is not None:
            n.info.update(gamma=spow[0], approx=spow[1].info["approx"])
        n.doc = doc
        n.pend = (a, b)
        n.emitted = False
        if sat:
            self.saturating.append(n.name)
            n.pend, n.emitted = None, True
            qb = fit_q(abs(b.const)) if b.const is not None else b.q
            expr = f"uq_mul_sat({a.name}, {self._bexpr(b, qb)}, {a.q + qb - n.q}, &ovf)"
            n.err += 0.5 * 2.0 ** -n.q
            n.rnd += 0.5 * 2.0 ** -n.q
            return self._emit(n, expr, doc + " (saturating: not proven)")
        self._cse[key] = n
        if not lazy:
            self.use(n)
        return n

    def _bexpr(self, b: Node, qb: int | None) -> str:
        if b.const is None:
            return b.name
        return c_int(int(round(b.const * 2.0 ** qb)))

    def _const_q(self, c: float, qa: int, q: int, ma: float = 0.0) -> int:
        """Format of a constant factor: its best one, or one making the product shift 32
        (the result is then the high word of smull: one instruction) if the coarser constant
        adds at most half an LSB of the result (|a| max * quantum/2 <= 2^-q / 2)."""
        best = fit_q(abs(c))
        want = 32 + q - qa
        if self.sym:
            return best
        if want <= best and (want >= best - max(3, self.slack) or ma * 2.0 ** -want <= 2.0 ** -q):
            return want
        return best

    def _hi_q(self, n: Node, q: int) -> int:
        """A format at most `slack` bits coarser than q that makes the product n a high word
        (a constant at its best format)."""
        if self.sym or not self.fixed or n.pend is None or n.emitted:
            return q
        a, b = n.pend
        qb = fit_q(abs(b.const)) if b.const is not None else b.q
        cand = a.q + qb - 32
        return cand if q - self.slack <= cand <= q else q

    def _product_expr(self, n: Node, q: int) -> tuple[str, float]:
        """The pending product n = a * b at Q q, and the rounding error of that."""
        a, b = n.pend
        n.emitted = True             # consumed: a second use would be a generator bug
        n.pend = ("consumed",)
        if not self.fixed:
            return f"{a.name} * {self._fl(b)}", 0.0
        if b.const is not None:
            ma = max(abs(a.lo), abs(a.hi)) + a.err
            qb = self._const_q(b.const, a.q, q, ma)
            braw = int(round(b.const * 2.0 ** qb))
            bexpr = c_int(braw)
            # the constant's quantisation error at this format (added to the best-format one)
            n.err += ma * abs(braw / 2.0 ** qb - b.const)
            n.info["cerr"] = n.info.get("cerr", 0.0) + abs(braw / 2.0 ** qb - b.const)
        else:
            qb, bexpr = b.q, b.name
        s = a.q + qb - q
        if s > 62:
            raise ValueError(f"{n.name}: product shift {s} out of range")
        if s == 32 and not self.sym:
            return f"uq_mul_hi({a.name}, {bexpr})", 2.0 ** -q
        if s >= 1 and self.trunc:
            return f"uq_mul_t({a.name}, {bexpr}, {s}u)", 2.0 ** -q
        if s >= 1:
            return f"{self.mul_fn}({a.name}, {bexpr}, {s}u)", 0.5 * 2.0 ** -q
        return f"uq_mul_shl({a.name}, {bexpr}, {-s}u)", 0.0

    def use(self, n: Node) -> Node:
        """Make sure n exists as a C variable (emit a pending product at its own format)."""
        if n.pend is not None and n.pend == ("consumed",):
            raise ValueError(f"{n.name}: product already folded into an addition, used again")
        if n.pend is not None and not n.emitted:
            n.q = self._hi_q(n, n.q)
            expr, r = self._product_expr(n, n.q)
            n.pend = None
            n.err += r
            n.rnd += r
            self._emit(n, expr, n.doc)
        return n

    def requant(self, a: Node, name: str, doc: str = "") -> Node:
        """a in the best format for its range (an exact left shift, or a rounding right shift)."""
        self.use(a)
        n = Node(self.prefix + name, a.lo, a.hi, a.err, fit_q(a.mag), op="requant", args=(a,))
        if not self.fixed:
            return self._emit(n, a.name, doc)
        expr, r = self._align(a, n.q)
        n.err += r
        n.rnd = r
        return self._emit(n, expr, doc)

    def neg(self, a: Node, name: str, doc: str = "") -> Node:
        self.use(a)
        n = Node(self.prefix + name, -a.hi, -a.lo, a.err, a.q, op="neg", args=(a,))
        return self._emit(n, f"-{a.name}", doc)

    def abs(self, a: Node, name: str, doc: str = "") -> Node:
        self.use(a)
        lo = 0.0 if a.lo <= 0 <= a.hi else min(abs(a.lo), abs(a.hi))
        n = Node(self.prefix + name, lo, max(abs(a.lo), abs(a.hi)), a.err, a.q, op="abs", args=(a,))
        if not self.fixed:
            return self._emit(n, f"({a.name} < 0.0f ? -{a.name} : {a.name})", doc)
        return self._emit(n, f"({a.name} < 0 ? -{a.name} : {a.name})", doc)

    def maxc(self, a: Node, v: float, name: str, doc: str = "") -> Node:
        self.use(a)
        n = Node(self.prefix + name, max(a.lo, v), max(a.hi, v), a.err, a.q, op="maxc", args=(a,), info={"v": v})
        if not self.fixed:
            return self._emit(n, f"({a.name} < {c_float(v)} ? {c_float(v)} : {a.name})", doc)
        raw = int(round(v * 2.0 ** a.q))
        n.err += abs(raw / 2.0 ** a.q - v)
        n.rnd = abs(raw / 2.0 ** a.q - v)
        return self._emit(n, f"({a.name} < {c_int(raw)} ? {c_int(raw)} : {a.name})", doc)

    def copysign(self, mag: Node, sgn: Node, name: str, doc: str = "", rho: float = 1.0) -> Node:
        """sign(sgn) * mag, mag = |sgn|^rho (0 < rho < 1). Where the computed sign is wrong,
        |sgn| <= err(sgn) = d, so the error is at most mag's plus 2 d^rho."""
        self.use(mag)
        self.use(sgn)
        m = max(abs(mag.lo), abs(mag.hi))
        flip = 2.0 * sgn.err ** rho if sgn.err > 0 else 0.0
        n = Node(self.prefix + name, -m, m, mag.err + flip, mag.q, op="copysign", args=(mag, sgn), info={"rho": rho})
        zero = "0.0f" if not self.fixed else "0"
        return self._emit(n, f"({sgn.name} < {zero} ? -{mag.name} : {mag.name})", doc)

    def call(self, fn: str, arg: Node, name: str, lo: float, hi: float, err: float, q: int, doc: str = "",
             info: dict | None = None) -> Node:
        self.use(arg)
        n = Node(self.prefix + name, lo, hi, err, q, op="call", args=(arg,), info=dict(info or {}))
        return self._emit(n, f"{fn}({arg.name})", doc)

    def poly(self, spec: approx.PolySpec, x: Node, name: str, doc: str = "") -> Node:
        """Horner in x^2 (odd: times x); the approximation error is added at the end."""
        x2 = self.use(self.mul(x, x, f"x2_{x.name}"))
        terms = spec.terms
        # Formats of the partial sums chosen so that every x^2 * p step is a high word
        # (shift 32): Q_k = Q_{k+1} - (32 - Q(x^2)), starting from the best format of p_0.
        # Each is checked to fit by the add (force_q is only taken when it does).
        p0_mag = sum(abs(t) * (x2.hi ** i) for i, t in enumerate(terms)) + 1e-9
        step = 32 - x2.q
        forced = {0: fit_q(p0_mag)}
        for k in range(1, len(terms)):
            forced[k] = forced[k - 1] + step
        y = self.const(terms[-1])
        for k in range(len(terms) - 2, -1, -1):
            t = self.mul(x2, y, f"{name}_h{k}")
            last = k == 0 and spec.parity == "even"
            y = self.add(self.const(terms[k]), t, name if last else f"{name}_p{k}", doc=doc if last else "",
                         force_q=forced[k] if not self.sym else None)
        if spec.parity == "odd":
            y = self.mul(x, y, name, doc)
        # the exact function's range and the approximation error
        y.lo, y.hi = max(y.lo, spec.f_lo), min(y.hi, spec.f_hi)
        y.err += spec.approx_err
        y.rnd += spec.approx_err
        y.info = dict(y.info, poly=spec.name, x=x)
        y.doc = doc
        return y


# ------------------------------------------------------------------------------------------
# The law

@dataclass
class Design:
    cfg: object
    arith: str
    qin: dict[str, int]
    q_tau: int
    env_raw: dict[str, int]
    x_err_raw: int
    tau_limit_raw: int
    theta_fall_raw: int
    stmts: list[Stmt]
    nodes: list[Node]
    polys: list[approx.PolySpec]
    pows: list[approx.PowSpec]
    tanh: approx.TanhSpec | None
    recip: approx.RecipSpec | None
    n_name: str
    r_name: str
    q_n: int
    q_r: int
    tau_shift: int
    saturating: list[str]
    err_bound: float                # worst-case |tau_C - tau_exact| (N m), before the clip
    rounding: str = "nearest"
    float_n: str = ""
    float_d: str = ""
    tau_negate: bool = True         # fixed: tau = -N R (D > 0) or +N R (R = 1/|D|, D < 0)
    probes: list[tuple[str, str, str, int, int]] = field(default_factory=list)  # (name, fn, kind, q_in, q_out)
    plan: "Plan | None" = None
    inputs: dict = field(default_factory=dict)      # input name -> Node (for codegen.proof)
    out_nodes: tuple = ()                           # (N, R): tau = -+ N R
    limit: float = 0.0
    proof_bound: float = float("nan")               # codegen.proof: the bound by subdivision (N m)
    proof_box: dict = field(default_factory=dict)   # its worst box in (theta, phi)
    observer: dict | None = None                    # law.observer_gain > 0: observer_design()
    params: dict = field(default_factory=dict)      # state-derived graph inputs (tilt observer): name -> Node

    @property
    def qformats(self) -> dict[str, int]:
        d = dict(self.qin)
        d["tau"] = self.q_tau
        return d


def wire_formats(cfg) -> dict[str, int]:
    """Q formats of the wire signals: every value up to twice its envelope bound fits, so
    that a difference of two in-envelope values (xdot - xdot_d) needs no shift."""
    return {s.name: min(31, fit_q(2.0 * s.limit(cfg))) for s in signals.ALL}


def tau_round_err(limit: float, limit_raw: int, q_tau: int) -> float:
    """Final rounding of tau (half an LSB) plus the C clip level's distance below the limit."""
    return 0.5 * 2.0 ** -q_tau + (limit - limit_raw * 2.0 ** -q_tau)


def _qraw(v: float, q: int) -> int:
    """v >= 0 quantised as the inputs are (round half away from zero)."""
    return int(math.floor(v * 2.0 ** q + 0.5))


def _pow_text(num: int, den: int) -> str:
    g = math.gcd(num, den)
    num, den = num // g, den // g
    return f"{num}/{den}" if den != 1 else f"{num}"


# Worst-case error targets of the polynomials (absolute, on their outputs). tau is at most ~25x
# as sensitive to any of them (cos(psi) through b, det and D is the largest), so each adds at
# most ~1e-5 N m; theta_d also feeds the singular |e3|^(rho-1) when rho < 1: tighter.
POLY_TARGET = 2.0 ** -22
THETA_D_TARGET = 2.0 ** -25


@dataclass(frozen=True)
class Plan:
    """The precision decisions of one law: approximation targets, rounding, format slack.
    ``Plan()`` is the default (the shipped precision); codegen.synth chooses one for a
    torque error budget."""

    poly: float = POLY_TARGET          # sin/cos polynomials, max abs error
    theta_d: float = THETA_D_TARGET    # theta_d(phi) polynomial (feeds the Hoelder |e3|^gamma)
    pow_rel: float = 2.0 ** -24        # |e|^gamma tables, relative
    tanh: float = 2.0 ** -20           # tanh segments, max abs error
    newton: bool = True                # 1/|D|: Newton step after the 32-bit division
    trunc: bool = True                 # products and shifts floor instead of round (default since
                                       # issue 14: same worst error found, 1/4 fewer instructions)
    slack: int = 2                     # bits a result may give up for a high-word product

    def describe(self) -> str:
        return (f"poly {self.poly:.1e}, theta_d {self.theta_d:.1e}, pow rel {self.pow_rel:.1e}, "
                f"tanh {self.tanh:.1e}, newton {'on' if self.newton else 'off'}, "
                f"{'truncating' if self.trunc else 'rounding'}, slack {self.slack}")

    def as_dict(self) -> dict:
        return dict(poly=self.poly, theta_d=self.theta_d, pow_rel=self.pow_rel, tanh=self.tanh,
                    newton=self.newton, trunc=self.trunc, slack=self.slack)


def build_law(cfg, arith: str = "fixed", rounding: str = "nearest", plan: Plan | None = None) -> Design:
    from host.model import Coeffs

    g = cfg.controller
    env = cfg.envelope
    k = Coeffs.of(cfg.plant)
    check_generable(cfg, arith)
    wq = wire_formats(cfg)
    qin = {n: wq[n] for n in WIRE}
    q_tau = wq["tau"]
    # The envelope's edges are inside: the raw limit is the edge quantised as the inputs are
    # (half away from zero, host.signals.quantize), and the analysis covers up to that raw value.
    env_raw = {s.name: _qraw(s.limit(cfg), qin[s.name]) for s in signals.INPUTS}
    x_err_raw = _qraw(env.x_err, qin["x"])
    eb = {n: env_raw[n] / 2.0 ** qin[n] for n in WIRE}
    eb["x_err"] = x_err_raw / 2.0 ** qin["x"]
    plan = plan or Plan()
    if rounding == "symmetric" and plan.trunc:
        plan = dataclasses.replace(plan, trunc=False)      # symmetric rounding is never a floor
    b = Builder(arith, rounding=rounding, trunc=plan.trunc, slack=plan.slack)
    fx = b.fixed
    polys: list[approx.PolySpec] = []
    pows: list[approx.PowSpec] = []
    probes: list[tuple[str, str, str, int, int]] = []

    # ---- inputs (raw ints; the float variant converts them) -------------------------
    def inp(name: str, lo: float, hi: float, q: int, raw_expr: str) -> Node:
        if fx:
            b.stmts.append(Stmt("int32_t", name, raw_expr, f"[{lo:.6g}, {hi:.6g}] Q{q} (exact)"))
            return b.param(name, lo, hi, q)
        b.stmts.append(Stmt("float", name, f"(float)({raw_expr}) * {c_float(2.0 ** -q)}", "converted input"))
        return b.param(name, lo, hi, q)

    # e1 = x - x_d: |e1| <= x_err is checked before (in int64), so the int32 difference is exact.
    e1 = inp("e1", -eb["x_err"], eb["x_err"], qin["x"], "(int32_t)((int64_t)in->x - (int64_t)in->x_d)")
    e2 = inp("e2", -2 * eb["xdot"], 2 * eb["xdot"], qin["xdot"], "in->xdot - in->xdot_d")
    th = inp("th", -eb["theta"], eb["theta"], qin["theta"], "in->theta")
    e4 = inp("e4", -eb["thetadot"], eb["thetadot"], qin["thetadot"], "in->thetadot")
    ph = inp("ph", -eb["phi"], eb["phi"], qin["phi"], "in->phi")
    xdd = inp("xdd", -eb["xddot_d"], eb["xddot_d"], qin["xddot_d"], "in->xddot_d")
    inputs = {"e1": e1, "e2": e2, "th": th, "e4": e4, "ph": ph, "xdd": xdd}
    # law.preview: theta_d from the slope ahead (its own input, same bound and Q as phi); the
    # nominal model keeps phi, the slope under the robot, as the float reference does
    preview = cfg.law.preview > 0
    if preview:
        pha = inputs["pha"] = inp("pha", -eb["phi_ahead"], eb["phi_ahead"], qin["phi_ahead"], "in->phi_ahead")
    else:
        pha = ph
    # e1 in its own best format (exact left shift) for the fractional powers
    if fx:
        e1 = b.requant(e1, "e1n", doc="e1 in its best format")

    # ---- trigonometry (polynomials; domains from the envelope) ----------------------
    psi_max = eb["theta"] + eb["phi"]
    psi = b.add(th, ph, "psi", doc="theta + phi")
    tgt = plan.poly
    sp = approx.design_poly("sin_psi", "sin(theta+phi)", np.sin, -psi_max, psi_max, "odd", tgt, d2=1.0)
    cp = approx.design_poly("cos_psi", "cos(theta+phi)", np.cos, -psi_max, psi_max, "even", tgt, d2=1.0)
    st = approx.design_poly("sin_th", "sin(theta)", np.sin, -eb["theta"], eb["theta"], "odd", tgt, d2=1.0)
    ratio = k.slope_ratio
    tdp = approx.design_poly("theta_d", "theta_d = asin(r (m_p+m_w)/(m_p l) sin(phi))",
                             lambda p: np.arcsin(ratio * np.sin(p)), -eb["phi"], eb["phi"], "odd", plan.theta_d)
    sph = approx.design_poly("sin_ph", "sin(phi)", np.sin, -eb["phi"], eb["phi"], "odd", tgt, d2=1.0)
    polys += [sp, cp, st, tdp, sph]
    sps = b.poly(sp, psi, "sps", "sin(psi)")
    cps = b.poly(cp, psi, "cps", "cos(psi)")
    sth = b.poly(st, th, "sth", "sin(theta)")
    sphi = b.poly(sph, ph, "sphi", "sin(phi)")
    thd = b.poly(tdp, pha, "thd", "theta_d(phi_ahead)" if preview else "theta_d(phi)")
    head = observer_head(b, cfg, qin, q_tau) if fx and cfg.law.observer_gain > 0 else None
    params: dict = {}
    if head is not None and head["tilt"]:
        # the tilt observer's offset delta (Q_tau) and theta_d shift kappa delta: computed by the
        # head from the state, inputs to the graph with their rounding against the float law's
        dl = params["ob_dl"] = b.param("ob_dl", -head["dl_lim"], head["dl_lim"], q_tau, err=head["dl_err"])
        tsh = params["ob_sh"] = b.param("ob_sh", -head["sh_lim"], head["sh_lim"], head["q_sh"], err=head["sh_err"])
        thd = b.add(thd, tsh, "thdk", doc="theta_d + kappa delta (law.tilt_gain)")
    e3 = b.sub(th, thd, "e3", doc="theta - theta_d")

    # ---- the two sliding surfaces -----------------------------------------------------
    tanh_spec = None

    def channel(i: int, e: Node, edot: Node, alpha: float, beta: float, p: int, q: int, en: str):
        """(s_i, A_i without the reference acceleration): s = edot + alpha e + beta sig(e)^rho,
        A = edot (alpha + rho beta |e|^(rho-1))."""
        rho = q / p
        ae = b.mul(e, b.const(alpha), f"ae{i}", f"alpha{i} e")
        s = b.add(edot, ae, f"sl{i}")
        if beta == 0.0 or q == p:
            if beta != 0.0:          # rho = 1: sig(e)^1 = e, |e|^0 = 1
                s = b.add(s, b.mul(e, b.const(beta), f"be{i}"), f"s{i}")
                gain = b.const(alpha + beta)
            else:
                gain = b.const(alpha)
            A = b.mul(edot, gain, f"A{i}", f"(alpha{i} + rho beta |e|^(rho-1)) edot")
            return s, A
        m = b.abs(e, f"m{i}", f"|{en}|")
        if rho > 1:
            gam = rho - 1.0
            dom_lo = 0.0
            u_in = m
        else:
            gam = rho - 1.0
            dom_lo = g.e_floor
            u_in = b.maxc(m, g.e_floor, f"mf{i}", f"max(|{en}|, e_floor)")
        u = pow_node(i, f"u{i}", u_in, gam, _pow_text(q - p, p), dom_lo)
        if rho > 1:
            sig = b.mul(e, u, f"sig{i}", f"sig({en})^rho{i} = {en} |{en}|^(rho{i}-1)", spow=(gam, u))
        else:
            pm = pow_node(i, f"pw{i}", m, rho, _pow_text(q, p), 0.0, suffix="r")
            sig = b.copysign(pm, e, f"sig{i}", f"sig({en})^rho{i}", rho=rho)
        s = b.add(s, b.mul(sig, b.const(beta), f"bs{i}"), f"s{i}", doc=f"s{i}")
        gain = b.add(b.const(alpha), b.mul(u, b.const(rho * beta), f"rbu{i}"), f"gn{i}")
        A = b.mul(edot, gain, f"A{i}", f"(alpha{i} + rho beta |e|^(rho-1)) edot")
        return s, A

    def pow_node(i: int, name: str, u: Node, gam: float, text: str, dom_lo: float, suffix: str = "d") -> Node:
        fn = f"uprise_pow{i}{suffix}"
        hi = u.hi + u.err
        lo_eff = max(dom_lo, 0.0)
        if fx:
            raw_max = int(math.ceil(hi * 2.0 ** u.q))
            raw_min = max(1, int(math.floor(lo_eff * 2.0 ** u.q))) if dom_lo > 0 else 1
            spec = approx.design_pow(fn, gam, text, u.q, raw_min, raw_max, rel_target=plan.pow_rel)
            pows.append(spec)
            vmax = max((raw_min / 2.0 ** u.q) ** gam, (raw_max / 2.0 ** u.q) ** gam)
            vmin = 0.0 if gam > 0 else min((raw_min / 2.0 ** u.q) ** gam, (raw_max / 2.0 ** u.q) ** gam)
            # propagated input error: Hoelder (0<gam<1), Lipschitz otherwise
            if u.err == 0:
                perr = 0.0
            elif 0 < gam < 1:
                perr = u.err ** gam
            elif gam >= 1:
                perr = gam * hi ** (gam - 1) * u.err
            else:
                perr = abs(gam) * lo_eff ** (gam - 1) * u.err
            probes.append((fn, fn, "pow", u.q, spec.q_out))
            return b.call(fn, u, name, vmin, vmax, spec.approx_err + perr, spec.q_out, f"|.|^({text})",
                          info={"kind": "pow", "gamma": gam, "dom_lo": lo_eff, "approx": spec.approx_err})
        pows.append(_float_pow_spec(fn, gam, text, lo_eff, hi))
        vmax = max(lo_eff ** gam if lo_eff > 0 else 0.0, hi ** gam)
        return b.call(fn, u, name, 0.0, vmax, 0.0, 0, f"|.|^({text})",
                      info={"kind": "pow", "gamma": gam, "dom_lo": lo_eff, "approx": 0.0})

    s1, A1 = channel(1, e1, e2, g.alpha1, g.beta1, g.p1, g.q1, "e1")
    A1 = b.sub(A1, xdd, "A1x", doc="A1 - xddot_d")
    s2, A2 = channel(2, e3, e4, g.alpha2, g.beta2, g.p2, g.q2, "e3")
    S = b.add(b.mul(s1, b.const(g.k1), "k1s1"), b.mul(s2, b.const(g.k2), "k2s2"), "S", doc="S = k1 s1 + k2 s2")
    # law.boundary = Phi: the switching function sees S / Phi (1: eq. (33) as printed, no node)
    Sw = S if cfg.law.boundary == 1.0 else b.requant(b.mul(S, b.const(1.0 / cfg.law.boundary), "Sp"), "SP",
                                                      doc="S / Phi (law.boundary)")
    if g.switching == "tanh":
        if fx:
            tanh_spec = approx.design_tanh(Sw.q, Sw.mag, target=plan.tanh)
            th_s = b.call("uprise_tanh", Sw, "tS", -1.0, 1.0, tanh_spec.approx_err + Sw.err, tanh_spec.q_out,
                          "tanh(S)" if Sw is S else "tanh(S / Phi)",
                          info={"kind": "tanh", "approx": tanh_spec.approx_err})
            probes.append(("uprise_tanh", "uprise_tanh", "tanh", Sw.q, tanh_spec.q_out))
        else:
            tanh_spec = _float_tanh_spec(Sw.mag)
            th_s = b.call("uprise_tanh", Sw, "tS", -1.0, 1.0, 0.0, 0, "tanh(S)", info={"kind": "tanh", "approx": 0.0})
    else:
        # sign(S): exact, as the reference's np.sign (0 at 0); sign(S / Phi) = sign(S)
        b.use(S)
        n = Node("tS", -1.0, 1.0, 0.0, 30, op="sign", args=(S,))
        if fx:
            th_s = b._emit(n, "(S > 0 ? INT32_C(1073741824) : (S < 0 ? -INT32_C(1073741824) : 0))", "sign(S)")
        else:
            th_s = b._emit(n, "(S > 0.0f ? 1.0f : (S < 0.0f ? -1.0f : 0.0f))", "sign(S)")
    W = b.add(b.mul(th_s, b.const(g.eta), "etaT"), b.mul(S, b.const(g.epsilon), "epsS"), "W",
              doc="eta tanh(S) + eps S")

    # ---- model terms, every 1/det cancelled -------------------------------------------
    th2 = b.mul(e4, e4, "td2", "thetadot^2")
    r1a = b.mul(b.mul(sps, th2, "spt"), b.const(k.mpl), "r1a")
    R1 = b.sub(r1a, b.mul(sphi, b.const(k.mg), "r1b"), "R1", doc="m_p l sin(psi) thd^2 - g (m_p+m_w) sin(phi)")
    R2 = b.mul(sth, b.const(k.mplg), "R2", "m_p g l sin(theta)")
    bb = b.mul(cps, b.const(k.mpl), "b", "b = m_p l cos(psi)")
    K1 = b.sub(b.const(g.k1 * k.c), b.mul(bb, b.const(g.k2), "k2b"), "K1", doc="k1 c - k2 b")
    K2 = b.sub(b.const(g.k2 * k.a), b.mul(bb, b.const(g.k1), "k1b"), "K2", doc="k2 a - k1 b")
    det = b.sub(b.const(k.a * k.c), b.mul(bb, bb, "b2"), "det", doc="det = a c - b^2")
    # the true range of b^2 is within [mpl^2 cos^2(psi_max), mpl^2]: tighten det
    det.lo = max(det.lo, k.a * k.c - k.mpl ** 2)
    kA = b.add(b.add(b.mul(A1, b.const(g.k1), "k1A1"), b.mul(A2, b.const(g.k2), "k2A2"), "kA"), W, "kAW",
               doc="k1 A1 + k2 A2 + W")
    N = b.add(b.add(b.mul(R1, K1, "R1K1"), b.mul(R2, K2, "R2K2"), "F"), b.mul(det, kA, "dkA"), "N",
              doc="N = k1 F1 + k2 F2 + det (k1 A1 + k2 A2 + W);  tau = -N / D")
    H = None
    if params:
        # the theta channel's own estimate d_hat + delta: tau = -(N + k2 G2 delta) / D - d_hat,
        # G2 = -(a + b/r) = det g2
        H = b.add(b.const(k.a), b.mul(bb, b.const(1.0 / k.r), "obHb"), "obH", doc="a + b/r = -det g2")
        N = b.sub(N, b.mul(b.mul(H, params["ob_dl"], "obHd"), b.const(g.k2), "obk2Hd"), "Nt",
                  doc="N - k2 (a + b/r) delta (tilt observer)")
    dc = g.k1 * k.c / k.r - g.k2 * k.a
    dk = k.mpl * (g.k1 - g.k2 / k.r)
    D = b.add(b.const(dc), b.mul(cps, b.const(dk), "dkc"), "D", doc="D = k1 G1 + k2 G2 = det (k1 g1 + k2 g2)")
    # exact range of D over the envelope (cos psi in [cos psi_max, 1]) intersected
    dex = sorted([dc + dk * math.cos(psi_max), dc + dk])
    D.lo, D.hi = max(D.lo, dex[0]), min(D.hi, dex[1])
    if D.lo - D.err <= 0 <= D.hi + D.err:
        raise ValueError("D = k1 G1 + k2 G2 is not proven away from zero over the envelope")
    negD = D.hi < 0
    obs = observer_design(b, cfg, k, qin, q_tau, R1, R2, bb, psi, psi_max, plan, polys, head, H) \
        if head is not None else None
    recip_spec = None
    limit = cfg.limits.torque
    tau_limit_raw = int(math.floor(limit * 2.0 ** q_tau))
    if fx:
        Dm = b.neg(D, "Dm", "|D|") if negD else D
        raw_min = int(math.floor((Dm.lo - Dm.err) * 2.0 ** Dm.q))
        raw_max = int(math.ceil((Dm.hi + Dm.err) * 2.0 ** Dm.q))
        recip_spec = approx.design_recip(Dm.q, raw_min, raw_max, newton=plan.newton)
        R = b.call("uprise_recip", Dm, "R", 1 / Dm.hi, 1 / Dm.lo,
                   recip_spec.approx_err / Dm.lo + Dm.err / (Dm.lo - Dm.err) ** 2, recip_spec.q_out,
                   "1/|D| (Newton-Raphson)" if plan.newton else "1/|D| (one division)",
                   info={"kind": "recip", "approx": recip_spec.approx_err})
        probes.append(("uprise_recip", "uprise_recip", "recip", Dm.q, recip_spec.q_out))
        tau_shift = N.q + R.q - q_tau
        nmax = max(abs(N.lo), abs(N.hi))
        # tau_C = clip(N_C R_C): against clip(N R) the relative error r of R costs at most
        # limit |r| (clip is 1-Lipschitz and saturates), N's error R N.err; + the final rounding
        # and the C's clip level limit_raw / 2^q_tau below the limit
        rel = R.err / R.lo
        r_part = min(nmax * R.err + N.err * R.err, limit * rel)
        err_bound = r_part + R.hi * N.err + tau_round_err(limit, tau_limit_raw, q_tau)
        if obs is not None:
            err_bound += obs["d_err"]        # tau = clip(u - d_hat): clip is 1-Lipschitz
        n_name, r_name, q_n, q_r = N.name, R.name, N.q, R.q
    else:
        tau_shift, err_bound = 0, float("nan")
        n_name, r_name, q_n, q_r = N.name, D.name, 0, 0
    return Design(cfg=cfg, arith=arith, qin=qin, q_tau=q_tau, env_raw=env_raw, x_err_raw=x_err_raw,
                  tau_limit_raw=tau_limit_raw,
                  theta_fall_raw=int(math.floor(env.theta * 2.0 ** qin["theta"])),
                  stmts=b.stmts, nodes=b.nodes, polys=polys, pows=pows, tanh=tanh_spec,
                  recip=recip_spec, n_name=n_name, r_name=r_name, q_n=q_n, q_r=q_r, tau_shift=tau_shift,
                  saturating=b.saturating, err_bound=err_bound, probes=probes,
                  float_n=N.name, float_d=D.name, tau_negate=not negD, rounding=rounding,
                  plan=plan, inputs=inputs, out_nodes=(N, R if fx else D), limit=limit, observer=obs,
                  params=params)


def law_reads(cfg) -> tuple[str, ...]:
    """The inputs the generated law reads and checks against the envelope, in contract order:
    phi_ahead only with law.preview > 0 (a law without preview ignores it)."""
    return tuple(n for n in WIRE if n != "phi_ahead" or cfg.law.preview > 0)


def check_generable(cfg, arith: str) -> None:
    """The [law] options the generated law carries: boundary layer and slope preview (both
    ariths), observer and tilt observer (fixed). The theta_d filter is in the float reference
    only: refused, never silently dropped."""
    w = cfg.law
    if w.theta_d_bandwidth > 0:
        raise ValueError("law.theta_d_bandwidth: the theta_d filter is in the float reference only, not in the "
                         "generated law; set it to 0 to generate C")
    if w.observer_gain > 0 and arith != "fixed":
        raise ValueError("law.observer_gain: the disturbance observer is generated in fixed point only (--arith fixed)")


def _rshift(expr: str, sh: int) -> str:
    return f"(({expr}) + ((int64_t)1 << {sh - 1})) >> {sh}"      # to nearest, ties up


def _align64(name: str, q_from: int, q_to: int) -> str:
    """int64 expression of the variable name (Q q_from) in Q q_to."""
    if q_from == q_to:
        return f"(int64_t){name}"
    if q_from < q_to:
        return f"((int64_t){name} * ((int64_t)1 << {q_to - q_from}))"
    return f"({_rshift(f'(int64_t){name}', q_from - q_to)})"


def _gain(v: float) -> tuple[int, int]:
    """(raw, q) of a positive constant gain: the largest q <= 30 with raw < 2^31."""
    q = min(fit_q(v), 30)
    return int(round(v * 2.0 ** q)), q


def observer_head(b: "Builder", cfg, qin: dict, q_tau: int) -> dict:
    """The observers' estimates from the state, emitted before the law's graph (``head``).

    Torque channel: d_hat = clamp(z + L xdot, +-D) (Q_tau). With the tilt observer
    (law.tilt_observer_gain = L2) also d_hat2 = clamp(z2 - L2 thetadot, +-D), the offset
    delta = clamp(d_hat2 - d_hat, +-Delta) (Q_tau, |.| <= Delta: the graph input ob_dl) and the
    theta_d shift kappa delta (Q_sh, |.| <= kappa Delta: ob_sh). A fresh start (after
    uprise_law_reset) sets z = -L xdot, z2 = L2 thetadot: d_hat = d_hat2 = 0, as the float law."""
    w = cfg.law
    L, D = w.observer_gain, w.observer_limit
    zlim = D + L * cfg.envelope.xdot                     # |xdot| <= envelope.xdot (checked on entry)
    qz = fit_q(zlim)
    L_raw, qL = _gain(L)
    s_lx = qin["xdot"] + qL - qz
    tilt = w.tilt_observer_gain > 0
    out: dict = {"L": L, "D": D, "zlim": zlim, "q_z": qz, "tilt": tilt,
                 "zlim_raw": int(math.floor(zlim * 2.0 ** qz)), "d_raw": int(math.floor(D * 2.0 ** q_tau))}
    shifts = [("L xdot", s_lx)]
    # d_hat's error against the exact z + L xdot at the same raw inputs: the rounding of L xdot
    # to Q_z (half an LSB) and of the constant L, then the shift to Q_tau
    out["d_err"] = 0.5 * 2.0 ** -qz + abs(L_raw / 2.0 ** qL - L) * cfg.envelope.xdot \
        + (0.5 * 2.0 ** -q_tau if q_tau < qz else 0.0)
    d_raw = out["d_raw"]
    lines = [f"const int64_t ob_lx = {_rshift(f'(int64_t)in->xdot * (int64_t){c_int(L_raw)}', s_lx)};   /* L xdot, Q{qz} */"]
    if tilt:
        L2, dl_lim, kappa = w.tilt_observer_gain, w.tilt_offset_limit, w.tilt_gain
        z2lim = D + L2 * cfg.envelope.thetadot
        qz2 = fit_q(z2lim)
        L2_raw, qL2 = _gain(L2)
        s_lt = qin["thetadot"] + qL2 - qz2
        shifts.append(("L2 thetadot", s_lt))
        lines.append(f"const int64_t ob_lt = {_rshift(f'(int64_t)in->thetadot * (int64_t){c_int(L2_raw)}', s_lt)};"
                     f"   /* L2 thetadot, Q{qz2} */")
        d2_err = 0.5 * 2.0 ** -qz2 + abs(L2_raw / 2.0 ** qL2 - L2) * cfg.envelope.thetadot \
            + (0.5 * 2.0 ** -q_tau if q_tau < qz2 else 0.0)
        dl_err = out["d_err"] + d2_err                     # clamps are 1-Lipschitz
        sh_lim = kappa * dl_lim
        q_sh = fit_q(sh_lim + 1e-6)
        if kappa > 0:
            k_raw, qk = _gain(kappa)
            s_k = q_tau + qk - q_sh
            shifts.append(("kappa delta", s_k))
            sh_err = 0.5 * 2.0 ** -q_sh + abs(k_raw / 2.0 ** qk - kappa) * dl_lim + kappa * dl_err
            sh_expr = f"(int32_t)({_rshift(f'(int64_t)ob_dl * (int64_t){c_int(k_raw)}', s_k)})"
        else:
            sh_err, sh_expr = 0.0, "0"
        out.update({"L2": L2, "z2lim": z2lim, "q_z2": qz2, "z2lim_raw": int(math.floor(z2lim * 2.0 ** qz2)),
                    "dl_lim": dl_lim, "dl_raw": int(math.floor(dl_lim * 2.0 ** q_tau)), "dl_err": dl_err,
                    "kappa": kappa, "q_sh": q_sh, "sh_lim": sh_lim, "sh_err": sh_err, "d2_err": d2_err})
    for name, sh in shifts:
        if not 1 <= sh <= 62:
            raise ValueError(f"observer: shift of {name} is {sh}, outside 1..62")
    lines += ["if (uprise_obs_valid == 0u) {",
              "    uprise_obs_z = (int32_t)(-ob_lx);   /* fresh start: d_hat = 0 */"]
    if tilt:
        lines.append("    uprise_obs_z2 = (int32_t)ob_lt;   /* d_hat2 = 0 */")
    lines += ["    uprise_obs_valid = 1u;",
              "    flags |= UPRISE_FLAG_FRESH;   /* tells the harness where the device reset */",
              "}"]

    def clamped(var: str, expr: str, lim: int, what: str) -> list[str]:
        return [f"int64_t {var} = {expr};   /* {what} */",
                f"if ({var} > {lim}) {{", f"    {var} = {lim};", f"}} else if ({var} < -{lim}) {{",
                f"    {var} = -{lim};", "}"]
    lines += clamped("ob_d", _align64("((int64_t)uprise_obs_z + ob_lx)", qz, q_tau).replace("(int64_t)((int64_t)", "((int64_t)"),
                     d_raw, f"d_hat = z + L xdot, Q{q_tau}")
    if tilt:
        lines += clamped("ob_d2", _align64("((int64_t)uprise_obs_z2 - ob_lt)", out["q_z2"], q_tau).replace("(int64_t)((int64_t)", "((int64_t)"),
                         d_raw, f"d_hat2 = z2 - L2 thetadot, Q{q_tau}")
        lines += clamped("ob_dl64", "ob_d2 - ob_d", out["dl_raw"], f"delta = d_hat2 - d_hat, Q{q_tau}")
        lines += [f"const int32_t ob_dl = (int32_t)ob_dl64;",
                  f"const int32_t ob_sh = {sh_expr};   /* kappa delta = {out['kappa']:g} delta, Q{out['q_sh']} */"]
    out["head"] = lines
    return out


def observer_design(b: "Builder", cfg, k, qin: dict, q_tau: int, R1: Node, R2: Node, bb: Node, psi: Node,
                    psi_max: float, plan, polys: list, head: dict, H: Node | None = None) -> dict:
    """The torque-channel disturbance observer of host.controller.StatefulLaw in fixed point
    (and the tilt observer with law.tilt_observer_gain).

    State z (static in the C law), |z| <= zlim = D + L xdot_max (clamped). Per step:
        d_hat = clamp(z + L xdot, +-D)                        (Q_tau, observer_head)
        tau   = clip(-N/D_sw - d_hat, +-limit)
        z    <- clamp(z - T L (P + G (tau + d_hat)) / det, +-zlim)
    with P = c R1 - b R2, G = c/r + b (so that f1 + g1 u = (P + G u)/det) and 1/det a
    polynomial in psi (det = a c - m_p^2 l^2 cos^2 psi is in [a c - (m_p l)^2, a c]: no
    division). The tilt observer's z2, |z2| <= z2lim = D + L2 thetadot_max (clamped):
        z2   <- clamp(z2 + T L2 (Q - H (tau + d_hat2)) / det, +-z2lim)
    with Q = a R2 - b R1, H = a + b/r (f2 + g2 u = (Q - H u)/det). Every format below is the
    largest that holds its proven range; the C lines are emitted after the torque (``tail``)."""
    w = cfg.law
    L, D, T = w.observer_gain, w.observer_limit, cfg.rate.control_dt
    u_max = cfg.limits.torque + D
    cR1 = b.mul(R1, b.const(k.c), "obcR1")
    bR2 = b.mul(bb, R2, "obbR2")
    P = b.requant(b.sub(cR1, bR2, "obP0"), "obP", doc="c R1 - b R2 (observer)")
    G = b.requant(b.add(b.const(k.c / k.r), bb, "obG0"), "obG", doc="c/r + b (observer)")
    ac, m2 = k.a * k.c, k.mpl ** 2
    spec = approx.design_poly("inv_det", "1/det = 1/(a c - (m_p l cos psi)^2)",
                              lambda p: 1.0 / (ac - m2 * np.cos(p) ** 2), -psi_max, psi_max, "even", plan.poly)
    polys.append(spec)
    idet = b.requant(b.poly(spec, psi, "idet0", "1/det"), "idet", doc="1/det (observer)")
    idet_max = max(abs(idet.lo), abs(idet.hi)) + idet.err

    def update(var: str, zq: int, zlim_raw: int, gain: float, A: Node, Gn: Node, sign_g: str, d_var: str,
               sign_z: str, tag: str) -> tuple[list[str], dict]:
        """z <- clamp(z sign_z T gain (A sign_g Gn (tau + d)) / det): lines and formats."""
        acc_max = max(abs(A.lo), abs(A.hi)) + A.err + (max(abs(Gn.lo), abs(Gn.hi)) + Gn.err) * u_max
        q_acc = fit_q(acc_max)
        xm_max = acc_max * idet_max
        q_xm = fit_q(xm_max)
        TG = T * gain
        q_tl = min(fit_q(TG, cap=62), 62 - 31)          # TG_raw * xm stays within int64 with margin
        while TG * 2.0 ** q_tl >= 2.0 ** 31:
            q_tl -= 1
        tl_raw = int(round(TG * 2.0 ** q_tl))
        s_acc_g = Gn.q + q_tau - q_acc
        s_xm = q_acc + idet.q - q_xm
        s_dz = q_xm + q_tl - zq
        for name, sh in ((f"{tag} G u", s_acc_g), (f"{tag} acc / det", s_xm), (f"{tag} T L xm", s_dz)):
            if not 1 <= sh <= 62:
                raise ValueError(f"observer: shift of {name} is {sh}, outside 1..62")
        lines = [
            "{",
            f"    const int64_t {tag}_u = (int64_t)out->tau + {d_var};   /* tau + d, Q{q_tau}, |.| <= {u_max:g} N m */",
            f"    const int64_t {tag}_acc = {_align64(A.name, A.q, q_acc)} {sign_g} ({_rshift(f'(int64_t){Gn.name} * {tag}_u', s_acc_g)});"
            f"   /* Q{q_acc}, |.| <= {acc_max:.4g} */",
            f"    const int64_t {tag}_xm = {_rshift(f'{tag}_acc * (int64_t){idet.name}', s_xm)};   /* model acceleration, Q{q_xm} */",
            f"    int64_t {tag}_z = (int64_t){var} {sign_z} ({_rshift(f'{tag}_xm * (int64_t){c_int(tl_raw)}', s_dz)});   /* T L = {TG:g}: Q{q_tl} */",
            f"    if ({tag}_z > {zlim_raw}) {{", f"        {tag}_z = {zlim_raw};", f"    }} else if ({tag}_z < -{zlim_raw}) {{",
            f"        {tag}_z = -{zlim_raw};", "    }",
            f"    {var} = (int32_t){tag}_z;",
            "}",
        ]
        return lines, {"q_acc": q_acc, "q_xm": q_xm, "q_tl": q_tl, "acc_max": acc_max, "xm_max": xm_max}

    tail_post, fm = update("uprise_obs_z", head["q_z"], head["zlim_raw"], L, P, G, "+", "ob_d", "-", "ob")
    out = {k_: v for k_, v in head.items() if k_ != "head"}
    out.update(fm)
    if head["tilt"]:
        aR2 = b.mul(R2, b.const(k.a), "obaR2")
        bR1 = b.mul(bb, R1, "obbR1")
        Qn = b.requant(b.sub(aR2, bR1, "obQ0"), "obQ", doc="a R2 - b R1 (tilt observer)")
        Hn = b.requant(H, "obHq", doc="a + b/r (tilt observer)")
        t2, fm2 = update("uprise_obs_z2", head["q_z2"], head["z2lim_raw"], w.tilt_observer_gain, Qn, Hn, "-",
                         "ob_d2", "+", "ob2")
        tail_post += t2
        out.update({f"tilt_{k_}": v for k_, v in fm2.items()})
    out.update({"head": head["head"], "tail_post": tail_post, "det_poly_err": spec.approx_err})
    return out


# ---- float32 variants of the table helpers (same segmentation, float tables) -----------

@dataclass
class FloatPowSpec:
    name: str
    gamma: float
    gamma_text: str
    seg_bits: int
    degree: int
    coef: list[list[float]]
    e_min: int             # binary exponents below -> 0 (gamma > 0) / clamped (gamma < 0 floored)
    e_max: int
    texp: list[float]      # 2^(E gamma) for E in e_min..e_max
    zero_is_zero: bool


def _float_pow_spec(name: str, gam: float, text: str, lo: float, hi: float) -> FloatPowSpec:
    seg_bits, degree = 4, 3
    n = 1 << seg_bits
    coef = [list(approx.cheb_poly(lambda z, a=1 + i / n: (a + z) ** gam, 0.0, 1.0 / n, degree)) for i in range(n)]
    e_max = math.floor(math.log2(hi)) + 1
    if lo > 0:
        e_min = math.floor(math.log2(lo)) - 1
    else:
        # below 2^e_min the value |e|^gam is < 2^-30: returned as 0
        e_min = -int(math.ceil(30 / gam)) - 1
    texp = [2.0 ** (e * gam) for e in range(e_min, e_max + 1)]
    return FloatPowSpec(name, gam, text, seg_bits, degree, coef, e_min, e_max, texp, gam > 0)


@dataclass
class FloatTanhSpec:
    w: int
    degree: int
    nseg: int
    coef: list[list[float]]
    sat: float


def _float_tanh_spec(smax: float) -> FloatTanhSpec:
    w, degree = 4, 3
    h = 2.0 ** -w
    s_sat = math.atanh(1.0 - 2.0 ** -24)
    nseg = int(math.ceil(s_sat / h))
    coef = [list(approx.cheb_poly(lambda z, a=i * h: np.tanh(a + z), 0.0, h, degree)) for i in range(nseg)]
    return FloatTanhSpec(w, degree, nseg, coef, nseg * h)
