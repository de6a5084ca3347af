"""Strong scaling: the same state on P = 1, 2, 4, ... ranks (strips along x).

For each size (a saved state of ../shared/bench, optionally tiled k times in x) and
each rank count, `mpigran bench` gives particle-steps per second and, on more than one
rank, the time per step split into compute, halo refresh, rebuilds (migration, ghosts,
lists), global reductions (waiting included) and Python overhead (slowest rank).
Efficiency = rate(P) / (P rate(1)). Writes a Markdown table and a PNG.

``--repeat N`` runs every rank count N times, alternating (1, 2, 1, 2, ...: a slow
stretch of a shared host then falls on both), and reports each point's median run (its
rate and split), the efficiency of the medians and the range of the rounds' own
efficiencies; the JSON keeps every run (``scaling/model.py`` takes each point's median).

    python scaling/strong.py --states c100 c316 --ranks 1 2 --out docs/strong.md \\
        --plot docs/figures/strong.png
    python scaling/strong.py --states c316 --tile 10 --ranks 1 2 --steps 1000 --repeat 5
    # on a cluster (inside an allocation; jobs/slurm/scaling.sbatch):
    python scaling/strong.py --states c316 --tile 10 --ranks 1 8 32 128 \\
        --launcher "srun" --out strong.md
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import ROOT, SPLIT, bench, md_table, median_run, split_cells, write  # noqa: E402

STEPS = {"c24": 20000, "c100": 3000, "c316": 500}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", nargs="+", default=["c100", "c316"])
    ap.add_argument("--tile", type=int, default=1, help="tile each state k times in x")
    ap.add_argument("--ranks", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--steps", type=int, help="steps per run (default by size)")
    ap.add_argument("--audit", choices=("on", "off"), default="off")
    ap.add_argument("--launcher", help='e.g. "srun" or "mpirun" (default: mpiexec here)')
    ap.add_argument("--out")
    ap.add_argument("--plot")
    ap.add_argument("--json", help="write every bench result here (scaling/model.py fits them)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per rank count, alternating; medians reported")
    a = ap.parse_args()
    if a.repeat < 1:
        sys.exit(f"--repeat {a.repeat}: give at least one run")
    rows, curves, raw = [], {}, []
    for st in a.states:
        scene = os.path.join(ROOT, "jobs", "bench", f"{st}_shear.toml")
        sets = [f"init.tile_x={a.tile}", f"output.energy_audit={a.audit == 'on'}".lower()]
        steps = a.steps or max(STEPS[st] // a.tile, 50)
        label = f"{st} x{a.tile}" if a.tile > 1 else st
        runs = {p: [] for p in a.ranks}
        for k in range(a.repeat):
            for p in a.ranks:
                res = bench(scene, p, steps, sets, a.launcher)
                runs[p].append(res)
                raw.append({"state": st, "tile": a.tile, "round": k, **res})
                print(f"{label} round {k + 1}/{a.repeat}: {p} ranks "
                      f"{res['particle_steps_per_s'] / 1e6:.2f} M/s", flush=True)
        base = median_run(runs[a.ranks[0]])["particle_steps_per_s"] / a.ranks[0]
        for p in a.ranks:
            res = median_run(runs[p])
            rate = res["particle_steps_per_s"]
            eff = rate / (p * base)
            rounds = [r["particle_steps_per_s"] * a.ranks[0]
                      / (p * f["particle_steps_per_s"])
                      for r, f in zip(runs[p], runs[a.ranks[0]])]
            spread = (f"{min(rounds):.2f}–{max(rounds):.2f}"
                      if a.repeat > 1 and p != a.ranks[0] else "")
            rows.append([label, res["grains"], p, f"{rate / 1e6:.2f}", f"{eff:.2f}"]
                        + ([spread] if a.repeat > 1 else []) + split_cells(res))
            curves.setdefault(label, []).append((p, rate, eff))
    each = ["rounds' efficiency"] if a.repeat > 1 else []
    what = (f"the median of {a.repeat} alternating runs" if a.repeat > 1 else "one run")
    text = (f"Strong scaling, free-grain steps per second (M/s), energy audit {a.audit}; "
            f"{what} per point; efficiency against the first rank count; µs per step "
            "on the slowest rank\n\n"
            + md_table(["state", "grains", "ranks", "M/s", "efficiency"] + each
                       + [f"{k} µs" for k in SPLIT], rows))
    write(text, a.out)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(raw, f, indent=1)
    if a.plot:
        from mpigran.analysis import plot_scaling
        plot_scaling(curves, a.plot, "strong scaling (same state on P ranks)")


if __name__ == "__main__":
    main()
