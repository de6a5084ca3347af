"""How much later a local rebuild test would rebuild: at each rebuild of a bench run (the
global test firing), the bound on |d_i - d_j| from bands of height one cutoff (by current
y; a contact's two grains lie in one band or two adjacent ones), beside the global
bounding box and LAMMPS's twice the largest displacement. Analysis only (numpy, at
rebuilds), one rank:

    python scaling/rebuild_bound.py jobs/bench/c316_shear.toml 3000
"""
import sys

import numpy as np

import mpigran.engine as E
from mpigran.bench import bench
from mpigran.kernels import layout as K
from mpigran.scene import load_scene

SKIN = 0.2          # the bench scenes' skin
bounds = []         # (banded bound, global box diagonal, twice the largest) per rebuild
_rebuild = E.Engine.rebuild


def _band_extremes(v, band, nb, reduce, init):
    out = np.full(nb, init)
    reduce.at(out, band, v)
    return out


def rebuild_and_record(self, *args, **kwargs):
    g = self.grains
    n = g.n_own
    if n and self.rebuilds > 3:          # past the warm-up's builds
        y = g.G[:n, K.Y]
        dx = g.G[:n, K.X] - g.C[:n, K.XREF]
        dx -= self.L * np.rint(dx / self.L)
        dy = y - g.C[:n, K.YREF]
        band = np.floor((y - y.min()) / self.prm[K.P_CELL]).astype(int)
        nb = band.max() + 1
        x0 = _band_extremes(dx, band, nb, np.minimum, np.inf)
        x1 = _band_extremes(dx, band, nb, np.maximum, -np.inf)
        y0 = _band_extremes(dy, band, nb, np.minimum, np.inf)
        y1 = _band_extremes(dy, band, nb, np.maximum, -np.inf)
        alone = np.hypot(x1 - x0, y1 - y0)
        px = np.maximum(x1[1:], x1[:-1]) - np.minimum(x0[1:], x0[:-1])
        py = np.maximum(y1[1:], y1[:-1]) - np.minimum(y0[1:], y0[:-1])
        banded = max(alone.max(), np.hypot(px, py).max())
        box = np.hypot(dx.max() - dx.min(), dy.max() - dy.min())
        bounds.append((banded, box, 2.0 * np.sqrt((dx * dx + dy * dy).max())))
    return _rebuild(self, *args, **kwargs)


def main():
    E.Engine.rebuild = rebuild_and_record
    r = bench(load_scene(sys.argv[1], []), int(sys.argv[2]))
    a = np.array(bounds)
    print(r["rebuilds"], "builds; skin", SKIN)
    print("band-local bound at the global trigger: median %.3f, max %.3f"
          % (np.median(a[:, 0]), a[:, 0].max()))
    print("global bbox diag: median %.3f; 2 max: median %.3f"
          % (np.median(a[:, 1]), np.median(a[:, 2])))


if __name__ == "__main__":
    main()
