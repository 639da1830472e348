"""Golden files of the generated C for the shipped configuration (tests/golden/).

    python3 -m codegen.golden            # compare, exit 1 and show a diff on a change
    python3 -m codegen.golden --update   # rewrite tests/golden/ (review the diff, then commit)

A template or design change shows up as a reviewed diff of tests/golden/<arith>/*.
"""
from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

GOLDEN = Path(__file__).resolve().parent.parent / "tests" / "golden"
ARITHS = ("fixed", "float32")


def expected() -> dict[str, str]:
    """relative path -> text of every golden file, rendered now."""
    from codegen.generate import render
    from host.config import load_config

    cfg = load_config()
    out = {}
    for arith in ARITHS:
        _d, files = render(cfg, arith)
        for name, text in files.items():
            out[f"{arith}/{name}"] = text
    return out


def diff() -> list[str]:
    lines: list[str] = []
    exp = expected()
    have = {str(p.relative_to(GOLDEN)): p.read_text(encoding="utf-8") for p in GOLDEN.rglob("*") if p.is_file()}
    for name in sorted(set(exp) | set(have)):
        a, b = have.get(name, ""), exp.get(name, "")
        if a != b:
            lines += difflib.unified_diff(a.splitlines(True), b.splitlines(True), f"golden/{name}", f"generated/{name}")
    return lines


def update() -> None:
    exp = expected()
    for p in GOLDEN.rglob("*"):
        if p.is_file() and str(p.relative_to(GOLDEN)) not in exp:
            p.unlink()
    for name, text in exp.items():
        p = GOLDEN / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8", newline="\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m codegen.golden", description=__doc__.splitlines()[0])
    ap.add_argument("--update", action="store_true", help="rewrite tests/golden/")
    a = ap.parse_args(argv)
    if a.update:
        update()
        print(f"updated {GOLDEN}")
        return 0
    d = diff()
    if d:
        sys.stdout.writelines(d)
        return 1
    print("golden files match")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
