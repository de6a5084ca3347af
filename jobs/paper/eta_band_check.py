"""How the CFBC spectral slope eta depends on its fit band (issue 16): eta of every CFBC
run at one wall speed, over the default band f/gamma_dot in ETA_BAND and over that band
shifted down and up by a factor (2 by default), means over seeds per applied N.

    python jobs/paper/eta_band_check.py /work/runs/cfbc_grid --velocity 1e-4

eta needs the sigma series, which the results ledger does not keep: the arguments are
the run directories (a sweep's --out). The ledger's own eta (written when the point was
recorded) is shown beside the default band's, as a check that the runs are the ledger's.
Prints a markdown table; ``--json PATH`` also writes the numbers.
"""
import argparse
import json
import math
import sys

from mpigran.analysis import ETA_BAND, load_runs, shear_measures
from mpigran.analysis.critical import eta_over_shear_band


def _mean_sem(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None, 0
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, None, 1
    var = sum((x - m) ** 2 for x in xs) / (len(xs) - 1)
    return m, math.sqrt(var / len(xs)), len(xs)


def _cell(m, e):
    if m is None:
        return "–"
    return f"{m:+.2f}" + (f" ± {e:.2f}" if e is not None else "")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", help="CFBC run directories (or trees of them)")
    ap.add_argument("--velocity", type=float, default=1e-4)
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--factor", type=float, default=2.0)
    ap.add_argument("--ledger", default="docs/data/cfbc_grid",
                    help="the study's ledger, for its recorded eta ('' for none)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    runs = [r for r in load_runs(args.dirs) if "shear_cfbc" in r.kinds and r.series]
    rows = [t for t in shear_measures(runs, "shear_cfbc", chains=False)
            if abs(t["velocity"] - args.velocity) <= 1e-9 * args.velocity
            and abs(t["mu"] - args.mu) < 1e-9]
    if not rows:
        sys.exit(f"eta_band_check: no CFBC run at v = {args.velocity:g}, mu = {args.mu:g} "
                 f"with a series under {args.dirs}")
    ledger = {}
    if args.ledger:
        for r in load_runs([args.ledger]):
            m = (getattr(r.run, "rec", None) or {}).get("measures") or {}
            ledger[r.name] = m.get("eta")
    by_path = {r.path: r for r in runs}
    f = args.factor
    bands = {"low": (ETA_BAND[0] / f, ETA_BAND[1] / f), "default": tuple(ETA_BAND),
             "high": (ETA_BAND[0] * f, ETA_BAND[1] * f)}
    per_run, notes = [], set()
    for t in sorted(rows, key=lambda t: (t["N"], t["seed"])):
        info = by_path[t["path"]]
        one = {"run": info.name, "N": t["N"], "seed": t["seed"], "I": t["I"],
               "ledger_eta": ledger.get(info.name)}
        for key, band in bands.items():
            e, why = eta_over_shear_band(info, "shear_cfbc", t["gamma_dot"], band=band)
            one[key] = e[0] if e else None
            if why:
                notes.add(f"{key} band {band[0]:g}–{band[1]:g}: {why}")
        per_run.append(one)
    head = ["N", "I", "seeds"] + [f"eta, f/γ̇ in [{b[0]:g}, {b[1]:g}]"
                                   for b in bands.values()] + ["high − low"]
    print(f"CFBC mu = {args.mu:g}, v = {args.velocity:g}: eta (mean ± sem over seeds)\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    table = []
    for N in sorted({r["N"] for r in per_run}):
        sel = [r for r in per_run if r["N"] == N]
        cells, means = [], {}
        for key in bands:
            m, e, n = _mean_sem([r[key] for r in sel])
            means[key] = m
            cells.append(_cell(m, e))
        diff = (means["high"] - means["low"]) if None not in (means["high"], means["low"]) \
            else None
        I = sum(r["I"] for r in sel) / len(sel)
        print(f"| {N:g} | {I:.2g} | {len(sel)} | " + " | ".join(cells) +
              f" | {'–' if diff is None else f'{diff:+.2f}'} |")
        table.append({"N": N, "I": I, "seeds": len(sel), **means})
    led = [(r["default"], r["ledger_eta"]) for r in per_run
           if r["default"] is not None and r["ledger_eta"] is not None]
    if led:
        worst = max(abs(a - b) for a, b in led)
        print(f"\nDefault band against the ledger's recorded eta: {len(led)} run(s), "
              f"largest difference {worst:.2g}.")
    for n in sorted(notes):
        print(f"- {n}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"velocity": args.velocity, "mu": args.mu, "bands": bands,
                       "by_N": table, "runs": per_run}, fh, indent=1)


if __name__ == "__main__":
    main()
