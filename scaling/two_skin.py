"""What a two-level neighbour list would save: a master list of a wider skin, searched
less often, and the working list (the scene's skin) filtered from it at every build.

On one rank and a bench scene, after ``mpigran bench``'s warm-up:

1. listed pairs a grain at the scene's skin and at each master skin;
2. the search (``find_pairs``) at each skin, and the filter of the working list from
   the master list at the same reference positions (checked to give the direct search's
   list, pair for pair and in order), in ns a grain (best of five);
3. over ``--steps`` steps of the scene, how many working builds the engine makes and how
   many master builds the rebuild test's bound would ask for, replayed on every grain's
   displacement since the last master build against (master skin - skin). The working
   builds differ between the master skins' runs (each run continues the last).

    python scaling/two_skin.py jobs/bench/c316_shear.toml --steps 1000
"""
import argparse
import time

import numpy as np
import mpigran.engine as E
from mpigran.bench import bench
from mpigran.kernels import layout as K
from mpigran.kernels.neighbors import filter_pairs, find_pairs
from mpigran.scene import load_scene


def best(f, *a, n=5):
    f(*a)
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        f(*a)
        ts.append(time.perf_counter() - t)
    return min(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--skins", type=float, nargs="+", default=[0.4, 0.6, 0.8])
    a = ap.parse_args()
    made = {}
    rebuild = E.Engine.rebuild

    def keep(self, *args, **kw):
        made["e"] = self
        return rebuild(self, *args, **kw)
    E.Engine.rebuild = keep
    bench(load_scene(a.scene, ["output.energy_audit=false"]), 20)
    e = made["e"]
    g = e.grains
    n = g.n_own
    xo, width, periodic = e._strip_geometry()

    def search(skin):
        return find_pairs(g.G, g.C, g.ids, n, g.n_tot, e.prm, skin, xo, width, periodic,
                          e._rsplit)
    pa0, pb0, _ = search(e.skin)
    print(f"skin {e.skin}: {pa0.size / n:.2f} listed pairs a grain, search "
          f"{1e9 * best(search, e.skin) / n:.0f} ns a grain")
    for sm in a.skins:
        mpa, mpb, (mrs, mre) = search(sm)

        def filt():
            return filter_pairs(g.G, g.C, mpa, mpb, mrs, mre, e.skin, e.L, True)
        pa, pb, _, _ = filt()
        same = np.array_equal(pa, pa0) and np.array_equal(pb, pb0)
        print(f"master skin {sm}: {mpa.size / n:.2f} listed pairs a grain, search "
              f"{1e9 * best(search, sm) / n:.0f} ns a grain, working list filtered from it "
              f"{1e9 * best(filt) / n:.0f} ns a grain "
              f"({'the direct search' + chr(39) + 's list' if same else 'NOT the direct list'})")
    L = e.L

    def xy():
        o = np.argsort(g.ids[:g.n_own])
        return g.G[:g.n_own, K.X][o].copy(), g.G[:g.n_own, K.Y][o].copy()
    for sm in a.skins:
        s = sm - e.skin
        x0, y0 = xy()
        r0, fires = e.rebuilds, 0
        for _ in range(a.steps):
            e.advance(1)
            x, y = xy()
            dx = x - x0
            dx -= L * np.rint(dx / L)
            dy = y - y0
            m = np.sqrt((dx * dx + dy * dy).max())
            bx, by = dx.max() - dx.min(), dy.max() - dy.min()
            # the rebuild test's two bounds on a pair's displacement difference
            if 2.0 * m > s and bx * bx + by * by > s * s:
                fires += 1
                x0, y0 = x, y
        print(f"master skin {sm}: {fires} master builds against {e.rebuilds - r0} working "
              f"builds in {a.steps} steps")


if __name__ == "__main__":
    main()
