"""Robustness campaigns (host/campaign.py, `hil campaign`): variants, summary, pool and Dask."""
from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from host.campaign import PARAMS, Variant, corners, monte_carlo, run_campaign, run_variant, summarise
from host.config import CONFIG_DIR
from host.errors import UserError


def test_corners_are_the_32_sign_combinations():
    cs = corners(0.2)
    assert len(cs) == 32 and len({lab for lab, _ in cs}) == 32
    for _lab, sc in cs:
        assert set(sc) == set(PARAMS) and all(v in (0.8, 1.2) for v in sc.values())


def test_monte_carlo_draws_are_seeded_and_within_the_spread():
    a, b = monte_carlo(50, 0.2, 7), monte_carlo(50, 0.2, 7)
    assert a == b and a != monte_carlo(50, 0.2, 8)
    assert all(0.8 <= v <= 1.2 for _, sc in a for v in sc.values())


def test_variant_changes_the_plant_not_the_controller(tmp_path):
    nominal = run_variant("robust-stabilize", None, Variant("n", tuple((p, 1.0) for p in PARAMS), "dissipative"))
    heavy = Variant("h", (("m_p", 1.2), ("m_w", 0.8)), "dissipative")
    assert nominal["metrics"]["settling_time_x"] <= 2.0          # the shipped design, nominal plant
    # m_p up, m_w down: theta_s of the real plant is below the law's nominal theta_d. Without
    # the tilt observer that leaves a steady offset (docs/robust-law.md, "tilt observer");
    # with it (robust.toml) the offset goes
    off = tmp_path / "robust-no-tilt.toml"
    off.write_text(re.sub(r"^tilt_(observer_gain|gain) = .*$", r"tilt_\1 = 0.0",
                          (CONFIG_DIR / "robust.toml").read_text(), flags=re.M))
    without = run_variant("robust-stabilize", str(off), heavy)["metrics"]
    with_tilt = run_variant("robust-stabilize", None, heavy)["metrics"]
    assert abs(without["steady_x_error"]) > 0.02 > 0.002 > abs(with_tilt["steady_x_error"])
    assert abs(nominal["metrics"]["steady_x_error"]) < 0.002
    assert with_tilt["settling_time_x"] <= 2.5 and without["settling_time_x"] is None


def test_corners_campaign_meets_every_target():
    """The issue's robustness targets on robust-stabilize: every +-20 % corner, both friction
    models (settles <= 2.5 s, dip >= -0.17 rad, peak torque <= 5 N m, peak tilt < 1 rad)."""
    rep = run_campaign("robust-stabilize", use_corners=True, frictions=("dissipative", "as-printed"))
    s = rep["summary"]
    assert s["runs"] == 64 and s["fell"] == 0
    assert s["all_met"], {k: (t["met"], t["worst"], t["worst_run"]) for k, t in s["targets"].items()}


def test_summary_counts_and_worst_case():
    res = [{"label": "a", "friction": "dissipative", "metrics": {"max_abs_x_err": 0.1, "peak_abs_tau": 2.0}},
           {"label": "b", "friction": "as-printed", "metrics": {"max_abs_x_err": 0.3, "peak_abs_tau": 1.0}},
           {"label": "c", "friction": "dissipative", "ended": "fell at t = 1 s"}]
    s = summarise(res, "terrain")
    t = s["targets"]["max_abs_x_err"]
    assert (t["met"], t["worst_run"], s["fell"], s["all_met"]) == (1, "c (dissipative)", 1, False)
    assert s["targets"]["peak_abs_tau"]["met"] == 2


@pytest.mark.parametrize("kw,message", [
    ({"use_corners": False, "mc": 0}, r"^nothing to run"),
    ({"spread": 1.5}, r"^--spread: must be in \[0, 1\)"),
    ({"mc": -1, "use_corners": False}, r"^--mc: must be non-negative"),
    ({"law": "fpga"}, r"^--law: must be one of float, c"),
    ({"frictions": ("sticky",)}, r"^--friction: must be one of"),
])
def test_bad_campaign_arguments(kw, message):
    with pytest.raises(UserError, match=message):
        run_campaign("robust-stabilize", **kw)


def test_local_pool_and_dask_cluster_give_the_same_runs():
    from dask.distributed import LocalCluster

    kw = dict(use_corners=False, mc=3, spread=0.2, seed=4, frictions=("dissipative", "as-printed"))
    local = run_campaign("robust-stabilize", workers=2, **kw)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        remote = run_campaign("robust-stabilize", scheduler=cluster.scheduler_address, **kw)
    assert len(local["results"]) == 6
    assert json.dumps(local["results"], sort_keys=True) == json.dumps(remote["results"], sort_keys=True)
    assert local["summary"] == remote["summary"]


def test_c_law_campaign_matches_the_float_law():
    kw = dict(use_corners=False, mc=1, seed=1, workers=1)
    f = run_campaign("robust-stabilize", law="float", **kw)["results"][0]["metrics"]
    c = run_campaign("robust-stabilize", law="c", **kw)["results"][0]["metrics"]
    assert abs(f["pulse_min_theta_err"] - c["pulse_min_theta_err"]) < 1e-4
    assert abs(f["peak_abs_tau"] - c["peak_abs_tau"]) < 1e-3


def test_cli_writes_json_and_histograms(tmp_path):
    js = tmp_path / "c.json"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "campaign", "robust-stabilize", "--mc", "2", "--workers", "1",
                        "--friction", "both", "--json", str(js), "--plot", str(tmp_path / "p")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(js.read_text())
    assert rep["summary"]["runs"] == 4 and rep["frictions"] == ["dissipative", "as-printed"]
    assert (tmp_path / "p" / "campaign-robust-stabilize-float.png").stat().st_size > 1000
    assert "settling_time_x" in r.stdout and "met by" in r.stdout


def test_cli_unreachable_scheduler_is_a_one_line_error():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "campaign", "robust-stabilize", "--mc", "1",
                        "--scheduler", "tcp://127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--scheduler tcp://127.0.0.1:9: cannot connect" in r.stderr
