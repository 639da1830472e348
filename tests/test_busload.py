"""Bus-load figures: the frame bit counts of ISO 11898-1 and the per-step load."""
from __future__ import annotations

import pytest

from hil import busload


@pytest.mark.parametrize("n, nominal, worst", [(8, 111, 135), (4, 79, 95), (2, 63, 75), (0, 47, 55)])
def test_classic_frame_bits(n, nominal, worst):
    assert busload.classic_bits(n) == (nominal, worst)


def test_classic_profiles_at_500k():
    full = busload.step_report("can", 1000, 500000, request=[(8, False)] * 5, reply=[(8, False)])
    assert (full["bits_per_step_nominal"], full["bits_per_step_worst"]) == (666, 810)
    assert full["load_pct"] == 133.2 and full["load_worst_pct"] == 162.0
    compact = busload.step_report("can", 1000, 500000, request=[(8, False)], reply=[(4, False)])
    assert compact["bits_per_step_worst"] == 230 and compact["load_worst_pct"] == 46.0


def test_fd_frame_bits():
    (a, d), (aw, dw) = busload.fd_bits(48)
    assert a == 17 + 13 and d == 1 + 4 + 8 * 48 + 4 + 21       # CRC-21 above 16 bytes
    (a8, d8), _ = busload.fd_bits(8)
    assert d8 == 1 + 4 + 64 + 4 + 17
    assert aw > a and dw > d
    # at equal rates an FD frame of 8 bytes costs more than a classic one (longer CRC)
    r = busload.step_report("can", 1000, 1000000, 1000000, request=[(8, True)])
    assert r["bits_per_step_nominal"] > busload.classic_bits(8)[0]


def test_fd_needs_a_data_rate():
    with pytest.raises(ValueError):
        busload.can_step([(48, True)], 500000)
