"""A same-code A/B that survives a noisy host: the same scene's engine built from two
source trees in one process, advanced in alternating chunks of steps, one rank.

On a shared VM the speed of separate runs drifts by 15% or more within minutes, more
than most changes to a kernel are worth. Here both engines see the same drift: the
figure is the median of the per-chunk speed ratios (quartiles beside it).

    git worktree add --detach /tmp/old HEAD~1
    python scaling/paired_ab.py /tmp/old jobs/bench/c100_shear.toml --chunk 500 --rounds 40

Two scenes on one tree, drift cancelled the same way (issue 15's "frictionless at least
1.3x frictional on the same 10^4 state"): the tree twice, overrides for the second only,

    python scaling/paired_ab.py . jobs/bench/c100_shear.toml --set-new contact.mu=0

The old tree's package is copied under another name (``mpigran_old``), so it must use
relative imports only (it does). Both engines run the scene's first stage without the
energy audit, as ``mpigran bench`` does with ``--set output.energy_audit=false``.
"""
import argparse
import importlib
import os
import shutil
import sys
import tempfile
import time

import numpy as np


def engine(pkg, scene_path, overrides, warmup):
    """A one-rank engine of the scene's first stage, from package ``pkg``, warmed up
    (kernels compiled, both kinds of rebuild done once). The set-up of ``mpigran.bench``,
    written out here because the old tree may predate any helper the new one has."""
    def m(name):
        return importlib.import_module(f"{pkg}.{name}")
    scene = m("scene").load_scene(scene_path, ["output.energy_audit=false"] + overrides)
    Sim = m("simulation").Simulation
    sim = Sim.__new__(Sim)
    sim.scene = scene
    sim.world = m("domain").self_world()
    sim.out_dir = None
    sim.progress = m("simulation").Progress(False)
    sim._logf = None
    sysm = m("system").build_system(scene)
    sim.length, sim.rmax, sim.y0 = sysm.length, sysm.rmax, sysm.y_origin
    sim.engine = sim._make_engine(sysm.grains, sysm.walls, sysm.length, sysm.rmax,
                                  sysm.y_origin, sysm.dt)
    sim.run_file = None
    sim.n_grains = sysm.grains.ids.size
    sim.area = m("measure").grain_area(sim.engine, sim.world)
    sim.prog = {"started": True, "steps": 0}
    m("protocols").make_stage(scene.stages[0], 0).start(sim, sim.prog)
    e = sim.engine
    e.advance(warmup)
    e._unsorted = m("engine").SORT_EVERY - 1
    e.rebuild()
    e.rebuild()
    e.advance(1)
    return e, sim.n_grains


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_tree", help="a checkout holding the old mpigran/ package")
    ap.add_argument("scene")
    ap.add_argument("--chunk", type=int, default=500, help="steps per chunk")
    ap.add_argument("--rounds", type=int, default=40, help="chunks per engine")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--set-new", action="append", default=[], metavar="KEY=VALUE",
                    help="an override of the new engine's scene only")
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="paired_ab_")
    try:
        shutil.copytree(os.path.join(a.old_tree, "mpigran"),
                        os.path.join(tmp, "mpigran_old"))
        sys.path.insert(0, tmp)
        old, n = engine("mpigran_old", a.scene, a.set, a.warmup)
        new, _ = engine("mpigran", a.scene, a.set + a.set_new, a.warmup)
        t_old, t_new = [], []
        for r in range(a.rounds):
            pair = ((old, t_old), (new, t_new))
            for e, acc in (pair if r % 2 == 0 else pair[::-1]):
                t0 = time.perf_counter()
                e.advance(a.chunk)
                acc.append(time.perf_counter() - t0)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    # the two engines ran the same steps: a change meant to keep every bit says so here
    same = all(np.array_equal(_by_id(old, f), _by_id(new, f)) for f in ("G", "C"))
    t_old, t_new = np.array(t_old), np.array(t_new)
    ratio = t_old / t_new
    print(f"{a.scene}: {n} grains, {a.rounds} rounds of {a.chunk} steps each")
    print(f"old {n * a.chunk / np.median(t_old) / 1e6:.2f} M/s, "
          f"new {n * a.chunk / np.median(t_new) / 1e6:.2f} M/s (medians); new/old speed: "
          f"median of paired ratios {np.median(ratio):.3f} "
          f"(quartiles {np.percentile(ratio, 25):.3f}-{np.percentile(ratio, 75):.3f})")
    print(f"final states bit for bit the same: {'yes' if same else 'NO'}")


def _by_id(e, field):
    """An engine's owned rows of grain store ``field``, in id order."""
    g = e.grains
    n = g.n_own
    return getattr(g, field)[:n][np.argsort(g.ids[:n])]


if __name__ == "__main__":
    main()
