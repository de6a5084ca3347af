"""Step strain convergence (SPEC §8's end rule): G at the default settings against a tightly
converged reference at the same strain, from the same relaxed packing.

    nice -n 19 python jobs/paper/g_convergence.py --out /work/runs/g_convergence

Per packing (n_side, mu, nu, seed; compact -> relax at the defaults, as
jobs/paper/static_12x12.toml) and strain eps, four step strains, each a run of its own
(compaction and relaxation are deterministic, so every variant starts from the same
relaxed packing):

- ``default``: the scene defaults (ke_threshold 1e-14, drift_tolerance 1e-3);
- ``ref``: ke_threshold 1e-22, drift_tolerance 1e-5, drift_floor 1e-9 (the reference);
- ``keonly``: drift_tolerance 0, the KE test alone (the rule before SPEC §8);
- ``relax20`` (eps = 1e-5 only): the relaxation to 1e-20 instead of 1e-14, then the
  default step strain: what the relaxation threshold changes in Z, N and G.

Resumable: a run whose run.h5 has its step-strain results is skipped (an unfinished one
is redone from scratch). At most ``--workers`` (2) runs at once, each one serial
``python -m mpigran run`` process inheriting the driver's niceness. The summary
(``summary.json``, and markdown tables on stdout and in ``tables.md``) is rebuilt from
the run directories at the end, or alone with ``--report``.
"""
import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

HERE = os.path.dirname(os.path.abspath(__file__))
SCENE = os.path.join(HERE, "static_12x12.toml")

VARIANTS = {
    "default": [],
    "ref": ["stages.2.ke_threshold=1e-22", "stages.2.drift_tolerance=1e-5",
            "stages.2.drift_floor=1e-9"],
    "keonly": ["stages.2.drift_tolerance=0"],
    "relax20": ["stages.1.ke_threshold=1e-20"],
}


def fmt(x):
    return f"{x:g}"


def points(args):
    out = []
    for n in sorted(args.n_side, reverse=True):
        for mu in args.mu:
            for nu in args.nu:
                for seed in args.seeds:
                    for eps in args.eps:
                        for var in VARIANTS:
                            if var == "relax20" and eps != 1e-5:
                                continue
                            name = f"n{n}_mu{fmt(mu)}_nu{nu:.3f}_s{seed}_e{fmt(eps)}_{var}"
                            sets = [f'name="{name}"', f"grains.n_side={n}",
                                    f"grains.seed={seed}", f"contact.mu={mu}",
                                    f"box.solid_fraction={nu}", f"stages.2.strain={eps}"]
                            out.append(dict(name=name, n=n, mu=mu, nu=nu, seed=seed, eps=eps,
                                            variant=var, sets=sets + VARIANTS[var]))
    return out


def load(out_dir):
    """(relax results, step-strain results) of a finished run, else None."""
    if not os.path.isfile(os.path.join(out_dir, "run.h5")):
        return None
    from mpigran.io import open_run
    try:
        res = open_run(out_dir).results
    except Exception:
        return None
    if "2_step_strain" not in res:
        return None
    return res["1_relax"], res["2_step_strain"]


def run_one(p, root):
    d = os.path.join(root, p["name"])
    if load(d) is not None:
        return p, "skipped", 0.0
    if os.path.exists(d):
        shutil.rmtree(d)
    cmd = [sys.executable, "-m", "mpigran", "run", SCENE, "--out", d, "--quiet"]
    for s in p["sets"]:
        cmd += ["--set", s]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    dt = time.monotonic() - t0
    if r.returncode != 0:
        return p, f"failed ({r.returncode}): {r.stderr.strip().splitlines()[-1:]}", dt
    return p, "done", dt


def collect(root, pts):
    rows = []
    for p in pts:
        got = load(os.path.join(root, p["name"]))
        if got is None:
            continue
        relax, ss = got
        row = {k: p[k] for k in ("name", "n", "mu", "nu", "seed", "eps", "variant")}
        for k in ("Z", "N"):
            row[f"relax_{k}"] = float(relax[k])
        row["relax_steps"] = int(relax["steps"])
        for k in ("G", "G_err", "Z", "N", "steps", "steps_before", "steps_after",
                  "converged", "sigma0"):
            if k in ss:
                v = ss[k]
                row[k] = bool(v) if k == "converged" else float(v)
        rows.append(row)
    return rows


def _key(r):
    return (r["n"], r["mu"], r["nu"], r["seed"], r["eps"])


def tables(rows):
    by = {}
    for r in rows:
        by.setdefault(_key(r), {})[r["variant"]] = r
    lines = []
    # 1. default and the old rule against the reference, per packing and strain
    lines += ["| n | μ | ν | seed | ε | G_ref | G_default | (G_def − G_ref)/G_ref | G_err/G "
              "| converged | steps def / ref (before+after) | KE only: (G − G_ref)/G_ref, its G_err/G |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k in sorted(by):
        v = by[k]
        if "default" not in v or "ref" not in v:
            continue
        d, ref = v["default"], v["ref"]
        if ref["G"] == 0.0:
            continue
        rel = (d["G"] - ref["G"]) / ref["G"]
        ko = v.get("keonly")
        kos = (f"{(ko['G'] - ref['G']) / ref['G']:+.1%}, {ko['G_err'] / abs(ko['G']):.2g}"
               if ko else "")
        lines.append(f"| {k[0]} | {fmt(k[1])} | {k[2]:.2f} | {k[3]} | {fmt(k[4])} | "
                     f"{ref['G']:.5f} | {d['G']:.5f} | {rel:+.2e} | {d['G_err'] / abs(d['G']):.2e} | "
                     f"{'yes' if d['converged'] else 'NO'} | "
                     f"{int(d['steps_before'])}+{int(d['steps_after'])} / "
                     f"{int(ref['steps_before'])}+{int(ref['steps_after'])} | {kos} |")
    # 2. summary over seeds
    groups = {}
    for k, v in by.items():
        if "default" in v and "ref" in v and v["ref"]["G"] != 0.0:
            groups.setdefault((k[0], k[1], k[4]), []).append(v)
    lines += ["", "| n | μ | ε | packings | max \\|ΔG\\|/G | max G_err/G | \\|ΔG\\| ≤ G_err | "
              "converged | mean steps default / ref | KE only: max \\|ΔG\\|/G |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for g in sorted(groups):
        vs = groups[g]
        dif = [abs(v["default"]["G"] - v["ref"]["G"]) / abs(v["ref"]["G"]) for v in vs]
        err = [v["default"]["G_err"] / abs(v["default"]["G"]) for v in vs]
        hold = sum(abs(v["default"]["G"] - v["ref"]["G"]) <= v["default"]["G_err"] +
                   v["ref"]["G_err"] for v in vs)
        conv = sum(v["default"]["converged"] for v in vs)
        sd = sum(v["default"]["steps"] for v in vs) / len(vs)
        sr = sum(v["ref"]["steps"] for v in vs) / len(vs)
        ko = [abs(v["keonly"]["G"] - v["ref"]["G"]) / abs(v["ref"]["G"]) for v in vs
              if "keonly" in v]
        lines.append(f"| {g[0]} | {fmt(g[1])} | {fmt(g[2])} | {len(vs)} | {max(dif):.1e} | "
                     f"{max(err):.1e} | {hold}/{len(vs)} | {conv}/{len(vs)} | "
                     f"{sd:.0f} / {sr:.0f} | {max(ko):.0%} |" if ko else "|")
    # 3. G(eps) of the reference
    eps_all = sorted({k[4] for k in by})
    lines += ["", "| n | μ | ν | seed | " + " | ".join(f"G_ref(ε = {fmt(e)})" for e in eps_all)
              + " | G(1e-4)/G(1e-6) | Z after step, 1e-6 / 1e-4 |",
              "|---|---|---|---|" + "---|" * len(eps_all) + "---|---|"]
    packs = sorted({k[:4] for k in by})
    for pk in packs:
        g = {e: by.get(pk + (e,), {}).get("ref") for e in eps_all}
        cells = " | ".join(f"{g[e]['G']:.5f}" if g[e] else "" for e in eps_all)
        ratio = (f"{g[1e-4]['G'] / g[1e-6]['G']:.4f}" if g.get(1e-4) and g.get(1e-6) else "")
        zz = (f"{g[1e-6]['Z']:.3f} / {g[1e-4]['Z']:.3f}" if g.get(1e-4) and g.get(1e-6) else "")
        lines.append(f"| {pk[0]} | {fmt(pk[1])} | {pk[2]:.2f} | {pk[3]} | {cells} | {ratio} | {zz} |")
    # 3b. per packing, the three strains side by side (the table of docs/RESULTS.md)
    lines += ["", "| n | μ | ν | seed | G_ref at ε = " + ", ".join(fmt(e) for e in eps_all) +
              " | (G_default − G_ref)/G_ref | max G_err/G | steps default / ref (mean) | "
              "KE test alone: (G − G_ref)/G_ref |", "|---|---|---|---|---|---|---|---|---|"]
    for pk in packs:
        v = {e: by.get(pk + (e,), {}) for e in eps_all}
        if not all("default" in v[e] and "ref" in v[e] and v[e]["ref"]["G"] for e in eps_all):
            continue
        refs = ", ".join(f"{v[e]['ref']['G']:.4f}" for e in eps_all)
        difs = ", ".join(f"{(v[e]['default']['G'] - v[e]['ref']['G']) / v[e]['ref']['G']:+.1e}"
                         for e in eps_all)
        errs = max(v[e]["default"]["G_err"] / abs(v[e]["default"]["G"]) for e in eps_all)
        sd = sum(v[e]["default"]["steps"] for e in eps_all) / len(eps_all)
        sr = sum(v[e]["ref"]["steps"] for e in eps_all) / len(eps_all)
        ko = ", ".join(f"{(v[e]['keonly']['G'] - v[e]['ref']['G']) / v[e]['ref']['G']:+.0%}"
                       if "keonly" in v[e] else "" for e in eps_all)
        lines.append(f"| {pk[0]} | {fmt(pk[1])} | {pk[2]:.2f} | {pk[3]} | {refs} | {difs} | "
                     f"{errs:.1e} | {sd:.0f} / {sr:.0f} | {ko} |")
    # 4. the relaxation threshold: Z, N at the end of relax and G
    lines += ["", "| n | μ | ν | seed | Z relax 1e-14 / 1e-20 | N relax 1e-14 / 1e-20 (rel. diff) | "
              "relax steps | G (ε = 1e-5) after relax 1e-14 / 1e-20 |",
              "|---|---|---|---|---|---|---|---|"]
    for pk in packs:
        v = by.get(pk + (1e-5,), {})
        a, b = v.get("default"), v.get("relax20")
        if not (a and b):
            continue
        dn = (a["relax_N"] - b["relax_N"]) / b["relax_N"] if b["relax_N"] else math.nan
        lines.append(f"| {pk[0]} | {fmt(pk[1])} | {pk[2]:.2f} | {pk[3]} | "
                     f"{a['relax_Z']:.4f} / {b['relax_Z']:.4f} | "
                     f"{a['relax_N']:.6g} / {b['relax_N']:.6g} ({dn:+.1e}) | "
                     f"{a['relax_steps']} / {b['relax_steps']} | {a['G']:.5f} / {b['G']:.5f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/work/runs/g_convergence")
    ap.add_argument("--n-side", type=int, nargs="+", default=[12, 24])
    ap.add_argument("--mu", type=float, nargs="+", default=[0.0, 0.5])
    ap.add_argument("--nu", type=float, nargs="+", default=[0.86, 0.88])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-6, 1e-5, 1e-4])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--report", action="store_true", help="only rebuild the summary")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    pts = points(args)
    if not args.report:
        t0 = time.monotonic()
        with ThreadPoolExecutor(max_workers=max(1, min(args.workers, 2))) as pool:
            futs = [pool.submit(run_one, p, args.out) for p in pts]
            for i, f in enumerate(as_completed(futs), 1):
                p, status, dt = f.result()
                print(f"[{i}/{len(pts)}] {p['name']}: {status} ({dt:.1f} s, "
                      f"{time.monotonic() - t0:.0f} s in all)", flush=True)
    rows = collect(args.out, pts)
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(rows, f, indent=1)
    text = tables(rows)
    with open(os.path.join(args.out, "tables.md"), "w") as f:
        f.write(text)
    print(text)
    return 0 if len(rows) == len(pts) else 1


if __name__ == "__main__":
    sys.exit(main())
