"""The compact classic profile on the harness side (docs/protocol.md, "Compact profile").

``Decoder`` is the device's on-board decoding (firmware/app/compact.h) re-written in Python,
integer for integer: the harness runs it on the frames it sends, so it knows the exact raw
law inputs the device computes, and the cffi law fed those inputs must give the device's
torque bit for bit. tests/test_compact.py checks the two implementations against each other
on random frame sequences (wraps, gaps, saturation).

``Sender`` is what the harness plays each period: the sensors a real board samples itself
(SENSE: encoder count, IMU tilt and rate) and, only when needed, the set-points of a
planner (REF_SLOPE when the acceleration or the slope changes, REF_TRAJ when the device's
extrapolation would drift more than a threshold from the true trajectory; each at least
every ``KEEPALIVE`` periods). CONTROL(RESET) arms the device at the first step.
"""
from __future__ import annotations

from dataclasses import dataclass

from host.signals import INT32_MAX, NAMES, quantize_one

KEEPALIVE = 100          # periods: each REF kind at least this often (100 ms at 1 kHz)
THRESHOLD_X = 2.0 ** -16  # m: REF_TRAJ when the device's x_d would be off by more (15 um)
THRESHOLD_V = 2.0 ** -10  # m/s: ... or its xdot_d (the frame itself carries 2^-12 m/s)
THRESHOLD_A = 2.0 ** -10   # m/s^2: REF_SLOPE when the held xddot_d is off by more (or phi changed)
SENSE_IDS = ("SENSE", "REF_TRAJ", "REF_SLOPE", "CONTROL")


def sat32(v: int) -> int:
    return INT32_MAX if v > INT32_MAX else (-INT32_MAX if v < -INT32_MAX else v)


def rdiv(a: int, b: int) -> int:
    """a / b rounded half away from zero (b > 0), as uprise__rdiv."""
    q, r = divmod(abs(a), b)
    if 2 * r >= b:
        q += 1
    return q if a >= 0 else -q


def scale(num: int, shift: int, div: int) -> int:
    """round(num 2^shift / div) saturated to the int32 range, as uprise__scale."""
    if shift >= 0:
        lim = 0x3FFFFFFFFFFFFFFF >> shift
        if num > lim or num < -lim:
            return INT32_MAX if num > 0 else -INT32_MAX
        return sat32(rdiv(num << shift, div))
    return sat32(rdiv(num, div << -shift))


def s16(u: int) -> int:
    u &= 0xFFFF
    return u - 0x10000 if u >= 0x8000 else u


def sat16(v: int) -> int:
    return 32767 if v > 32767 else (-32767 if v < -32767 else v)


@dataclass
class Decoder:
    """uprise_compact_t and its functions (firmware/app/compact.h)."""
    q: dict                   # the law's wire Q formats
    shifts: dict              # (message, signal) -> left shift to the law format
    hz: int
    x0: int = 0
    x1: int = 0
    n_x: int = 0
    enc: int = 0
    xd0: int = 0
    vd0: int = 0
    ad: int = 0
    phi: int = 0
    phi_ahead: int = 0
    n: int = 0
    have_traj: bool = False
    have_slope: bool = False

    @property
    def max_age(self) -> int:
        return self.hz // 4

    def reset(self) -> None:
        self.x0 = self.x1 = self.n_x = self.enc = 0
        self.xd0 = self.vd0 = self.ad = self.phi = self.phi_ahead = self.n = 0
        self.have_traj = self.have_slope = False

    def ref(self) -> tuple[int, int]:
        """(x_d, xdot_d) extrapolated to the current n."""
        q, hz = self.q, self.hz
        n = min(self.n, 4095)
        xv = scale(self.vd0 * n, q["x_d"] - q["xdot_d"], hz)
        xa = scale(self.ad * n * n, q["x_d"] - q["xddot_d"], 2 * hz * hz)
        va = scale(self.ad * n, q["xdot_d"] - q["xddot_d"], hz)
        return sat32(self.xd0 + xv + xa), sat32(self.vd0 + va)

    def traj(self, x_d: int, xdot_d16: int) -> None:
        self.xd0 = x_d
        self.vd0 = sat32(xdot_d16 << self.shifts[("REF_TRAJ", "xdot_d")])
        self.n = 0
        self.have_traj = True

    def slope(self, xddot_d16: int, phi16: int, phi_ahead16: int) -> None:
        if self.have_traj:
            self.xd0, self.vd0 = self.ref()
            self.n = 0
        self.ad = sat32(xddot_d16 << self.shifts[("REF_SLOPE", "xddot_d")])
        self.phi = sat32(phi16 << self.shifts[("REF_SLOPE", "phi")])
        self.phi_ahead = sat32(phi_ahead16 << self.shifts[("REF_SLOPE", "phi_ahead")])
        self.have_slope = True

    def sense(self, d: int, enc: int, theta16: int, thetadot16: int) -> tuple[dict[str, int], bool]:
        """The law inputs by name (uprise_compact_in_t), and whether a valid set-point is held."""
        q, hz = self.q, self.hz
        sh = self.shifts[("SENSE", "enc")]
        if self.n_x == 0:
            x, v = sat32(s16(enc) << sh), 0
            self.n_x = 1
        else:
            x = sat32(self.x0 + (s16(enc - self.enc) << sh))
            if d == 1 and self.n_x >= 2:
                v = scale((3 * x - 4 * self.x0 + self.x1) * hz, q["xdot"] - q["x"], 2)
            else:
                v = scale((x - self.x0) * hz, q["xdot"] - q["x"], d)
            self.n_x = 2 if d == 1 else 1
        self.x1, self.x0, self.enc = self.x0, x, enc & 0xFFFF
        if self.n < 0xFFFFFF:
            self.n += d - 1
        fresh = self.have_traj and self.have_slope and self.n <= self.max_age
        x_d, xdot_d = self.ref()
        inputs = {"x": x, "xdot": v, "theta": sat32(theta16 << self.shifts[("SENSE", "theta")]),
                  "thetadot": sat32(thetadot16 << self.shifts[("SENSE", "thetadot")]), "x_d": x_d,
                  "xdot_d": xdot_d, "xddot_d": self.ad, "phi": self.phi, "phi_ahead": self.phi_ahead}
        if self.n < 0xFFFFFF:
            self.n += 1
        return inputs, fresh


def tau16(tau_raw: int, shift: int) -> int:
    """uprise_compact_tau: the law's Q_tau torque rounded to TORQUE_C's 16 bits."""
    return sat16(rdiv(int(tau_raw), 1 << shift))


def fold_flags(flags: int, flag: dict) -> int:
    """What TORQUE_C.status keeps of the law flags, in the law's own bit positions: ENVELOPE
    and REJECTED share one bit (reported as ENVELOPE)."""
    out = flags & (flag["SATURATED"] | flag["OVERFLOW"] | flag["FRESH"])
    if flags & (flag["ENVELOPE"] | flag["REJECTED"]):
        out |= flag["ENVELOPE"]
    return out


def status_byte(fault: int, flags: int, flag: dict) -> int:
    """uprise_compact_status."""
    s = fault & 0x0F
    s |= 0x10 if flags & flag["SATURATED"] else 0
    s |= 0x20 if flags & (flag["ENVELOPE"] | flag["REJECTED"]) else 0
    s |= 0x40 if flags & flag["OVERFLOW"] else 0
    s |= 0x80 if flags & flag["FRESH"] else 0
    return s


def unfold_status(status: int, flag: dict) -> tuple[int, int]:
    """TORQUE_C.status -> (fault, law flags as fold_flags gives them)."""
    flags = ((flag["SATURATED"] if status & 0x10 else 0) | (flag["ENVELOPE"] if status & 0x20 else 0)
             | (flag["OVERFLOW"] if status & 0x40 else 0) | (flag["FRESH"] if status & 0x80 else 0))
    return status & 0x0F, flags


def shifts_of(schema, qformats) -> dict:
    """(message, signal) -> left shift from the signal's fixed resolution to its law format."""
    return {(m.name, s.name): qformats[s.law] - s.fixed_q
            for m in schema.messages for s in m.signals if s.fixed_q is not None}


class Sender:
    """The harness's side of one compact run: frames to send each period, and the raw law
    inputs the device decodes from them. ``x_origin``: where the robot is armed (the
    device's odometry starts at 0 there; x and x_d travel relative to it)."""

    def __init__(self, codec, hz: int, x_origin: float = 0.0):
        from codegen.proto import compact_problem
        from host.errors import UserError

        why = compact_problem(codec.schema, codec.qformats)
        if not why and (hz != int(hz) or not 1 <= hz <= 10000):
            why = f"rate.control_hz = {hz:g} is not a whole number of Hz in 1..10000 (the device counts periods)"
        if why:
            raise UserError(f"--profile compact: {why} (docs/protocol.md, \"Compact profile\")")
        self.codec, self.hz, self.x_origin = codec, int(hz), float(x_origin)
        self.q = codec.qformats
        self.sh = shifts_of(codec.schema, self.q)
        self.fq = {(m.name, s.name): s.fixed_q for m in codec.schema.messages for s in m.signals
                   if s.fixed_q is not None}
        self.dec = Decoder(dict(self.q), self.sh, self.hz)
        self.age_traj = self.age_slope = KEEPALIVE
        self.held16 = None                  # (xddot_d16, phi16) the device holds
        self.ref_frames = 0                 # REF_TRAJ + REF_SLOPE frames sent
        self.steps = 0

    def _q16(self, msg: str, sig: str, v: float) -> int:
        return sat16(quantize_one(v, self.fq[(msg, sig)]))

    def step(self, k: int, x: float, theta: float, thetadot: float, x_d: float, xdot_d: float,
             xddot_d: float, phi: float, phi_ahead: float | None = None) -> tuple[list[tuple[int, bytes]], list[int]]:
        """This period's frames (REF frames first, SENSE last) and the device's law inputs in
        contract order (host/signals.py). ``phi_ahead``: the slope the preview looks at (None:
        phi, a law without a preview)."""
        c, ids = self.codec, self.codec.ids
        frames: list[tuple[int, bytes]] = []
        if k == 0:
            self.dec.reset()
            self.held16 = None
            self.age_traj = self.age_slope = KEEPALIVE
            frames.append((ids["CONTROL"], c.pack("CONTROL", cmd=1, counter=c.next_counter("CONTROL"))))
        a16 = self._q16("REF_SLOPE", "xddot_d", xddot_d)
        p16 = self._q16("REF_SLOPE", "phi", phi)
        pa16 = self._q16("REF_SLOPE", "phi_ahead", phi if phi_ahead is None else phi_ahead)
        held = self.held16
        if (held is None or held[1:] != (p16, pa16) or self.age_slope >= KEEPALIVE
                or abs(held[0] - a16) > THRESHOLD_A * 2.0 ** self.fq[("REF_SLOPE", "xddot_d")]):
            frames.append((ids["REF_SLOPE"], c.pack("REF_SLOPE", xddot_d=a16, phi=p16, phi_ahead=pa16,
                                                    counter=c.next_counter("REF_SLOPE"))))
            self.dec.slope(a16, p16, pa16)
            self.held16, self.age_slope = (a16, p16, pa16), 0
        xq = quantize_one(x_d - self.x_origin, self.q["x_d"])
        vq = quantize_one(xdot_d, self.q["xdot_d"])
        ex, ev = self.dec.ref()             # what the next SENSE would extrapolate to
        if (not self.dec.have_traj or self.age_traj >= KEEPALIVE
                or abs(ex - xq) > THRESHOLD_X * 2.0 ** self.q["x_d"]
                or abs(ev - vq) > THRESHOLD_V * 2.0 ** self.q["xdot_d"]):
            v16 = self._q16("REF_TRAJ", "xdot_d", xdot_d)
            frames.append((ids["REF_TRAJ"], c.pack("REF_TRAJ", x_d=xq, xdot_d=v16,
                                                   counter=c.next_counter("REF_TRAJ"))))
            self.dec.traj(xq, v16)
            self.age_traj = 0
        enc = quantize_one(x - self.x_origin, self.fq[("SENSE", "enc")]) & 0xFFFF
        th16 = self._q16("SENSE", "theta", theta)
        thd16 = self._q16("SENSE", "thetadot", thetadot)
        frames.append((ids["SENSE"], c.pack("SENSE", enc=enc, theta=th16, thetadot=thd16,
                                            counter=c.next_counter("SENSE"))))
        decoded, _fresh = self.dec.sense(1, enc, th16, thd16)
        inputs = [decoded[name] for name in NAMES]
        self.age_traj += 1
        self.age_slope += 1
        self.ref_frames += sum(1 for i, _ in frames if i in (ids["REF_TRAJ"], ids["REF_SLOPE"]))
        self.steps += 1
        return frames, inputs


def closed_loop(scenario, law, codec=None, stateful_resets: bool = True) -> tuple[dict, "Sender"]:
    """The scenario with the generated C law (codegen.claw) fed what the compact profile
    carries, decoded as the device decodes it, and the torque TORQUE_C returns. Bit-identical
    to a device run (every device reply is checked equal to this law on these inputs), without
    a device: for the accuracy figures of docs/protocol.md against the float loop."""
    from hil.codec import Codec
    from host.sim import ClosedLoop

    codec = codec or Codec({k: int(v) for k, v in law.qformats.items()})
    sender = Sender(codec, scenario.config.rate.control_hz, x_origin=scenario.initial[0])
    loop = ClosedLoop(scenario)
    sh = codec.tau_c_shift
    scale = 2.0 ** -codec.qformats["tau"]
    if getattr(law, "stateful", False):
        law.reset()
    k = 0
    while not loop.done:
        o = loop.observe()
        _frames, inputs = sender.step(k, o.x, o.theta, o.thetadot, o.x_d, o.xdot_d, o.xddot_d, o.phi,
                                      getattr(o, "phi_ahead", None))
        tau, _flags = law.step(inputs)
        loop.advance((tau16(tau, sh) << sh) * scale)
        k += 1
    return loop.trace(), sender


def accuracy_table(names=("paper-stabilize", "paper-terrain")) -> list[str]:
    """docs/protocol.md's table: the compact loop against the float loop, per scenario."""
    import numpy as np

    from codegen.claw import load
    from host.scenario import load_scenario
    from host.sim import simulate

    out = ["| scenario | steps | max \\|x - x_float\\| mm | max \\|theta - theta_float\\| mrad | REF frames / step |",
           "| --- | ---: | ---: | ---: | ---: |"]
    for name in names:
        sc = load_scenario(name)
        law = load(sc.config)
        ref = simulate(sc)
        got, s = closed_loop(sc, law)
        dx = float(np.max(np.abs(got["x"] - ref["x"])))
        dth = float(np.max(np.abs(got["theta"] - ref["theta"])))
        out.append(f"| {name} | {s.steps} | {dx * 1e3:.3f} | {dth * 1e3:.3f} | {s.ref_frames / s.steps:.4f} |")
    return out


if __name__ == "__main__":
    import sys

    print("\n".join(accuracy_table(sys.argv[1:] or ("paper-stabilize", "paper-terrain"))))
