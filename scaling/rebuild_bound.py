"""How much later a local rebuild test would rebuild: at each rebuild of a bench run (the
global test firing), the bound on |d_i - d_j| from bands of height one cutoff (by current
y; a contact's two grains lie in one band or two adjacent ones), beside the global
bounding box and LAMMPS's twice the largest displacement. Analysis only (numpy, at
rebuilds), one rank:

    python scaling/rebuild_bound.py jobs/bench/c316_shear.toml 3000
"""
import sys, numpy as np
from mpigran.scene import load_scene
from mpigran.bench import bench
import mpigran.engine as E
from mpigran.kernels import layout as K
out = []
orig = E.Engine.rebuild
def rb(self, *a, **k):
    g = self.grains; n = g.n_own
    if n and self.rebuilds > 3:
        x = g.G[:n, K.X]; y = g.G[:n, K.Y]
        dx = x - g.C[:n, K.XREF]; dx -= self.L * np.rint(dx / self.L)
        dy = y - g.C[:n, K.YREF]
        H = self.prm[K.P_CELL]
        b = np.floor((y - y.min()) / H).astype(int); nb = b.max() + 1
        def ext(v, f, init):
            r = np.full(nb, init); f.at(r, b, v); return r
        x0, x1 = ext(dx, np.minimum, np.inf), ext(dx, np.maximum, -np.inf)
        y0, y1 = ext(dy, np.minimum, np.inf), ext(dy, np.maximum, -np.inf)
        # band alone and adjacent pairs
        diag = np.hypot(x1 - x0, y1 - y0)
        px = np.maximum(x1[1:], x1[:-1]) - np.minimum(x0[1:], x0[:-1])
        py = np.maximum(y1[1:], y1[:-1]) - np.minimum(y0[1:], y0[:-1])
        local = max(diag.max(), np.hypot(px, py).max())
        gl = np.hypot(dx.max() - dx.min(), dy.max() - dy.min())
        m = np.sqrt((dx * dx + dy * dy).max())
        out.append((local, gl, 2 * m))
    return orig(self, *a, **k)
E.Engine.rebuild = rb
scene = load_scene(sys.argv[1], [])
r = bench(scene, int(sys.argv[2]))
a = np.array(out)
print(r["rebuilds"], "builds; skin", 0.2)
print("band-local bound at the global trigger: median %.3f, max %.3f" % (np.median(a[:, 0]), a[:, 0].max()))
print("global bbox diag: median %.3f; 2 max: median %.3f" % (np.median(a[:, 1]), np.median(a[:, 2])))
