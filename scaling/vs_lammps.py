"""mpigran beside LAMMPS on the same compacted states, in one sitting.

For each saved state of ../shared/bench (c24: 576 grains, c100: 10^4, c316: ~10^5) and
each rank count, run LAMMPS's `bench.sh --data` (gran/hooke/history, the same shear) and
`mpigran bench` on the same state, alternating, several times; report the best and the
median free-grain steps per second of each and their ratio. The machine is shared and
noisy: only ratios measured side by side count.

    python scaling/vs_lammps.py --states c24 c100 c316 --ranks 1 2 --repeat 3 \
        --out docs/bench_vs_lammps.md

Needs `apt-get install -y lammps` (bench.sh uses mpirun.openmpi for LAMMPS; mpigran uses
the mpiexec beside this Python).
"""
import argparse
import gzip
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SHARED = os.path.join(os.path.dirname(ROOT), "shared", "bench")
MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")
STEPS = {"c24": 20000, "c100": 5000, "c316": 1000}


def lammps_cmd(data, ranks, steps, mu):
    """(command, environment) of ``bench.sh`` on a saved state."""
    env = {**os.environ, "MU": str(mu)}
    return ["bash", os.path.join(SHARED, "bench.sh"), "--data", data, str(ranks),
            str(steps)], env


def parse_lammps(stdout):
    """LAMMPS's free particle-steps per second from bench.sh's output."""
    return float(re.search(r"free_steps_per_s=(\d+)", stdout).group(1))


def unpack_state(state, tmp):
    """The saved LAMMPS state ``state`` (``../shared/bench/<state>.data.gz``) unpacked
    under ``tmp``; its path."""
    data = os.path.join(tmp, f"{state}.data")
    src = os.path.join(SHARED, f"{state}.data.gz")
    with gzip.open(src, "rb") as f, open(data, "wb") as g:
        shutil.copyfileobj(f, g)
    return data


def lammps(data, ranks, steps, mu):
    cmd, env = lammps_cmd(data, ranks, steps, mu)
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    return parse_lammps(out.stdout)


def mpigran_cmd(state, ranks, steps, mu, audit):
    """The ``mpigran bench`` command of a state's shear scene."""
    scene = os.path.join(ROOT, "jobs", "bench", f"{state}_shear.toml")
    cmd = [sys.executable, "-m", "mpigran", "bench", scene, "--steps", str(steps), "--json",
           "--set", f"contact.mu={mu}", "--set", f"output.energy_audit={str(audit).lower()}"]
    return [MPIEXEC, "-n", str(ranks)] + cmd if ranks > 1 else cmd


def bench_json(stdout):
    """The JSON object ``mpigran bench --json`` prints last."""
    return json.loads(stdout.strip().splitlines()[-1])


def parse_mpigran(stdout):
    """mpigran's particle-steps per second from ``mpigran bench --json``."""
    return float(bench_json(stdout)["particle_steps_per_s"])


def mpigran(state, ranks, steps, mu, audit):
    out = subprocess.run(mpigran_cmd(state, ranks, steps, mu, audit), capture_output=True,
                         text=True, check=True)
    return bench_json(out.stdout)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", nargs="+", default=["c24", "c100", "c316"])
    ap.add_argument("--ranks", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--steps", nargs="+", default=[], metavar="STATE=N",
                    help="steps per run of a state (default: " +
                    ", ".join(f"{k}={v}" for k, v in STEPS.items()) + ")")
    ap.add_argument("--no-audit", action="store_true",
                    help="skip the runs with the energy audit (the like-for-like runs only)")
    ap.add_argument("--out")
    a = ap.parse_args()
    for item in a.steps:
        st, n = item.split("=")
        STEPS[st] = int(n)
    if shutil.which("lmp") is None:
        sys.exit("LAMMPS not found: apt-get install -y lammps")
    tmp = tempfile.mkdtemp()
    rows = []
    for st in a.states:
        data = unpack_state(st, tmp)
        for p in a.ranks:
            lr, mr, ar, extra = [], [], [], None
            for _ in range(a.repeat):
                lr.append(lammps(data, p, STEPS[st], a.mu))
                # like for like: LAMMPS keeps no energy audit; then mpigran's default
                res = mpigran(st, p, STEPS[st], a.mu, audit=False)
                mr.append(res["particle_steps_per_s"])
                extra = res
                if not a.no_audit:
                    ar.append(mpigran(st, p, STEPS[st], a.mu, audit=True)
                              ["particle_steps_per_s"])
                else:
                    ar.append(float("nan"))
            row = {"state": st, "grains": extra["grains"], "ranks": p, "steps": STEPS[st],
                   "lammps_best": max(lr), "lammps_median": statistics.median(lr),
                   "mpigran_best": max(mr), "mpigran_median": statistics.median(mr),
                   "audit_best": max(ar), "audit_median": statistics.median(ar),
                   "us_per_step": extra.get("us_per_step"),
                   "rebuild_share": extra.get("rebuild_share"),
                   "rebuilds": extra.get("rebuilds")}
            row["ratio_best"] = row["mpigran_best"] / row["lammps_best"]
            row["ratio_median"] = row["mpigran_median"] / row["lammps_median"]
            row["audit_ratio_best"] = row["audit_best"] / row["lammps_best"]
            rows.append(row)
            print(json.dumps(row), flush=True)
    cpu = next((ln.split(":", 1)[1].strip() for ln in
                subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
                if ln.startswith("Model name")), "?")
    lines = [f"CPU: {cpu}. "
             f"mu = {a.mu}, free-grain steps per second (M/s), best and median of {a.repeat} "
             "alternating runs; mpigran without the energy audit (the same work as LAMMPS), "
             "and with it (the default)", "",
             "| state | grains | ranks | LAMMPS best | mpigran best | ratio | LAMMPS median "
             "| mpigran median | ratio | with audit best | ratio | rebuild share |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['state']} | {r['grains']} | {r['ranks']} | {r['lammps_best']/1e6:.2f} "
                     f"| {r['mpigran_best']/1e6:.2f} | {r['ratio_best']:.2f} "
                     f"| {r['lammps_median']/1e6:.2f} | {r['mpigran_median']/1e6:.2f} "
                     f"| {r['ratio_median']:.2f} | {r['audit_best']/1e6:.2f} "
                     f"| {r['audit_ratio_best']:.2f} "
                     f"| {100 * (r['rebuild_share'] or 0):.1f}% |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
