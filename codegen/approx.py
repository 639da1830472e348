"""Function approximations for the generated law, with their worst-case errors.

Every decision about an approximation (degree, segment count, coefficient formats) is made
here; the C templates only lay the chosen numbers out. Polynomials are Chebyshev
interpolants (near-minimax), converted to monomials, quantised, and their error measured
densely against numpy in float64 (``poly_error``). The table-driven helpers (|e|^gamma,
tanh, 1/D) have bit-exact integer models here (``PowSpec.eval`` etc.): the stated error is
the maximum over a dense sweep of that model, and the tests check the C against numpy.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

INT32_MAX = (1 << 31) - 1
MARGIN = 64            # LSBs of head room kept below INT32_MAX by every format choice


def fit_q(mag: float, cap: int = 60) -> int:
    """Largest fraction-bit count with mag * 2^q + MARGIN <= INT32_MAX (mag >= 0)."""
    if mag <= 0:
        return cap
    q = math.floor(math.log2((INT32_MAX - MARGIN) / mag))
    while mag * 2.0 ** q + MARGIN > INT32_MAX:
        q -= 1
    return min(q, cap)


def cheb_poly(f, lo: float, hi: float, deg: int, parity: str | None = None) -> np.ndarray:
    """Monomial coefficients (low to high, in x) of the Chebyshev interpolant of f on [lo, hi]."""
    n = deg + 1
    k = np.arange(n)
    t = np.cos(np.pi * (k + 0.5) / n)
    mid, half = (hi + lo) / 2, (hi - lo) / 2
    xs = mid + half * t
    c = np.polynomial.chebyshev.chebfit(t, f(xs), deg)
    # Convert chebyshev in t = (x - mid)/half to monomials in x.
    p_t = np.polynomial.chebyshev.cheb2poly(c)
    poly = np.polynomial.Polynomial(p_t, domain=[lo, hi], window=[-1, 1]).convert()
    coef = np.array(poly.coef, dtype=float)
    coef = np.pad(coef, (0, n - len(coef)))
    if parity == "odd":
        coef[0::2] = 0.0
    elif parity == "even":
        coef[1::2] = 0.0
    return coef


def poly_eval(coef, x):
    y = np.zeros_like(np.asarray(x, dtype=float))
    for c in coef[::-1]:
        y = y * x + c
    return y


@dataclass(frozen=True)
class PolySpec:
    """An odd or even polynomial in x (Horner in x^2), used through the fixed-point IR."""

    name: str
    what: str            # text for the docs, e.g. "sin(psi)"
    lo: float
    hi: float
    parity: str          # "odd" | "even"
    coef: tuple[float, ...]  # coefficients of x^0, x^1, ... (zeros for the other parity)
    approx_err: float    # max |poly - f| over [lo, hi], float64, dense
    f_lo: float
    f_hi: float

    @property
    def degree(self) -> int:
        return len(self.coef) - 1

    @property
    def terms(self) -> tuple[float, ...]:
        """Coefficients of (x^2)^k (odd: times x)."""
        start = 1 if self.parity == "odd" else 0
        return tuple(self.coef[start::2])


def design_poly(name: str, what: str, f, lo: float, hi: float, parity: str, target: float,
                max_deg: int = 21, d2: float | None = None) -> PolySpec:
    """Smallest-degree odd/even Chebyshev polynomial with max error <= target.

    The error is the maximum over 200001 equispaced points plus the interpolation remainder
    h^2/8 max|e''| between them (e = p - f, |e''| <= sum |c_k| k (k-1) M^(k-2) + max|f''|;
    d2 = max|f''| if known, else 1.5 x its dense maximum)."""
    xs = np.linspace(lo, hi, 200001)
    h = xs[1] - xs[0]
    fx = f(xs)
    if d2 is None:
        d2 = 1.5 * float(np.max(np.abs(np.diff(fx, 2)))) / h ** 2
    m = max(abs(lo), abs(hi))
    start = 1 if parity == "odd" else 0
    for deg in range(start + 2, max_deg + 1, 2):
        coef = cheb_poly(f, lo, hi, deg, parity)
        p2 = sum(abs(c) * k * (k - 1) * m ** (k - 2) for k, c in enumerate(coef) if k >= 2)
        err = float(np.max(np.abs(poly_eval(coef, xs) - fx))) + h * h / 8 * (p2 + d2)
        if err <= target:
            fl, fh = float(fx.min()), float(fx.max())
            return PolySpec(name, what, lo, hi, parity, tuple(float(c) for c in coef), err, fl, fh)
    raise ValueError(f"{what}: no polynomial up to degree {max_deg} reaches {target:g}")


def _rshift_round(p, s):
    """Round-to-nearest (ties up) arithmetic right shift on numpy int64: the C uq_mul."""
    if s <= 0:
        return p * (1 << -s)
    return (p + (1 << (s - 1))) >> s


def _horner_shift(p, s):
    """The C Horner step: floor(p / 2^32) (uq_mul_hi) at s = 32, else round to nearest."""
    return p >> 32 if s == 32 else _rshift_round(p, s)


def _rshift_round_pos(p, s):
    """Round-half-up right shift (operand known >= 0)."""
    return (p + (1 << (s - 1))) >> s


# ----------------------------------------------------------------------------------------
# |u|^gamma: normalise by the leading one, segmented polynomial for the mantissa, a table
# of 2^(E gamma) per exponent.

@dataclass
class PowSpec:
    name: str
    gamma: float
    gamma_text: str
    q_in: int
    raw_min: int          # smallest positive input raw value that can reach it (>= 1)
    raw_max: int
    q_out: int
    seg_bits: int         # 2^seg_bits segments of [1, 2)
    degree: int
    q_c: int              # common format of the Horner coefficients/partial sums
    coef: list[list[int]] = field(default_factory=list)   # [segment][power] raw, Q q_c
    p_min: int = 0
    p_max: int = 0
    tmant: list[int] = field(default_factory=list)         # 2^((p-q_in) gamma) in Q(q_out + 32 - q_c)
    approx_err: float = 0.0        # max abs error of the integer model vs float64 (dense)
    rel_err: float = 0.0
    zero_is_zero: bool = True      # gamma > 0: 0^gamma = 0

    @property
    def z_shift(self) -> int:
        """z is kept in Q(30 + z_shift): Q32 when it fits, so each Horner step is one smull."""
        return min(2, self.seg_bits)

    def eval(self, u: np.ndarray) -> np.ndarray:
        """Bit-exact model of the generated C (u: int64 array of raw inputs)."""
        u = np.asarray(u, dtype=np.int64)
        out = np.zeros_like(u)
        nz = u > 0
        v = u[nz]
        p = np.floor(np.log2(v.astype(np.float64))).astype(np.int64)
        # exact msb: fix float rounding near powers of two
        p = np.where((np.int64(1) << p) > v, p - 1, p)
        p = np.where((np.int64(1) << (p + 1)) <= v, p + 1, p)
        m = (v << (30 - p))                       # Q30 in [2^30, 2^31)
        seg = (m >> (30 - self.seg_bits)) & ((1 << self.seg_bits) - 1)
        z = (m - (np.int64(1) << 30) - (seg << (30 - self.seg_bits))) << self.z_shift
        coef = np.array(self.coef, dtype=np.int64)
        y = coef[seg, self.degree]
        for k in range(self.degree - 1, -1, -1):
            y = coef[seg, k] + _horner_shift(z * y, 30 + self.z_shift)
        pc = np.clip(p, self.p_min, self.p_max) - self.p_min
        tm = np.array(self.tmant, dtype=np.int64)[pc]
        out[nz] = (y * tm) >> 32            # the high word of smull: no variable 64-bit shift
        return out
        return out


@functools.lru_cache(maxsize=256)      # pure; the synthesis asks for the same tables many times
def design_pow(name: str, gamma: float, gamma_text: str, q_in: int, raw_min: int, raw_max: int,
               rel_target: float = 2.0 ** -24) -> PowSpec:
    """|u|^gamma for raw u in [raw_min, raw_max] (Q q_in), 0 for u = 0 when gamma > 0."""
    assert raw_min >= 1 and raw_max >= raw_min
    fmax = max((raw_min / 2.0 ** q_in) ** gamma, (raw_max / 2.0 ** q_in) ** gamma)
    best = None
    for degree in range(1, 8):
        for seg_bits in range(0, 7):
            n = 1 << seg_bits
            errs = []
            for i in range(n):
                a = 1 + i / n
                coef = cheb_poly(lambda z: (a + z) ** gamma, 0.0, 1.0 / n, degree)
                zs = np.linspace(0, 1.0 / n, 801)
                errs.append(np.max(np.abs(poly_eval(coef, zs) - (a + zs) ** gamma) / (a + zs) ** gamma))
            if max(errs) <= rel_target / 4:
                best = (degree, seg_bits)
                break
        if best:
            break
    if best is None:
        raise ValueError(f"{name}: no segmented polynomial reaches {rel_target:g}")
    degree, seg_bits = best
    n = 1 << seg_bits
    fl = [cheb_poly(lambda z, a=1 + i / n: (a + z) ** gamma, 0.0, 1.0 / n, degree) for i in range(n)]
    # Horner partial sums are bounded by sum |c_k| z^k <= max over the segment (+ slack).
    mags = [sum(abs(c) * (1.0 / n) ** k for k, c in enumerate(cs)) for cs in fl]
    q_c = fit_q(max(mags + [float(np.max(np.abs(np.array(fl))))]) * 1.01, cap=30)
    coef = [[int(round(c * 2.0 ** q_c)) for c in cs] for cs in fl]
    coef[0][0] = 1 << q_c       # (1 + 0)^gamma = 1 exactly: powers of two are exact
    p_min = raw_min.bit_length() - 1
    p_max = raw_max.bit_length() - 1
    # result = (mantissa(Q q_c) * T[p]) >> 32 with T[p] = 2^((p - q_in) gamma) in Q(q_out + 32 - q_c):
    # one smull high word. q_out is the finest format whose largest table entry fits int32.
    tmax = max(2.0 ** ((p - q_in) * gamma) for p in (p_min, p_max))
    q_out = min(fit_q(fmax * (1 + 1e-6), cap=60), math.floor(math.log2((INT32_MAX - MARGIN) / tmax)) - 32 + q_c)
    tmant = [int(round(2.0 ** ((p - q_in) * gamma) * 2.0 ** (q_out + 32 - q_c))) for p in range(p_min, p_max + 1)]
    spec = PowSpec(name, gamma, gamma_text, q_in, raw_min, raw_max, q_out, seg_bits, degree, q_c,
                   coef, p_min, p_max, tmant, zero_is_zero=gamma > 0)
    # Dense sweep: every exponent, 4096 mantissas each + both ends of the range.
    us = []
    for p in range(p_min, p_max + 1):
        lo, hi = max(1 << p, raw_min), min((1 << (p + 1)) - 1, raw_max)
        us.append(np.unique(np.linspace(lo, hi, min(4097, hi - lo + 1)).astype(np.int64)))
    u = np.concatenate(us)
    got = spec.eval(u) / 2.0 ** q_out
    want = (u / 2.0 ** q_in) ** gamma
    err = np.abs(got - want)
    spec.approx_err = float(err.max()) + 2.0 ** -q_out      # + 1 LSB for unsampled points
    spec.rel_err = float(np.max(err / want))
    return spec


# ----------------------------------------------------------------------------------------
# tanh: |S| in uniform segments of width 2^-w up to a saturation point, local polynomials.

@dataclass
class TanhSpec:
    name: str
    q_in: int
    q_out: int
    w: int                # segment width 2^-w (real units)
    degree: int
    nseg: int
    q_c: int
    coef: list[list[int]] = field(default_factory=list)
    sat_raw: int = 0      # |S| raw >= sat_raw -> +-1
    approx_err: float = 0.0

    @property
    def seg_shift(self) -> int:
        return self.q_in - self.w

    @property
    def z_shift(self) -> int:
        """z < 2^-w is kept in Q32 (one smull per Horner step) when w >= 2."""
        return 32 - self.q_in if self.w >= 2 and self.q_in <= 32 else 0

    def eval(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.int64)
        a = np.abs(s)
        one = np.int64(1) << self.q_out
        sat = a >= self.sat_raw
        ac = np.where(sat, 0, a)
        seg = ac >> self.seg_shift
        z = (ac - (seg << self.seg_shift)) << self.z_shift
        coef = np.array(self.coef, dtype=np.int64)
        y = coef[seg, self.degree]
        for k in range(self.degree - 1, -1, -1):
            y = coef[seg, k] + _horner_shift(z * y, self.q_in + self.z_shift)
        y = np.where(sat, one, y)
        return np.where(s < 0, -y, y)


@functools.lru_cache(maxsize=256)
def design_tanh(q_in: int, in_max: float, target: float = 2.0 ** -20, max_seg: int = 128) -> TanhSpec:
    s_sat = math.atanh(1.0 - target / 4)
    for degree in range(1, 7):
        for w in range(0, 7):
            if w > q_in:
                break
            h = 2.0 ** -w
            nseg = int(math.ceil(s_sat / h))
            if nseg > max_seg:
                break
            ok = True
            for i in range(nseg):
                cs = cheb_poly(lambda z, a=i * h: np.tanh(a + z), 0.0, h, degree)
                zs = np.linspace(0, h, 401)
                if np.max(np.abs(poly_eval(cs, zs) - np.tanh(i * h + zs))) > target / 4:
                    ok = False
                    break
            if ok:
                fl = [cheb_poly(lambda z, a=i * h: np.tanh(a + z), 0.0, h, degree) for i in range(nseg)]
                mags = [sum(abs(c) * h ** k for k, c in enumerate(cs)) for cs in fl]
                q_c = min(30, fit_q(max(mags + [float(np.max(np.abs(np.array(fl))))]) * 1.01, cap=30))
                coef = [[int(round(c * 2.0 ** q_c)) for c in cs] for cs in fl]
                coef[0][0] = 0          # tanh(0) = 0 exactly: the helper is then exactly odd
                sat_raw = nseg << (q_in - w)
                q_out = q_c          # the output shares the coefficients' format (|tanh| <= 1 fits)
                spec = TanhSpec("tanh", q_in, q_out, w, degree, nseg, q_c, coef, sat_raw)
                top = min(int(in_max * 2 ** q_in), sat_raw + (1 << q_in))
                s = np.unique(np.concatenate([np.linspace(0, top, 400001).astype(np.int64),
                                              np.arange(nseg + 1) << (q_in - w)]))
                got = spec.eval(s) / 2.0 ** q_out
                spec.approx_err = float(np.max(np.abs(got - np.tanh(s / 2.0 ** q_in)))) + 2.0 ** -q_out
                return spec
    raise ValueError("tanh: no segmented polynomial reaches the target")


# ----------------------------------------------------------------------------------------
# 1/D for D in a proven positive range: 32-bit unsigned division of a 16-bit-ish divisor for
# the first estimate, one Newton-Raphson step y (2 - D y) in 64-bit products.

@dataclass
class RecipSpec:
    name: str
    q_in: int
    q_out: int
    raw_min: int
    raw_max: int
    t: int                # divisor shift: d16 = D >> t
    num_shift: int        # y0 = (2^31 / d16) << num_shift  (or >> -num_shift)
    q_two: int            # format of the product D*y (2 is 2 << q_two)
    approx_err: float = 0.0   # relative
    newton: bool = True       # False: y0 alone (relative error ~1e-4, for loose budgets)

    def eval(self, d: np.ndarray) -> np.ndarray:
        d = np.asarray(d, dtype=np.int64)
        if not self.newton:
            # divisor rounded, dividend 2^32 - 1: ~2 bits better than the Newton seed
            d16 = (d + (np.int64(1) << (self.t - 1))) >> self.t if self.t > 0 else d
            y0 = np.int64(0xFFFFFFFF) // d16
            return y0 << self.num_shift if self.num_shift >= 0 else y0 >> -self.num_shift
        d16 = d >> self.t
        y0 = (np.int64(1) << 31) // d16
        y0 = y0 << self.num_shift if self.num_shift >= 0 else y0 >> -self.num_shift
        # e = D*y0 in Q q_two
        sh = self.q_in + self.q_out - self.q_two
        e = _rshift_round_pos(d * y0, sh)
        two = np.int64(2) << self.q_two
        y1 = _rshift_round(y0 * (two - e), self.q_two)
        return y1


@functools.lru_cache(maxsize=256)
def design_recip(q_in: int, raw_min: int, raw_max: int, newton: bool = True) -> RecipSpec:
    vmax = 2.0 ** q_in / raw_min
    q_out = fit_q(vmax * 1.001, cap=60)
    q_two = 29            # D*y ~ 1, 2 - D*y in [~0.9, ~1.1]: Q29 has room
    d = np.unique(np.concatenate([np.linspace(raw_min, raw_max, 200001).astype(np.int64),
                                  np.array([raw_min, raw_max], dtype=np.int64)]))
    want = 2.0 ** q_in / d
    best = None
    # Newton: y0 = 2^31 / (d >> t), d >> t ~ 16 bits, then shifted by q_out + q_in - t - 31.
    # Without: y0 = (2^32 - 1) / round(d / 2^t), t chosen (14..18 bits of divisor) for the
    # smallest measured error.
    bits = [16] if newton else [14, 15, 16, 17, 18]
    for b in bits:
        t = max(0 if newton else 1, raw_max.bit_length() - b)
        num_shift = q_out + q_in - t - (31 if newton else 32)
        spec = RecipSpec("recip", q_in, q_out, raw_min, raw_max, t, num_shift, q_two, newton=newton)
        y = spec.eval(d)
        if int(y.max()) > INT32_MAX:
            continue
        got = y / 2.0 ** q_out
        spec.approx_err = float(np.max(np.abs(got - want) / want)) + 2.0 ** -q_out / float(want.min())
        if best is None or spec.approx_err < best.approx_err:
            best = spec
    spec = best
    if spec is None or spec.approx_err > (2.0 ** -24 if newton else 2.0 ** -10):
        raise ValueError("recip: relative error too large")
    return spec
