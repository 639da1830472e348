"""Error-budget-driven synthesis: the cheapest law whose proven torque error is <= E.

    codegen generate --tau-error E        (or [codegen] tau_error = E in the configuration)

The knobs (codegen.numeric.Plan) each have a ladder of levels from cheap to precise:
polynomial targets (sin/cos, theta_d), the |e|^gamma tables' relative target, tanh's target,
the Newton step of 1/|D|, truncating or rounding products, and how many bits a result may
give up so that a product is the high word of smull. A greedy descent starts from the
cheapest plan and, while the proven bound (codegen.proof) exceeds E, takes the single-knob
step with the best bound decrease per estimated instruction; the result is then proven
with the full subdivision. The cost is a static estimate of Cortex-M3 instructions per
step (``estimate``), calibrated against codegen/bench.py's unicorn counts (python -m
codegen.pareto prints both), plus 0.002 per byte of tables (flash as the secondary cost).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, replace

from codegen.numeric import Design, Plan, build_law

LADDERS = {
    "poly": [2.0 ** -10, 2.0 ** -13, 2.0 ** -16, 2.0 ** -19, 2.0 ** -22],
    "theta_d": [2.0 ** -14, 2.0 ** -17, 2.0 ** -20, 2.0 ** -23, 2.0 ** -25, 2.0 ** -28],
    "pow_rel": [2.0 ** -8, 2.0 ** -12, 2.0 ** -16, 2.0 ** -20, 2.0 ** -24],
    "tanh": [2.0 ** -8, 2.0 ** -11, 2.0 ** -14, 2.0 ** -17, 2.0 ** -20],
    "newton": [False, True],
    "trunc": [True, False],
    "slack": [8, 4, 2, 0],
}
SEARCH_BOXES = 60

# Cortex-M3 instructions (arm-none-eabi-gcc 12.2 -O2): least squares on unicorn counts of
# 24 plans (the default, its rounding variant and 22 random ladder levels; 40 random states
# each), features with a negative weight dropped (the shifts: collinear with the products),
# tanh's degree weight set by hand (2.5: it was collinear too). Residual within +-12
# instructions (3.7 %) on those plans; python -m codegen.pareto prints the estimate beside
# the measured count.
W = {"base": 175.35, "mul_hi": 1.97, "mul_round": 6.40, "mul_t": 3.28, "pow_deg": 3.99, "tanh_deg": 2.5,
     "newton": 16.28}


def features(d: Design) -> dict[str, float]:
    text = " ".join(s.expr for s in d.stmts)
    f = {k: 0.0 for k in W}
    f["base"] = 1.0
    f["mul_hi"] = len(re.findall(r"uq_mul_hi\(", text))
    f["mul_round"] = len(re.findall(r"uq_mul(_s)?\(", text))
    f["mul_t"] = len(re.findall(r"uq_mul_t\(", text))
    f["pow_deg"] = sum(p.degree for p in d.pows)
    if d.tanh is not None:
        f["tanh_deg"] = float(d.tanh.degree)
    if d.recip is not None:
        f["newton"] = float(d.recip.newton)
    return f


def estimate(d: Design) -> float:
    """Static estimate of the Cortex-M3 instructions of one uprise_law_step."""
    f = features(d)
    return sum(W[k] * v for k, v in f.items())


def table_bytes(d: Design) -> int:
    """Flash of the helpers' tables (|e|^gamma coefficients and exponent tables, tanh)."""
    n = sum(4 * ((1 << p.seg_bits) * (p.degree + 1) + len(p.tmant)) for p in d.pows)
    if d.tanh is not None:
        n += 4 * d.tanh.nseg * (d.tanh.degree + 1)
    return n


FLASH_WEIGHT = 0.002     # flash is secondary: 500 bytes of tables weigh as one instruction


def cost(d: Design) -> float:
    return estimate(d) + FLASH_WEIGHT * table_bytes(d)


@dataclass
class Choice:
    plan: Plan
    design: Design
    bound: float           # proven (subdivision), N m
    cost: float            # estimated M3 instructions
    steps: list[str]


def _eval(cfg, plan: Plan, rounding: str, boxes: int) -> tuple[Design, float, float]:
    from codegen.proof import prove

    d = build_law(cfg, "fixed", rounding, plan)
    return d, prove(d, boxes).bound, cost(d)


_CACHE: dict[tuple, Choice] = {}


def synthesize(cfg, tau_error: float, rounding: str = "nearest") -> Choice:
    """The cheapest plan found whose proven bound is <= tau_error (ValueError if none).
    Deterministic, so memoised per process on (configuration content, budget, rounding)."""
    if not tau_error > 0:
        raise ValueError(f"tau_error must be positive, got {tau_error!r}")
    from host.config import Codegen

    key = (cfg.replace(codegen=Codegen()).digest(), float(tau_error), rounding)
    if key not in _CACHE:
        _CACHE[key] = _synthesize(cfg, tau_error, rounding)
    return _CACHE[key]


def _synthesize(cfg, tau_error: float, rounding: str) -> Choice:
    level = {k: 0 for k in LADDERS}

    def plan_of(lv):
        return Plan(**{k: LADDERS[k][i] for k, i in lv.items()})

    # the most precise plan first: an unreachable budget is one evaluation, not a full descent
    top = {k: len(v) - 1 for k, v in LADDERS.items()}
    _d, tb, _c = _eval(cfg, plan_of(top), rounding, SEARCH_BOXES)
    if tb > tau_error:
        raise ValueError(f"no plan reaches a proven torque error of {tau_error:g} N m (best {tb:.3g} N m)")
    d, bound, cost = _eval(cfg, plan_of(level), rounding, SEARCH_BOXES)
    steps = [f"start: bound {bound:.2e}, ~{cost:.0f} instr"]
    while bound > tau_error:
        best = None
        for k in LADDERS:
            # the next level of k that changes the bound (a plateau: the same degree twice)
            for i in range(level[k] + 1, len(LADDERS[k])):
                lv = dict(level, **{k: i})
                try:
                    dk, bk, ck = _eval(cfg, plan_of(lv), rounding, SEARCH_BOXES)
                except ValueError:
                    break
                if bk < bound * (1 - 1e-6):
                    gain = (bound - bk) / max(ck - cost, 1.0)
                    if best is None or gain > best[0]:
                        best = (gain, k, lv, dk, bk, ck)
                    break
        if best is None:
            raise ValueError(f"no plan reaches a proven torque error of {tau_error:g} N m "
                             f"(best {bound:.3g} N m)")
        _g, k, level, d, bound, cost = best
        steps.append(f"{k} -> {LADDERS[k][level[k]]:g}: bound {bound:.2e}, ~{cost:.0f} instr")
    plan = plan_of(level)
    # drop knobs tightened early that the final plan no longer needs (cheapest first)
    for k in LADDERS:
        while level[k] > 0:
            lv = dict(level, **{k: level[k] - 1})
            try:
                dk, bk, ck = _eval(cfg, plan_of(lv), rounding, SEARCH_BOXES)
            except ValueError:
                break
            if bk > tau_error or ck > cost:
                break
            level, d, bound, cost = lv, dk, bk, ck
            steps.append(f"{k} back to {LADDERS[k][level[k]]:g}: bound {bound:.2e}, ~{cost:.0f} instr")
        plan = plan_of(level)
    from codegen.proof import FINAL_BOXES, prove

    final = prove(d, FINAL_BOXES).bound
    return Choice(plan, d, min(final, bound), cost, steps)


def default_plan() -> Plan:
    return Plan()


__all__ = ["Choice", "LADDERS", "estimate", "features", "synthesize", "default_plan", "replace"]
