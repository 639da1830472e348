"""issue 11: libFuzzer with ASan+UBSan over every firmware function that reads outside bytes
(codegen/fuzz.py, firmware/fuzz/), bounded: a fixed number of inputs per target (seeded, so the
run is the same on every machine; no clock in the verdict). Every crash input ever found is in
tests/fuzz_regressions/<target>/ and replayed here. The longer run: docs/faults.md."""
from __future__ import annotations

import pytest

from codegen import fuzz
from codegen.generate import generate
from host.config import load_config

# inputs per target: ~60-90 s in all on this shared 2-core machine (python -m codegen.fuzz prints the rates)
RUNS = {"cobs": 500_000, "law": 1_000_000, "canframe": 1_000_000, "serlink": 200_000, "app": 200_000}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    work = tmp_path_factory.mktemp("fuzz")
    law = generate(load_config(), work / "law")
    return work, fuzz.build(law, work / "bin"), fuzz.build(law, work / "bin", coverage=True)


def test_every_target_is_listed():
    assert set(RUNS) == set(fuzz.TARGETS) == set(fuzz.WHAT)


@pytest.mark.parametrize("target", sorted(fuzz.TARGETS))
def test_regression_inputs_pass(built, target):
    work, exes, _ = built
    files = sorted((fuzz.REGRESSIONS / target).glob("*")) if (fuzz.REGRESSIONS / target).is_dir() else []
    corpus = work / "seeds" / target
    fuzz.seed(target, corpus)
    res = fuzz.replay(exes[target], files + sorted(corpus.iterdir()))
    assert res.returncode == 0, res.stderr[-3000:]


@pytest.mark.parametrize("target", sorted(fuzz.TARGETS))
def test_bounded_fuzz_finds_nothing(built, target):
    work, exes, cov_exes = built
    corpus = work / "corpus" / target
    n_seeds = fuzz.seed(target, corpus)
    r = fuzz.run(exes[target], corpus, work / "crashes" / target, runs=RUNS[target])
    cov = fuzz.coverage(cov_exes[target], corpus, work / "cov")
    print(f"\n{target}: {r.inputs:,} inputs in {r.seconds:.0f} s, cov {r.cov} edges, ft {r.features}, "
          f"corpus {r.corpus} from {n_seeds} seeds; " +
          ", ".join(f"{src} lines {c['lines']:.1f} % branches {c['branches']:.1f} %" for src, c in cov.items()
                    if src.endswith(".c") or src.endswith("canframe.h")))
    assert r.crashes == [] and r.rc == 0, r.tail
    assert r.inputs == RUNS[target]
    # what each target exists for is reached (libFuzzer is seeded, yet its corpus order varies a little
    # between runs: a floor with room; the lines left are the transmit side and unreachable guards)
    key = {"cobs": "common/cobs.c", "serlink": "common/serlink.c", "app": "app/app.c",
           "canframe": "hostport/canframe.h", "law": "uprise_law.c"}[target]
    assert cov[key]["lines"] >= 80.0, cov
