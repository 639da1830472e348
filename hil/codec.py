"""Python codec of the uprise messages, driven by the same schema as uprise_proto.h and the DBC.

Physical floats -> raw ints with the law's Q formats (host.signals.quantize_one: round half
away from zero, like C ``lround``, saturated to +-INT32_MAX), and raw ints <-> frames (8 bytes
classic; STATE_FD is one 48-byte CAN FD frame). The
harness feeds the dequantised values to the float reference so both see the same inputs.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterable, Mapping

from codegen.proto import Message, Schema, check_qformats, load_schema
from host import signals
from host.errors import UserError
from host.signals import quantize_one

#: The law's inputs in uprise_law_in_t order (the signal contract, host/signals.py).
LAW_INPUTS = signals.NAMES
#: The four request parts, then COMMIT: the order the harness sends one step.
REQUEST_MESSAGES = ("STATE_X", "STATE_TH", "REF_X", "REF_A", "COMMIT")
#: The CAN FD request: one frame carrying the whole step (the four parts + COMMIT).
REQUEST_MESSAGE_FD = "STATE_FD"
#: The law's one quantiser (half away from zero, saturated to +-INT32_MAX).
quantise = quantize_one


@dataclass(frozen=True)
class Torque:
    seq: int
    flags: int
    fault: int
    tau: int  # raw, Q_tau


@dataclass(frozen=True)
class Status:
    fault: int
    mode: int
    last_seq: int
    rx_frames: int
    bad_frames: int


class Codec:
    """Pack/unpack every schema message; quantise with the given Q formats."""

    def __init__(self, qformats: Mapping[str, int], schema: Schema | None = None):
        self.schema = schema or load_schema()
        self.qformats = check_qformats(self.schema, qformats)
        self._by_id = {m.id: m for m in self.schema.messages}
        self._structs = {m.id: [(s, struct.Struct("<" + s.struct_code)) for s in m.signals]
                         for m in self.schema.messages}
        self.ids = {m.name: m.id for m in self.schema.messages}

    def fault(self, name: str) -> int:
        """The code of fault ``name`` (the schema's enum.fault)."""
        try:
            return self.schema.enums["fault"][name]
        except KeyError:
            raise UserError(f"unknown fault {name!r}") from None

    # -- scaling ------------------------------------------------------------------
    def quantise(self, key: str, phys: float) -> int:
        try:
            return quantise(float(phys), self.qformats[key])
        except UserError:
            raise UserError(f"cannot quantise {key}={phys!r}") from None

    def dequantise(self, key: str, raw: int) -> float:
        return raw / float(1 << self.qformats[key])

    def quantise_inputs(self, phys: Mapping[str, float] | object) -> dict[str, int]:
        """Raw law inputs from a mapping or an object with attributes (host.sim.Observation)."""
        get = phys.__getitem__ if isinstance(phys, Mapping) else (lambda k: getattr(phys, k))
        return {k: self.quantise(k, get(k)) for k in LAW_INPUTS}

    def dequantise_inputs(self, raw: Mapping[str, int]) -> dict[str, float]:
        return {k: self.dequantise(k, raw[k]) for k in LAW_INPUTS}

    # -- frames -------------------------------------------------------------------
    def message(self, name_or_id: str | int) -> Message:
        if isinstance(name_or_id, int):
            m = self._by_id.get(name_or_id)
            if m is None:
                raise UserError(f"unknown message id 0x{name_or_id:03x}")
            return m
        return self.schema.by_name(name_or_id)

    def pack(self, name_or_id: str | int, values: Mapping[str, int] | None = None, **kw: int) -> bytes:
        """Raw signal values -> frame bytes (reserved bytes 0); every signal must be given."""
        m = self.message(name_or_id)
        vals = dict(values or {}, **kw)
        buf = bytearray(m.length)
        for sig, st in self._structs[m.id]:
            if sig.name not in vals:
                raise UserError(f"{m.name}: missing signal {sig.name}")
            v = vals.pop(sig.name)
            if isinstance(v, bool) or not isinstance(v, int) or not sig.raw_min <= v <= sig.raw_max:
                raise UserError(f"{m.name}.{sig.name}: raw value {v!r} outside {sig.ctype}")
            st.pack_into(buf, sig.offset, v)
        if vals:
            raise UserError(f"{m.name}: unknown signal(s) {sorted(vals)}")
        return bytes(buf)

    def unpack(self, name_or_id: str | int, data: bytes) -> dict[str, int]:
        """Frame bytes -> raw signal values; wrong length is a UserError (malformed frame)."""
        m = self.message(name_or_id)
        if len(data) != m.length:
            raise UserError(f"{m.name}: frame of {len(data)} bytes, expected {m.length}")
        return {sig.name: st.unpack_from(data, sig.offset)[0] for sig, st in self._structs[m.id]}

    def physical(self, name_or_id: str | int, raw: Mapping[str, int]) -> dict[str, float | int]:
        """Raw values -> physical (Q signals scaled, the others unchanged)."""
        m = self.message(name_or_id)
        return {s.name: (self.dequantise(s.q, raw[s.name]) if s.q else raw[s.name]) for s in m.signals}

    # -- one step -----------------------------------------------------------------
    def request_frames(self, raw_inputs: Mapping[str, int], seq: int, cmd: int = 0,
                       fd: bool = False) -> list[tuple[int, bytes]]:
        """The frames of a step: classic = four parts in table order, then COMMIT(seq, cmd);
        ``fd=True`` = the one 48-byte STATE_FD frame carrying all of it."""
        ids = self.ids
        r = raw_inputs
        if fd:
            vals = {k: r[k] for k in LAW_INPUTS}
            return [(ids[REQUEST_MESSAGE_FD], self.pack(REQUEST_MESSAGE_FD, vals, seq=seq & 0xFFFF, cmd=cmd))]
        return [
            (ids["STATE_X"], self.pack("STATE_X", x=r["x"], xdot=r["xdot"])),
            (ids["STATE_TH"], self.pack("STATE_TH", theta=r["theta"], thetadot=r["thetadot"])),
            (ids["REF_X"], self.pack("REF_X", x_d=r["x_d"], xdot_d=r["xdot_d"])),
            (ids["REF_A"], self.pack("REF_A", xddot_d=r["xddot_d"], phi=r["phi"])),
            (ids["COMMIT"], self.pack("COMMIT", seq=seq & 0xFFFF, cmd=cmd)),
        ]

    def parse_request(self, frames: Iterable[tuple[int, bytes]]) -> tuple[dict[str, int], int, int]:
        """Inverse of request_frames (for fake devices): (raw_inputs, seq, cmd)."""
        raw: dict[str, int] = {}
        seq = cmd = None
        for can_id, data in frames:
            vals = self.unpack(can_id, data)
            if can_id in (self.ids["COMMIT"], self.ids[REQUEST_MESSAGE_FD]):
                seq, cmd = vals.pop("seq"), vals.pop("cmd")
            raw.update(vals)
        missing = [k for k in LAW_INPUTS if k not in raw]
        if missing or seq is None:
            raise UserError(f"incomplete request: missing {missing or ['COMMIT']}")
        return raw, seq, cmd

    def torque_frame(self, seq: int, tau: int, flags: int = 0, fault: int = 0) -> tuple[int, bytes]:
        return self.ids["TORQUE"], self.pack("TORQUE", seq=seq & 0xFFFF, flags=flags, fault=fault, tau=tau)

    def decode_reply(self, can_id: int, data: bytes) -> Torque | Status:
        """A DUT frame -> Torque or Status; any other id or length is a UserError."""
        if can_id == self.ids["TORQUE"]:
            return Torque(**self.unpack(can_id, data))
        if can_id == self.ids["STATUS"]:
            return Status(**self.unpack(can_id, data))
        raise UserError(f"unexpected frame id 0x{can_id:03x} from the device")
