"""What a second busy core costs a one-rank run on this host: the ceiling of two-rank
efficiency that no decomposition can beat.

Two ranks of a strip code share the machine's last-level cache and memory bandwidth. To
see what that sharing alone costs, run the same one-rank benchmark by itself, then two
independent copies at once (each pinned to its own core, nothing exchanged between
them): the ratio of a copy's speed beside the other to its speed alone is the
efficiency two perfectly independent halves would get. The same for LAMMPS on the same
state (`../shared/bench/bench.sh --data`). Rounds alternate alone / together.

    python scaling/corun.py --state c316 --rounds 3
    python scaling/corun.py --state c316 --tile 10 --rounds 3     # 10^6 grains, mpigran only

Prints, per code, the speeds alone and together (median of the rounds, M particle-steps
per second) and their ratio; and the ratio of the slower copy of each pair. The mean says
what sharing the cache and memory costs; the slower copy says what a pair of ranks that
waits for each other every step could at best keep when one core runs slower than the
other for a whole run (within a run the slower core can change, which a coupled pair
pays and this does not see). ``--json`` keeps every round. Pinning uses ``taskset``
(util-linux) when it is on PATH.
"""
import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from vs_lammps import (STEPS, lammps_cmd, mpigran_cmd, parse_lammps,  # noqa: E402
                       parse_mpigran, unpack_state)


def _pinned(cmd, core):
    return (["taskset", "-c", str(core)] + cmd) if shutil.which("taskset") else cmd


def _run(cmds, env=None):
    """Start every command at once; return their stdouts."""
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              errors="replace", env=env) for c in cmds]
    outs = []
    for p in procs:
        out, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"{' '.join(p.args)} failed: {err.strip()[-300:]}")
        outs.append(out)
    return outs


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--state", default="c316", choices=sorted(STEPS))
    ap.add_argument("--steps", type=int)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--no-lammps", action="store_true")
    ap.add_argument("--tile", type=int, default=1,
                    help="the state tiled k times in x (mpigran only: LAMMPS is not run)")
    ap.add_argument("--json", help="write every round's speeds here")
    a = ap.parse_args()
    steps = a.steps or STEPS[a.state]
    cmd = mpigran_cmd(a.state, 1, steps, a.mu, False)
    if a.tile > 1:
        cmd += ["--set", f"init.tile_x={a.tile}"]
    codes = {"mpigran": (cmd, parse_mpigran, None)}
    if not a.no_lammps and a.tile == 1:
        data = unpack_state(a.state, tempfile.mkdtemp())
        cmd, env = lammps_cmd(data, 1, steps, a.mu)
        # OpenMPI binds a one-rank job to core 0 by default: both copies would share it
        env["OMPI_MCA_hwloc_base_binding_policy"] = "none"
        codes["LAMMPS"] = (cmd, parse_lammps, env)
    res = {k: {"alone": [], "together": [], "slower": []} for k in codes}
    for r in range(a.rounds):
        for name, (cmd, parse, env) in codes.items():
            res[name]["alone"].append(parse(_run([_pinned(cmd, 0)], env)[0]))
            both = [parse(o) for o in _run([_pinned(cmd, 0), _pinned(cmd, 1)], env)]
            res[name]["together"].append(statistics.mean(both))
            res[name]["slower"].append(min(both))
    name = a.state + (f" x{a.tile}" if a.tile > 1 else "")
    print(f"{name}, {steps} steps, one rank, {a.rounds} rounds "
          "(median, M particle-steps/s):")
    for name, d in res.items():
        alone = statistics.median(d["alone"]) / 1e6
        both = statistics.median(d["together"]) / 1e6
        slow = statistics.median(d["slower"]) / 1e6
        print(f"  {name}: alone {alone:.2f}, beside a second copy {both:.2f} "
              f"(each), ratio {both / alone:.3f}; the slower copy {slow:.2f}, "
              f"ratio {slow / alone:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"state": a.state, "tile": a.tile, "steps": steps, "rounds": res}, f,
                      indent=1)


if __name__ == "__main__":
    main()
