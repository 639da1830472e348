"""The emulated board on the outside world: bridges, the lockstep clock, per-step profile.

``EmuSession(machine, control_hz)`` owns a Machine and connects it:
- ``attach_pty()``: USART1 <-> a pty pair (returns the slave path; any serial link opens it);
- ``attach_can(interface, channel)``: bxCAN <-> a python-can bus (``socketcan``/``vcan0``, or
  the in-process ``virtual`` bus). The bridge is the other node on the bus: it acknowledges
  the device's frames (without a bridge every transmission is an ACK error).
``start()`` runs the emulator in a thread, ``stop()`` ends it; ``profile()`` is the report.

Time is the emulator's (cycles of the core clock). Host input is given arrival times in
emulated time, never from the wall clock, so a lockstep run is repeatable bit for bit:
- a request (serial packets, or CAN frames, up to the packet/frame that carries COMMIT or
  STATE_FD) starts at ``max(next_gate, reply time)``; its bytes/frames then arrive back to
  back at the line rate (USART frame time from BRR, CAN frame bits at the BTR bit rate);
- ``next_gate`` = that request's start + one control period: between two requests exactly
  one control period of emulated time passes, as on a real 1 kHz bus;
- the emulator runs ahead only to the point where it needs the next host input, then waits
  (wall clock) for it; if the device does not answer a request it keeps running for up to
  ``NO_REPLY_WAIT_S`` of emulated time (its own TIMEOUT shows up then).
Only a request that never completes (no COMMIT) depends on the wall clock: after
``INCOMPLETE_GRACE_S`` of host silence it is closed where it is.

Per step (one TORQUE reply): cycles in exception handlers, in ``uprise_law_step``, busy
cycles (not sleeping), and latency from the end of the COMMIT (or STATE_FD) frame to the end
of the TORQUE frame on the wire.
"""
from __future__ import annotations

import os
import select
import threading
import time
import tty

from hil import framing

from .bxcan import CanFrame
from .core import Machine
from .periph import EmuError

NO_REPLY_WAIT_S = 0.5
INCOMPLETE_GRACE_S = 0.25
WAIT_POLL_S = 0.05


class _Schema:
    def __init__(self):
        from codegen.proto import load_schema

        ids = {m.name: m.id for m in load_schema().messages}
        self.commit = {ids["COMMIT"], ids["STATE_FD"], ids["SENSE"]}   # a frame that ends a request
        self.torque = {ids["TORQUE"], ids["TORQUE_C"]}                  # ... and its reply


class EmuSession:
    def __init__(self, machine: Machine, control_hz: float):
        self.m = machine
        self.control_hz = float(control_hz)
        self.ids = _Schema()
        self.kind: str | None = None
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._calls: list = []
        self._calls_lock = threading.Lock()
        # lockstep gate (emulated cycles)
        self.req_open = False
        self.req_start = 0
        self.next_gate = None
        self.awaiting = False
        self.reply_at = 0
        self.commit_at = None
        self.line_t = 0
        self.last_arrival = 0
        self._last_input_wall = time.monotonic()
        # profile
        self.steps: list[tuple[int, int, int, int]] = []   # (isr, law, busy, latency) cycles per reply
        self._snap = (0, 0, 0)
        self._law_t0 = None
        self._law_isr0 = 0
        self._law_last = 0
        self.law_calls = 0
        self.cpu_s = 0.0              # CPU time of the emulator thread (its own cost, whatever the load)
        self.hz_at_reply: list[int] = []
        self._install_law_probe()

    # -- profiling ------------------------------------------------------------------------
    def _install_law_probe(self) -> None:
        entry = self.m.symbols.get("uprise_law_step")
        if entry is None:
            return
        self._returns: set[int] = set()

        def on_entry(m):
            self._law_t0 = m.block_start_cycle()
            self._law_isr0 = m.isr_cycles
            ret = m.uc.reg_read(_LR) & ~1
            if ret not in self._returns:
                self._returns.add(ret)
                m.probe(ret, on_return)

        def on_return(m):
            if self._law_t0 is not None:
                self._law_last = m.block_start_cycle() - self._law_t0 - (m.isr_cycles - self._law_isr0)
                self._law_t0 = None
                self.law_calls += 1

        self.m.probe(entry, on_entry)

    def _on_reply(self, cycle: int) -> None:
        m = self.m
        isr0, busy0, law_calls0 = self._snap
        busy = (m.cyc - m.sleep_cycles)
        lat = cycle - self.commit_at if self.commit_at is not None else 0
        law = self._law_last if self.law_calls != law_calls0 else 0
        self.steps.append((m.isr_cycles - isr0, law, busy - busy0, lat))
        self.hz_at_reply.append(m.hz)
        self._snap = (m.isr_cycles, busy, self.law_calls)
        self.awaiting = False
        self.reply_at = cycle
        self.commit_at = None
        m.request_yield()            # hand the reply over now, not at the end of the slice

    def profile(self) -> dict:
        """Per-step cycle statistics, stack high-water mark, resets and faults of the run."""
        m = self.m
        hz = m.hz
        out = {"board": m.spec.name, "core": m.spec.core, "sysclk_hz": hz, "cycle_model": {
            "source": "hil/emu/cycles.py (Cortex-M3/M4 TRM instruction timings, flash wait states)",
            "flash_ws_non_sequential": m.model.flash_ws, "taken_branch_penalty": m.model.taken_branch_penalty,
            "exception_entry": m.model.exc_entry, "exception_exit": m.model.exc_exit},
            "replies": len(self.steps), "stack_high_water_bytes": m.stack_high_water(),
            "stack_region_bytes": m.stack_reserved, "resets": [c for _, c in m.resets],
            "faults": m.faults[:20], "violations": m.violations[:20], "exceptions_taken": m.n_exceptions,
            "emulated_s": round(m.cyc / hz, 6), "emulator_cpu_s": round(self.cpu_s, 3),
            "emulator_fast_path": m.fast_stats(),
            "emulator_cpu_us_per_step": round(self.cpu_s / len(self.steps) * 1e6, 1) if self.steps else None}
        names = ("isr", "law", "busy", "latency")
        for k, name in enumerate(names):
            vals = sorted(s[k] for s in self.steps)
            if not vals:
                out[f"{name}_cycles"] = None
                continue
            n = len(vals)
            out[f"{name}_cycles"] = {"mean": round(sum(vals) / n, 1), "p50": vals[n // 2],
                                     "p99": vals[min(n - 1, int(0.99 * n))], "max": vals[-1], "min": vals[0]}
        if self.steps:
            lat = sorted(s[3] for s in self.steps)
            out["latency_us"] = {"p50": round(lat[len(lat) // 2] / hz * 1e6, 2),
                                 "max": round(lat[-1] / hz * 1e6, 2)}
            out["worst_step_us"] = round(max(s[2] for s in self.steps) / hz * 1e6, 2)
        if m.usart is not None:
            out["usart"] = dict(m.usart.stats)
        if m.can is not None:
            out["can"] = dict(m.can.stats, tec=m.can.tec, rec=m.can.rec)
        return out

    # -- lockstep gate ----------------------------------------------------------------------
    def period(self) -> int:
        return self.m.cycles(1.0 / self.control_hz)

    def horizon(self) -> int:
        if self.next_gate is None:
            self.next_gate = self.period()
        if self.req_open:
            return self.last_arrival
        if self.awaiting:
            return self.next_gate + self.m.cycles(NO_REPLY_WAIT_S)
        return max(self.next_gate, self.reply_at)

    def _begin_item(self) -> int:
        """Arrival base of the next host item (opens a request when none is open)."""
        if not self.req_open:
            start = self.horizon() if not self.awaiting else self.next_gate
            self.req_open = True
            self.req_start = start
            self.line_t = max(self.line_t, start)
        return self.line_t

    def _end_request(self, at: int) -> None:
        self.req_open = False
        self.awaiting = True
        self.commit_at = at
        self.next_gate = self.req_start + self.period()

    def _close_incomplete(self) -> None:
        self.req_open = False
        self.awaiting = False
        self.next_gate = self.req_start + self.period()

    # -- serial bridge ------------------------------------------------------------------
    def attach_pty(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        self.kind = "serial"
        self._master, self._slave = master, slave
        self._rx_pkt = bytearray()
        self._tx_pkt = bytearray()
        self._out = bytearray()
        self.m.usart.on_tx = self._uart_tx
        self.m.usart.hand_over_on(0)         # a packet ends with 0x00: the reply check needs it at once
        return os.ttyname(slave)

    def _uart_tx(self, byte: int, cycle: int) -> None:
        self._out.append(byte)
        if byte == 0:
            body, self._tx_pkt = bytes(self._tx_pkt), bytearray()
            try:
                recs = framing.decode_packet(body) if body else []
            except framing.FramingError:
                recs = []
            if any(i in self.ids.torque for i, _ in recs):
                self._on_reply(cycle)
        else:
            self._tx_pkt.append(byte)

    def _serial_input(self, data: bytes) -> None:
        start = 0
        for i, b in enumerate(data):
            if b != 0:
                self._rx_pkt.append(b)
                continue
            body, self._rx_pkt = bytes(self._rx_pkt), bytearray()
            chunk = data[start:i + 1]
            start = i + 1
            base = self._begin_item()
            self.line_t = self.last_arrival = self.m.usart.schedule_rx(base, chunk)
            try:
                recs = framing.decode_packet(body) if body else []
            except framing.FramingError:
                recs = []
            if any(r in self.ids.commit for r, _ in recs):
                self._end_request(self.line_t)
        if start < len(data):
            base = self._begin_item()
            self.line_t = self.last_arrival = self.m.usart.schedule_rx(base, data[start:])

    def _flush_serial(self) -> None:
        while self._out:
            n = os.write(self._master, bytes(self._out))
            del self._out[:n]

    # -- CAN bridge ---------------------------------------------------------------------
    def attach_can(self, interface: str, channel: str) -> None:
        import can

        if self.m.can is None:
            raise EmuError(f"the {self.m.spec.name} has no CAN controller: use a serial link")
        try:
            self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        except (OSError, can.CanError) as exc:
            raise EmuError(f"--dut emu: cannot open CAN {interface} {channel!r}: {exc}") from None
        self.kind = "can"
        self._can_fd = self.bus.fileno() if interface == "socketcan" else None
        self.m.can.bus_attached = True
        self.m.can.on_tx = self._can_tx
        self.fd_frames_seen = 0

    def _can_tx(self, fr: CanFrame, cycle: int) -> None:
        import can

        self.bus.send(can.Message(arbitration_id=fr.id, is_extended_id=fr.ext, is_remote_frame=fr.rtr,
                                  data=fr.data, dlc=len(fr.data)))
        if fr.id in self.ids.torque and not fr.ext:
            self._on_reply(cycle)

    def _can_input(self, msg) -> None:
        if msg.is_error_frame:
            return
        if msg.is_fd:
            self.fd_frames_seen += 1   # a classic controller answers an FD frame with an error frame
            return
        fr = CanFrame(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, bytes(msg.data))
        base = self._begin_item()
        self.line_t = self.last_arrival = self.m.can.schedule_rx(base, [fr])
        if fr.id in self.ids.commit and not fr.ext:
            self._end_request(self.line_t)

    # -- the loop -----------------------------------------------------------------------
    def _pump(self, timeout: float) -> bool:
        got = False
        if self.kind == "serial":
            r, _, _ = select.select([self._master], [], [], timeout)
            if r:
                try:
                    data = os.read(self._master, 4096)
                except OSError:          # EIO: nobody has the slave open (the harness left)
                    data = b""
                if data:
                    self._serial_input(data)
                    got = True
        elif self.kind == "can":
            msg = self.bus.recv(timeout=timeout)
            while msg is not None:
                self._can_input(msg)
                got = True
                msg = self.bus.recv(timeout=0)
        else:
            time.sleep(timeout)
        if got:
            self._last_input_wall = time.monotonic()
        return got

    def _flush(self) -> None:
        if self.kind == "serial":
            self._flush_serial()

    def call(self, fn, timeout: float = 10.0):
        """Run ``fn(machine)`` in the emulator thread between two passes (unicorn is not
        thread-safe: fault injection from a test goes through here); returns its result."""
        if self._thread is None:
            return fn(self.m)
        done = threading.Event()
        box = {}

        def job():
            try:
                box["value"] = fn(self.m)
            except BaseException as exc:  # noqa: BLE001 -- re-raised in the caller
                box["error"] = exc
            done.set()

        with self._calls_lock:
            self._calls.append(job)
        if not done.wait(timeout):
            raise EmuError("the emulator thread did not run the call")
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def step(self, wait: float = WAIT_POLL_S) -> None:
        """One pass: take host input, run to the horizon, hand the output over."""
        if self._calls:
            with self._calls_lock:
                calls, self._calls = self._calls, []
            for job in calls:
                job()
        self._pump(0)
        h = self.horizon()
        if self.m.cyc < h:
            self.m.run(h)
            self._flush()
            return
        self._flush()
        if not self._pump(wait) and self.req_open and \
                time.monotonic() - self._last_input_wall > INCOMPLETE_GRACE_S:
            self._close_incomplete()

    def boot(self, limit_s: float = 0.2) -> None:
        """Run the reset sequence until the firmware first sleeps (clocks, drivers, boot
        STATUS done); the first request may arrive from then on."""
        m = self.m
        end = m.cyc + m.cycles(limit_s)
        while not m.sleeping and m.cyc < end:
            m.run(m.cyc + 2000)
        if not m.sleeping:
            raise EmuError(f"the {m.spec.name} firmware did not reach its idle loop within {limit_s} s of "
                           f"emulated time (pc 0x{m.pc:08x})")
        self.next_gate = m.cyc
        self._flush()

    def start(self) -> None:
        self.boot()
        self._thread = threading.Thread(target=self._loop, name="uprise-emu", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        t0 = time.thread_time()
        try:
            while not self._stop.is_set():
                self.step()
                self.cpu_s = time.thread_time() - t0
        except BaseException as exc:  # noqa: BLE001 -- reported by stop()/check()
            self.error = exc
            if self.kind == "serial":
                os.close(self._master)   # the harness sees the line go dead at once
                self.kind = None

    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        if self.kind == "serial":
            os.close(self._master)
        if getattr(self, "_slave", None) is not None:
            os.close(self._slave)
            self._slave = None
        if self.kind == "can":
            self.bus.shutdown()
        self.kind = None


from unicorn.arm_const import UC_ARM_REG_LR as _LR  # noqa: E402
