"""`hil campaign`: a scenario over plant variations (host/campaign.py); fractions meeting each
target, the worst run, histograms. Local process pool, or a Dask cluster with --scheduler."""
from __future__ import annotations

import json

from host.errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("campaign", help="run a scenario over plant variations (robustness)",
                       description="Run a scenario over +-spread corners and/or Monte-Carlo draws of m_w, m_p, "
                                   "i_w, i_p, c_f (the controller keeps the nominal model), with one or both "
                                   "friction models; report the fraction of runs meeting each target.")
    p.add_argument("scenario", help="scenario name (host/scenarios/*.toml) or path to a .toml file")
    p.add_argument("--config", help="configuration TOML (default: the one the scenario names)")
    p.add_argument("--corners", action="store_true", help="every corner of +-spread (2^5 = 32 plants)")
    p.add_argument("--mc", type=int, default=0, metavar="N", help="N Monte-Carlo draws, each factor U(1-s, 1+s)")
    p.add_argument("--spread", type=float, default=0.2, help="relative spread s (default 0.2: +-20 %%)")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte-Carlo draws (default 0)")
    p.add_argument("--friction", default="scenario",
                   help="dissipative, as-printed, none, both (dissipative and as-printed) or scenario (default)")
    p.add_argument("--law", choices=("float", "c"), default="float",
                   help="float reference (default) or the generated C law (cffi) in the loop")
    p.add_argument("--workers", type=int, help="local processes (default: all cores)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask cluster instead")
    p.add_argument("--json", metavar="FILE", help="write every run and the summary as JSON")
    p.add_argument("--plot", metavar="DIR", help="write the histograms as PNG")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.commands.sim import _clean, _writable, plot_dir
    from host.campaign import plot_histograms, run_campaign
    from host.scenario import load_scenario
    from pathlib import Path

    json_path = _writable(args.json, "--json") if args.json else None
    if args.plot:
        plot_dir(args.plot)
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers: must be at least 1, got {args.workers}")
    if args.friction == "both":
        frictions = ("dissipative", "as-printed")
    elif args.friction == "scenario":
        frictions = (load_scenario(args.scenario).friction,)
    else:
        frictions = (args.friction,)
    rep = run_campaign(args.scenario, args.config, use_corners=args.corners, mc=args.mc, spread=args.spread,
                       seed=args.seed, frictions=frictions, law=args.law, workers=args.workers,
                       scheduler=args.scheduler)
    s = rep["summary"]
    print(f"{rep['scenario']} [{rep['law']} law] {s['runs']} runs ({', '.join(rep['frictions'])}), "
          f"+-{100 * rep['spread']:g} %: {s['fell']} fell")
    for key, t in s["targets"].items():
        worst = "never" if t["worst"] is None else f"{t['worst']:.4g}"
        print(f"  {key:22s} {t['sense']} {t['bound']:<6g} met by {t['met']}/{s['runs']} "
              f"({100 * t['fraction']:.1f} %), worst {worst} at {t['worst_run']}")
    print(f"  all runs meet every target: {'yes' if s['all_met'] else 'NO'}")
    if json_path:
        json_path.write_text(json.dumps(_clean(rep), indent=2) + "\n")
    if args.plot:
        for p in plot_histograms(rep, Path(args.plot)):
            print(f"  wrote {p}")
    return 0
