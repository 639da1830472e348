"""Fault injection for `hil run --inject`: faults on the link and in the states, each with the
firmware's promised reaction, checked instead of failed on (docs/faults.md).

Three parts, none of which depends on the runner's stepping loop:

* :func:`parse_inject` reads ``drop=0.01,corrupt=0.001,silence=5.0s+0.1`` into a :class:`Plan`;
* :class:`InjectingLink` wraps any Link: it sees each step's request frames in ``send_frames``
  (one call per step), applies at most one fault to them, and records every reply that comes
  back through ``recv`` (TORQUE and STATUS, decoded);
* :class:`InjectRunner` is the Runner with two hooks: every event also reaches the link's
  checker (``_event``), and the verdict (``failures``) is the checker's: each injected fault
  must show its expected reaction, and every other step must be as clean as in a normal run.

Spec syntax, items separated by commas (``--inject-seed N`` seeds every random choice):

  CLASS=RATE          per step probability, e.g. drop=0.01
  CLASS=@A[-B]        at step A (to B), 0-based; step 0 (the reset step) is never faulted
  CLASS=Ts            at the step of scenario time T seconds, e.g. kill=3.0s
  delay=WHEN+D        delay that step's frames by D seconds (WHEN as above)
  silence=WHEN+D      send nothing for D seconds before that step (D >= 2x the device TIMEOUT)

At most one fault per step; the step after a fault is never faulted (it checks recovery), nor
the steps of a latch until its reset.
"""
from __future__ import annotations

import collections
import math
import random
import time
from dataclasses import dataclass, field
from typing import Callable

from hil.codec import LAW_INPUTS, REQUEST_MESSAGE_FD, Codec, Status, Torque
from hil.links import Frame, Link
from host.errors import UserError

# Class -> (expected reaction of the firmware, as stated in docs/faults.md). The checker below
# implements exactly these; tests/test_inject.py asserts the table and that a device reacting
# otherwise fails the run.
EXPECTED = {
    "drop": "a part lost: TORQUE fault INCOMPLETE, tau 0; COMMIT lost: no TORQUE; next step normal",
    "duplicate": "a part twice: normal TORQUE; COMMIT or STATE_FD twice: one normal TORQUE, the repeat is a "
                 "replay (same E2E counter): ignored, no second TORQUE, STATUS E2E_COUNTER; next step normal",
    "reorder": "COMMIT still last: normal TORQUE; COMMIT before a part: TORQUE INCOMPLETE, tau 0; next step normal",
    "corrupt": "packet rejected whole (CRC/COBS): no TORQUE, STATUS BAD_FRAME with bad_frames counted (while a "
               "TIMEOUT is current: TIMEOUT stays, the packet is counted in a later STATUS); next step normal",
    "delay": "shorter than half the TIMEOUT: normal TORQUE; longer than twice the TIMEOUT: STATUS TIMEOUT "
             "during the delay, then a normal TORQUE (the late step clears it)",
    "silence": "STATUS TIMEOUT (zero torque) during the silence, last_seq = the step before; the next step "
               "is normal again (TIMEOUT clears itself)",
    "envelope": "TORQUE fault ENVELOPE, flag ENVELOPE, tau 0; latched (fault ENVELOPE, tau 0) on every step "
                "until a COMMIT cmd=1 (sent 5 steps later), then normal",
    "nonfinite": "an input INT32_MIN (the wire's no-value): TORQUE fault ENVELOPE (FALL when it is theta: the "
                 "fall is checked first), flags ENVELOPE|REJECTED, tau 0; latched until COMMIT cmd=1 (5 steps "
                 "later), then normal",
    "kill": "the device is killed and restarted: no TORQUE for that step; the new device boots (STATUS "
            "fault NONE, mode IDLE, last_seq 0) and the next step is normal",
}
CLASSES = tuple(EXPECTED)
RATE_ORDER = ("kill", "silence", "delay", "envelope", "nonfinite", "corrupt", "reorder", "duplicate", "drop")
LATCH_STEPS = 5           # latched steps checked before the injector sends the reset
NO_REPLY_GRACE = 0.005    # s: how long to wait for a TORQUE that must not come (a late one is still seen)
KILL_BOOT_WAIT = 2.0      # s: the restarted device's first periodic STATUS comes within 100 ticks
MAX_LISTED = 200          # faults listed one by one in the report (all are counted)


@dataclass
class Item:
    cls: str
    rate: float = 0.0                 # per step; 0 = at the given steps/time
    steps: tuple[int, int] | None = None
    t: float | None = None
    duration: float = 0.0             # delay / silence, seconds


@dataclass
class Plan:
    items: list[Item]
    seed: int = 0
    spec: str = ""

    @property
    def classes(self) -> set[str]:
        return {i.cls for i in self.items}


def _bad(spec: str, why: str) -> UserError:
    return UserError(f"--inject {spec!r}: {why}")


def parse_inject(spec: str, seed: int = 0) -> Plan:
    """``drop=0.01,corrupt=0.001,silence=5.0s+0.1`` -> Plan; a bad item is one line naming it."""
    items = []
    if not spec or not spec.strip():
        raise _bad(spec, "empty; e.g. drop=0.01,corrupt=0.001,silence=5.0s+0.1")
    for part in spec.split(","):
        part = part.strip()
        cls, eq, val = part.partition("=")
        if cls not in EXPECTED:
            raise _bad(part, f"unknown class {cls!r} (known: {', '.join(CLASSES)})")
        if not eq or not val:
            raise _bad(part, "needs a value: CLASS=RATE, CLASS=@STEP[-STEP] or CLASS=Ts")
        when, plus, dur = val.partition("+")
        item = Item(cls)
        if cls in ("delay", "silence"):
            if not plus:
                raise _bad(part, f"{cls} needs a duration: {cls}=WHEN+SECONDS, e.g. {cls}=5.0s+0.1")
            item.duration = _number(part, dur, "duration")
            if not 0 < item.duration <= 10.0:
                raise _bad(part, f"duration must be in (0, 10] s, got {dur}")
        elif plus:
            raise _bad(part, f"{cls} takes no duration")
        if when.startswith("@"):
            a, dash, b = when[1:].partition("-")
            if not a.isdigit() or (dash and not b.isdigit()):
                raise _bad(part, f"step range {when!r}: expected @A or @A-B (0-based step numbers)")
            lo, hi = int(a), int(b) if dash else int(a)
            if hi < lo:
                raise _bad(part, f"step range {when!r} is empty")
            if lo == 0:
                raise _bad(part, "step 0 is the reset step and is never faulted; start at @1")
            item.steps = (lo, hi)
        elif when.endswith("s"):
            item.t = _number(part, when[:-1], "time")
            if item.t < 0:
                raise _bad(part, f"time must be >= 0, got {when}")
        else:
            item.rate = _number(part, when, "rate")
            if not 0 < item.rate <= 1:
                raise _bad(part, f"rate must be in (0, 1], got {when}")
            if cls == "silence":
                raise _bad(part, "silence is at a time or step (silence=5.0s+0.1), not at a rate")
        items.append(item)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UserError(f"--inject-seed must be a non-negative integer, got {seed!r}")
    return Plan(items, seed, spec)


def _number(part: str, text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise _bad(part, f"{what} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise _bad(part, f"{what} must be finite, got {text!r}")
    return v


# -- what was done, what was seen -------------------------------------------------------------

@dataclass
class Fault:
    step: int
    cls: str
    expect: str                      # one of the checker's kinds (see Checker.KINDS)
    detail: str
    observed: str = ""
    ok: bool | None = None


@dataclass(frozen=True)
class SeqTorque:
    """A TORQUE with the seq of the request whose E2E counter it echoes."""
    seq: int
    flags: int
    fault: int
    tau: int


@dataclass
class Seen:
    """Replies received while a step was current."""
    torques: list = field(default_factory=list)     # Torque
    statuses: list = field(default_factory=list)    # Status


class DeviceControl:
    """Kill and restart the device (``--dut host``); returns the new link spec."""

    def __init__(self, kill: Callable[[], None], start: Callable[[], str]):
        self.kill, self.start = kill, start


class InjectingLink(Link):
    """Any Link with faults applied to the request path and every reply recorded."""

    def __init__(self, inner: Link, plan: Plan, codec: Codec, *, dt: float, device_timeout: float,
                 envelope_raw: dict | None = None, control: DeviceControl | None = None,
                 reopen: Callable[[str], Link] | None = None):
        super().__init__(inner.spec)
        self.inner, self.plan, self.codec = inner, plan, codec
        self.dt, self.device_timeout = dt, device_timeout
        self.env_raw = envelope_raw or {}
        self.control, self.reopen = control, reopen
        self.fd = bool(getattr(inner, "fd", False))
        self.rng = random.Random(plan.seed)
        self.step = -1
        self.faults: list[Fault] = []
        self.expect: dict[int, Fault] = {}           # step -> what the firmware must do there
        self.blocked: set[int] = set()               # no new fault here (recovery / latch)
        self.reset_at: set[int] = set()              # COMMIT cmd=1 on these steps
        self.seen: collections.defaultdict[int, Seen] = collections.defaultdict(Seen)
        self.events: collections.defaultdict[int, list] = collections.defaultdict(list)
        self.skipped = collections.Counter()         # faults drawn on a blocked step
        self._pending: collections.deque[Frame] = collections.deque()
        self._no_reply_until: float | None = None
        self._planned: Item | None = None
        self._planned_for = -1
        self._pause_after: tuple[int, float] | None = None   # (seq of the TORQUE to pause after, s)
        self._paused_for = -1                                 # the step whose pause is done
        self._commit = codec.ids["COMMIT"]
        self._fd_id = codec.ids[REQUEST_MESSAGE_FD]
        self._ctr_seq: dict[int, int] = {}           # E2E counter TORQUE echoes -> the step's seq
        self._fault_code = codec.schema.enums["fault"]
        self._check_plan()

    def _check_plan(self) -> None:
        cls = self.plan.classes
        if "corrupt" in cls and not hasattr(self.inner, "ser"):
            raise UserError("--inject corrupt: needs a serial link (its CRC-16 must catch the flipped bits); a CAN "
                            "frame's CRC is checked by the CAN controller, below anything the firmware sees")
        if "kill" in cls and self.control is None:
            raise UserError("--inject kill: needs --dut host (the harness must be able to restart the device)")
        if {"envelope", "nonfinite"} & cls and not self.env_raw:
            raise UserError("--inject envelope/nonfinite: needs the law's envelope (--law DIR or --dut host|qemu)")
        for it in self.plan.items:
            if it.cls == "silence" and it.duration < 2 * self.device_timeout:
                raise UserError(f"--inject silence: {it.duration:g} s is less than twice the device's TIMEOUT "
                                f"({self.device_timeout * 1e3:g} ms): the reaction could not be checked")
            if it.cls in ("reorder",) and self.fd:
                raise UserError("--inject reorder: a CAN FD step is one frame; nothing to reorder")

    # -- which fault, if any, this step ------------------------------------------------------
    def _draw(self, k: int) -> Item | None:
        """Same number of random draws every step, so a run is reproducible whatever happens."""
        t = k * self.dt
        chosen = None
        for it in sorted(self.plan.items, key=lambda i: RATE_ORDER.index(i.cls)):
            r = self.rng.random()
            hit = (r < it.rate if it.rate else
                   (it.steps[0] <= k <= it.steps[1]) if it.steps else
                   (t - self.dt / 2 <= it.t < t + self.dt / 2))
            if hit and chosen is None:
                chosen = it
            elif hit:
                self.skipped[it.cls] += 1
        if chosen is not None and (k == 0 or k in self.blocked):
            self.skipped[chosen.cls] += 1
            return None
        return chosen

    def _add(self, k: int, cls: str, expect: str, detail: str, block: int = 1) -> Fault:
        f = Fault(k, cls, expect, detail)
        self.expect[k] = f
        if len(self.faults) < 10 ** 6:
            self.faults.append(f)
        for j in range(k + 1, k + 1 + block):
            self.blocked.add(j)
        return f

    # -- the request path ---------------------------------------------------------------------
    def _send(self, frames: list[Frame]) -> None:
        k = self.step = self.step + 1
        self._no_reply_until = None
        self._ctr_seq[self.codec.reply_counter(frames)] = (k + 1) & 0xFFFF
        if k in self.reset_at:
            frames = [self._with_cmd(f, 1) for f in frames]
        it = self._planned if self._planned_for == k else self._draw(k)
        if it is not None:
            getattr(self, f"_do_{it.cls}")(k, it, frames)
        else:
            self.inner.send_frames(frames)
        # One step ahead, so that a pause (delay, silence) before step k+1 can be made while the
        # runner is still receiving step k's TORQUE: the runner's reply timeout for step k+1 then
        # starts after the pause, whatever its length (the same draws in the same order).
        self._planned, self._planned_for = self._draw(k + 1), k + 1
        self._pause_after = None
        if self._planned is not None and self._planned.cls in ("delay", "silence"):
            self._pause_after = ((k + 1) & 0xFFFF, self._planned.duration)

    def _expect_no_reply(self) -> None:
        self._no_reply_until = time.perf_counter() + NO_REPLY_GRACE

    def _last_is_commit(self, frames: list[Frame]) -> bool:
        return frames[-1][0] in (self._commit, self._fd_id)

    def _do_drop(self, k, it, frames):
        i = self.rng.randrange(len(frames))
        name = self.codec.message(frames[i][0]).name
        rest = frames[:i] + frames[i + 1:]
        if frames[i][0] in (self._commit, self._fd_id):
            self._add(k, "drop", "no_reply", f"{name} dropped")
            self._expect_no_reply()
        else:
            self._add(k, "drop", "incomplete", f"{name} dropped")
        if rest:
            self.inner.send_frames(rest)

    def _do_duplicate(self, k, it, frames):
        i = self.rng.randrange(len(frames))
        name = self.codec.message(frames[i][0]).name
        out = frames[:i + 1] + [frames[i]] + frames[i + 1:]
        kind = "dup_fd" if frames[i][0] == self._fd_id else "dup_commit" if frames[i][0] == self._commit else "normal"
        self._add(k, "duplicate", kind, f"{name} sent twice")
        self.inner.send_frames(out)

    def _do_reorder(self, k, it, frames):
        out = list(frames)
        while out == frames:
            self.rng.shuffle(out)
        order = " ".join(self.codec.message(i).name for i, _ in out)
        self._add(k, "reorder", "normal" if self._last_is_commit(out) else "incomplete", f"sent as {order}")
        self.inner.send_frames(out)

    def _do_corrupt(self, k, it, frames):
        nbits = self.rng.randint(1, 3)
        port = self.inner.ser
        flips = []

        def write(data, _write=port.write):
            buf = bytearray(data)
            # distinct bits (flipping one twice is no fault); not in the last byte, the 0x00
            # delimiter (flipping it only merges two packets, which is caught as well)
            for b in sorted(self.rng.sample(range((len(buf) - 1) * 8), nbits)):
                buf[b // 8] ^= 1 << (b % 8)
                flips.append(f"byte {b // 8} bit {b % 8}")
            return _write(bytes(buf))

        port.write = write
        try:
            self.inner.send_frames(frames)
        finally:
            del port.write                      # back to the class's method
        self._add(k, "corrupt", "rejected", f"{nbits} bit(s) flipped on the wire after COBS/CRC: {', '.join(flips)}")
        self._expect_no_reply()

    def _pause(self, seconds: float) -> None:
        """Send nothing for ``seconds`` while still reading (replies are kept for recv)."""
        until = time.perf_counter() + seconds
        while True:
            left = until - time.perf_counter()
            if left <= 0:
                return
            got = self.inner.recv(timeout=left)
            if got is not None:
                self._pending.append(got)

    def _do_delay(self, k, it, frames):
        d, tmo = it.duration, self.device_timeout
        expect = "normal" if d <= 0.5 * tmo else "timeout" if d >= 2 * tmo else "timeout_or_normal"
        self._add(k, "delay", expect, f"frames held back {d * 1e3:g} ms (device TIMEOUT {tmo * 1e3:g} ms)")
        if self._paused_for != k:           # the previous step's TORQUE never came: pause here
            self._pause(d)
        self.inner.send_frames(frames)

    def _do_silence(self, k, it, frames):
        self._add(k, "silence", "timeout", f"nothing sent for {it.duration:g} s before this step")
        if self._paused_for != k:
            self._pause(it.duration)
        self.inner.send_frames(frames)

    def _state_fault(self, k, frames, cls: str, field_name: str, raw: int, expect: str, detail: str):
        out = self._reseal([self._with_field(f, field_name, raw) for f in frames])
        # |theta| beyond THETA_FALL (INT32_MIN is) latches FALL: the firmware checks the fall first
        fall = field_name == "theta"
        self._add(k, cls, expect + ("_fall" if fall else ""), detail, block=LATCH_STEPS + 1)
        for j in range(k + 1, k + LATCH_STEPS):
            self.expect[j] = Fault(j, cls, "latched_fall" if fall else "latched", f"latched since step {k}")
        self.reset_at.add(k + LATCH_STEPS)
        self.expect[k + LATCH_STEPS] = Fault(k + LATCH_STEPS, cls, "reset", f"COMMIT cmd=1 after the latch of step {k}")
        self.inner.send_frames(out)

    def _do_envelope(self, k, it, frames):
        name = self.rng.choice(("xdot", "thetadot", "xddot_d"))
        env = int(self.env_raw[name])
        raw = min(2 ** 31 - 1, env + max(1, env // 2)) * self.rng.choice((1, -1))
        self._state_fault(k, frames, "envelope", name, raw, "latch_envelope",
                          f"{name} raw {raw} beyond the envelope +-{env}")

    def _do_nonfinite(self, k, it, frames):
        name = self.rng.choice([n for n in LAW_INPUTS if n in self.env_raw])   # the inputs the law checks
        self._state_fault(k, frames, "nonfinite", name, -(2 ** 31), "latch_rejected",
                          f"{name} = INT32_MIN (a non-finite state on the wire)")

    def _do_kill(self, k, it, frames):
        assert self.control is not None and self.reopen is not None
        self._add(k, "kill", "restart", "device killed (SIGKILL) and restarted; this step's frames lost")
        self.control.kill()
        logger, self.inner._logger = self.inner._logger, None
        try:
            self.inner.close()
        except Exception:  # noqa: BLE001 -- the far end is dead; closing our side may complain
            pass
        spec = self.control.start()
        self.inner = self.reopen(spec)
        self.inner._logger = logger
        self.spec = self.inner.spec
        # Opening a tty flushes what the new device said at boot; its periodic STATUS (every 100
        # ticks) then shows a fresh device: mode IDLE, last_seq 0. Wait for it (kept for recv).
        until = time.perf_counter() + KILL_BOOT_WAIT
        while time.perf_counter() < until:
            got = self.inner.recv(timeout=until - time.perf_counter())
            if got is None:
                break
            self._pending.append(got)
            if got[0] == self.codec.ids["STATUS"]:
                break
        self._expect_no_reply()

    def _with_field(self, frame: Frame, name: str, raw: int) -> Frame:
        """The frame with one field changed at its source: its E2E header is recomputed."""
        can_id, data = frame
        vals = self.codec.unpack(can_id, data)
        if name not in vals:
            return frame
        vals[name] = raw
        out = self.codec.pack(can_id, vals)
        return can_id, (self.codec.protect(can_id, out) if self.codec.message(can_id).e2e_profile else out)

    def _reseal(self, frames: list[Frame]) -> list[Frame]:
        """COMMIT.parts_crc over the (changed) parts, as a sender that measured them would send."""
        if frames[-1][0] != self._commit:
            return frames
        raw = {}
        for can_id, data in frames[:-1]:
            raw.update(self.codec.unpack(can_id, data))
        if any(k not in raw for k in LAW_INPUTS):
            return frames
        return frames[:-1] + [self._with_field(frames[-1], "parts_crc", self.codec.parts_crc(raw))]

    def _with_cmd(self, frame: Frame, cmd: int) -> Frame:
        if frame[0] not in (self._commit, self._fd_id):
            return frame
        return self._with_field(frame, "cmd", cmd)

    # -- the reply path -----------------------------------------------------------------------
    def _recv(self, timeout: float | None) -> Frame | None:
        if self._pending:
            got = self._pending.popleft()
        else:
            if self._no_reply_until is not None:
                left = self._no_reply_until - time.perf_counter()
                timeout = max(0.0, left) if timeout is None else max(0.0, min(timeout, left))
            got = self.inner.recv(timeout=timeout)
        if got is not None:
            try:
                msg = self.codec.decode_reply(*got)
            except UserError:
                msg = None                 # the runner counts it as a bad frame
            if isinstance(msg, Torque):
                msg = SeqTorque(self._ctr_seq.get(msg.ctr, -1), msg.flags, msg.fault, msg.tau)
                self.seen[max(self.step, 0)].torques.append(msg)
                if self._pause_after is not None and msg.seq == (self.step + 1) & 0xFFFF:
                    # the last TORQUE before a planned pause: make the pause now (see _send)
                    _, seconds = self._pause_after
                    self._pause_after = None
                    self._paused_for = self.step + 1
                    self._pause(seconds)
            elif isinstance(msg, Status):
                self.seen[max(self.step, 0)].statuses.append(msg)
        return got

    def _close(self) -> None:
        self.inner.close()

    def stats(self) -> dict:
        return self.inner.stats() if hasattr(self.inner, "stats") else {}

    def note_event(self, step: int, kind: str, detail: str) -> None:
        self.events[step].append((kind, detail))

    # -- the verdict -------------------------------------------------------------------------
    def evaluate(self, steps_run: int) -> tuple[list[Fault], list[str]]:
        """Check each injected fault's reaction; list what no injected fault explains."""
        return Checker(self, steps_run).run()


class Checker:
    """Compares what the device did with EXPECTED, step by step."""

    # runner event kinds an expectation explains (on its own step; stale_seq on the next one)
    EXPLAINS = {
        "normal": set(), "timeout_or_normal": set(), "timeout": set(),
        "incomplete": {"bit_mismatch"}, "no_reply": {"no_reply"}, "rejected": {"no_reply"},
        "restart": {"no_reply"}, "dup_commit": set(), "dup_fd": set(),
        "latch_envelope": {"bit_mismatch"}, "latch_rejected": {"bit_mismatch"}, "latched": {"bit_mismatch"},
        "latch_rejected_fall": {"bit_mismatch"}, "latched_fall": {"bit_mismatch"},
        "reset": set(),
    }
    # faults: judged from the replies themselves; lateness is not what injection tests (lockstep
    # latency does not fail a run, and --inject runs are lockstep)
    ALWAYS_OK = {"fault", "harness_stall", "late"}

    def __init__(self, link: InjectingLink, steps_run: int):
        self.l, self.n = link, steps_run
        self.F = link._fault_code
        self.seq = lambda k: (k + 1) & 0xFFFF
        # every TORQUE ever received, by sequence number
        self.by_seq: collections.defaultdict[int, list] = collections.defaultdict(list)
        for k, s in link.seen.items():
            for t in s.torques:
                self.by_seq[t.seq].append((k, t))

    def _torques(self, k: int) -> list:
        return [t for _, t in self.by_seq.get(self.seq(k), [])]

    def _statuses(self, lo: int, hi: int) -> list:
        return [s for j in range(lo, hi + 1) for s in self.l.seen.get(j, Seen()).statuses]

    def _name(self, code: int) -> str:
        return next((n for n, v in self.F.items() if v == code), f"UNKNOWN_{code}")

    def _describe(self, k: int) -> str:
        ts = self._torques(k)
        parts = [f"TORQUE fault {self._name(t.fault)} flags 0x{t.flags:02x} tau {t.tau}" for t in ts] or ["no TORQUE"]
        st = [f"STATUS {self._name(s.fault)} (last_seq {s.last_seq}, bad_frames {s.bad_frames})"
              for s in self._statuses(k, k + 1) if s.fault or s.last_seq == 0]
        return "; ".join(parts + st[:3])

    def _one_normal(self, k: int) -> bool:
        ts = self._torques(k)
        return len(ts) == 1 and ts[0].fault == self.F["NONE"]

    def check(self, f: Fault) -> bool:
        k, F, ts = f.step, self.F, self._torques(f.step)
        if f.expect in ("normal", "reset", "timeout_or_normal"):
            return self._one_normal(k)
        if f.expect == "timeout":
            prev = (self.seq(k - 1))
            return self._one_normal(k) and any(s.fault == F["TIMEOUT"] and s.last_seq == prev
                                               for s in self._statuses(k, k))
        if f.expect == "incomplete":
            return len(ts) == 1 and ts[0].fault == F["INCOMPLETE"] and ts[0].tau == 0 and ts[0].flags == 0
        if f.expect == "no_reply":
            return not ts
        if f.expect == "rejected":
            before = ([s.bad_frames for s in self._statuses(0, k - 1)][-1:] or [-1])[0]
            bad = [s for s in self._statuses(k, k + 1) if s.fault == F["BAD_FRAME"]]
            if bad:
                return not ts and bad[0].bad_frames != before
            # A TIMEOUT already current (a pause on our side) stays the reported cause: the packet is
            # then only counted, seen in a later STATUS (docs/firmware.md: garbage does not mask TIMEOUT).
            in_timeout = any(s.fault == F["TIMEOUT"] for s in self._statuses(max(0, k - 2), k + 1))
            later = [s.bad_frames for j in range(k, self.n + 1) for s in self.l.seen.get(j, Seen()).statuses]
            return not ts and in_timeout and any(((c - before) & 0xFFFF) >= 1 for c in later)
        if f.expect in ("dup_commit", "dup_fd"):   # the repeat is a replay: the E2E counter check ignores it
            return (self._one_normal(k)
                    and any(s.fault == F["E2E_COUNTER"] and s.last_seq == self.seq(k) for s in self._statuses(k, k + 1)))
        code = F["FALL"] if f.expect.endswith("_fall") else F["ENVELOPE"]
        if f.expect.startswith(("latch_envelope", "latch_rejected")):
            want = 0x2 | (0x4 if f.expect.startswith("latch_rejected") else 0)
            return len(ts) == 1 and ts[0].fault == code and ts[0].tau == 0 and (ts[0].flags & want) == want
        if f.expect.startswith("latched"):
            return len(ts) == 1 and ts[0].fault == code and ts[0].tau == 0
        if f.expect == "restart":
            idle = self.l.codec.schema.enums["mode"]["IDLE"]
            boot = [s for s in self._statuses(k, k + 1)
                    if s.last_seq == 0 and s.fault == F["NONE"] and s.mode == idle]
            return not ts and bool(boot)
        raise AssertionError(f.expect)

    def run(self) -> tuple[list[Fault], list[str]]:
        l, F = self.l, self.F
        for f in l.faults:
            if f.step >= self.n:
                f.ok, f.observed = None, "not reached (the run ended first)"
                continue
            f.ok = self.check(f)
            f.observed = self._describe(f.step)
            # the promise "next step normal" after every transient fault
            nxt = f.step + 1
            if f.ok and not f.expect.startswith("latch_") and nxt < self.n and nxt not in l.expect:
                if not self._one_normal(nxt):
                    f.ok = False
                    f.observed += f"; next step: {self._describe(nxt)} (not recovered)"
        # the latched and reset steps are checked as part of their fault
        for k, f in l.expect.items():
            if (f.expect.startswith("latched") or f.expect == "reset") and k < self.n:
                owner = next((g for g in l.faults if g.cls == f.cls and g.step < k and k - g.step <= LATCH_STEPS), None)
                if owner is not None and owner.ok and not self.check(f):
                    owner.ok = False
                    owner.observed += f"; step {k} ({f.expect}): {self._describe(k)}"
        unexplained = []
        for k in range(self.n):
            exp = l.expect.get(k)
            allowed = set(self.ALWAYS_OK)
            if exp is not None:
                allowed |= self.EXPLAINS[exp.expect]
            prev = l.expect.get(k - 1)
            if prev is not None and prev.expect in ("dup_commit", "dup_fd", "no_reply", "rejected", "restart"):
                allowed.add("stale_seq")
            for kind, detail in l.events.get(k, []):
                if kind not in allowed:
                    unexplained.append(f"step {k}: {kind}: {detail}")
            if exp is None:
                ts = self._torques(k)
                if any(t.fault for t in ts):
                    unexplained.append(f"step {k}: device fault {self._name(ts[0].fault)} with no fault injected")
            # a STATUS fault must come from an injected fault in the last two steps (or be a TIMEOUT:
            # the runner judges those as harness stalls or device faults itself)
            for s in l.seen.get(k, Seen()).statuses:
                if s.fault in (F["NONE"], F["TIMEOUT"]):
                    continue
                if not any(j in l.expect for j in range(k - 2, k + 1)):
                    unexplained.append(f"step {k}: STATUS fault {self._name(s.fault)} with no fault injected")
        return l.faults, unexplained


def injection_report(link: InjectingLink, faults: list[Fault], unexplained: list[str]) -> dict:
    per = {}
    for f in faults:
        c = per.setdefault(f.cls, {"injected": 0, "verified": 0, "failed": 0, "not_reached": 0,
                                   "expected": EXPECTED[f.cls]})
        c["injected"] += 1
        key = "verified" if f.ok else "not_reached" if f.ok is None else "failed"
        c[key] += 1
    for it in link.plan.items:
        per.setdefault(it.cls, {"injected": 0, "verified": 0, "failed": 0, "not_reached": 0,
                                "expected": EXPECTED[it.cls]})
    for cls, n in link.skipped.items():
        per[cls]["skipped"] = n
    return {
        "spec": link.plan.spec, "seed": link.plan.seed, "classes": per,
        "injected_total": sum(c["injected"] for c in per.values()),
        "verified_total": sum(c["verified"] for c in per.values()),
        "faults": [{"step": f.step, "t": round(f.step * link.dt, 6), "class": f.cls, "detail": f.detail,
                    "expected": f.expect, "observed": f.observed, "ok": f.ok} for f in faults[:MAX_LISTED]],
        "unexplained": unexplained[:MAX_LISTED], "unexplained_total": len(unexplained),
    }


def make_runner(*args, **kw):
    """An InjectRunner (the import of hil.runner is deferred, like cmd_run's)."""
    from hil.runner import Runner

    class InjectRunner(Runner):
        """Runner whose events also reach the checker and whose verdict is the checker's."""

        def _event(self, step, kind, detail):
            super()._event(step, kind, detail)
            self.link.note_event(step, kind, detail)

        def failures(self):
            st = self.stats
            faults, unexplained = self.link.evaluate(st.steps)
            self.injection = injection_report(self.link, faults, unexplained)
            out = []
            bad = [f for f in faults if f.ok is False]
            if bad:
                out.append(f"{len(bad)} injected fault(s) without the expected reaction, e.g. step {bad[0].step} "
                           f"{bad[0].cls} ({bad[0].detail}): expected {bad[0].expect}, observed {bad[0].observed}")
            if unexplained:
                out.append(f"{len(unexplained)} problem(s) no injected fault explains, e.g. {unexplained[0]}")
            if st.aborted:
                out.append("aborted: " + st.aborted)
            return out

        def report(self, wall):
            rep = super().report(wall)
            rep["injection"] = self.injection
            return rep

    return InjectRunner(*args, **kw)


def summary_lines(inj: dict) -> list[str]:
    lines = [f"  injected (--inject {inj['spec']}, seed {inj['seed']}): {inj['injected_total']} fault(s), "
             f"{inj['verified_total']} reaction(s) verified, {inj['unexplained_total']} unexplained problem(s)"]
    for cls, c in sorted(inj["classes"].items()):
        extra = f", {c['failed']} FAILED" if c["failed"] else ""
        extra += f", {c['not_reached']} not reached" if c["not_reached"] else ""
        extra += f", {c['skipped']} skipped (step blocked)" if c.get("skipped") else ""
        lines.append(f"    {cls:<9} injected {c['injected']:>5}, verified {c['verified']:>5}{extra}: {c['expected']}")
    for f in [f for f in inj["faults"] if f["ok"] is False][:5]:
        lines.append(f"    FAILED step {f['step']} {f['class']} ({f['detail']}): expected {f['expected']}, "
                     f"observed {f['observed']}")
    return lines


__all__ = ["CLASSES", "EXPECTED", "DeviceControl", "InjectingLink", "Plan", "make_runner", "parse_inject",
           "summary_lines"]
