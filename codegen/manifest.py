"""The manifest of a generated law folder, read one way by everyone.

``codegen generate`` writes ``manifest.json`` last (so a folder with one is complete);
the cffi build, the harness, the QEMU and emulator devices and the benchmarks read it
through ``read_manifest``, which checks what they rely on and, given the scenario's
configuration, refuses a law generated from another one (its torques would otherwise
only show up as "wrong torque" during the run).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from host import signals
from host.errors import UserError

FILE = "manifest.json"


@dataclass(frozen=True)
class Manifest:
    folder: Path
    arith: str                         # "fixed" | "float32"
    config_sha256: str
    qformats: dict[str, int]           # every signal of host.signals.ALL
    envelope_raw: dict[str, int]       # |raw| limits of the inputs (and x_err)
    tau_limit_raw: int
    control_hz: float
    timeout_ms: float
    error_bound_tau: float | None      # proven max |tau_C - tau_float64| (fixed only)
    data: dict = field(repr=False)     # the whole document (approximations, probes, files...)

    @property
    def path(self) -> Path:
        return self.folder / FILE

    @property
    def inputs_checked(self) -> tuple[str, ...]:
        """The inputs the law reads and checks against the envelope (phi_ahead only with a
        slope preview, codegen.numeric.law_reads); an older manifest: the first eight."""
        got = self.data.get("inputs_checked")
        if isinstance(got, list) and all(n in signals.NAMES for n in got):
            return tuple(got)
        return tuple(n for n in signals.NAMES if n != "phi_ahead")

    def check_config(self, cfg, also_accept=(), what: str = "--law") -> None:
        """One-line error unless the law was generated from ``cfg`` (or an accepted digest)."""
        if self.config_sha256 not in (cfg.digest(), *also_accept):
            raise UserError(f"{what} {self.folder}: generated from configuration {self.config_sha256[:16]}..., "
                            f"but the scenario runs {cfg.digest()[:16]}... "
                            f"({getattr(cfg, 'source', '') or 'built-in'}); regenerate the law from that "
                            f"configuration (codegen generate --config ...)")


def read_manifest(folder: str | Path, cfg=None, also_accept=(), what: str = "--law") -> Manifest:
    """Parse and check ``folder/manifest.json``; with ``cfg``, also the config digest."""
    folder = Path(folder)
    path = folder / FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{what} {folder}: no {FILE} (run codegen generate first)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: not a JSON object")

    def need(key, kind):
        v = data.get(key)
        if not isinstance(v, kind) or isinstance(v, bool):
            raise UserError(f"{path}: '{key}' missing or not {getattr(kind, '__name__', kind)}")
        return v

    q = need("qformats", dict)
    missing = [n for n in (s.name for s in signals.ALL) if not isinstance(q.get(n), int)]
    if missing:
        raise UserError(f"{path}: qformats lacks {', '.join(missing)} (a law from an older generator: regenerate it)")
    bound = data.get("error_bound_tau")
    m = Manifest(folder=folder, arith=need("arith", str), config_sha256=need("config_sha256", str),
                 qformats={k: int(v) for k, v in q.items()}, envelope_raw=dict(need("envelope_raw", dict)),
                 tau_limit_raw=int(need("tau_limit_raw", int)), control_hz=float(need("control_hz", (int, float))),
                 timeout_ms=float(need("timeout_ms", (int, float))),
                 error_bound_tau=float(bound) if isinstance(bound, (int, float)) else None, data=data)
    if cfg is not None:
        m.check_config(cfg, also_accept, what)
    return m
