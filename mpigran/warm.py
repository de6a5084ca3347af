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
    from .kernels.integrate import (close_step, ref_extremes, grown_bound, bound_safe,
                                    next_tracks, N_EXT)
    from .kernels.neighbors import (strip_owners, ghost_slots, pack_rows, pack_rows_at,
                                    unpack_rows, edge_ghosts, kept_rows, keys_touching,
                                    id_set, leaving_histories, row_maps, fill_holes,
                                    history_table, lookup_new_rows)
    from .kernels.measure import worst_overlap, insane_grains
    from .kernels.exact import exact_partials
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
        # the pass of several ranks, which writes the ghosts' rows as it goes
        slot = np.full(e.grains.n_own, -1, np.int64)
        slot[0] = 1
        gg = e.grains
        ext = np.empty(N_EXT)
        for track in (True, False):
            close_step(gg.G, e.F, gg.C, gg.n_own, e.prm, e.frictional, True, True,
                       e.audit_rows, ext, slot, np.zeros((4, 5)), track)
            close_step(gg.G, e.F, gg.C, gg.n_own, e.prm, e.frictional, False, True,
                       e.audit_rows, ext, None, None, track)
        # the displacement bound of several ranks' steps
        ref_extremes(gg.G, gg.C, gg.n_own, e.L, ext)
        bound_safe(grown_bound(0.0, 1.0, walls.state, 0.02, e.L), walls.state, 0.2, 1.0)
        next_tracks(0.0, np.inf, walls.state, 0.2, 1.0, 0.02, e.L)
        # a migration's histories, by rows and by keys, and the rows' maps after it
        nt = gg.n_tot
        leaving_histories(gg.ids, walls.ids, np.full(nt, -1, np.int64), 1, e.pa, e.pb,
                          e.S, e.wi, e.wk, e.WS)
        row_maps(gg.ids[:nt].copy(), gg.n_own, np.arange(gg.n_own), gg.ids, nt)
        keep = np.ones(gg.n_own, np.bool_)
        for arr in (gg.G, gg.ids.reshape(-1, 1)):
            fill_holes(arr, keep, gg.n_own)
        tk, ts = history_table(np.array([5, 7], np.int64), np.array([0.1, 0.2]))
        found = np.zeros(tk.size, np.bool_)
        new = np.zeros(nt, np.bool_)
        lookup_new_rows(new, gg.ids, gg.ids, e.pa, e.pb, tk, ts, e.S, found, False)
        lookup_new_rows(new, gg.ids, walls.ids, e.wi, e.wk, tk, ts, e.WS, found, True)
        # the run's checks of a state (an initial one's overlaps, every grain's sanity)
        worst_overlap(gg.G, gg.n_own, e.pa, e.pb, e.wi, e.wk, walls.gx, walls.side,
                      walls.state, e.prm)
        insane_grains(gg.G, gg.n_own, walls.state[0, K.WY], walls.state[1, K.WY])
    # the multi-rank kernels (not reached on one rank): the wall forces' reduction, the
    # owners, the ghost rows' places and copies
    from .kernels.exact import fix_merge_ranks, FIX_LEN
    fix_merge_ranks(np.zeros((2, 4, FIX_LEN), np.int64), np.zeros((2, K.NW)), K.WFX, K.WFY)
    # as the step's collective hands them over: the accumulator rows of a wider table
    fix_merge_ranks(np.zeros((2, 6, FIX_LEN), np.int64)[:, :4], np.zeros((2, K.NW)), K.WFX,
                    K.WFY)
    rows = np.arange(3, dtype=np.int64)
    edges = np.array([0.0, 5.0, 10.0])
    strip_owners(g.C[:, K.XREF], edges)
    strip_owners(np.array([1.0, 6.0]), edges)
    buf = np.zeros((8, 5))
    slot, dup, at = ghost_slots(n, rows, rows + 1, 4)
    pack_rows(g.G, rows, 5, buf)
    pack_rows_at(g.G, dup, at, 5, buf)
    unpack_rows(g.G, 0, 5, buf[:3])
    edge_ghosts(g.G, g.C, n, 0.0, 5.0, 1.0, 0.5, 1, 2, 3, 0)
    kept_rows(np.ones(n, np.bool_), n)
    keys_touching(np.zeros(2, np.int64), id_set(g.ids[:2].copy()))
    exact_partials(np.zeros(3))
    from . import kernel_cache_dir
    return kernel_cache_dir()


if __name__ == "__main__":
    print(warm())
