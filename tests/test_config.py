"""Every bad configuration or scenario gets a one-line error naming the field."""
import subprocess
import sys
import tomllib

import pytest

from host.config import DEFAULT_CONFIG, from_mapping, load_config
from host.errors import ConfigError, UserError
from host.scenario import SCENARIO_DIR, from_mapping as scenario_from_mapping

BASE = tomllib.loads(DEFAULT_CONFIG.read_text())


def _with(section, field, value):
    raw = {k: dict(v) for k, v in BASE.items()}
    if value is None:
        del raw[section][field]
    else:
        raw[section][field] = value
    return raw


@pytest.mark.parametrize("section,field,value,message", [
    ("controller", "p1", 8, r"^controller\.p1: must be a positive odd integer, got 8$"),
    ("controller", "q2", -3, r"^controller\.q2: must be a positive odd integer"),
    ("controller", "q1", 13.0, r"^controller\.q1: must be an integer, got 13\.0$"),
    ("controller", "alpha1", 0.0, r"^controller\.alpha1: must be positive"),
    ("controller", "eta", -1.0, r"^controller\.eta: must be positive"),
    ("controller", "epsilon", "1", r"^controller\.epsilon: must be a number"),
    ("controller", "beta2", -0.1, r"^controller\.beta2: must be non-negative"),
    ("controller", "k2", None, r"^controller\.k2: missing$"),
    ("controller", "switching", "sat", r"^controller\.switching: must be 'tanh' or 'sign'"),
    ("controller", "gamma", 1.0, r"^controller\.gamma: unknown field"),
    ("plant", "r", 0.0, r"^plant\.r: must be positive"),
    ("plant", "m_p", float("nan"), r"^plant\.m_p: must be finite"),
    ("rate", "plant_dt", 0.0003, r"^rate\.plant_dt: the control period 0\.001 s must be a whole multiple"),
    ("envelope", "phi", 1.2, r"^envelope\.phi: .* beyond the largest slope with an equilibrium"),
    ("envelope", "theta", 0.2, r"^envelope\.theta: .* does not contain the equilibrium tilt"),
    ("limits", "torque", 0.0, r"^limits\.torque: must be positive"),
    ("limits", "timeout_ms", 1e14, r"^limits\.timeout_ms: at most 2\^32 - 1 control periods"),
    ("rate", "control_hz", 999.5, r"^rate\.control_hz: must be a whole number of Hz, got 999\.5$"),
])
def test_bad_field(section, field, value, message):
    with pytest.raises(ConfigError, match=message) as err:
        from_mapping(_with(section, field, value))
    assert "\n" not in str(err.value)


def test_switching_denominator_that_changes_sign_is_refused():
    raw = _with("controller", "k1", 20.0)
    with pytest.raises(ConfigError, match=r"^controller\.k1/k2: k1 g1 \+ k2 g2 changes sign over the envelope \(from -?[0-9.]+ to [0-9.]+"):
        from_mapping(raw)


def test_denominator_too_close_to_zero_is_refused():
    # k1 such that the denominator is one-signed but nearly vanishes at the edge of the envelope
    raw = _with("controller", "k1", 18.5)
    with pytest.raises(ConfigError, match=r"^controller\.k1/k2: k1 g1 \+ k2 g2 comes within [0-9.]+ of zero over the envelope"):
        from_mapping(raw)


def test_missing_section_and_unknown_section():
    raw = {k: v for k, v in BASE.items() if k != "rate"}
    with pytest.raises(ConfigError, match=r"^rate: missing section$"):
        from_mapping(raw)
    with pytest.raises(ConfigError, match=r"^extra: unknown section"):
        from_mapping({**BASE, "extra": {}})


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"config file .*nope\.toml: not found"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant\nm_w = 1")
    with pytest.raises(ConfigError, match=r"not valid TOML"):
        load_config(bad)


def test_q_less_than_p_is_accepted():
    cfg = load_config(overrides={"controller": {"p1": 13, "q1": 9}})
    assert cfg.controller.p1 == 13


def test_digest_is_stable_and_content_based():
    assert load_config().digest() == load_config().digest()
    assert load_config(overrides={"controller": {"eta": 2.0}}).digest() != load_config().digest()


def _scenario_raw(name="paper-stabilize"):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.mark.parametrize("patch,message", [
    (lambda r: r.update(friction="sticky"), r"friction: must be one of dissipative, as-printed, none"),
    (lambda r: r["terrain"].update(segments=[{"slope_deg": 70.0}]), r"slope 70\.00 deg has no equilibrium"),
    (lambda r: r["terrain"].update(segments=[{"slope_deg": 25.0}]), r"slope 25\.00 deg is outside the envelope"),
    (lambda r: r["reference"].update(kind="sine"), r"reference\.kind: must be 'step' or 'velocity'"),
    (lambda r: r["disturbance"][0].update(t_end=5.0), r"disturbance\[0\]\.t_end: must be after t_start"),
    (lambda r: r["initial"].update(theta="0.2"), r"initial\.theta: must be a finite number"),
    (lambda r: r.update(duration=-1.0), r"duration: must be positive"),
    (lambda r: r.update(noise={"theta_std": -0.1}), r"noise\.theta_std: must be non-negative"),
    (lambda r: r["terrain"].update(segments=[{"until": 5.0, "slope_deg": 0.0}, {"until": 3.0, "slope_deg": 1.0}, {"slope_deg": 0.0}]),
     r"terrain\.segments\[1\]\.until: must be beyond the previous end 5 m"),
    (lambda r: r["terrain"].update(segments=[{"until": 5.0, "height": 9.0}, {"slope_deg": 0.0}]),
     r"terrain\.segments\[0\]\.height: rise 9 m over 5 m is steeper than vertical"),
    (lambda r: r.update(colour="red"), r"colour: unknown field"),
])
def test_bad_scenario(patch, message):
    raw = _scenario_raw()
    patch(raw)
    with pytest.raises(UserError, match=message) as err:
        scenario_from_mapping(raw, name="s")
    assert "\n" not in str(err.value)


def test_cli_reports_bad_input_in_one_line(tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace("p1 = 9", "p1 = 4"))
    r = subprocess.run([sys.executable, "-m", "hil.cli", "sim", "paper-stabilize", "--config", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == "hil: error: controller.p1: must be a positive odd integer, got 4"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "sim", "no-such"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "scenario 'no-such': not found" in r.stderr
