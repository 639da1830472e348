#!/usr/bin/env python3
"""Planted defects: does the suite catch plausible one-line mistakes? (run by hand, not in CI)

Each defect below changes one line of the product. For each, this script copies the worktree
(without .venv, build and output folders) to a scratch folder, applies that one change, runs
the tests written to catch it, and records whether they failed (killed) or passed (survived).
Golden-file tests are never in a defect's selection: a golden file would catch anything that
changes the generated C, which says nothing about whether a test understands the behaviour.

    python3 tools/planted_defects.py              # all, ~6 min on the 2-core machine
    python3 tools/planted_defects.py cobs-ff tanh-edge   # some
    python3 tools/planted_defects.py --list

Exit status 0 when every defect is killed, 1 when one survived, 2 when one no longer applies
(its line changed: update the defect) or the unmodified tree fails its tests.
Uses the Python that runs it (run it with the project's .venv/bin/python).
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IGNORE = shutil.ignore_patterns(".venv", "build", "out", ".git", "__pycache__", ".pytest_cache", "*.egg-info",
                                ".hypothesis")


@dataclass(frozen=True)
class Defect:
    name: str
    path: str          # file, relative to the repository root
    old: str           # exactly one occurrence
    new: str
    tests: tuple[str, ...]
    what: str


DEFECTS = [
    Defect("compact-stale-ref", "firmware/app/compact.h",
           "int fresh = c->have_traj != 0u && c->have_slope != 0u && c->n <= c->max_age;",
           "int fresh = c->have_traj != 0u && c->have_slope != 0u;",
           ("tests/test_compact.py::test_firmware_compact_setpoints_expire",),
           "compact profile: set-points never expire (a planner that died goes on steering)"),
    Defect("compact-velocity", "firmware/app/compact.h",
           "int64_t dd = 3 * (int64_t)x - 4 * (int64_t)c->x0 + (int64_t)c->x1;",
           "int64_t dd = 3 * (int64_t)x - 4 * (int64_t)c->x0 + (int64_t)c->x0;",
           ("tests/test_compact.py::test_decoder_c_equals_python",),
           "compact profile: the device's second-order velocity uses the wrong sample"),
    Defect("compact-sense-window", "firmware/app/app.c",
           "if (ctr_fresh(*ctr, last, valid, UPRISE_E2E_P11_COUNTER_MOD, UPRISE_E2E_MAX_DELTA_P11,\n"
           "                  (uint8_t)UPRISE_CMD_RUN) == 0) {",
           "if (ctr_fresh(*ctr, last, valid, UPRISE_E2E_P11_COUNTER_MOD, UPRISE_E2E_MAX_DELTA_P11,\n"
           "                  (uint8_t)UPRISE_CMD_RESET) == 0) {",
           ("tests/test_compact.py::test_firmware_compact_rejects_bad_sense_and_ref_frames",),
           "compact profile: a replayed SENSE is acted on (no counter window)"),
    Defect("compact-engine-slope", "hil/engine/engine.c",
           "        uprise_compact_slope(&g_dec, a16, p16, pa16);\n", "",
           ("tests/test_compact.py::test_hil_run_compact_over_pty_is_bit_exact",),
           "harness: the compiled loop's copy of the device's decoding misses REF_SLOPE"),
    Defect("compact-harness-slope", "hil/compact.py",
           "            self.dec.slope(a16, p16, pa16)\n", "",
           ("tests/test_compact.py::test_compiled_and_python_loops_send_the_same_compact_steps",),
           "harness: its Python copy of the device's decoding misses REF_SLOPE (the check must see it)"),
    Defect("cobs-ff", "firmware/common/cobs.c",
           "if (code != 0xFFu && in < len) {", "if (in < len) {",
           ("tests/test_exact.py::test_c_cobs_known_vectors", "tests/test_exact.py::test_c_cobs_long_blocks_and_round_trip"),
           "C cobs_decode adds a zero after a 254-byte block (issue 11: survived before)"),
    Defect("crc-poly", "codegen/proto.py", "crc_nibble_table(0x1021, 16)", "crc_nibble_table(0x1012, 16)",
           ("tests/test_exact.py::test_c_crc16_check_value_and_python",),
           "wrong CRC-16 polynomial in the firmware's generated nibble table"),
    Defect("recip-floor", "codegen/templates/uprise_law.c.j2",
           "e = ((int64_t)d * (int64_t)y0 + ((int64_t)1 << {{ recip.e_shift - 1 }})) >> {{ recip.e_shift }};",
           "e = ((int64_t)d * (int64_t)y0) >> {{ recip.e_shift }};",
           ("tests/test_exact.py::test_c_helpers_equal_their_python_models_bit_for_bit",),
           "1/D Newton step floors instead of rounding (issue 11: only the golden file caught it)"),
    Defect("tanh-edge", "codegen/templates/uprise_law.c.j2",
           "if (a >= {{ tanh.sat_raw }}) {", "if (a > {{ tanh.sat_raw }}) {",
           ("tests/test_exact.py::test_c_helpers_equal_their_python_models_bit_for_bit",),
           "tanh saturates one LSB late (reads one row past its table)"),
    Defect("timeout-10x", "firmware/app/app.c",
           "if (g.ticks_since_commit >= UPRISE_TIMEOUT_TICKS) {", "if (g.ticks_since_commit >= 10u * UPRISE_TIMEOUT_TICKS) {",
           ("tests/test_exact.py::test_timeout_fires_after_exactly_the_configured_ticks",),
           "TIMEOUT ten times too long (issue 11: caught only indirectly)"),
    Defect("timeout-ticks-codegen", "codegen/generate.py",
           "timeout_ticks=int(math.ceil(cfg.limits.timeout_ms * 1e-3 * cfg.rate.control_hz - 1e-9)),",
           "timeout_ticks=int(math.ceil(cfg.limits.timeout_ms * 1e-2 * cfg.rate.control_hz - 1e-9)),",
           ("tests/test_exact.py::test_generated_timeout_ticks_follow_the_configuration",),
           "the generator writes a TIMEOUT ten times too long"),
    Defect("tolerance-10x", "hil/commands/run.py",
           "tol, tsrc = law.tolerance, law.source", "tol, tsrc = 10 * law.tolerance, law.source",
           ("tests/test_exact.py::test_harness_tolerance_is_the_manifest_bound",),
           "harness tolerance ten times the proven bound (issue 11: passed every test)"),
    Defect("tolerance-compare", "hil/runner.py",
           "viol = np.flatnonzero(~(err <= self.opt.tolerance))",
           "viol = np.flatnonzero(~(err <= 10 * self.opt.tolerance))",
           ("tests/test_exact.py::test_error_between_bound_and_ten_times_bound_is_a_violation",),
           "the runner compares against ten times its tolerance"),
    Defect("fault-torque", "firmware/app/app.c",
           "g.tau_cmd = (fault == UPRISE_FAULT_NONE) ? out.tau : 0;", "g.tau_cmd = out.tau;",
           ("tests/test_fuzz.py::test_bounded_fuzz_finds_nothing[app]",),
           "torque passed on in a fault state (the fuzz shadow model, S2)"),
    Defect("latch-any-cmd", "firmware/app/app.c",
           "if (cmd == UPRISE_CMD_RESET) {", "if (cmd <= UPRISE_CMD_RESET) {",
           ("tests/test_fuzz.py::test_bounded_fuzz_finds_nothing[app]",
            "tests/test_inject.py::test_every_class_against_the_firmware"),
           "any COMMIT clears a latched fault (fuzz shadow S1, --inject envelope)"),
    Defect("serlink-crc", "firmware/common/serlink.c",
           "if (crc != crc16_ccitt_false(raw, plen) ||", "if ((crc ^ crc16_ccitt_false(raw, plen)) > 0xFFFFu ||",
           ("tests/test_fuzz.py::test_bounded_fuzz_finds_nothing[serlink]",
            "tests/test_inject.py::test_acceptance_command_passes_with_every_fault_caught_and_reported"),
           "the serial link stops checking the CRC (fuzz differential, --inject corrupt)"),
    Defect("canframe-ids", "firmware/hostport/canframe.h",
           "(can_id & ~(uint32_t)CAN_SFF_MASK) == 0u", "(can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)) == 0u",
           ("tests/test_fuzz.py::test_regression_inputs_pass[canframe]",),
           "the host port takes standard frames with id bits above 11 again (the fuzz finding)"),
    Defect("fall-angle", "host/sim.py",
           "if abs(psi) >= math.pi / 2:", "if abs(psi) >= math.pi:",
           ("tests/test_bad_input.py::test_nonfinite_state_is_diverged",),
           "the simulation's fall check at the wrong angle"),
    Defect("torque-limit", "host/config.py",
           "MAX_TORQUE = 1.0e4 ", "MAX_TORQUE = 1.0e7 ",
           ("tests/test_bad_input.py::test_semantic_config_errors",),
           "limits.torque = 1e6 accepted again"),
    Defect("generate-in-place", "codegen/generate.py",
           "        for name, text in files.items():\n            _write(tmp / name, text)",
           "        for name, text in files.items():\n"
           "            _write(out / name, text) if out.exists() else _write(tmp / name, text)",
           ("tests/test_bad_input.py::test_generate_failure_leaves_previous_output_untouched",),
           "codegen writes the law straight into --out again (a failed run leaves a mix)"),
    Defect("inject-incomplete", "hil/inject.py",
           'return len(ts) == 1 and ts[0].fault == F["INCOMPLETE"] and ts[0].tau == 0 and ts[0].flags == 0',
           "return len(ts) == 1",
           ("tests/test_inject.py::test_a_device_that_runs_incomplete_steps_fails_the_drop_check",),
           "the injection checker no longer checks the INCOMPLETE reaction"),
    # issue 8 / 10: freshness, the excusal rules, the compiled loop's plant
    Defect("seq-window", "firmware/app/app.c",
           "return ahead >= 1u && ahead <= SEQ_WINDOW;", "return ahead <= SEQ_WINDOW || cmd == UPRISE_CMD_RUN;",
           ("tests/test_firmware_build.py::test_replayed_and_jumping_sequence_numbers_are_ignored",),
           "the firmware answers replayed and far-jumping sequence numbers again"),
    # issue 10: end-to-end protection
    Defect("e2e-repeat-accepted", "firmware/app/app.c",
           "if (delta == 0u || delta > max_delta) {", "if (delta > max_delta) {",
           ("tests/test_firmware_build.py::test_e2e_rejects_each_class_and_counts_it",),
           "the firmware acts on a repeated E2E counter (a replayed frame)"),
    Defect("e2e-parts-crc-ignored", "firmware/app/app.c",
           "return uprise_parts_crc(b) == parts_crc;", "return (int)((uprise_parts_crc(b) ^ parts_crc) | 1u);",
           ("tests/test_firmware_build.py::test_e2e_rejects_each_class_and_counts_it",),
           "parts that do not match COMMIT.parts_crc make a step"),
    Defect("e2e-p11-crc-init", "codegen/templates/uprise_proto.h.j2",
           "return uprise_crc8_j1850(uprise_crc8_j1850(0x00u, id, 2u), &d[1], len - 1u);",
           "return uprise_crc8_j1850(uprise_crc8_j1850(0xFFu, id, 2u), &d[1], len - 1u);",
           ("tests/test_e2e.py::test_c_matches_autosar_e2e",),
           "the C P11 CRC starts at 0xFF (CRC-8 J1850's catalogue init) instead of P11's 0x00"),
    # issue 13: the slope preview on the wire
    Defect("preview-reads-phi", "codegen/numeric.py",
           'qin["phi_ahead"], "in->phi_ahead")', 'qin["phi_ahead"], "in->phi")',
           ("tests/test_robust_chain.py::test_preview_law_reads_phi_ahead_and_keeps_phi_for_the_model",),
           "the generated law with a preview takes theta_d from phi, not phi_ahead"),
    Defect("ref-p-not-a-part", "firmware/app/app.c",
           "#define PARTS_ALL     (PART_STATE_X | PART_STATE_TH | PART_REF_X | PART_REF_A | PART_REF_P)",
           "#define PARTS_ALL     (PART_STATE_X | PART_STATE_TH | PART_REF_X | PART_REF_A)",
           ("tests/test_firmware_build.py::test_host_ref_p_is_the_fifth_part",),
           "a classic step without REF_P (phi_ahead) runs the law"),
    Defect("harness-torque-counter", "hil/runner.py",
           "            if msg.ctr != seq:", "            if False:",
           ("tests/test_runner.py",),
           "the harness takes a TORQUE whatever E2E counter it echoes"),
    Defect("bad-frame-keeps-parts", "firmware/app/app.c",
           "    drop_parts(); /* a step split around a bad frame is not one the sender vouched for */", "",
           ("tests/test_firmware_build.py::test_parts_split_around_a_bad_packet_are_dropped",),
           "parts split around a bad packet still make a step"),
    Defect("incomplete-excuse-unbounded", "hil/runner.py",
           "and int(tr.tau_raw[k]) == 0 and tr.t_rx[k] - tr.t_send[k] >= self._timeout_earliest)",
           "and int(tr.tau_raw[k]) == 0)",
           ("tests/test_runner.py::test_incomplete_is_excused_only_when_the_step_can_have_spread_over_the_timeout",),
           "every INCOMPLETE is excused as our own pause"),
    Defect("timeout-excuse-no-reply-bound", "hil/runner.py",
           "bound = min(bound, tr.t_rx[j + 1])", "bound = bound",
           ("tests/test_runner.py::test_timeout_is_excused_only_when_a_correct_device_could_have_timed_out",),
           "a TIMEOUT is excused although the device answered the next step too soon"),
    Defect("engine-rk4", "hil/engine/plant.h.j2",
           "double h6 = h / 6.0;", "double h6 = h / 6.0000001;",
           ("tests/test_engine.py::test_c_plant_step_matches_python_within_1e12",),
           "the compiled plant's RK4 weights are off by 2e-8"),
]


def _scratch() -> Path:
    d = Path(tempfile.mkdtemp(prefix="uprise-defect-"))
    shutil.copytree(ROOT, d / "repo", ignore=IGNORE)
    return d / "repo"


def _pytest(repo: Path, tests: tuple[str, ...]) -> tuple[int, float, str]:
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
                       cwd=repo, capture_output=True, text=True)
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    last = lines[-1] if lines else r.stderr.strip()[-200:]
    if " error" in last:         # a build or collection error is not a test catching the defect
        return 0, time.monotonic() - t0, f"{last} (an ERROR, not a failed test: make the defect compile)"
    return r.returncode, time.monotonic() - t0, last


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="defects to plant (default: all)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--no-baseline", action="store_true", help="skip running the tests on the unmodified tree")
    a = ap.parse_args(argv)
    chosen = [d for d in DEFECTS if not a.names or d.name in a.names]
    if a.list or not chosen:
        for d in DEFECTS:
            print(f"{d.name:<22} {d.path}: {d.what}")
        return 0 if chosen else 2
    for d in chosen:
        n = (ROOT / d.path).read_text().count(d.old)
        if n != 1:
            print(f"{d.name}: the line to change occurs {n} times in {d.path}: update the defect", file=sys.stderr)
            return 2
    if not a.no_baseline:
        repo = _scratch()
        tests = tuple(sorted({t for d in chosen for t in d.tests}))
        rc, secs, last = _pytest(repo, tests)
        shutil.rmtree(repo.parent, ignore_errors=True)
        print(f"baseline (unmodified tree, {len(tests)} test selections): {'pass' if rc == 0 else 'FAIL'} "
              f"in {secs:.0f} s: {last}")
        if rc != 0:
            return 2
    killed = 0
    for d in chosen:
        repo = _scratch()
        p = repo / d.path
        p.write_text(p.read_text().replace(d.old, d.new))
        rc, secs, last = _pytest(repo, d.tests)
        shutil.rmtree(repo.parent, ignore_errors=True)
        ok = rc != 0
        killed += ok
        print(f"{'KILLED  ' if ok else 'SURVIVED'} {d.name:<22} {secs:5.0f} s  {d.what}  [{last}]")
    print(f"kill rate: {killed}/{len(chosen)}")
    return 0 if killed == len(chosen) else 1


if __name__ == "__main__":
    raise SystemExit(main())
