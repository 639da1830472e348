"""Python codec of the uprise messages, driven by the same schema as uprise_proto.h and the DBC.

Physical floats -> raw ints with the law's Q formats (host.signals.quantize_one: round half
away from zero, like C ``lround``, saturated to +-INT32_MAX), and raw ints <-> frames (8 bytes
classic; STATE_FD is one 48-byte CAN FD frame). The
harness feeds the dequantised values to the float reference so both see the same inputs.
Every request and reply carries an AUTOSAR E2E header (profile 11 on classic frames,
profile 5 on STATE_FD), computed here with the autosar-e2e package (docs/protocol.md).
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
#: The five request parts (the schema's, codegen.proto.Schema.parts), then COMMIT: the order
#: the harness sends one step.
REQUEST_MESSAGES = (*(m.name for m in load_schema().parts), "COMMIT")
#: The CAN FD request: one frame carrying the whole step (the five parts + COMMIT).
REQUEST_MESSAGE_FD = "STATE_FD"
#: The law's one quantiser (half away from zero, saturated to +-INT32_MAX).
quantise = quantize_one

#: E2E counter range per profile (P11: 0..14, P05: 0..255).
E2E_MOD = {"P11": 15, "P05": 256}


def e2e_protect(m: Message, data: bytes, counter: int) -> bytes:
    """``data`` with the message's E2E header written for ``counter`` (autosar-e2e)."""
    from e2e import p05, p11

    buf = bytearray(data)
    if m.e2e_profile == "P11":
        buf[1] = counter % 15
        p11.e2e_p11_protect(buf, m.e2e_data_id, data_id_mode=p11.E2E_P11_DATAID_NIBBLE,
                            increment_counter=False)
    else:
        buf[2] = counter & 0xFF
        p05.e2e_p05_protect(buf, m.e2e_data_id, increment_counter=False)
    return bytes(buf)


def e2e_check(m: Message, data: bytes) -> str:
    """"ok", "data_id" (P11 nibble not this message's) or "crc"."""
    from e2e import p05, p11

    if m.e2e_profile == "P11":
        if (data[1] >> 4) != ((m.e2e_data_id >> 8) & 0xF):
            return "data_id"
        ok = p11.e2e_p11_check(bytearray(data), m.e2e_data_id, data_id_mode=p11.E2E_P11_DATAID_NIBBLE)
    else:
        ok = p05.e2e_p05_check(bytes(data), m.e2e_data_id)
    return "ok" if ok else "crc"


def e2e_counter(m: Message, data: bytes) -> int:
    return data[1] & 0x0F if m.e2e_profile == "P11" else data[2]


class E2EReceiver:
    """The harness's counter window per reply message: "ok", "repeated" (delta 0) or "window"
    (delta beyond max_delta, or the invalid P11 counter 15). As AUTOSAR's P11 check does, a
    CRC-valid frame's counter is stored even when out of window (a jump is reported once)."""

    def __init__(self, schema: Schema):
        self.max_delta = {"P11": schema.e2e["max_delta_p11"], "P05": schema.e2e["max_delta_p05"]}
        self.last: dict[int, int] = {}

    def check(self, m: Message, counter: int, resync: bool = False) -> str:
        mod = E2E_MOD[m.e2e_profile]
        if counter >= mod:
            return "window"
        last = self.last.get(m.id)
        if last is not None and not resync:
            delta = (counter - last) % mod
            if delta == 0:
                return "repeated"
            if delta > self.max_delta[m.e2e_profile]:
                self.last[m.id] = counter
                return "window"
        self.last[m.id] = counter
        return "ok"


@dataclass(frozen=True)
class Torque:
    ctr: int    # E2E counter: the request's (echo)
    flags: int
    fault: int
    tau: int    # raw, Q_tau


@dataclass(frozen=True)
class Status:
    ctr: int
    fault: int
    mode: int
    last_seq: int
    bad_frames: int


@dataclass(frozen=True)
class StatusE2E:
    ctr: int
    rx_frames: int
    crc_errors: int
    data_id_errors: int
    counter_errors: int


class Codec:
    """Pack/unpack every schema message; quantise with the given Q formats."""

    def __init__(self, qformats: Mapping[str, int], schema: Schema | None = None):
        self.schema = schema or load_schema()
        self.qformats = check_qformats(self.schema, qformats)
        self._by_id = {m.id: m for m in self.schema.messages}
        self._structs = {m.id: [(s, struct.Struct("<" + s.struct_code)) for s in m.signals]
                         for m in self.schema.messages}
        self.ids = {m.name: m.id for m in self.schema.messages}
        self._tx_ctr: dict[int, int] = {}     # E2E sender counters, per message
        self.rx = E2EReceiver(self.schema)     # E2E receiver state of the replies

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

    def pack(self, name_or_id: str | int, values: Mapping[str, int] | None = None, *,
             counter: int | None = None, **kw: int) -> bytes:
        """Raw signal values -> frame bytes (reserved bytes 0); every signal must be given.
        An E2E message takes ``counter=`` (its header is computed) or raw e2e_crc/e2e_ctr."""
        m = self.message(name_or_id)
        vals = dict(values or {}, **kw)
        if m.e2e_profile and counter is not None:
            vals.setdefault("e2e_crc", 0)
            vals.setdefault("e2e_ctr", 0)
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
        if m.e2e_profile and counter is not None:
            return e2e_protect(m, bytes(buf), counter)
        return bytes(buf)

    def protect(self, name_or_id: str | int, data: bytes, counter: int | None = None) -> bytes:
        """Recompute an E2E header (after editing a frame); ``counter`` None keeps the frame's."""
        m = self.message(name_or_id)
        return e2e_protect(m, data, e2e_counter(m, data) if counter is None else counter)

    def next_counter(self, name: str) -> int:
        """The sender's E2E counter for the next ``name`` frame (P11 0..14, P05 0..255)."""
        m = self.message(name)
        c = self._tx_ctr.get(m.id, -1)
        c = (c + 1) % E2E_MOD[m.e2e_profile]
        self._tx_ctr[m.id] = c
        return c

    def parts_crc(self, raw_inputs: Mapping[str, int]) -> int:
        """COMMIT.parts_crc: CRC-16/CCITT-FALSE over the parts' signal bytes (the law inputs,
        int32 LE in contract order: 36 bytes) + the parts data ID."""
        from e2e.crc import calculate_crc16

        r = raw_inputs
        body = b"".join(struct.pack("<" + s.struct_code, r[s.q]) for s in self.schema.parts_signals)
        return calculate_crc16(body + self.schema.e2e["parts_data_id"].to_bytes(2, "little"))

    def unpack(self, name_or_id: str | int, data: bytes) -> dict[str, int]:
        """Frame bytes -> raw signal values; wrong length is a UserError (malformed frame)."""
        m = self.message(name_or_id)
        if len(data) != m.length:
            raise UserError(f"{m.name}: frame of {len(data)} bytes, expected {m.length}")
        return {sig.name: st.unpack_from(data, sig.offset)[0] for sig, st in self._structs[m.id]}

    def physical(self, name_or_id: str | int, raw: Mapping[str, int]) -> dict[str, float | int]:
        """Raw values -> physical (Q signals scaled, the others unchanged)."""
        m = self.message(name_or_id)
        return {s.name: (raw[s.name] * 2.0 ** -s.fixed_q if s.fixed_q is not None
                         else self.dequantise(s.q, raw[s.name]) if s.q else raw[s.name]) for s in m.signals}

    # -- one step -----------------------------------------------------------------
    def request_frames(self, raw_inputs: Mapping[str, int], seq: int, cmd: int = 0,
                       fd: bool = False) -> list[tuple[int, bytes]]:
        """The frames of a step: classic = five parts in table order, then COMMIT(seq, cmd);
        ``fd=True`` = the one 48-byte STATE_FD frame carrying all of it."""
        ids = self.ids
        r = raw_inputs
        if fd:
            vals = {k: r[k] for k in LAW_INPUTS}
            return [(ids[REQUEST_MESSAGE_FD], self.pack(REQUEST_MESSAGE_FD, vals, seq=seq & 0xFFFF, cmd=cmd,
                                                        counter=self.next_counter(REQUEST_MESSAGE_FD)))]
        parts = [(m.id, self.pack(m.id, {s.name: r[s.q] for s in m.signals})) for m in self.schema.parts]
        return parts + [(ids["COMMIT"], self.pack("COMMIT", seq=seq & 0xFFFF, cmd=cmd, parts_crc=self.parts_crc(r),
                                                  counter=self.next_counter("COMMIT")))]

    def reply_counter(self, frames: list[tuple[int, bytes]]) -> int:
        """The E2E counter TORQUE must echo for a request (its last frame's, modulo 15)."""
        can_id, data = frames[-1]
        return e2e_counter(self.message(can_id), data) % 15

    def parse_request(self, frames: Iterable[tuple[int, bytes]]) -> tuple[dict[str, int], int, int]:
        """Inverse of request_frames (for fake devices): (raw_inputs, seq, cmd)."""
        raw: dict[str, int] = {}
        seq = cmd = None
        for can_id, data in frames:
            vals = self.unpack(can_id, data)
            if can_id in (self.ids["COMMIT"], self.ids[REQUEST_MESSAGE_FD]):
                seq, cmd = vals.pop("seq"), vals.pop("cmd")
                for k in ("e2e_crc", "e2e_ctr", "parts_crc"):
                    vals.pop(k, None)
            raw.update(vals)
        missing = [k for k in LAW_INPUTS if k not in raw]
        if missing or seq is None:
            raise UserError(f"incomplete request: missing {missing or ['COMMIT']}")
        return raw, seq, cmd

    def torque_frame(self, ctr: int, tau: int, flags: int = 0, fault: int = 0,
                     compact: bool = False) -> tuple[int, bytes]:
        """TORQUE (``compact``: TORQUE_C, tau rounded to its 16 bits) echoing the request's E2E
        counter ``ctr`` (fake devices)."""
        if compact:
            from hil import compact as cp

            tau16 = cp.tau16(tau, self.tau_c_shift)
            return self.ids["TORQUE_C"], self.pack("TORQUE_C", tau=tau16, status=cp.status_byte(fault, flags, signals.FLAG),
                                                   counter=ctr % 15)
        return self.ids["TORQUE"], self.pack("TORQUE", flags=flags, fault=fault, tau=tau, counter=ctr % 15)

    @property
    def tau_c_shift(self) -> int:
        """TORQUE_C.tau (2^-q) -> the law's Q_tau: a left shift by this."""
        return self.qformats["tau"] - self.message("TORQUE_C").signal("tau").fixed_q

    def decode_reply(self, can_id: int, data: bytes) -> Torque | Status | StatusE2E:
        """A DUT frame -> Torque, Status or StatusE2E; any other id or length, a wrong E2E
        CRC or data ID, and a repeated or out-of-window STATUS counter are a UserError.
        (TORQUE's counter is the request's echo: the caller compares it.)"""
        kinds = {self.ids["TORQUE"]: Torque, self.ids["TORQUE_C"]: Torque, self.ids["STATUS"]: Status,
                 self.ids["STATUS_E2E"]: StatusE2E}
        kind = kinds.get(can_id)
        if kind is None:
            raise UserError(f"unexpected frame id 0x{can_id:03x} from the device")
        m = self.message(can_id)
        vals = self.unpack(can_id, data)
        why = e2e_check(m, data)
        if why != "ok":
            raise UserError(f"{m.name}: wrong E2E {'CRC' if why == 'crc' else 'data ID'}")
        ctr = e2e_counter(m, data)
        if kind is Status and vals["mode"] == self.schema.enums["mode"]["IDLE"]:
            self.rx.last.clear()           # a device announcing its boot restarts its counters
        if kind is not Torque:
            fresh = self.rx.check(m, ctr)
            if fresh != "ok":
                raise UserError(f"{m.name}: E2E counter {ctr} {'repeated' if fresh == 'repeated' else 'out of window'}")
        del vals["e2e_crc"], vals["e2e_ctr"]
        if can_id == self.ids["TORQUE_C"]:    # the law's Q_tau and flags as the fold keeps them
            from hil import compact as cp

            fault, flags = cp.unfold_status(vals["status"], signals.FLAG)
            return Torque(ctr=ctr, flags=flags, fault=fault, tau=vals["tau"] << self.tau_c_shift)
        return kind(ctr=ctr, **vals)
