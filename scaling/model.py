"""The strip performance model of docs/SCALING.md, fitted to `strong.py --json` output.

Per step, on each of P strips of a box of length L (grains per unit area rho; halo =
cutoff + skin = 2 r_max + 2 skin, the band along each edge whose grains have partners
across it, c = 2 halo L rho of them per rank; ghosts g = 2 (r_mean + r_max + s) L rho
per rank, the grains that can be listed with one across an edge, ``domain.borders``,
where s is the skin of the list the ghosts serve: the master list's for a system that
runs two lists, ``neighbors.master_skin_for``, as every system projected below does):

    T(P) = t_g (N/P + c/4) (1 + a) (1 + b) + t_h g + t_s + 2 t_r (log2 P - 1)

fitted to one- and two-rank measurements of a large and a small state:
- t_g: compute and rebuilds per owned grain-step, 1 / (one-rank rate of the large state);
- c/4: the pairs with a ghost are computed on both ranks (about half of the band lies
  within a cutoff of the edge, each with about half its pairs across);
- a: what a grain-step costs more on several ranks than on one beyond its ghosts: the
  two-rank large state's compute and rebuild time over t_g (N/2 + c/4), minus one (a
  rank's rebuild migrates grains, chooses ghosts and carries histories through a hash
  table, which one rank does not; and two ranks share the memory bandwidth);
- b: load imbalance, the reduce share (waiting included) of a two-rank step of the
  large state;
- t_h: halo refresh per ghost and step (halo µs / ghosts, large state, two ranks);
- t_s: the fixed cost of the step's blocking collectives (reduce µs of the small state
  on two ranks, where imbalance is small in absolute terms);
- t_r: per allreduce stage on a cluster interconnect — an assumption (10 µs), which this
  machine cannot measure; it matters only beyond ~10^3 ranks.

Prints the fitted parameters, the model beside every measured multi-rank point, and the
predicted efficiency E = t_g N / (P T) of square boxes (h = l) for 10^6..10^8 grains on
64..1024 ranks, for the paper's radii (Gaussian cut at 0.9) and the bench states'.

    python scaling/strong.py --states c100 c316 --ranks 1 2 --json docs/strong.json
    python scaling/model.py docs/strong.json --out docs/model.md

Several runs of a state and rank count in the input (repeated strong.py runs' JSON lists
put together): each is represented by its run of median speed.
"""
import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import md_table, median_run, write  # noqa: E402
from mpigran.kernels.neighbors import master_skin_for  # noqa: E402

T_R = 10.0            # µs per allreduce stage on a cluster (assumed)
SIZES = (10 ** 6, 10 ** 7, 10 ** 8)
RANKS = (64, 128, 256, 512, 1024)


R_MEAN = 0.5          # mean radius of the paper's grains and of the bench states'


def halo(rmax, skin):
    return 2.0 * rmax + 2.0 * skin


def ghost_reach(rmax, skin, rmean=R_MEAN):
    """How far from a strip edge a grain is sent as a ghost, on average."""
    return rmean + rmax + skin


def step_us(p, n, length, rho, hw, prm, gw=None):
    """``hw``: the halo band (``halo``); ``gw``: the ghost reach (``ghost_reach``; by
    default the bench states' skin and the band's r_max)."""
    if gw is None:
        gw = ghost_reach((hw - 2.0 * prm["skin"]) / 2.0, prm["skin"])
    c = 2.0 * hw * length * rho if p > 1 else 0.0
    g = 2.0 * gw * length * rho if p > 1 else 0.0
    # the stages of the reductions beyond the two-rank one that t_s measured
    stages = 2.0 * prm["t_r"] * (math.log2(p) - 1.0) if p > 2 else 0.0
    fixed = prm["t_s"] if p > 1 else 0.0
    multi = (1.0 + prm.get("a", 0.0)) * (1.0 + prm["b"]) if p > 1 else 1.0
    return prm["t_g"] * (n / p + c / 4.0) * multi + prm["t_h"] * g + fixed + stages


def efficiency(p, n, length, rho, hw, prm, gw=None):
    return prm["t_g"] * n / (p * step_us(p, n, length, rho, hw, prm, gw))


def fit(results, large, small):
    def pick(state, ranks):
        # several runs of one state and rank count (JSON files of repeated strong.py
        # runs put together): the run of the median speed
        runs = [r for r in results if r["state"] == state and r["ranks"] == ranks
                and r.get("tile", 1) == 1]
        if not runs:
            sys.exit(f"no {state} result on {ranks} rank(s) in the input")
        return median_run(runs)
    one, two, small2 = pick(large, 1), pick(large, 2), pick(small, 2)
    us2 = two["us_per_step"]
    total2 = 1e6 * two["seconds"] / two["steps"]
    t_g = 1e6 / one["particle_steps_per_s"]
    # the cutoff band's grains along both edges of a strip (their pairs across are
    # computed on both ranks)
    band = 2.0 * halo(two["rmax"], two["skin"]) * two["height"] * (
        one["grains"] / (one["length"] * one["height"]))
    owned = two["grains"] / 2.0 + band / 4.0
    return {"t_g": t_g,
            "a": (us2["compute"] + us2["rebuild"]) / (t_g * owned) - 1.0,
            "b": us2["reduce"] / total2,
            "t_h": us2["halo"] / two["ghosts_per_rank"],
            "t_s": small2["us_per_step"]["reduce"],
            "t_r": T_R,
            "rho": one["grains"] / (one["length"] * one["height"]),
            "skin": one["skin"], "bench_rmax": one["rmax"]}


def projection(prm):
    """The fitted parameters as projections use them. a < 0 is a half-size strip
    running from cache better than the whole state on one rank (the fit's two-rank point
    holds half the grains its t_g was measured on); a projected strip of ~10^5 grains
    holds as many as that one-rank run, so the projections take no such gain."""
    return {**prm, "a": max(prm.get("a", 0.0), 0.0)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("strong_json", nargs="+",
                    help="output of scaling/strong.py --json (several files: their runs "
                         "together)")
    ap.add_argument("--large", default="c316")
    ap.add_argument("--small", default="c100")
    ap.add_argument("--paper-rmax", type=float, default=0.9,
                    help="largest radius of the paper's grains (the default Gaussian cut)")
    ap.add_argument("--out")
    a = ap.parse_args()
    results = []
    for path in a.strong_json:
        with open(path) as f:
            results += json.load(f)
    prm = fit(results, a.large, a.small)
    lines = [f"Fitted: t_g = {prm['t_g'] * 1e3:.1f} ns per owned grain-step, a = "
             f"{prm['a']:.3f}, b = {prm['b']:.3f}, t_h = {prm['t_h'] * 1e3:.1f} ns per ghost-step, t_s = "
             f"{prm['t_s']:.1f} µs per step, t_r = {prm['t_r']:g} µs (assumed), "
             f"rho = {prm['rho']:.3f} grains per unit area.\n"]
    # one-rank rates by state and tiling (strong.py names a tiled state like its source)
    groups = {}
    for r in results:
        groups.setdefault((r["state"], r.get("tile", 1), r["ranks"]), []).append(r)
    med = [sorted(g, key=lambda r: r["particle_steps_per_s"])[(len(g) - 1) // 2]
           for g in groups.values()]
    base = {(r["state"], r.get("tile", 1)): r["particle_steps_per_s"]
            for r in med if r["ranks"] == 1}
    rows = []
    for r in med:
        key = (r["state"], r.get("tile", 1))
        if r["ranks"] < 2 or key not in base:
            continue
        hw = halo(r["rmax"], r["skin"])
        n = r["grains"]
        gw = ghost_reach(r["rmax"], r.get("master_skin") or r["skin"])
        model = efficiency(r["ranks"], n, r["length"], n / (r["length"] * r["height"]), hw,
                           {**prm, "t_g": 1e6 / base[key]}, gw)
        meas = r["particle_steps_per_s"] / (r["ranks"] * base[key])
        rows.append([r["state"], n, r["ranks"], f"{meas:.2f}", f"{model:.2f}"])
    lines.append("Measured against the model:\n")
    lines.append(md_table(["state", "grains", "ranks", "measured efficiency", "model"],
                          rows))
    if prm["a"] < 0.0:
        lines.append(f"\nProjections with a = 0 (the fitted {prm['a']:.3f} is the locality "
                     "a half-size strip gains, which strips of the one-rank state's size "
                     "do not).")
    prm = projection(prm)
    for label, rmax in ((f"Paper's radii (largest {a.paper_rmax:g})", a.paper_rmax),
                        (f"Bench states' radii (largest {prm['bench_rmax']:.2g})",
                         prm["bench_rmax"])):
        hw = halo(rmax, prm["skin"])
        table = []
        for n in SIZES:
            length = math.sqrt(n / prm["rho"])
            # the skin ghosts are chosen for: the master list's where the rule runs two
            gs = master_skin_for(prm["skin"], n, length, rmax) or prm["skin"]
            cells = []
            for p in RANKS:
                w = length / p
                # the domain's refusal: strips narrower than 2 r_max + the ghosts' skin
                if w < 2.0 * rmax + gs:
                    cells.append("refused")
                else:
                    e = efficiency(p, n, length, prm["rho"], hw, prm,
                                   ghost_reach(rmax, gs))
                    cells.append(f"{e:.2f} (w {w:.0f})")
            table.append([f"10^{round(math.log10(n))}"] + cells)
        lines.append(f"\n{label}: halo {hw:.1f}, ghosts' skin {gs:.2g}; efficiency (strip "
                     "width w in grain diameters), square box\n")
        lines.append(md_table(["grains"] + [str(p) for p in RANKS], table))
    write("\n".join(lines), a.out)


if __name__ == "__main__":
    main()
