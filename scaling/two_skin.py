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
from numba import njit

import mpigran.engine as E
from mpigran.bench import bench
from mpigran.kernels import layout as K
from mpigran.kernels.contact import seam
from mpigran.kernels.neighbors import find_pairs
from mpigran.scene import load_scene


@njit(cache=True)
def filter_pairs(G, C, mpa, mpb, skin, L, pa, pb, mk, pos):
    """The master pairs closer than R_i + R_j + skin at the reference positions, in the
    master's order (mk: their master index; pos[k]: the working pairs before master
    pair k). Returns their count."""
    m = 0
    for k in range(mpa.size):
        a = np.uint64(mpa[k])
        b = np.uint64(mpb[k])
        dx = seam(C[a, K.XREF] - C[b, K.XREF], L)
        dy = C[a, K.YREF] - C[b, K.YREF]
        rc = G[a, K.R] + G[b, K.R] + skin
        pos[k] = m
        pa[m] = mpa[k]
        pb[m] = mpb[k]
        mk[m] = k
        m += dx * dx + dy * dy < rc * rc
    pos[mpa.size] = m
    return m


@njit(cache=True)
def runs_from(pos, rs, re, ws, we):
    """The working runs of each grain from the master's."""
    for i in range(rs.size):
        ws[i] = pos[rs[i]]
        we[i] = pos[re[i]]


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
        pa, pb, mk = np.empty_like(mpa), np.empty_like(mpb), np.empty_like(mpa)
        pos = np.empty(mpa.size + 1, np.int64)
        ws, we = np.empty_like(mrs), np.empty_like(mre)

        def filt():
            m = filter_pairs(g.G, g.C, mpa, mpb, e.skin, e.L, pa, pb, mk, pos)
            runs_from(pos, mrs, mre, ws, we)
            return m
        m = filt()
        same = np.array_equal(pa[:m], pa0) and np.array_equal(pb[:m], pb0)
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
