"""A real package: the wheel carries everything (templates, schema, firmware sources, linker
scripts, UML files), and the tools work from an installed copy in any folder.

The wheel is installed without dependencies into a fresh venv outside the checkout; the
dependencies come from this test's own environment through a .pth line (no network)."""
from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    import shutil

    tmp = tmp_path_factory.mktemp("pkg")
    src = tmp / "src"                     # a copy: building writes build/ and *.egg-info into the tree
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "out", "__pycache__",
                                                             "*.egg-info", ".pytest_cache", ".hypothesis"))
    wheels = tmp / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(wheels), str(src)], check=True, capture_output=True, text=True, cwd=tmp)
    whl = next(wheels.glob("uprise-*.whl"))
    venv = tmp / "v"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    vpy = venv / "bin" / "python"
    purelib = subprocess.run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    deps = [p for p in {sysconfig.get_paths()["purelib"], *site.getsitepackages()} if "site-packages" in p]
    Path(purelib, "_uprise_test_deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(vpy), "install", "-q", "--no-deps", str(whl)],
                   check=True, capture_output=True, text=True)
    work = tmp / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("UPRISE_")}
    env.update(HOME=str(tmp / "home"), PATH=f"{venv / 'bin'}:{env.get('PATH', '')}")
    return venv, work, env, whl


def _run(args, installed, **kw):
    venv, work, env, _ = installed
    return subprocess.run(args, cwd=work, env=env, capture_output=True, text=True, timeout=600, **kw)


def test_wheel_carries_the_firmware_templates_and_schema(installed):
    import zipfile

    names = set(zipfile.ZipFile(installed[3]).namelist())
    for need in ["uprise_firmware/app/app.c", "uprise_firmware/stm32/ld/f405.ld", "uprise_firmware/common/serlink.c",
                 "uprise_firmware/hostport/main.c", "codegen/schema/messages.toml", "codegen/templates/uprise_law.c.j2",
                 "hil/engine/engine.c", "hil/engine/plant.h.j2", "hil/uml/init.sh", "host/config/paper.toml",
                 "host/scenarios/paper-terrain.toml"]:
        assert need in names, need


def test_installed_copy_is_what_runs(installed):
    venv = installed[0]
    r = _run([str(venv / "bin" / "python"), "-c",
              "import codegen.paths as p, host, hil; print(p.FIRMWARE_DIR); print(p.BUILD_DIR); print(host.__file__)"],
             installed)
    fw, build, host_file = r.stdout.split()
    assert str(venv) in fw and str(venv) in host_file, r.stdout
    assert str(ROOT) not in build and build.endswith(".cache/uprise")


def test_codegen_build_stm32_and_host_from_any_folder(installed):
    venv = installed[0]
    r = _run([str(venv / "bin" / "codegen"), "build", "--target", "stm32", "--out", "o"], installed)
    assert r.returncode == 0, r.stderr
    assert list((installed[1] / "o").rglob("*.elf")) and list((installed[1] / "o").rglob("*.hex"))
    r = _run([str(venv / "bin" / "codegen"), "build", "--target", "host", "--out", "h"], installed)
    assert r.returncode == 0, r.stderr
    assert list((installed[1] / "h").rglob("uprise-fw-host"))


def test_hil_run_host_dut_from_an_installed_copy(installed):
    venv = installed[0]
    r = _run([str(venv / "bin" / "hil"), "run", "paper-stabilize", "--dut", "host", "--steps", "300",
              "--json", "r.json"], installed)
    assert r.returncode == 0, (r.stdout, r.stderr)
    rep = json.loads((installed[1] / "r.json").read_text())
    assert rep["pass"] and rep["engine"] == "compiled" and rep["cffi_check"]["checked"] == 300
