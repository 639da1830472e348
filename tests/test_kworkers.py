"""--rt-kworkers: the kernel's workqueue threads get SCHED_FIFO for the run and their own
policy back afterwards (hil/engine/kworkers.py)."""
from __future__ import annotations

import os

import pytest

from hil.engine.kworkers import KWORKER, KworkerBoost, _kworkers


def _policies(pids):
    out = {}
    for pid in pids:
        try:
            out[pid] = (os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority)
        except OSError:
            pass
    return out


def test_pattern_takes_workers_not_rescuers():
    assert KWORKER.match("kworker/u9:0") and KWORKER.match("kworker/1:2H-kblockd") and KWORKER.match("kworker/0:1")
    assert not KWORKER.match("kworker/R-rcu_gp") and not KWORKER.match("ksoftirqd/0")


@pytest.mark.skipif(os.geteuid() != 0, reason="needs CAP_SYS_NICE (CI runs as root)")
def test_boost_raises_and_restores():
    before = _policies(_kworkers())
    assert before, "no kworker threads found in /proc"
    with KworkerBoost(priority=7) as kw:
        assert kw.changed and not kw.refused
        during = _policies(p for p, _, _ in kw.changed)
        assert during and all(v == (os.SCHED_FIFO, 7) for v in during.values())
        assert kw.describe().startswith("kworkers FIFO 7")
    after = _policies(before)
    assert all(after[p] == before[p] for p in after), "a kworker kept the boost"


def test_disabled_touches_nothing():
    before = _policies(_kworkers())
    with KworkerBoost(enabled=False) as kw:
        assert kw.changed == [] and kw.describe() == ""
        after = _policies(before)
        assert all(after[p] == before[p] for p in after)
