"""Time to solution of the static protocol at each box size, from the results ledger, and
what larger boxes would cost on a cluster by docs/SCALING.md's strip model.

Reads the static points of a ledger (``docs/data/static/*.json``: each holds its wall
time, steps, ranks and CPU) and prints, per box size L (grains per side) and friction:
the points, ranks, steps (median, and the slowest point's), wall time (median, slowest)
and grain-steps per second. The steps a point needs grow with L (the relaxation near the
jump slows down); a power law steps ~ L^z through the per-size medians of the points
nearest the jump gives the steps of 384x384 and 1024x1024 points. Their wall time on P
ranks is the strip model's step time (``model.step_us``, fitted to a strong-scaling run
of this machine) calibrated to the static runs' own measured rate: the model's step time
scaled by the ratio of the measured to the modelled step at the largest measured size.

    python scaling/time_to_solution.py docs/data/static --strong docs/strong.json \
        --out docs/time_to_solution.md
"""
import argparse
import glob
import json
import math
import os
import statistics
import sys
import tomllib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import md_table, write  # noqa: E402
import model  # noqa: E402
from mpigran.analysis.loading import stage_result  # noqa: E402
from mpigran.analysis.tables import z_rigid  # noqa: E402

# the paper's grains (SPEC §7): radius mean 0.5, Gaussian sigma 0.25 cut to [0.1, 0.9]
PAPER_RMAX = 0.9
TARGETS = {384: (16, 32, 64), 1024: (64, 128, 256)}


def load(ledger):
    pts = []
    for path in sorted(glob.glob(os.path.join(ledger, "*.json"))):
        with open(path) as f:
            d = json.load(f)
        if d.get("n_side") and d.get("wall_s") and d.get("steps"):
            pts.append(d)
    if not pts:
        sys.exit(f"{ledger}: no static ledger points with wall time and steps")
    return pts


def z_step(d):
    """Z of the rigid network after the step strain, as ``mpigran report`` reads a jump
    (``analysis.tables``' Z_rigid): the step's Z where the packing carries a confining
    stress (both walls' mean N) of at least the step strain's drift_floor x k_n, else 0.
    A loose packing can keep contacts of vanishing overlap through the step (192x192
    frictionless at 0.85: Z 3.2 at N 2e-13); read by its raw Z it would pass for a point
    at the jump, and the slow jammed points beside it would be left out. Without a step
    strain, Z at the end of relax."""
    index, step = stage_result(d["results"], "step_strain")
    if step is None:
        return (d["results"].get("1_relax") or {}).get("Z", float("nan"))
    scene = tomllib.loads(d["scene"])
    stages = scene.get("stages", [])
    return z_rigid(scene, stages[index] if index < len(stages) else {}, step)


def near_jump(points):
    """The points whose Z after the step lies between the loose and the jammed values
    (0.5 < Z < 3.5) or, where none does, the two nearest the jump on each side: the
    slowest to relax, the ones a study must pay for."""
    mid = [d for d in points if 0.5 < z_step(d) < 3.5]
    if len(mid) >= 2:
        return mid
    loose = sorted((d for d in points if not z_step(d) >= 0.5), key=lambda d: -d["nu"])
    rigid = sorted((d for d in points if z_step(d) >= 0.5), key=lambda d: d["nu"])
    return loose[:2] + rigid[:2]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ledger", help="a static study's ledger directory")
    ap.add_argument("--strong", default=os.path.join(os.path.dirname(__file__), "..",
                                                      "docs", "strong.json"),
                    help="scaling/strong.py --json output to fit the model to")
    ap.add_argument("--out")
    a = ap.parse_args()
    pts = load(a.ledger)
    groups = {}
    for d in pts:
        groups.setdefault((d["n_side"], d["mu"]), []).append(d)
    rows = []
    near = {}
    for (L, mu), ds in sorted(groups.items()):
        steps = [d["steps"] for d in ds]
        wall = [d["wall_s"] for d in ds]
        rate = [L * L * d["steps"] / d["wall_s"] for d in ds]
        ranks = sorted({d["ranks"] for d in ds})
        cpus = sorted({d.get("cpu", "?") for d in ds})
        nj = near[(L, mu)] = near_jump(ds)
        rows.append([f"{L}x{L}", L * L, f"{mu:g}", len(ds), "/".join(map(str, ranks)),
                     f"{statistics.median(steps) / 1e3:.0f}k", f"{max(steps) / 1e3:.0f}k",
                     f"{statistics.median(d['steps'] for d in nj) / 1e3:.0f}k",
                     f"{statistics.median(wall):.0f}", f"{max(wall):.0f}",
                     f"{statistics.median(rate) / 1e6:.1f}", "; ".join(cpus)])
    lines = ["Per point, the whole static protocol (compact, relax, step strain), from the "
             f"ledger `{a.ledger}`:\n",
             md_table(["size", "grains", "μ", "points", "ranks", "steps (median)",
                       "steps (slowest)", "steps near the jump", "wall s (median)",
                       "wall s (slowest)", "M grain-steps/s (median)", "CPU"], rows)]
    with open(a.strong) as f:
        prm = model.projection(model.fit(json.load(f), "c316", "c100"))
    hw = model.halo(PAPER_RMAX, prm["skin"])
    # the static runs' own rate at the largest size measured on several ranks
    multi = [d for d in pts if d["ranks"] > 1] or pts
    Lm = max(d["n_side"] for d in multi)
    big = [d for d in multi if d["n_side"] == Lm]
    p_meas = statistics.median(d["ranks"] for d in big)
    us_meas = statistics.median(1e6 * d["wall_s"] / d["steps"] for d in big)
    rho = statistics.median(Lm * Lm / box_area(d) for d in big)
    length_m = math.sqrt(Lm * Lm / rho)
    k = us_meas / model.step_us(p_meas, Lm * Lm, length_m, rho, hw, prm)
    lines.append(f"\nModel (`scaling/model.py` fitted to `{os.path.relpath(a.strong)}`) "
                 f"calibrated to the {Lm}x{Lm} points ({p_meas:g} ranks, {us_meas:.0f} µs a "
                 f"step measured, start-up and output included): factor {k:.2f} on the "
                 f"bench-fitted step time; ρ = {rho:.3f} grains per unit area, halo "
                 f"{hw:.1f} (the paper's radii).\n")
    for mu in sorted({m for _, m in groups}):
        sizes = sorted(L for L, m in groups if m == mu)
        if len(sizes) < 2:
            continue
        xs = [math.log(L) for L in sizes]
        ys = [math.log(statistics.median(d["steps"] for d in near[(L, mu)])) for L in sizes]
        n = len(xs)
        mx, my = sum(xs) / n, sum(ys) / n
        z = (sum((x - mx) * (y - my) for x, y in zip(xs, ys))
             / sum((x - mx) ** 2 for x in xs))
        c = math.exp(my - z * mx)
        lines.append(f"μ = {mu:g}: steps near the jump ≈ {c:.3g} L^{z:.2f} (least squares in "
                     f"log-log over L = {', '.join(map(str, sizes))}).\n")
        proj = []
        for L, plist in TARGETS.items():
            N = L * L
            length = math.sqrt(N / rho)
            steps = c * L ** z
            for p in (1,) + plist:
                w = length / p
                if p > 1 and w < hw:
                    proj.append([f"{L}x{L}", N, p, f"{steps / 1e6:.2f}M", "refused", "", ""])
                    continue
                us = k * model.step_us(p, N, length, rho, hw, prm)
                hours = us * 1e-6 * steps / 3600
                eff = model.efficiency(p, N, length, rho, hw, prm)
                proj.append([f"{L}x{L}", N, p, f"{steps / 1e6:.2f}M",
                             f"{w:.0f}" if p > 1 else "–", f"{eff:.2f}",
                             f"{hours:.2f} h ({hours * p:.1f} core-h)"])
        lines.append(md_table(["size", "grains", "ranks", "steps", "strip width",
                               "model efficiency", "wall time per point"], proj))
        lines.append("")
    write("\n".join(lines), a.out)


def box_area(d):
    """l x h of a static point: the compaction ends when h = l (SPEC §2), so the area is
    the square of the height its results record."""
    h = d["results"]["0_compact"]["h"]
    return h * h


if __name__ == "__main__":
    main()
