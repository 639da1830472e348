"""libFuzzer targets over every firmware function that reads outside bytes (firmware/fuzz/).

``build(law_dir, out_dir)`` compiles each target with clang ``-fsanitize=fuzzer,address,undefined``
(and, with ``coverage=True``, a source-coverage build); ``seed(target, dir)`` writes seeds made
from valid frames of the protocol; ``run(...)`` fuzzes for a number of inputs or seconds and
parses libFuzzer's figures; ``coverage(...)`` replays a corpus through the coverage build and
returns llvm-cov's line/branch figures per source file. Every input that ever crashed is kept
in tests/fuzz_regressions/<target>/ and replayed by the test suite.

    python -m codegen.fuzz --runs 1000000            # what ./run test does, per target: see tests/test_fuzz.py
    python -m codegen.fuzz --time 600 --coverage     # the longer run of docs/faults.md
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from host.errors import UserError

ROOT = Path(__file__).resolve().parent.parent
FW = ROOT / "firmware"
FUZZ = FW / "fuzz"
REGRESSIONS = ROOT / "tests" / "fuzz_regressions"

# target -> sources (relative to firmware/, "LAW" = the generated uprise_law.c). app.c is
# compiled with its two entry points renamed, so the link layers call the shadow model first.
TARGETS = {
    "cobs": ["fuzz/fuzz_cobs.c", "common/cobs.c"],
    "serlink": ["fuzz/fuzz_serlink.c", "fuzz/shadow.c", "app/app.c", "common/serlink.c", "common/cobs.c",
                "common/crc16.c", "LAW"],
    "app": ["fuzz/fuzz_app.c", "fuzz/shadow.c", "app/app.c", "LAW"],
    "canframe": ["fuzz/fuzz_canframe.c", "fuzz/shadow.c", "app/app.c", "LAW"],
    "law": ["fuzz/fuzz_law.c", "LAW"],
}
WHAT = {
    "cobs": "cobs_decode/cobs_encode vs a reference decoder and round trip, up to 1 KiB",
    "serlink": "serial bytes: delimiting, COBS, CRC-16, record layout -> app (differential + shadow)",
    "app": "app_on_frame/app_on_tick: any id, length 0-64, STATE_FD, ticks (shadow model)",
    "canframe": "host port SocketCAN acceptance (canframe.h) -> app (shadow model)",
    "law": "uprise_law_step input checks: envelope, INT32_MIN, x - x_d, torque limit",
}
SAN = ["-fsanitize=fuzzer,address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer"]
COV = ["-fsanitize=fuzzer", "-fprofile-instr-generate", "-fcoverage-mapping"]
WARN = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-g", "-O1"]
RENAME = ["-Dapp_on_frame=real_app_on_frame", "-Dapp_on_bad_frame=real_app_on_bad_frame"]


class FuzzToolsMissing(UserError):
    """clang with libFuzzer (Debian: clang, libclang-rt-14-dev) is not installed."""


def _tool(name: str) -> str:
    for cand in (name, f"{name}-14"):
        p = shutil.which(cand)
        if p:
            return p
    raise FuzzToolsMissing(f"{name} not found: install the Debian packages clang libclang-rt-14-dev llvm-14")


def build(law_dir, out_dir, coverage: bool = False) -> dict[str, Path]:
    """Compile every target against the law in ``law_dir``; returns target -> executable."""
    cc = _tool("clang")
    law = Path(law_dir).resolve()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    inc = [f"-I{FW / 'app'}", f"-I{FW / 'common'}", f"-I{FW / 'hostport'}", f"-I{FUZZ}", f"-I{law}"]
    mode = COV if coverage else SAN
    exes = {}
    for target, srcs in TARGETS.items():
        objs = []
        for s in srcs:
            src = law / "uprise_law.c" if s == "LAW" else FW / s
            obj = out / f"{target}-{'cov' if coverage else 'san'}-{Path(s).stem if s != 'LAW' else 'law'}.o"
            extra = RENAME if s == "app/app.c" else []
            # -fsanitize=fuzzer on the objects: coverage instrumentation; libFuzzer's main at link
            cflags = [f.replace("-fsanitize=fuzzer", "-fsanitize=fuzzer-no-link") for f in mode]
            _run([cc, *WARN, *cflags, *extra, *inc, "-c", str(src), "-o", str(obj)], f"compiling {s} for {target}")
            objs.append(str(obj))
        exe = out / f"fuzz-{target}{'-cov' if coverage else ''}"
        _run([cc, *mode, *map(str, objs), "-o", str(exe)], f"linking fuzz-{target}")
        exes[target] = exe
    return exes


def _run(cmd: list[str], what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        lines = (res.stderr or res.stdout).strip().splitlines()
        raise UserError(f"{what} failed: {lines[0] if lines else 'no output'}")


# -- seeds: valid frames of the protocol -------------------------------------------------------

def _steps(n: int = 6):
    """Raw inputs and frames of the first steps of paper-stabilize (valid, in the envelope)."""
    from hil.codec import Codec
    from host.scenario import load_scenario
    from host.sim import ClosedLoop
    from codegen.numeric import wire_formats

    sc = load_scenario("paper-stabilize")
    codec = Codec(wire_formats(sc.config))
    loop = ClosedLoop(sc)
    out = []
    for k in range(n):
        raw = codec.quantise_inputs(loop.observe())
        out.append((raw, codec.request_frames(raw, k + 1, cmd=1 if k == 0 else 0),
                    codec.request_frames(raw, k + 1, cmd=1 if k == 0 else 0, fd=True)))
        loop.advance(0.0)
    return codec, out


def seed(target: str, corpus: Path) -> int:
    """Write seed inputs for ``target`` into ``corpus``; returns how many."""
    from hil import framing
    from hil.codec import LAW_INPUTS

    corpus.mkdir(parents=True, exist_ok=True)
    codec, steps = _steps()
    seeds: list[bytes] = []
    if target == "cobs":
        seeds = [b"\xff" + bytes(range(1, 256)), b"\xff" + bytes(range(1, 256)) + b"\x01\x00\x02",
                 b"\xff" + bytes(254) + bytes(range(1, 255)), b"\x20" + b"\x00" * 10, b"\x40\x01\x02\x03"]
        seeds += [b"\xff" + framing.encode_packet(f)[:-1] for _, f, _ in steps[:3]]
    elif target == "serlink":
        wire = b"".join(framing.encode_packet(f) for _, f, _ in steps)
        seeds = [b"\x00" + wire, b"\x01" + wire, b"\x10" + wire[: len(wire) // 2] + b"\x00\x00" + wire,
                 b"\x3f" + framing.encode_packet(steps[0][1]) + b"\x13\x37\x00" + framing.encode_packet(steps[1][1])]
    elif target == "app":
        ids = [codec.ids[n] for n in ("STATE_X", "STATE_TH", "REF_X", "REF_A", "REF_P", "COMMIT")]
        ops = bytearray()
        for _, frames, fd in steps:
            for can_id, data in frames:
                ops += bytes([ids.index(can_id)]) + data
            ops += b"\xc0"                    # one tick
        for _, _, fd in steps[:2]:
            ops += bytes([6, 0]) + fd[0][1] + b"\xd3"   # STATE_FD (group 6, selector 0), 20 ticks
        seeds = [bytes(ops), bytes(ops[: len(ops) // 2]) + b"\xff\xff" + bytes(ops), _compact_ops(codec)]
    elif target == "canframe":
        rec = bytearray()
        for _, frames, _ in steps:
            for can_id, data in frames:
                rec += bytes([0x00, 0, *can_id.to_bytes(4, "little"), len(data), 1]) + data
        for _, _, fd in steps[:2]:
            rec += bytes([0x05, 0, *fd[0][0].to_bytes(4, "little"), 48, 3]) + fd[0][1]
        seeds = [bytes(rec)]
    elif target == "law":
        for raw, _, _ in steps:
            seeds.append(b"".join(int(raw[k]).to_bytes(4, "little", signed=True) for k in LAW_INPUTS) + b"\x00")
        seeds.append(b"\x00" * (4 * len(LAW_INPUTS)) + b"\xff")
    else:
        raise UserError(f"unknown fuzz target {target!r} (known: {', '.join(TARGETS)})")
    for i, s in enumerate(seeds):
        (corpus / f"seed-{i:02d}").write_bytes(s)
    regress = REGRESSIONS / target
    if regress.is_dir():
        for p in sorted(regress.iterdir()):
            shutil.copy(p, corpus / f"regression-{p.name}")
    return len(seeds)


def _compact_ops(codec) -> bytes:
    """The app target's op stream of a compact run (hil/compact.py Sender): op 6, then the
    message selector (1 SENSE, 2 REF_TRAJ, 3 REF_SLOPE, 4 CONTROL), then its bytes."""
    from hil.compact import Sender

    sel = {codec.ids[n]: i + 1 for i, n in enumerate(("SENSE", "REF_TRAJ", "REF_SLOPE", "CONTROL"))}
    sender = Sender(codec, 1000)
    ops = bytearray()
    for k in range(40):
        frames, _ = sender.step(k, 1e-4 * k, 0.02, -0.1, 0.01 * k, 0.2, 0.5 if k < 20 else 0.0,
                                0.1 if k < 30 else 0.0)
        for can_id, data in frames:
            ops += bytes([6, sel[can_id]]) + data
        ops += b"\xc0"
    return bytes(ops)


# -- running -----------------------------------------------------------------------------------

@dataclass
class FuzzResult:
    target: str
    inputs: int = 0                 # executed units
    seconds: float = 0.0
    cov: int = 0                    # libFuzzer's coverage counters (edges) at the end
    features: int = 0
    corpus: int = 0
    crashes: list[str] = field(default_factory=list)
    rc: int = 0
    tail: str = ""


def run(exe: Path, corpus: Path, artifacts: Path, runs: int | None = None, seconds: int | None = None,
        jobs_seed: int = 1) -> FuzzResult:
    """Fuzz ``exe`` from ``corpus`` (which grows); crash inputs land in ``artifacts``."""
    artifacts.mkdir(parents=True, exist_ok=True)
    args = [str(exe), str(corpus), f"-artifact_prefix={artifacts}/", f"-seed={jobs_seed}", "-print_final_stats=1",
            "-max_len=4096", "-timeout=10", "-rss_limit_mb=1024"]
    if runs is not None:
        args.append(f"-runs={runs}")
    if seconds is not None:
        args.append(f"-max_total_time={seconds}")
    env = dict(os.environ, ASAN_OPTIONS="abort_on_error=1:detect_leaks=1", UBSAN_OPTIONS="print_stacktrace=1")
    res = subprocess.run(args, capture_output=True, text=True, env=env)
    text = res.stderr
    r = FuzzResult(exe.name.removeprefix("fuzz-"), rc=res.returncode, tail="\n".join(text.splitlines()[-30:]))
    m = re.search(r"stat::number_of_executed_units:\s*(\d+)", text)
    r.inputs = int(m.group(1)) if m else 0
    m = re.search(r"Done (\d+) runs in (\d+) second", text)
    if m:
        r.seconds = float(m.group(2))
    covs = re.findall(r"cov: (\d+) ft: (\d+) corp: (\d+)", text)
    if covs:
        r.cov, r.features, r.corpus = map(int, covs[-1])
    r.crashes = sorted(str(p) for p in artifacts.iterdir() if p.name.split("-")[0] in ("crash", "leak", "timeout", "oom"))
    return r


def replay(exe: Path, files: list[Path]) -> subprocess.CompletedProcess:
    """Run each file once through the target (a regression check)."""
    env = dict(os.environ, ASAN_OPTIONS="abort_on_error=1:detect_leaks=1")
    return subprocess.run([str(exe), *map(str, files)], capture_output=True, text=True, env=env)


def coverage(cov_exe: Path, corpus: Path, work: Path, sources: list[str] | None = None) -> dict[str, dict]:
    """Line and branch coverage (llvm-cov) of the firmware sources by the inputs in ``corpus``."""
    work.mkdir(parents=True, exist_ok=True)
    raw = work / f"{cov_exe.name}.profraw"
    env = dict(os.environ, LLVM_PROFILE_FILE=str(raw))
    files = sorted(str(p) for p in corpus.iterdir())
    for i in range(0, len(files), 500):     # argv size: in chunks, profiles merged below
        env["LLVM_PROFILE_FILE"] = str(work / f"{cov_exe.name}-{i}.profraw")
        subprocess.run([str(cov_exe), *files[i:i + 500]], capture_output=True, text=True, env=env)
    prof = work / f"{cov_exe.name}.profdata"
    raws = sorted(str(p) for p in work.glob(f"{cov_exe.name}-*.profraw"))
    _run([_tool("llvm-profdata"), "merge", "-sparse", *raws, "-o", str(prof)], "llvm-profdata merge")
    res = subprocess.run([_tool("llvm-cov"), "export", "-summary-only", f"-instr-profile={prof}", str(cov_exe)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise UserError(f"llvm-cov export failed: {res.stderr.strip().splitlines()[:1]}")
    import json

    out = {}
    for f in json.loads(res.stdout)["data"][0]["files"]:
        name = f["filename"]
        key = name.split("/firmware/")[-1] if "/firmware/" in name else Path(name).name
        if "fuzz/" in key:
            continue
        s = f["summary"]
        out[key] = {"lines": s["lines"]["percent"], "branches": s["branches"]["percent"],
                    "functions": s["functions"]["percent"]}
    return out


def _main(argv=None) -> int:
    import argparse
    import sys
    import tempfile

    from codegen.generate import generate
    from host.config import load_config

    p = argparse.ArgumentParser(prog="python -m codegen.fuzz", description="fuzz the firmware's input paths")
    p.add_argument("--runs", type=int, default=None, help="inputs per target (default 1,000,000 unless --time)")
    p.add_argument("--time", type=int, default=None, help="seconds per target instead")
    p.add_argument("--targets", default=",".join(TARGETS), help="comma-separated subset")
    p.add_argument("--out", default=None, help="work folder (kept: corpora, crashes; default: a temporary one)")
    p.add_argument("--coverage", action="store_true", help="report line/branch coverage of the firmware sources")
    a = p.parse_args(argv)
    targets = a.targets.split(",")
    try:
        for t in targets:
            if t not in TARGETS:
                raise UserError(f"--targets: unknown target {t!r} (known: {', '.join(TARGETS)})")
        runs = a.runs if a.runs is not None or a.time is not None else 1_000_000
        work = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="uprise-fuzz-"))
        law = generate(load_config(), work / "law")
        exes = build(law, work / "bin")
        cov_exes = build(law, work / "bin", coverage=True) if a.coverage else {}
        total_crashes = 0
        for t in targets:
            corpus = work / "corpus" / t
            n = seed(t, corpus)
            r = run(exes[t], corpus, work / "crashes" / t, runs=runs, seconds=a.time)
            total_crashes += len(r.crashes)
            print(f"{t:<9} {r.inputs:>10,} inputs in {r.seconds:>4.0f} s, cov {r.cov} edges, ft {r.features}, "
                  f"corpus {r.corpus} (from {n} seeds), crashes {len(r.crashes)}: {WHAT[t]}")
            for c in r.crashes:
                print(f"  crash input: {c} (keep it: cp {c} {REGRESSIONS / t}/)")
            if a.coverage:
                for src, c in coverage(cov_exes[t], corpus, work / "cov").items():
                    print(f"  coverage {src:<22} lines {c['lines']:5.1f} %  branches {c['branches']:5.1f} %")
        print(f"work folder: {work}")
    except UserError as exc:
        print(f"fuzz: error: {exc}", file=sys.stderr)
        return 2
    return 1 if total_crashes else 0


if __name__ == "__main__":
    raise SystemExit(_main())
