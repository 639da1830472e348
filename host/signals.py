"""The law's signal contract: one table, read by every side.

Each input and the output of the control law, in ``uprise_law_in_t`` order, with its unit,
the configuration bound that sizes its Q format, and what it means. Everything that
lists the law's signals is derived from ``INPUTS`` / ``OUTPUT``: the C struct and its
comments (codegen templates), the cffi declarations and batch glue (codegen.claw), the
wire formats (codegen.numeric.wire_formats), the harness's codec and compiled engine
(hil.codec, hil.engine), the message schema's checks (codegen.proto) and the docs' tables
(``codegen signals`` prints the Markdown table of docs/interfaces.md).

The quantiser is here too, the one function that turns a physical value into the law's raw
int32: round half away from zero (C ``lround``), saturate to +-INT32_MAX. INT32_MIN is kept
out of reach on purpose: the law reads it as "no value" (flag REJECTED), so only a sender
that means it (a fault injection of a non-finite sensor) puts it on the wire.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from host.errors import UserError

INT32_MAX = (1 << 31) - 1
NO_VALUE = -(1 << 31)   # INT32_MIN on the wire: the law rejects it (UPRISE_FLAG_REJECTED)


@dataclass(frozen=True)
class Signal:
    name: str        # C field, Python key, trace column
    unit: str
    bound: str       # "envelope.<field>" or "limits.<field>": |value| <= that bound in the declared envelope
    doc: str

    def limit(self, cfg) -> float:
        """The configuration's bound on |value| (its Q format holds twice that)."""
        section, field = self.bound.split(".")
        return float(getattr(getattr(cfg, section), field))


INPUTS: tuple[Signal, ...] = (
    Signal("x", "m", "envelope.x", "wheel position along the slope"),
    Signal("xdot", "m/s", "envelope.xdot", "wheel velocity"),
    Signal("theta", "rad", "envelope.theta", "measured body tilt from the true vertical (with sensor noise)"),
    Signal("thetadot", "rad/s", "envelope.thetadot", "body tilt rate"),
    Signal("x_d", "m", "envelope.x", "position set-point"),
    Signal("xdot_d", "m/s", "envelope.xdot", "velocity set-point"),
    Signal("xddot_d", "m/s^2", "envelope.xddot_d", "acceleration set-point"),
    Signal("phi", "rad", "envelope.phi", "slope angle under the robot, positive uphill"),
    Signal("phi_ahead", "rad", "envelope.phi", "slope angle at x + law.preview * xdot_d, the slope the robot is "
           "about to reach; equals phi when the law has no preview"),
)
OUTPUT = Signal("tau", "N*m", "limits.torque", "wheel torque command, saturated to the limit")

#: The law's output flags (uprise_law_out_t.flags, UPRISE_FLAG_<NAME>): bit value, meaning.
FLAGS: dict[str, tuple[int, str]] = {
    "SATURATED": (1 << 0, "torque clipped to the configured limit"),
    "ENVELOPE": (1 << 1, "an input is outside the declared envelope: tau = 0"),
    "REJECTED": (1 << 2, "an input is INT32_MIN, the wire's \"no value\": tau = 0"),
    "OVERFLOW": (1 << 3, "an internal saturating operation clipped"),
}
#: Flags that only a stateful law (law.observer_gain > 0, docs/robust-law.md) defines and sets.
STATEFUL_FLAGS: dict[str, tuple[int, str]] = {
    "FRESH": (1 << 4, "the observer started afresh at this step (after a reset)"),
}
FLAG = {name: bit for name, (bit, _doc) in {**FLAGS, **STATEFUL_FLAGS}.items()}

NAMES: tuple[str, ...] = tuple(s.name for s in INPUTS)       # uprise_law_in_t order
ALL: tuple[Signal, ...] = (*INPUTS, OUTPUT)
BY_NAME: dict[str, Signal] = {s.name: s for s in ALL}


def quantize(values, q) -> np.ndarray:
    """Physical values -> raw int32: round(v 2^q) half away from zero, saturated to +-INT32_MAX.

    ``values`` and ``q`` broadcast (an (..., 9) array against the 9 input formats, or a
    scalar against one). NaN has no raw value: it is a UserError, never a silent number.
    """
    v = np.asarray(values, dtype=float)
    if np.isnan(v).any():
        raise UserError("cannot quantise NaN")
    s = v * np.exp2(np.asarray(q, dtype=float))
    r = np.sign(s) * np.floor(np.abs(s) + 0.5)
    return np.clip(r, -INT32_MAX, INT32_MAX).astype(np.int32)


def quantize_one(value: float, q: int) -> int:
    """``quantize`` for one Python float (no numpy round trip in per-step code)."""
    if math.isnan(value):
        raise UserError("cannot quantise NaN")
    v = value * (1 << q) if q >= 0 else value / (1 << -q)
    if v >= INT32_MAX:
        return INT32_MAX
    if v <= -INT32_MAX:
        return -INT32_MAX
    r = math.floor(abs(v) + 0.5)
    return int(r if v >= 0 else -r)


def dequantize(raw, q):
    """Raw int -> physical value (exact: a power-of-two scale)."""
    return np.asarray(raw, dtype=float) * np.exp2(-np.asarray(q, dtype=float))


def markdown_table(qformats: dict[str, int] | None = None) -> str:
    """The docs' signal table (with the Q formats of one configuration when given)."""
    head = "| # | signal | unit | bounded by | meaning |" + (" Q |" if qformats else "")
    rule = "| --- | --- | --- | --- | --- |" + (" --- |" if qformats else "")
    rows = []
    for i, s in enumerate(ALL):
        idx = str(i) if s is not OUTPUT else "out"
        q = f" Q{qformats[s.name]} |" if qformats else ""
        rows.append(f"| {idx} | `{s.name}` | {s.unit} | `{s.bound}` | {s.doc} |{q}")
    return "\n".join([head, rule, *rows])

