"""The generated law folder builds on its own (CMake and make, host and ARM), and the
integration example of docs/integration.md compiles and runs against it."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from codegen.generate import generate
from host.config import load_config

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs" / "examples" / "control_step.c"
needs_arm = pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None, reason="arm-none-eabi-gcc missing")
needs_cmake = pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake missing (apt-get install cmake)")


@pytest.fixture(scope="module")
def law(tmp_path_factory):
    return generate(load_config(), tmp_path_factory.mktemp("law"))


def _run(cmd, cwd):
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (cmd, r.stdout[-2000:], r.stderr[-2000:])
    return r


def _arch(lib: Path) -> str:
    return _run(["arm-none-eabi-readelf", "-A", str(lib)], lib.parent).stdout


@needs_cmake
def test_cmake_host_build_and_the_example_runs(law, tmp_path):
    _run(["cmake", "-S", str(law), "-B", str(tmp_path / "b")], tmp_path)
    _run(["cmake", "--build", str(tmp_path / "b")], tmp_path)
    lib = tmp_path / "b" / "libuprise_law.a"
    assert lib.is_file()
    exe = tmp_path / "example"
    _run(["cc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-DUPRISE_EXAMPLE_MAIN", f"-I{law}", str(EXAMPLE),
          str(lib), "-o", str(exe)], tmp_path)
    out = _run([str(exe)], tmp_path).stdout.split()
    tau0, flags0, tau1, flags1 = (int(v) for v in out)
    assert (tau0, flags0) == (0, 0)            # at rest on the reference: no torque
    assert flags1 == 0 and tau1 != 0           # tilted: a torque, inside the envelope


@needs_cmake
@needs_arm
@pytest.mark.arm
@pytest.mark.parametrize("cpu, tag", [("cortex-m3", "Tag_CPU_name: \"7-M\""), ("cortex-m4", "Tag_FP_arch: VFPv4-D16")])
def test_cmake_arm_build(law, tmp_path, cpu, tag):
    _run(["cmake", "-S", str(law), "-B", str(tmp_path / "b"), f"-DCMAKE_TOOLCHAIN_FILE={law / 'arm-none-eabi.cmake'}",
          f"-DUPRISE_CPU={cpu}"], tmp_path)
    _run(["cmake", "--build", str(tmp_path / "b")], tmp_path)
    assert tag in _arch(tmp_path / "b" / "libuprise_law.a")


@needs_arm
@pytest.mark.arm
def test_plain_makefile_host_and_arm(law, tmp_path):
    d = tmp_path / "law"
    shutil.copytree(law, d)
    _run(["make"], d)
    assert (d / "libuprise_law.a").is_file()
    _run(["make", "clean"], d)
    _run(["make", "CROSS=arm-none-eabi-", "CPU=cortex-m3"], d)
    assert "Tag_CPU_name: \"7-M\"" in _arch(d / "libuprise_law.a")
    # the example also cross-compiles warning-free for the M3
    _run(["arm-none-eabi-gcc", "-mcpu=cortex-m3", "-mthumb", "-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Werror",
          f"-I{d}", "-c", str(EXAMPLE), "-o", str(tmp_path / "ex.o")], d)
