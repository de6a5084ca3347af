"""Where a neighbour-list rebuild spends its time, part by part, on each rank.

Wraps the rebuild's parts (migration and its exchange, ghost selection and its
exchange, reordering, pair search, wall pairs, history table and look-up, the
collectives) in timers and runs ``mpigran bench`` on a scene:

    mpiexec -n 2 python scaling/rebuild_profile.py jobs/bench/c316_shear.toml --steps 1000

``--clock thread`` times each part by the thread's CPU time instead of the wall clock:
the host taking the core away then costs nothing, so the work of each part stands out
on a noisy shared host (a collective's wait still counts: MPICH polls while it waits).
"""
import argparse
import collections
import json
import time

import mpigran.domain as D
import mpigran.engine as E
from mpigran.bench import bench
from mpigran.scene import load_scene

T = collections.defaultdict(float)
C = collections.Counter()
CLOCK = {"wall": time.perf_counter, "thread": time.thread_time}
clock = time.perf_counter


def timed(mod, name, label=None):
    f = getattr(mod, name)
    label = label or name

    def wrap(*a, **k):
        t0 = clock()
        try:
            return f(*a, **k)
        finally:
            T[label] += clock() - t0
            C[label] += 1
    setattr(mod, name, wrap)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--clock", choices=sorted(CLOCK), default="wall")
    a = ap.parse_args()
    global clock
    clock = CLOCK[a.clock]
    for name in ("max_jump2", "owned_order", "find_pairs", "find_wall_pairs",
                 "history_table", "lookup_history", "lost_histories",
                 "carry_pair_history", "carry_wall_history", "row_maps",
                 "lookup_new_rows", "filter_pairs", "carry_by_master",
                 "displacement_extremes"):
        timed(E, name)
    for name in ("leaving_histories", "kept_rows", "fill_holes", "keys_touching"):
        timed(D, name)
    timed(D.StripDomain, "migrate")
    timed(D.StripDomain, "borders")
    timed(D.StripDomain, "_exchange")
    timed(D.World, "any")
    timed(D.World, "int_sum")
    timed(D.World, "max_array")
    import mpigran.state as St
    timed(St.Grains, "permute_owned")
    timed(E.Engine, "rebuild")
    # the warm-up (compilation included) ends at bench's first barrier: start there
    barrier = D.World.barrier
    seen = []

    def reset_at_first_barrier(self):
        barrier(self)
        if not seen:
            seen.append(1)
            T.clear()
            C.clear()
    D.World.barrier = reset_at_first_barrier
    import mpigran.simulation as S
    made = {}
    make = S.Simulation._make_engine

    def keep(self, *args, **kw):
        made["e"] = make(self, *args, **kw)
        return made["e"]
    S.Simulation._make_engine = keep
    sc = load_scene(a.scene, overrides=a.set)
    w = D.world()
    T.clear()
    C.clear()
    out = bench(sc, a.steps)
    nreb = C["rebuild"]
    rows = {k: round(1e6 * v / max(nreb, 1), 1) for k, v in sorted(T.items())}
    e = made["e"]
    per_step = {}
    if e.domain is not None:
        per_step = {k: round(1e6 * v / a.steps, 1) for k, v in e.domain.timers.items()
                    if k != "steps"}
    parts = w.gather({"rank": w.rank, "rebuilds": nreb, "owned": int(e.grains.n_own),
                      "ghosts": int(e.grains.n_ghost), "pairs": int(e.pa.size),
                      "us_per_step": per_step, "us_per_rebuild": rows})
    if w.root:
        print(json.dumps({"bench": out, "ranks": parts}, indent=1))


if __name__ == "__main__":
    main()
