"""``mpigran bench``: time the stepping loop of a scene's first stage, JIT warm-up and
set-up excluded."""
import time

import numpy as np

from .domain import world as _world
from .kernels import layout as K
from .protocols import make_stage
from .simulation import Simulation


def bench(scene, steps, warmup=50):
    w = _world()
    sim = Simulation.__new__(Simulation)
    # a Simulation without output files: only the state and the stage configuration
    sim.scene = scene
    sim.world = w
    sim.out_dir = None
    from .simulation import Progress
    sim.progress = Progress(False)
    sim._logf = None
    from .system import build_system
    sysm = build_system(scene)
    sim.length, sim.rmax, sim.y0 = sysm.length, sysm.rmax, sysm.y_origin
    sim.master_skin = sim._master_skin_of(sysm)
    sim.engine = sim._make_engine(sysm.grains, sysm.walls, sysm.length, sysm.rmax,
                                  sysm.y_origin, sysm.dt)
    sim.run_file = None
    sim.n_grains = int(w.int_sum([sim.engine.grains.n_own])[0])
    from .measure import grain_area
    sim.area = grain_area(sim.engine, w)
    sim.prog = {"started": True, "steps": 0}
    stage = make_stage(scene.stages[0], 0)
    stage.start(sim, sim.prog)
    e = sim.engine
    e.advance(warmup)           # compiles (or loads) every kernel of a step
    # and a rebuild of each kind: a master build that reorders the rows (every
    # SORT_EVERY master builds; on several ranks with the migration, the ghosts and the
    # carry by row maps), then a working build; then every kernel a run can call,
    # loaded from numba's cache (``warm``: a migration's kernels are only reached when a
    # grain leaves). Without the master build the warm-up's rebuilds were working ones,
    # and the first master build of the timed steps loaded its kernels and reordered:
    # 41 ms against 11 for the next, at c316 on two ranks (``scaling/rebuild_profile.py``)
    from .engine import SORT_EVERY
    from .warm import warm
    e._unsorted = SORT_EVERY - 1
    e.rebuild(master=True)
    e.rebuild()
    warm()
    e.advance(1)
    w.barrier()
    r0, m0 = e.rebuilds, e.master_builds
    s0 = e.rebuild_seconds
    if e.domain is not None:
        for k in e.domain.timers:
            e.domain.timers[k] = 0.0 if k != "steps" else 0
    from .kernels import loaded_variants
    v0 = loaded_variants()
    t0 = time.perf_counter()
    e.advance(steps)
    w.barrier()
    mine = time.perf_counter() - t0
    loaded = w.max(loaded_variants() - v0)
    dt = w.max(mine)
    out = {"grains": sim.n_grains, "ranks": w.size, "steps": steps, "seconds": dt,
           "particle_steps_per_s": sim.n_grains * steps / dt,
           "rebuilds": e.rebuilds - r0, "frictional": e.frictional, "dt": e.dt,
           "scene": scene.name,
           # kernels compiled or loaded inside the timed steps (0: the warm-up had them)
           "kernels_loaded_in_timing": int(loaded)}
    out["length"] = e.L
    out["height"] = e.walls.h
    out["rmax"] = float(e.prm[K.P_CELL] - e.skin) / 2.0
    out["skin"] = e.skin
    # the two-level list's master skin (None: one list), with how often it was searched
    out["master_skin"] = e.master_skin
    out["master_builds"] = e.master_builds - m0
    if e.domain is None:
        # the share of the stepping loop spent rebuilding lists (one rank: timed around
        # each rebuild; several: the slowest rank's split below)
        out["rebuild_share"] = round((e.rebuild_seconds - s0) / dt, 4)
    else:
        out["ghosts_per_rank"] = w.max(int(e.grains.n_ghost))
        # the strips at the end (moved towards equal work at rebuilds: ``rebalance``)
        out["strip_widths"] = [round(float(x), 3) for x in np.diff(e.domain.edges)]
        out["rebalances"] = e.domain.rebalances
        # per-step split on the slowest rank: kernels, halo refresh, rebuilds, global
        # reductions (waiting for other ranks included), and Python overhead (the rest)
        tm = dict(e.domain.timers)
        parts = w.gather(tm)
        if w.root:
            slow = max(parts, key=lambda t: sum(v for k, v in t.items() if k != "steps"))
            per = {k: 1e6 * v / steps for k, v in slow.items() if k != "steps"}
            per["python"] = 1e6 * dt / steps - sum(per.values())
            out["us_per_step"] = {k: round(v, 2) for k, v in per.items()}
            # every rank's split (the balance: compute differs where the work does)
            out["us_per_step_ranks"] = [
                {k: round(1e6 * v / steps, 2) for k, v in t.items() if k != "steps"}
                for t in parts]
            out["rebuild_share"] = round(per["rebuild"] * steps / 1e6 / dt, 4)
    return out if w.root else None
