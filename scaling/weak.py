"""Weak scaling: a state tiled P times in x on P ranks, so each rank keeps one copy's
worth of grains (a strip of the same width). Efficiency = rate(P) / (P rate(1)).

    python scaling/weak.py --state c100 --ranks 1 2 --out docs/weak.md \\
        --plot docs/figures/weak.png
    python scaling/weak.py --state c316 --ranks 1 16 64 256 --launcher "srun"
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import ROOT, SPLIT, bench, md_table, split_cells, write  # noqa: E402

STEPS = {"c24": 20000, "c100": 3000, "c316": 500}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--state", default="c100")
    ap.add_argument("--ranks", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--steps", type=int)
    ap.add_argument("--audit", choices=("on", "off"), default="off")
    ap.add_argument("--launcher")
    ap.add_argument("--out")
    ap.add_argument("--plot")
    a = ap.parse_args()
    scene = os.path.join(ROOT, "jobs", "bench", f"{a.state}_shear.toml")
    steps = a.steps or STEPS[a.state]
    rows, curve, base = [], [], None
    for p in a.ranks:
        res = bench(scene, p, steps, [f"init.tile_x={p}",
                                      f"output.energy_audit={a.audit == 'on'}".lower()],
                    a.launcher)
        rate = res["particle_steps_per_s"]
        if base is None:
            base = rate / a.ranks[0]
        eff = rate / (p * base)
        rows.append([p, res["grains"], f"{rate / 1e6:.2f}", f"{rate / p / 1e6:.2f}",
                     f"{eff:.2f}"] + split_cells(res))
        curve.append((p, rate, eff))
        print(rows[-1], flush=True)
    text = (f"Weak scaling of {a.state} tiled P times in x on P ranks, energy audit "
            f"{a.audit}; µs per step on the slowest rank\n\n"
            + md_table(["ranks", "grains", "M/s", "M/s per rank", "efficiency"]
                       + [f"{k} µs" for k in SPLIT], rows))
    write(text, a.out)
    if a.plot:
        from mpigran.analysis import plot_scaling
        plot_scaling({a.state: curve}, a.plot, "weak scaling (one copy of the state per rank)")


if __name__ == "__main__":
    main()
