"""Speed against error: which time step (and skin) a run can afford.

For dt = t_col/10 ... t_col/200 (t_col of the lightest pair, 0.2375 for the paper's
grains), measured here on this machine:
- a binary head-on collision: e_n averaged over 32 impact phases against
  exp(-gamma t_col/2) (SPEC §1);
- a dense sheared packing (the 576-grain compacted state of ../shared/bench, mu = 0.5):
  CVBC at v = 0.01 over a strain of 3 — the energy-audit residual per unit work of the
  walls, the steady-state <sigma>, <N> and <Z> (second half); CFBC at N = 1e-3 from the
  same state — <nu>; the observables on four copies of the state side by side
  (`--tile`), which averages four times as many slip events. Each observable's bias is
  against its value extrapolated to dt -> 0 (a line through dt <= t_col/35 weighted by
  the block-averaged standard errors), marked where it exceeds twice its standard error
  (a smaller bias is not resolved);
- cost: wall-clock seconds per unit of simulated time of the CVBC run, and `mpigran
  bench` particle-steps per second; and the cost of the skin at the default dt.

    python scaling/speed_vs_error.py --out docs/speed_vs_error.md \\
        --plot docs/figures/speed_vs_error.png          # ~5 minutes here
"""
import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import ROOT, bench, md_table, write  # noqa: E402

import mpigran  # noqa: E402
from mpigran.engine import Engine, collision_time  # noqa: E402
from mpigran.kernels import layout as K  # noqa: E402
from mpigran.scene import parse_scene  # noqa: E402
from mpigran.state import make_grains  # noqa: E402
from mpigran.walls import Walls  # noqa: E402

TC = collision_time(1.0, 1.0, 0.5)
DIVS = (10, 20, 35, 50, 100, 200)
BENCH_DIR = os.path.join(ROOT, "jobs", "bench")


def restitution(dt, nphase=32, v0=0.1):
    """Phase-averaged e_n of two equal grains (m = 1, R = 0.5) meeting head on."""
    out = []
    for p in range(nphase):
        gap = 0.02 + (p + 0.5) / nphase * v0 * dt
        g = make_grains(np.arange(2), np.array([8.0, 9.0 + gap]), np.array([25.0, 25.0]),
                        np.array([0.5 * v0, -0.5 * v0]), np.zeros(2), np.zeros(2),
                        np.full(2, 0.5), np.ones(2))
        e = Engine(g, Walls.regular(20.0, 0.0, 50.0, 1.0, 1000, 1.0), 20.0, 1.0, 0.0, 1.0,
                   0.0, dt, 0.2)
        touched = False
        for _ in range(100000):
            e.advance(1)
            G = e.grains.G
            d = abs(G[1, K.X] - G[0, K.X]) - 1.0
            if d < 0:
                touched = True
            elif touched:
                break
        G = e.grains.G
        i0, i1 = np.argsort(e.grains.ids[:2])
        # approach at relative speed v0, part at e_n v0
        out.append((G[i1, K.VX] - G[i0, K.VX]) / v0)
    return float(np.mean(out)) / math.exp(-TC / 2) - 1.0


def scene_text(dt, kind, strain, tile=1):
    stage = ('type = "shear_cvbc"\nvelocity = 0.01' if kind == "cvbc" else
             'type = "shear_cfbc"\nvelocity = 0.01\nnormal_stress = 1e-3')
    return f"""
name = "sve_{kind}"
[contact]
mu = 0.5
[run]
dt = {dt!r}
[init]
lammps_data = "../../../shared/bench/c24.data.gz"
soft_start = true
tile_x = {tile}
[output]
series_every = 100
[[stages]]
{stage}
strain = {strain}
"""


def shear(dt, kind, strain, tmp, tile=1):
    scene = parse_scene(scene_text(dt, kind, strain, tile), BENCH_DIR)
    t0 = time.perf_counter()
    run = mpigran.run(scene, os.path.join(tmp, f"{kind}_{dt:.6f}"))
    wall = time.perf_counter() - t0
    res = run.results["0_shear_" + kind]
    s = run.series
    sim_time = s["time"][-1] - s["time"][0]
    work = s["work_walls"][-1] - s["work_walls"][0]
    resid = s["audit_residual"][-1] - s["audit_residual"][0]
    return {"wall": wall, "sim_time": sim_time, "audit": abs(resid) / abs(work), **res}


def extrapolate(dts, vals, sems, dt_max):
    """Value at dt -> 0, and its standard error, of the straight line fitted to the
    points with dt <= dt_max, weighted by their standard errors."""
    dts, vals, sems = (np.asarray(v, float) for v in (dts, vals, sems))
    o = dts <= dt_max
    w = 1.0 / sems[o]
    A = np.stack([np.ones(o.sum()), dts[o]], axis=1) * w[:, None]
    coef, *_ = np.linalg.lstsq(A, vals[o] * w, rcond=None)
    cov = np.linalg.inv(A.T @ A)
    return float(coef[0]), float(np.sqrt(cov[0, 0]))


def _bias(r, k, digits):
    mark = "*" if r[f"z_{k}"] > 2.0 else ""
    return f"{r[f'err_{k}'] * 100:.{digits}f}%{mark}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--divs", nargs="+", type=float, default=DIVS, help="t_col / dt values")
    ap.add_argument("--strain", type=float, default=3.0)
    ap.add_argument("--tile", type=int, default=4,
                    help="copies of the 576-grain state side by side for the sheared "
                         "observables (a wider layer averages more slip events)")
    ap.add_argument("--out")
    ap.add_argument("--plot")
    ap.add_argument("--json")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp()
    shear(TC / 50, "cvbc", 0.01, tmp)     # compile / load the kernels outside the timing
    rows = []
    for div in a.divs:
        dt = TC / div
        en = restitution(dt)
        cv = shear(dt, "cvbc", a.strain, tmp)
        cvt = shear(dt, "cvbc", a.strain, tmp, a.tile) if a.tile > 1 else cv
        cf = shear(dt, "cfbc", a.strain, tmp, a.tile)
        rate = bench(os.path.join(BENCH_DIR, "c24_shear.toml"), 1, 20000,
                     [f"run.dt={dt!r}"])["particle_steps_per_s"]
        rows.append({"div": div, "dt": dt, "dt_over_tcol": 1.0 / div, "en": en,
                     "audit": cv["audit"], "sigma": cvt["sigma_mean"],
                     "sigma_sem": cvt["sigma_sem"], "N": cvt["N_mean"],
                     "N_sem": cvt["N_sem"], "Z": cvt["Z_mean"], "Z_sem": cvt["Z_sem"],
                     "nu": cf["nu_mean"],
                     "nu_sem": cf["nu_sem"], "cost": cv["wall"] / cv["sim_time"],
                     "rate": rate})
        print(json.dumps(rows[-1]), flush=True)
    dts = [r["dt"] for r in rows]
    # the dt -> 0 reference: a weighted line through dt <= t_col/35 (where the biases of
    # e_n and the audit are already small against the observables' scatter)
    ext = {k: extrapolate(dts, [r[k] for r in rows], [r[k + "_sem"] for r in rows],
                          TC / 35 * 1.0001) for k in ("sigma", "N", "Z", "nu")}
    ref = {k: v[0] for k, v in ext.items()}
    for r in rows:
        r["err_en"] = abs(r["en"])
        r["err_audit"] = r["audit"]
        for k in ("sigma", "N", "Z", "nu"):
            r[f"err_{k}"] = abs(r[k] - ref[k]) / abs(ref[k])
            # the bias in units of its standard error (the point's and the reference's)
            r[f"z_{k}"] = abs(r[k] - ref[k]) / math.hypot(r[k + "_sem"], ext[k][1])
    skins = []
    for skin in (0.05, 0.1, 0.2, 0.4, 0.8):
        res = bench(os.path.join(BENCH_DIR, "c100_shear.toml"), 1, 3000,
                    [f"run.skin={skin}", "run.dt=0.02"])
        skins.append([skin, f"{res['particle_steps_per_s'] / 1e6:.2f}", res["rebuilds"]])
    table = md_table(
        ["t_col/dt", "dt", "e_n error", "audit resid./work", "<sigma> (bias)",
         "<N> (bias)", "<Z> (bias)", "CFBC <nu> (bias)", "s per unit time", "M/s"],
        [[f"{r['div']:g}", f"{r['dt']:.4f}", f"{r['en'] * 100:+.2f}%",
          f"{r['audit'] * 100:.2g}%",
          f"{r['sigma']:.3e} ± {r['sigma_sem']:.1e} ({_bias(r, 'sigma', 1)})",
          f"{r['N']:.3e} ± {r['N_sem']:.1e} ({_bias(r, 'N', 1)})",
          f"{r['Z']:.3f} ± {r['Z_sem']:.3f} ({_bias(r, 'Z', 1)})",
          f"{r['nu']:.4f} ± {r['nu_sem']:.4f} ({_bias(r, 'nu', 2)})",
          f"{r['cost']:.4f}", f"{r['rate'] / 1e6:.2f}"] for r in rows])
    text = (f"t_col = {TC:.4f} (lightest pair); CVBC/CFBC from the c24 state, v = 0.01, "
            f"strain {a.strain}; audit on the 576 grains, the sheared observables on "
            f"{a.tile} copies side by side ({576 * a.tile} grains); dt -> 0 values "
            "(weighted line through dt <= t_col/35): " +
            ", ".join(f"<{k}> {ext[k][0]:.4g} ± {ext[k][1]:.2g}" for k in ext) +
            "; bias in brackets, * where it exceeds twice its standard error\n\n" + table +
            "\nSkin at dt = 0.02 (c100, 1 rank):\n\n" +
            md_table(["skin", "M/s", "rebuilds in 3000 steps"], skins))
    write(text, a.out)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "ref": ref, "skins": skins}, f, indent=1)
    if a.plot:
        from mpigran.analysis import plot_speed_vs_error
        plot_speed_vs_error(rows, a.plot)


if __name__ == "__main__":
    main()
