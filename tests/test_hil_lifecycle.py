"""`hil run` as a process: the report survives a reader that leaves, a device that dies is a
failed run (exit 1) with the reason in the report, SIGTERM stops and reaps the device and
removes every temporary folder."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from codegen.generate import generate
from host.config import load_config


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return generate(load_config(), tmp_path_factory.mktemp("law"))


def _hil(args, tmp_path, **kw):
    env = dict(os.environ, TMPDIR=str(tmp_path))       # the run's temporary folders land here
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "run", *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def _device_pids(tmp_path) -> list[int]:
    out = subprocess.run(["pgrep", "-f", f"^{tmp_path}/.*/uprise-fw-host "], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def _wait_for_device(tmp_path, timeout=30.0) -> list[int]:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        pids = _device_pids(tmp_path)
        if pids:
            return pids
        time.sleep(0.05)
    raise AssertionError("the host DUT never started")


def test_json_is_written_before_the_summary(tmp_path, law_dir):
    out = tmp_path / "r.json"
    p = _hil(["paper-stabilize", "--dut", "host", "--law", str(law_dir), "--steps", "500", "--json", str(out)],
             tmp_path)
    first = p.stdout.readline()          # like `| head -1`: read one line and leave
    p.stdout.close()
    p.wait(timeout=60)
    assert "PASS" in first
    rep = json.loads(out.read_text())
    assert rep["pass"] and rep["steps"] == 500


def test_device_that_dies_mid_run_fails_the_run_with_the_reason(tmp_path, law_dir):
    out = tmp_path / "r.json"
    p = _hil(["paper-terrain", "--dut", "host", "--law", str(law_dir), "--json", str(out)], tmp_path)
    pids = _wait_for_device(tmp_path)
    time.sleep(1.0)                      # the loop is running now
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 1, err
    rep = json.loads(out.read_text())
    assert not rep["pass"] and rep["aborted"] and "link lost" in rep["aborted"]
    assert 0 < rep["steps"] < 131000
    assert any(f.startswith("aborted:") for f in rep["failures"])


def test_sigterm_stops_and_reaps_the_device_and_removes_its_folders(tmp_path, law_dir):
    p = _hil(["paper-terrain", "--dut", "host"], tmp_path)       # no --law: it generates one too
    _wait_for_device(tmp_path)
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 143, err
    assert "terminated" in err
    assert _device_pids(tmp_path) == []
    left = [x.name for x in tmp_path.iterdir() if x.name.startswith("uprise-")]
    assert left == [], left
