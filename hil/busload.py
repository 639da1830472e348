"""Bits on the wire per control step, and the bus load they make (docs/protocol.md, "Bus load").

Classic CAN, 11-bit identifier, n data bytes: 47 + 8n bits including the 3-bit interframe
space (SOF 1, ID 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15, CRC delimiter 1, ACK 2,
EOF 7, IFS 3); bit stuffing applies to the 34 + 8n bits from SOF to the CRC and adds at
most floor((34 + 8n - 1) / 4) bits (a stuff bit after every 4 equal bits, worst case).

CAN FD (ISO 11898-1:2015), 11-bit identifier, bit-rate switch on: the arbitration phase
(SOF 1, ID 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1 = 17 bits, up to the sample point of BRS)
and the tail (CRC delimiter 1, ACK 2, EOF 7, IFS 3 = 13 bits) run at the nominal rate; the
data phase (ESI 1, DLC 4, data 8n, stuff count 4, CRC 17 for n <= 16 or 21 above) at the
data rate. Dynamic stuffing covers SOF..data (worst floor((len - 1) / 4)); the CRC field
has fixed stuff bits, one every 4 bits plus one ahead: ceil((4 + crc) / 4).

Serial: 10 bits per byte (8N1) of the encoded packets.
"""
from __future__ import annotations

import math

CLASSIC_OVERHEAD, CLASSIC_STUFFED = 47, 34
FD_ARB, FD_TAIL = 17, 13


def classic_bits(n: int) -> tuple[int, int]:
    """(nominal, worst-case stuffed) bits of one classic frame with n data bytes."""
    nominal = CLASSIC_OVERHEAD + 8 * n
    return nominal, nominal + (CLASSIC_STUFFED + 8 * n - 1) // 4


def fd_bits(n: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """((nominal-rate bits, data-rate bits), same with worst-case stuffing) of one FD frame."""
    crc = 17 if n <= 16 else 21
    data_phase = 1 + 4 + 8 * n + 4 + crc
    dyn = FD_ARB + 1 + 4 + 8 * n                   # SOF .. end of data: dynamic stuffing
    dyn_stuff = (dyn - 1) // 4
    fixed_stuff = math.ceil((4 + crc) / 4)
    arb_share = FD_ARB / dyn                       # split the dynamic stuff bits by phase length
    arb_stuff = math.ceil(dyn_stuff * arb_share)
    return ((FD_ARB + FD_TAIL, data_phase),
            (FD_ARB + FD_TAIL + arb_stuff, data_phase + fixed_stuff + dyn_stuff - arb_stuff))


def can_step(frames: list[tuple[int, bool]], bitrate: int, data_bitrate: int | None = None) -> dict:
    """Load of one step's frames [(data bytes, is_fd), ...] at ``bitrate`` (FD data phase at
    ``data_bitrate``), as seconds of bus time and bits-equivalent at the nominal rate."""
    t_nom = t_worst = 0.0
    bits_nom = bits_worst = 0
    for n, is_fd in frames:
        if is_fd:
            if not data_bitrate:
                raise ValueError("an FD frame needs a data bit rate")
            (a, d), (aw, dw) = fd_bits(n)
            t_nom += a / bitrate + d / data_bitrate
            t_worst += aw / bitrate + dw / data_bitrate
            bits_nom += a + d
            bits_worst += aw + dw
        else:
            nom, worst = classic_bits(n)
            t_nom += nom / bitrate
            t_worst += worst / bitrate
            bits_nom += nom
            bits_worst += worst
    return {"bits_nominal": bits_nom, "bits_worst": bits_worst, "time_nominal_s": t_nom, "time_worst_s": t_worst}


def step_report(kind: str, rate_hz: float, bitrate: int, data_bitrate: int | None = None,
                request: list[tuple[int, bool]] | None = None, reply: list[tuple[int, bool]] | None = None,
                serial_bytes: int | None = None) -> dict:
    """The report's "bus" section: per-step bits and the load at the control rate."""
    if kind == "serial":
        bits = 10 * (serial_bytes or 0)
        load = bits * rate_hz / bitrate
        return {"kind": "serial", "baud": bitrate, "bytes_per_step": serial_bytes, "bits_per_step": bits,
                "load_pct": round(100 * load, 2), "load_worst_pct": round(100 * load, 2)}
    frames = list(request or []) + list(reply or [])
    r = can_step(frames, bitrate, data_bitrate)
    return {"kind": "can_fd" if data_bitrate else "can", "bitrate": bitrate, "data_bitrate": data_bitrate,
            "frames_per_step": len(frames), "frame_bytes": [n for n, _ in frames],
            "bits_per_step_nominal": r["bits_nominal"], "bits_per_step_worst": r["bits_worst"],
            "load_pct": round(100 * r["time_nominal_s"] * rate_hz, 2),
            "load_worst_pct": round(100 * r["time_worst_s"] * rate_hz, 2)}


PROFILES = [  # (name, request frames, reply frames, FD data rate)
    ("classic, compact (8 B SENSE + 5 B TORQUE_C; REF frames on change)", [(8, False)], [(5, False)], None),
    ("classic, full precision (6 x 8 B request + 8 B TORQUE)", [(8, False)] * 6, [(8, False)], None),
    ("CAN FD (48 B STATE_FD + 8 B TORQUE), data phase 2 Mbit/s", [(48, True)], [(8, False)], 2000000),
    ("CAN FD (48 B STATE_FD + 8 B TORQUE), data phase 5 Mbit/s", [(48, True)], [(8, False)], 5000000),
]


def table(rate_hz: float = 1000.0) -> list[str]:
    """docs/protocol.md's bus-load table: each profile's load (nominal / worst-case stuffed)."""
    rates = (125000, 250000, 500000, 1000000)
    out = [f"| profile, {rate_hz:g} Hz | frames/step | bits/step nominal / worst | "
           + " | ".join(f"{r // 1000}k" for r in rates) + " |",
           "| --- | ---: | ---: |" + " ---: |" * len(rates)]
    for name, req, rep, dr in PROFILES:
        cells = []
        for br in rates:
            r = step_report("can", rate_hz, br, dr, request=req, reply=rep)
            cells.append(f"{r['load_pct']:.0f} / {r['load_worst_pct']:.0f} %")
        r = step_report("can", rate_hz, 500000, dr, request=req, reply=rep)
        out.append(f"| {name} | {r['frames_per_step']} | {r['bits_per_step_nominal']} / {r['bits_per_step_worst']} | "
                   + " | ".join(cells) + " |")
    return out


if __name__ == "__main__":
    print("\n".join(table()))
