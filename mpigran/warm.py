"""Compile every kernel once into numba's cache, on one process.

Ranks of an MPI job then load the cache instead of racing to write it. The CLI calls
``warm`` on one rank per cache directory before the other ranks start their work
(``cli._warm_cache_once``). The cache directory is ``mpigran.kernel_cache_dir()``, named
by a hash of the kernel sources, so every rank of a job finds the same one and a changed
kernel is compiled afresh. ``python -m mpigran.warm`` warms it and prints where it is."""
import numpy as np


def warm():
    """Compile (or load) every kernel; returns the cache directory."""
    from .engine import Engine
    from .kernels import layout as K
    from .measure import contact_forces, energies, coordination
    from .state import make_grains
    from .walls import Walls
    from .domain import self_world
    w1 = self_world()
    n = 6
    x = np.linspace(1.0, 9.0, n)
    y = np.full(n, 2.0) + 0.3 * np.arange(n)
    for mu, audit in ((0.5, True), (0.0, True), (0.5, False), (0.0, False)):
        g = make_grains(np.arange(1, n + 1), x, y, np.full(n, 0.1), np.zeros(n), np.zeros(n),
                        np.full(n, 0.5), np.ones(n))
        walls = Walls.regular(10.0, 0.0, 5.0, 1.0, 100, 1.0)
        walls.set_mode(1, K.CFBC, vx=0.01, normal_stress=1e-3)
        e = Engine(g, walls, 10.0, 1.0, 0.5, 1.0, mu, 0.02, 0.2, rmax=0.5, audit=audit)
        e.set_damping(0.01)
        e.advance(5)
        e.affine_shear(1e-6, 0.5)
        e.prime()
        e.rebuild()
        energies(e, w1)
        coordination(e, w1)
        contact_forces(e)
    # the multi-rank reduction of the wall forces (not reached on one rank)
    from .kernels.exact import fix_merge_ranks, FIX_LEN
    fix_merge_ranks(np.zeros((2, 4, FIX_LEN), np.int64), np.zeros((2, K.NW)), K.WFX, K.WFY)
    from . import kernel_cache_dir
    return kernel_cache_dir()


if __name__ == "__main__":
    print(warm())
