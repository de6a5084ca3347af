"""The CFBC steady solid fraction, mpigran beside LAMMPS, from the very same states.

For each seed (and friction coefficient) mpigran compacts and relaxes a 24x24 layer at
nu = 0.84 (the protocol of jobs/paper/cfbc_24x24.toml) and exports it as a LAMMPS data
file (`mpigran export --format lammps-data`). From that file both codes then shear the
layer under CFBC with the same model, time step, wall speed, applied stress, ramp and
strain: mpigran with `[init] lammps_data`, LAMMPS with `pair_style gran/hooke/history`
(in.cfbc beside this file). Neither run has tangential histories at its start (a data
file holds none). Each run's steady <nu> is its mean over the second half of the stage,
with a block-averaged standard error; the table sets the two codes side by side.

    python jobs/lammps/cfbc_crosscheck.py --out /work/runs/xcheck --seeds 1 2 \
        --normal-stress 1e-6 1e-4 --strain 1.5
    python jobs/lammps/cfbc_crosscheck.py --out /work/runs/xcheck --seeds 1 2 --mu 0 \
        --normal-stress 1e-4 --strain 1.5

Resumable: finished runs are skipped. Needs `lmp` (apt-get install -y lammps); LAMMPS runs
on one rank without mpirun. Writes DIR/crosscheck.md.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

import numpy as np

from mpigran.io import lammps_data_init

HERE = os.path.dirname(os.path.abspath(__file__))

# the paper job's CFBC protocol (jobs/paper/sweep_cfbc.py): relaxed at nu = 0.84, the
# applied stress ramped from the grains' own to N over the first tenth of the stage
PREP = """name = "{name}"
[grains]
n_side = {n_side}
seed = {seed}
[contact]
mu = {mu}
[box]
solid_fraction = 0.84
[[stages]]
type = "compact"
[[stages]]
type = "relax"
"""
# soft_start: the relaxed layer at nu = 0.84 has overlaps of small grains above the
# 20% guard
SHEAR = """name = "{name}"
{init}
[contact]
mu = {mu}
[run]
dt = {dt!r}
skin = {skin}
[output]
series_every = {every}
checkpoint_every = 200000
[[stages]]
type = "shear_cfbc"
normal_stress = {N!r}
velocity = {v!r}
strain = {strain!r}
ramp_time = {ramp!r}
"""
RAMP_FRACTION = 0.1
EVERY = 200
SKIN = 0.2


def fmt(x):
    return f"{x:g}".replace("+", "")


def sh(cmd, cwd=None):
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{r.stdout[-2000:]}"
                           f"{r.stderr[-2000:]}")
    return r.stdout


def mpigran(*args):
    return sh([sys.executable, "-m", "mpigran", *map(str, args)])


def prepare(root, seed, mu, n_side):
    """Compact and relax with mpigran; export the state. Returns the data file."""
    d = os.path.join(root, f"prep_mu{fmt(mu)}_s{seed}")
    data = os.path.join(d, "final.data")
    if os.path.isfile(data):
        return data
    os.makedirs(root, exist_ok=True)
    scene = os.path.join(root, f"prep_mu{fmt(mu)}_s{seed}.toml")
    with open(scene, "w") as f:
        f.write(PREP.format(name=os.path.basename(d), n_side=n_side, seed=seed, mu=mu))
    if os.path.isdir(d):
        shutil.rmtree(d)
    mpigran("run", scene, "--out", d, "--quiet")
    mpigran("export", d, "--format", "lammps-data", "--out", data + ".tmp")
    os.replace(data + ".tmp", data)
    return data


def shear_params(data, mu, v, n, strain):
    """dt (mpigran's default for these grains) and the stage length, as both codes use."""
    from mpigran.io import read_lammps_data
    from mpigran.scene import parse_scene
    from mpigran.system import build_system
    text = SHEAR.format(name="probe", init=lammps_data_init(data, soft_start=True), mu=mu,
                        dt=1.0, skin=SKIN, every=EVERY, N=n, v=v, strain=strain,
                        ramp=1.0).replace("dt = 1.0", 'dt = "auto"')
    dt = build_system(parse_scene(text, ".")).dt
    d = read_lammps_data(data)
    wall = d["type"] >= 2
    ys = [d["y"][d["type"] == t].mean() for t in (2, 3)]
    h = float(ys[1] - ys[0] - 2.0 * d["radius"][wall][0])
    steps = int(round(strain * h / (v * dt)))
    ramp = RAMP_FRACTION * strain * h / v
    return float(dt), steps, float(ramp)


def _mpigran_done(out):
    from mpigran.io import InputError, open_run
    if not os.path.isfile(os.path.join(out, "run.h5")):
        return False
    try:
        return any(k.endswith("_shear_cfbc") for k in open_run(out).results)
    except (InputError, OSError):
        return False


def run_mpigran(out, data, mu, v, n, strain, dt, ramp):
    if _mpigran_done(out):
        return out
    ckpt = os.path.join(out, "checkpoint.h5")
    if os.path.isfile(ckpt):
        mpigran("run", "--restart", ckpt, "--quiet")
        return out
    scene = out + ".toml"
    with open(scene, "w") as f:
        f.write(SHEAR.format(name=os.path.basename(out),
                             init=lammps_data_init(data, soft_start=True), mu=mu, dt=dt,
                             skin=SKIN, every=EVERY, N=n, v=v, strain=strain, ramp=ramp))
    if os.path.isdir(out):
        shutil.rmtree(out)
    mpigran("run", scene, "--out", out, "--quiet")
    return out


def _lammps_done(out):
    """The shear run finished: its log has the loop times of the `run 0` and of the run."""
    log = os.path.join(out, "log.lammps")
    return os.path.isfile(log) and open(log).read().count("Loop time of") >= 2


def run_lammps(out, data, mu, v, n, dt, steps, ramp, lmp="lmp"):
    if _lammps_done(out):
        return out
    os.makedirs(out, exist_ok=True)
    sh([lmp, "-in", os.path.join(HERE, "in.cfbc"), "-var", "data", os.path.abspath(data),
        "-var", "dt", repr(dt), "-var", "v", repr(v), "-var", "N", repr(n),
        "-var", "mu", repr(mu), "-var", "ramp", repr(ramp), "-var", "steps", str(steps),
        "-var", "every", str(EVERY), "-var", "skin", str(SKIN), "-log", "log.lammps",
        "-screen", "none"], cwd=out)
    return out


def lammps_series(out):
    """Rows (step, nu, h, N, sigma, ke) of the shear run in out/log.lammps."""
    rows, on = [], 0
    for line in open(os.path.join(out, "log.lammps")):
        if line.split()[:2] == ["Step", "v_nu"]:
            on += 1
            continue
        if on == 2:
            tok = line.split()
            if len(tok) == 6 and re.fullmatch(r"\d+", tok[0]):
                rows.append([float(t) for t in tok])
            elif line.startswith("Loop time"):
                break
    a = np.array(rows)
    return {"step": a[:, 0], "nu": a[:, 1], "h": a[:, 2], "N": a[:, 3], "sigma": a[:, 4]}


def mpigran_series(out):
    from mpigran.io import open_run
    s = open_run(out).series
    return {k: s[k] for k in ("step", "nu", "h", "N", "sigma")}


def steady(series):
    """Means over the second half of the stage with block standard errors."""
    from mpigran.protocols import block_sem
    n = len(series["nu"])
    out = {}
    for k in ("nu", "N", "sigma"):
        a = np.asarray(series[k][n // 2:], float)
        out[k] = (float(a.mean()), block_sem(a))
    return out


def table(rows):
    lines = ["| μ | N | seed | mpigran <ν> | LAMMPS <ν> | LAMMPS − mpigran | mpigran <σ>/<N> "
             "| LAMMPS <σ>/<N> |", "|---|---|---|---|---|---|---|---|"]
    diffs = {}
    for (mu, n, seed), (m, l) in sorted(rows.items()):
        d = l["nu"][0] - m["nu"][0]
        e = math.hypot(l["nu"][1], m["nu"][1])
        diffs.setdefault((mu, n), []).append(d)
        lines.append(f"| {mu:g} | {n:g} | {seed} | {m['nu'][0]:.4f} ± {m['nu'][1]:.4f} | "
                     f"{l['nu'][0]:.4f} ± {l['nu'][1]:.4f} | {d:+.4f} ± {e:.4f} | "
                     f"{m['sigma'][0] / m['N'][0]:.3f} | {l['sigma'][0] / l['N'][0]:.3f} |")
    lines += ["", "| μ | N | runs | mean of LAMMPS − mpigran |", "|---|---|---|---|"]
    for (mu, n), ds in sorted(diffs.items()):
        sem = np.std(ds, ddof=1) / math.sqrt(len(ds)) if len(ds) > 1 else float("nan")
        lines.append(f"| {mu:g} | {n:g} | {len(ds)} | {np.mean(ds):+.4f} ± {sem:.4f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--velocity", type=float, default=1e-4)
    ap.add_argument("--normal-stress", type=float, nargs="+", default=[1e-6, 1e-4])
    ap.add_argument("--strain", type=float, default=1.5)
    ap.add_argument("--n-side", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--lmp", default="lmp")
    a = ap.parse_args(argv)
    if shutil.which(a.lmp) is None:
        sys.exit(f"LAMMPS ({a.lmp}) not found: apt-get install -y lammps")
    root = os.path.abspath(a.out)
    t0 = time.monotonic()
    data = {s: prepare(root, s, a.mu, a.n_side) for s in a.seeds}
    jobs = []
    for s in a.seeds:
        for n in a.normal_stress:
            dt, steps, ramp = shear_params(data[s], a.mu, a.velocity, n, a.strain)
            tag = f"mu{fmt(a.mu)}_v{fmt(a.velocity)}_N{fmt(n)}_s{s}"
            jobs.append((("lammps", tag), run_lammps, (os.path.join(root, "lammps_" + tag),
                         data[s], a.mu, a.velocity, n, dt, steps, ramp, a.lmp)))
            jobs.append((("mpigran", tag), run_mpigran, (os.path.join(root, "mpigran_" + tag),
                         data[s], a.mu, a.velocity, n, a.strain, dt, ramp)))
    with ThreadPoolExecutor(max_workers=a.workers) as pool:
        futs = {pool.submit(fn, *args): key for key, fn, args in jobs}
        for f in as_completed(futs):
            f.result()
            print(f"[{time.monotonic() - t0:7.0f} s] {futs[f][0]} {futs[f][1]} done",
                  flush=True)
    rows = {}
    for d in sorted(os.listdir(root)):
        m = re.fullmatch(r"lammps_mu([\d.e-]+)_v([\d.e-]+)_N([\d.e-]+)_s(\d+)", d)
        mp = os.path.join(root, "mpigran_" + d[7:])
        # only pairs whose two runs have finished (another invocation may be running)
        if not m or not _lammps_done(os.path.join(root, d)) or not _mpigran_done(mp):
            continue
        pair = (steady(mpigran_series(mp)), steady(lammps_series(os.path.join(root, d))))
        rows[(float(m.group(1)), float(m.group(3)), int(m.group(4)))] = pair
    txt = table(rows)
    with open(os.path.join(root, "crosscheck.md"), "w") as f:
        f.write(txt)
    print(txt)


if __name__ == "__main__":
    main()
