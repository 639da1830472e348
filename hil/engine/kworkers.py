"""Raise the kernel's workqueue threads to SCHED_FIFO for a real-time run over a pty.

Every byte written to a pty reaches the other side through ``flush_to_ldisc``, which the
kernel runs in a workqueue thread (``kworker/u*`` for the unbound queue, ``kworker/N:*``
per CPU), at SCHED_OTHER. The loop and the host DUT can be SCHED_FIFO, yet each request and
each reply still waits for a time-shared kworker: on a busy machine that is where the
late replies of a pty real-time run come from (docs/hil.md, "Real time over a pty").
This is the usual real-time rig set-up (PREEMPT_RT users raise irq threads the same way):
for the run, the kworkers get a FIFO priority above the loop's and the device's (their work
is a few microseconds a byte batch; at 40, below the loop, a kworker woken on the loop's CPU
waited out the loop's final spin and the idle-machine figures got worse: docs/hil.md) and
above every ordinary process; afterwards each one we changed gets its old policy back.

Opt-in (``hil run --realtime --rt-kworkers``, ``python3 -m hil.bench_rt --kworkers``):
it changes threads that are not ours, and needs CAP_SYS_NICE. Kworkers the kernel creates
during the run keep SCHED_OTHER: the boost is best effort, and says how many it raised.
"""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path

KWORKER = re.compile(r"^kworker/(u\d+|\d+):")   # unbound and per-CPU workers (not the rescuers "R-")
DEFAULT_PRIORITY = 60


def _kworkers(proc: Path = Path("/proc")) -> list[int]:
    pids = []
    for d in proc.iterdir():
        if not d.name.isdigit():
            continue
        try:
            comm = (d / "comm").read_text().strip()
        except OSError:
            continue
        if KWORKER.match(comm):
            pids.append(int(d.name))
    return sorted(pids)


def _is_kworker(pid: int) -> bool:
    try:
        return bool(KWORKER.match(Path(f"/proc/{pid}/comm").read_text().strip()))
    except OSError:
        return False


class KworkerBoost:
    """Context manager: kworkers at SCHED_FIFO ``priority`` inside, their old policy after."""

    def __init__(self, priority: int = DEFAULT_PRIORITY, enabled: bool = True, who: str = "hil run"):
        self.priority, self.enabled, self.who = priority, enabled, who
        self.changed: list[tuple[int, int, int]] = []   # (pid, old policy, old priority)
        self.refused = 0

    def __enter__(self):
        if not self.enabled:
            return self
        for pid in _kworkers():
            try:
                old = os.sched_getscheduler(pid)
                prio = os.sched_getparam(pid).sched_priority
                if old == os.SCHED_FIFO and prio >= self.priority:
                    continue
                os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(self.priority))
                self.changed.append((pid, old, prio))
            except PermissionError:
                self.refused += 1
            except (ProcessLookupError, OSError):
                continue                                   # the worker exited meanwhile
        if self.refused and not self.changed:
            print(f"{self.who}: warning: --rt-kworkers refused (needs CAP_SYS_NICE): pty replies will wait "
                  f"for time-shared kernel threads", file=sys.stderr)
        return self

    def __exit__(self, *exc):
        for pid, policy, prio in self.changed:
            if not _is_kworker(pid):                       # gone, or the pid is someone else's now
                continue
            try:
                os.sched_setscheduler(pid, policy, os.sched_param(prio))
            except OSError:
                pass
        self.changed.clear()

    def describe(self) -> str:
        if not self.enabled:
            return ""
        return f"kworkers FIFO {self.priority} ({len(self.changed)})" if self.changed else "kworkers refused"
