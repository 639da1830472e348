"""In-process "device": the float reference controller answers, quantised to the wire format.

Used by ``hil run --dut reference`` (no hardware, a baseline for comparisons) and by the
harness tests' fake devices. It is not bit-identical with the C law: only the float
reference check applies to it.
"""
from __future__ import annotations

import collections
import math

from hil.codec import LAW_INPUTS, Codec, e2e_check, e2e_counter
from host.signals import FLAG

from . import Frame, Link


def reference_reply(codec: Codec, controller, raw_inputs: dict, seq: int, compact: bool = False) -> Frame:
    """TORQUE (``compact``: TORQUE_C) for one step: float law on the dequantised inputs,
    quantised, flags 0/SATURATED. ``seq``: the request's E2E counter, echoed."""
    phys = codec.dequantise_inputs(raw_inputs)
    tau = float(controller.torque(*(phys[k] for k in LAW_INPUTS)))
    limit = controller.cfg.limits.torque
    flags = FLAG["SATURATED"] if abs(tau) >= limit else 0
    if not math.isfinite(tau):
        return codec.torque_frame(seq, 0, flags=FLAG["REJECTED"], fault=codec.fault("ENVELOPE"), compact=compact)
    return codec.torque_frame(seq, codec.quantise("tau", tau), flags=flags, compact=compact)


class ReferenceLink(Link):
    """A Link whose far end is the Python controller, answering every COMMIT at once."""

    log_channel = "reference"

    def __init__(self, codec: Codec, controller, spec: str = "reference", log: str | None = None):
        super().__init__(spec, log=log)
        self.codec, self.controller = codec, controller
        self._parts: dict[int, dict] = {}
        self._out: collections.deque[Frame] = collections.deque()
        self._compact = None                 # hil.compact.Decoder once a CONTROL arrived
        self._sense_ctr: int | None = None

    def _on_compact(self, can_id: int, data: bytes) -> None:
        """The compact profile as the firmware decodes it (hil/compact.py mirrors compact.h)."""
        from hil import compact

        ids, c = self.codec.ids, self.codec
        if e2e_check(c.message(can_id), data) != "ok":
            return
        vals = c.unpack(can_id, data)
        if can_id == ids["CONTROL"]:
            self._compact = compact.Decoder(dict(c.qformats), compact.shifts_of(c.schema, c.qformats),
                                            self.controller.cfg.rate.control_hz)
            self._sense_ctr = None
            return
        if self._compact is None:
            return
        if can_id == ids["REF_TRAJ"]:
            self._compact.traj(vals["x_d"], vals["xdot_d"])
        elif can_id == ids["REF_SLOPE"]:
            self._compact.slope(vals["xddot_d"], vals["phi"], vals["phi_ahead"])
        else:
            ctr = e2e_counter(c.message(can_id), data)
            d = 1 if self._sense_ctr is None else (ctr - self._sense_ctr) % 15 or 1
            self._sense_ctr = ctr
            inputs, fresh = self._compact.sense(d, vals["enc"], vals["theta"], vals["thetadot"])
            if not fresh:
                self._out.append(c.torque_frame(ctr, 0, fault=c.fault("INCOMPLETE"), compact=True))
            else:
                self._out.append(reference_reply(c, self.controller, {k: inputs[k] for k in LAW_INPUTS}, ctr,
                                                 compact=True))

    def _send(self, frames: list[Frame]) -> None:
        """Parts are held; COMMIT / STATE_FD must pass its E2E check (a failing one is
        ignored, as the firmware does) and is answered echoing its counter."""
        ends = (self.codec.ids["COMMIT"], self.codec.ids["STATE_FD"])
        compact_ids = {self.codec.ids[n] for n in ("SENSE", "REF_TRAJ", "REF_SLOPE", "CONTROL")}
        for can_id, data in frames:
            if can_id in compact_ids:
                self._on_compact(can_id, data)
                continue
            vals = self.codec.unpack(can_id, data)
            if can_id not in ends:
                self._parts[can_id] = vals
                continue
            m = self.codec.message(can_id)
            if e2e_check(m, data) != "ok":
                self._parts.clear()
                continue
            ctr = e2e_counter(m, data)
            raw = {k: v for part in self._parts.values() for k, v in part.items()}
            self._parts.clear()
            if can_id == ends[1]:
                raw = {k: vals[k] for k in LAW_INPUTS}
            elif all(k in raw for k in LAW_INPUTS) and self.codec.parts_crc(raw) != vals["parts_crc"]:
                self._out.append(self.codec.torque_frame(ctr, 0, fault=self.codec.fault("E2E_CRC")))
                continue
            if any(k not in raw for k in LAW_INPUTS):
                self._out.append(self.codec.torque_frame(ctr, 0, fault=self.codec.fault("INCOMPLETE")))
            else:
                self._out.append(reference_reply(self.codec, self.controller, raw, ctr))

    def _recv(self, timeout: float | None) -> Frame | None:
        return self._out.popleft() if self._out else None


class ReferenceResponder:
    """Serve a Link as the reference device in a thread (benchmarks, loopback checks).

    Frames are handled exactly as ReferenceLink does; run it on a second Link to the same
    CAN channel as the harness (a serial link needs a real far end instead).
    """

    def __init__(self, link: Link, codec: Codec, controller):
        import threading

        self.link, self.codec, self.controller = link, codec, controller
        self._inner = ReferenceLink(codec, controller, spec=f"responder:{link.spec}")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="reference-responder", daemon=True)

    def _serve(self) -> None:
        while not self._stop.is_set():
            got = self.link.recv(0.02)
            if got is None:
                continue
            try:
                self._inner.send_frames([got])
            except Exception:  # a malformed frame: the harness counts it, we keep serving
                continue
            out = []
            while True:
                f = self._inner.recv(0)
                if f is None:
                    break
                out.append(f)
            if out:
                self.link.send_frames(out)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(2.0)
        self.link.close()
