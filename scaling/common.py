"""What the scaling scripts share: running `mpigran bench` under a launcher, and tables.

The launcher is the mpiexec beside this Python by default (the mpich wheel's); on a
cluster give --launcher "srun" or "mpirun" (the batch script in jobs/slurm does).
"""
import json
import os
import shlex
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")
SPLIT = ("compute", "halo", "rebuild", "reduce", "python")


def bench(scene, ranks, steps, sets=(), launcher=None):
    """One `mpigran bench --json` run; returns its JSON object."""
    cmd = [sys.executable, "-m", "mpigran", "bench", scene, "--steps", str(steps), "--json"]
    for s in sets:
        cmd += ["--set", s]
    if ranks > 1 or launcher:
        if launcher:
            pre = shlex.split(launcher)
            n_flag = ["-n", str(ranks)] if "-n" not in pre else []
        else:
            pre, n_flag = [MPIEXEC], ["-n", str(ranks)]
        cmd = pre + n_flag + cmd
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{out.stderr.strip()}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def median_run(results):
    """The run of median speed among repeated runs of one point (the lower middle of an
    even count): its rate and its split per step belong together, and a noisy host's
    odd minute is left out."""
    order = sorted(results, key=lambda r: r["particle_steps_per_s"])
    return order[(len(order) - 1) // 2]


def split_cells(res):
    us = res.get("us_per_step") or {}
    return [f"{us[k]:.0f}" if k in us else "–" for k in SPLIT]


def md_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write(text, out):
    print(text)
    if out:
        with open(out, "w") as f:
            f.write(text)
