"""The neighbour search against brute force on broad size distributions.

The bench states' radii are a Gaussian cut only below (the tail reaches 3.2 R̄), and the
search then splits grains into small and large ones (``split_radius``). Whatever the
split, the list must hold exactly the pairs closer than R_i + R_j + skin, once each,
lower id first, in the global order: periodic boxes and strips with ghosts alike.
"""
import numpy as np
import pytest

from mpigran.kernels import layout as K
from mpigran.kernels.neighbors import find_pairs, split_radius, order_keys

SKIN = 0.2


def broad_packing(n, seed, nu=0.8):
    """Random positions of n grains (overlaps allowed: the search does not care) with
    radii N(0.5, 0.5) cut below at 0.05: a much broader tail than the bench states."""
    rng = np.random.default_rng(seed)
    r = rng.normal(0.5, 0.5, 4 * n)
    r = r[r > 0.05][:n]
    L = float(np.sqrt(np.pi * (r ** 2).sum() / nu))
    x = rng.uniform(0.0, L, n)
    y = rng.uniform(0.0, L, n)
    G = np.zeros((n, K.NG))
    C = np.zeros((n, K.NC))
    G[:, K.X], G[:, K.Y], G[:, K.R] = x, y, r
    C[:, K.XREF], C[:, K.YREF] = x, y
    ids = rng.permutation(n).astype(np.int64) + 1
    prm = np.zeros(K.NPARAM)
    prm[K.P_L] = L
    prm[K.P_CELL] = 2 * r.max() + SKIN
    return G, C, ids, prm, L


def brute(G, ids, L, rows_a, rows_b):
    """Pair keys (lower id, higher id) of all rows_a x rows_b pairs within the cutoff."""
    ia, ib = np.meshgrid(rows_a, rows_b, indexing="ij")
    ia, ib = ia.ravel(), ib.ravel()
    keep = ia != ib
    ia, ib = ia[keep], ib[keep]
    dx = G[ia, K.X] - G[ib, K.X]
    dx -= L * np.rint(dx / L)
    dy = G[ia, K.Y] - G[ib, K.Y]
    rc = G[ia, K.R] + G[ib, K.R] + SKIN
    close = dx * dx + dy * dy < rc * rc
    lo = np.minimum(ids[ia[close]], ids[ib[close]])
    hi = np.maximum(ids[ia[close]], ids[ib[close]])
    return np.unique(lo * (1 << 32) + hi)


def listed(pa, pb, ids):
    assert np.all(ids[pa] < ids[pb]), "a pair not oriented lower id first"
    keys = ids[pa] * (1 << 32) + ids[pb]
    assert np.unique(keys).size == keys.size, "a pair listed twice"
    return np.sort(keys)


def assert_global_order(pa, pb, runs, C, ids, n, prm):
    """Each pair in the run of its grain earlier in the key order (``runs``: grain i's
    pairs are [rstart[i], rend[i])), runs in key order, each run's partners in key
    order."""
    key = order_keys(C, ids, n, prm)
    rstart, rend = runs
    run = np.full(pa.size, -1)
    for i in range(n):
        run[rstart[i]:rend[i]] = i
    assert np.all(run >= 0) and np.sum(rend - rstart) == pa.size, "runs do not tile the list"
    assert np.all((run == pa) | (run == pb)), "a pair in the run of neither grain"
    part = np.where(run == pa, pb, pa)
    assert np.all(key[run] < key[part]), "a pair not in the run of its earlier grain"
    order = np.lexsort((key[part], key[run]))
    assert np.array_equal(order, np.arange(pa.size)), "pairs not in the global order"


@pytest.mark.parametrize("seed", [1, 2])
def test_periodic_box_any_split_gives_the_brute_force_list(seed):
    G, C, ids, prm, L = broad_packing(1500, seed)
    n = ids.size
    want = brute(G, ids, L, np.arange(n), np.arange(n))
    rauto = split_radius(G[:, K.R], SKIN)
    # the automatic split is a real one here (large grains exist), and so are the
    # forced ones: from almost every grain large to none
    assert np.isfinite(rauto) and np.sum(G[:, K.R] > rauto) >= 10
    for rsplit in (rauto, np.inf, 0.3, 0.6, 1.0, float(np.quantile(G[:, K.R], 0.999))):
        pa, pb, runs = find_pairs(G, C, ids, n, n, prm, SKIN, 0.0, L, True, rsplit)
        got = listed(pa, pb, ids)
        assert np.array_equal(got, want), (
            f"rsplit {rsplit}: {np.setdiff1d(want, got).size} pairs missing, "
            f"{np.setdiff1d(got, want).size} extra")
        assert_global_order(pa, pb, runs, C, ids, n, prm)


@pytest.mark.parametrize("lo_f, hi_f", [(0.3, 0.65), (0.0, 0.4), (0.7, 1.0), (0.93, 0.99)])
def test_strip_with_ghosts_lists_owned_pairs_once(lo_f, hi_f):
    """A strip [lo, hi) of a periodic box: owned grains inside, ghosts within a halo of
    cutoff + skin on either side (wrapped coordinates), searched over [lo - halo,
    hi + halo) as ``StripDomain.cell_range`` gives it. Every pair with an owned grain
    is listed, in the global order; pairs of two ghosts are not. The strips at the ends
    of the box straddle the seam: their columns wrap to 0 inside the search."""
    G, C, ids, prm, L = broad_packing(2000, 5)
    cut = prm[K.P_CELL]
    lo, hi, halo = lo_f * L, hi_f * L, cut + SKIN
    u = (G[:, K.X] - lo) % L
    own = np.flatnonzero(u < hi - lo)
    ghost = np.flatnonzero((u >= hi - lo) & ((u < hi - lo + halo) | (u >= L - halo)))
    xo, width = lo - halo, hi - lo + 2 * halo
    rows = np.concatenate([own, ghost])
    G2, C2, ids2 = G[rows], C[rows], ids[rows]
    n_own, n_tot = own.size, rows.size
    a = np.arange(n_tot)
    want = brute(G2, ids2, L, np.arange(n_own), a)
    for rsplit in (split_radius(G2[:n_own, K.R], SKIN), np.inf, 0.5):
        pa, pb, runs = find_pairs(G2, C2, ids2, n_own, n_tot, prm, SKIN, xo, width, False,
                                  rsplit)
        got = listed(pa, pb, ids2)
        assert np.all((pa < n_own) | (pb < n_own)), "a pair of two ghosts listed"
        assert np.array_equal(got, want), (
            f"rsplit {rsplit}: {np.setdiff1d(want, got).size} pairs missing, "
            f"{np.setdiff1d(got, want).size} extra")
        assert_global_order(pa, pb, runs, C2, ids2, n_tot, prm)


@pytest.mark.parametrize("seed", range(6))
def test_strip_whose_halos_nearly_close_the_ring(seed):
    """Two strips of a box a few grains wide, as ``StripDomain`` cuts them: the strip
    and its halos (2 R_max + skin each) span less than the box, but within a cell of
    the grid of ``order_keys``, so both ends of the search share a global column. A
    ghost at the far end of one halo then sits in the column where the other halo
    starts, and its pairs with owned grains across the strip's edge must be listed."""
    rng = np.random.default_rng(seed)
    n = 400
    r = np.clip(rng.normal(0.5, 0.05, n), 0.35, 0.65)
    rmax = r.max()
    halo = 2 * rmax + SKIN
    L = 4 * halo + 0.5 * 4 * halo / int(4 * halo)     # strip + halos = L - cell / 2
    G = np.zeros((n, K.NG))
    C = np.zeros((n, K.NC))
    x, y = rng.uniform(0.0, L, n), rng.uniform(0.0, 40.0, n)
    G[:, K.X], G[:, K.Y], G[:, K.R] = x, y, r
    C[:, K.XREF], C[:, K.YREF] = x, y
    ids = rng.permutation(n).astype(np.int64) + 1
    prm = np.zeros(K.NPARAM)
    prm[K.P_L] = L
    for rank in (0, 1):
        lo, hi = rank * L / 2, (rank + 1) * L / 2
        own = np.flatnonzero((x >= lo) & (x < hi))
        u = (x - lo) % L
        near = (u >= hi - lo) & ((u < hi - lo + r + rmax + SKIN) | (u >= L - r - rmax - SKIN))
        rows = np.concatenate([own, np.flatnonzero(near)])
        xo, width = lo - halo, hi - lo + 2 * halo
        assert L - L / int(L) < width < L
        G2, C2, ids2 = G[rows], C[rows], ids[rows]
        pa, pb, runs = find_pairs(G2, C2, ids2, own.size, rows.size, prm, SKIN, xo, width,
                                  False, np.inf)
        want = brute(G2, ids2, L, np.arange(own.size), np.arange(rows.size))
        got = listed(pa, pb, ids2)
        assert np.array_equal(got, want), (
            f"rank {rank}: {np.setdiff1d(want, got).size} pairs missing, "
            f"{np.setdiff1d(got, want).size} extra")
        assert_global_order(pa, pb, runs, C2, ids2, rows.size, prm)


def test_narrow_periodic_box_wraps_large_grains_once():
    """A box only a few cells wide: a large grain's square of cells wraps onto itself and
    must still visit each column once (no pair listed twice)."""
    G, C, ids, prm, L = broad_packing(60, 7, nu=0.5)
    n = ids.size
    want = brute(G, ids, L, np.arange(n), np.arange(n))
    for rsplit in (0.3, 0.5, np.inf):
        pa, pb, runs = find_pairs(G, C, ids, n, n, prm, SKIN, 0.0, L, True, rsplit)
        assert np.array_equal(listed(pa, pb, ids), want)
        assert_global_order(pa, pb, runs, C, ids, n, prm)


# ---------------------------------------------------------------------------------------
# the rebuild test: the lists stay valid while no two displacements differ by the skin
# ---------------------------------------------------------------------------------------
def _extremes(d):
    """The ``N_EXT`` extremes the integrator leaves for displacements d (n x 2)."""
    d = np.asarray(d, float)
    return np.array([d[:, 0].max(), (-d[:, 0]).max(), d[:, 1].max(), (-d[:, 1]).max(),
                     (d ** 2).sum(axis=1).max()])


def _walls(bottom=(0.0, 0.0), top=(0.0, 0.0)):
    """Wall state with each wall displaced by (dx, dy) since the build."""
    W = np.zeros((2, K.NW))
    for side, (dx, dy) in enumerate((bottom, top)):
        W[side, K.WOFFREF], W[side, K.WYREF] = 1.0, 20.0 * side
        W[side, K.WOFF], W[side, K.WY] = 1.0 + dx, 20.0 * side + dy
    return W


@pytest.mark.parametrize("d, walls, expect, why", [
    ([(0.15, 0.0)] * 3, _walls(), False,
     "a block moved 0.15 < skin: no pair came closer; LAMMPS's test (skin/2) rebuilds"),
    ([(0.25, 0.0)] * 3, _walls(), True, "the block slid 0.25 > skin past the walls"),
    ([(0.25, 0.0)] * 3, _walls((0.25, 0.0), (0.25, 0.0)), False,
     "grains and walls moved together by 0.25"),
    ([(0.25, 0.0)] * 3, _walls((0.0, 0.0), (0.25, 0.0)), True,
     "the top wall came along, the bottom one did not"),
    ([(0.09, 0.0), (-0.09, 0.0)], _walls(), False, "two grains 0.18 apart, < skin"),
    ([(0.11, 0.0), (-0.11, 0.0)], _walls(), True, "two grains 0.22 apart, > skin"),
    ([(0.09, 0), (-0.09, 0), (0, 0.09), (0, -0.09)], _walls(), False,
     "the box's diagonal 0.25 exceeds the skin but no two differ by more than 0.18"),
    ([(0.7, 0.0)] * 3, _walls((0.7, 0.0), (0.7, 0.0)), True,
     "everything moved together beyond the cap (half a cutoff, 0.6)"),
])
def test_rebuild_needed_hand_cases(d, walls, expect, why):
    from mpigran.kernels.integrate import rebuild_needed
    assert rebuild_needed(_extremes(d), walls, SKIN, 0.6) is expect, why


def test_rebuild_needed_never_later_than_the_per_grain_test():
    """Random displacements of grains and walls: whenever the largest grain and wall
    displacements are within skin/2 (LAMMPS's test passes) no rebuild is asked for, and
    whenever some pair of grains, or a grain and a wall, differ by more than the skin a
    rebuild is asked for (the lists could miss a contact)."""
    from mpigran.kernels.integrate import rebuild_needed
    rng = np.random.default_rng(3)
    asked = 0
    for trial in range(3000):
        n = int(rng.integers(1, 6))
        common = rng.normal(0, 0.1, 2) * rng.integers(0, 2)
        d = common + rng.normal(0, 0.06, (n, 2))
        bw, tw = rng.normal(0, 0.06, 2), rng.normal(0, 0.06, 2)
        need = rebuild_needed(_extremes(d), _walls(bw, tw), SKIN, 0.6)
        asked += need
        m = np.sqrt((d ** 2).sum(axis=1)).max()
        if m <= 0.5 * SKIN and max(np.hypot(*bw), np.hypot(*tw)) <= 0.5 * SKIN:
            assert not need
        apart = max(np.hypot(*(a - b)) for a in d for b in d)
        to_wall = max(np.hypot(*(a - w)) for a in d for w in (bw, tw))
        if max(apart, to_wall) > SKIN:
            assert need
    assert 300 < asked < 2700          # both outcomes well represented


# ---------------------------------------------------------------------------------------
# the list on strips is the one-rank list, grain by grain (the rules of StripDomain)
# ---------------------------------------------------------------------------------------
def _strip_rows(C, G, P, rank, L, skin):
    """The rows a rank of ``StripDomain`` holds: its owned grains (by reference x), then
    the ghosts its neighbours send (grains within R_i + R_max + skin of an edge facing
    it), and the x range it searches (``cell_range``)."""
    rmax = G[:, K.R].max()
    width = L / P
    own_of = np.minimum((C[:, K.XREF] / width).astype(np.int64), P - 1)
    rows = [np.flatnonzero(own_of == rank)]
    for src in sorted({(rank - 1) % P, (rank + 1) % P} - {rank}):
        lo, hi = src * width, (L if src == P - 1 else (src + 1) * width)
        mine = np.flatnonzero(own_of == src)
        reach = G[mine, K.R] + (rmax + skin + 1e-9 * (L + 1.0))
        send = np.zeros(mine.size, bool)
        if (src - 1) % P == rank:
            send |= C[mine, K.XREF] - lo < reach
        if (src + 1) % P == rank:
            send |= hi - C[mine, K.XREF] < reach
        rows.append(mine[send])
    lo, hi = rank * width, (L if rank == P - 1 else (rank + 1) * width)
    halo = 2 * rmax + skin
    if (hi - lo) + 2 * halo >= L:
        geometry = (0.0, L, True)
    else:
        geometry = (lo - halo, (hi - lo) + 2 * halo, False)
    return np.concatenate(rows), rows[0].size, geometry


def _partner_sequences(pa, pb, ids, n_own):
    """Each owned grain's partner ids in list order: the order its forces are summed."""
    out = {}
    for a, b in zip(pa.tolist(), pb.tolist()):
        if a < n_own:
            out.setdefault(int(ids[a]), []).append(int(ids[b]))
        if b < n_own:
            out.setdefault(int(ids[b]), []).append(int(ids[a]))
    return out


@pytest.mark.parametrize("seed", [3, 4])
def test_strips_sum_every_grain_in_the_one_rank_order(seed):
    """Cut a box into 2, 3 and 4 strips as ``StripDomain`` does (each rank's own
    ``split_radius``): every owned grain's partners come in the same sequence as in the
    one-rank list, which is what makes its force sum bitwise the same. Some grains sit
    exactly on cell boundaries and at x just below L."""
    G, C, ids, prm, L = broad_packing(1200, seed)
    n = ids.size
    cw = L / int(L)
    for i in range(0, n, 37):
        C[i, K.XREF] = G[i, K.X] = cw * (i % int(L))
    C[5, K.XREF] = G[5, K.X] = np.nextafter(L, 0.0)
    pa, pb, _ = find_pairs(G, C, ids, n, n, prm, SKIN, 0.0, L, True,
                           split_radius(G[:, K.R], SKIN))
    want = _partner_sequences(pa, pb, ids, n)
    for P in (2, 3, 4):
        assert L / P >= prm[K.P_CELL]
        for rank in range(P):
            rows, n_own, (xo, width, periodic) = _strip_rows(C, G, P, rank, L, SKIN)
            G2, C2, ids2 = G[rows], C[rows], ids[rows]
            qa, qb, _ = find_pairs(G2, C2, ids2, n_own, rows.size, prm, SKIN, xo, width,
                                   periodic, split_radius(G2[:n_own, K.R], SKIN))
            got = _partner_sequences(qa, qb, ids2, n_own)
            for gid in ids2[:n_own].tolist():
                assert got.get(gid, []) == want.get(gid, []), (
                    f"P={P} rank {rank}: grain {gid} sums {got.get(gid)} against "
                    f"{want.get(gid)} on one rank")


def test_kept_rows_is_the_map_of_fill_holes():
    """``kept_rows`` predicts where ``fill_holes`` puts each staying row (the migration
    hands that map to the history carry)."""
    from mpigran.kernels.neighbors import kept_rows, fill_holes
    rng = np.random.default_rng(0)
    for _ in range(2000):
        n = int(rng.integers(0, 40))
        stay = rng.uniform(size=n) < rng.uniform()
        A = np.arange(n, dtype=np.int64).reshape(-1, 1).copy()
        m = fill_holes(A, stay, n)
        want = np.full(n, -1)
        want[A[:m, 0]] = np.arange(m)
        assert m == stay.sum() and np.array_equal(kept_rows(stay, n), want)


def test_ghost_slots_places_every_sent_row_once_per_neighbour():
    """Each row of the two send lists lands at its place in the flat window (list 0 at
    k, list 1 at cap + k): first places through ``slot``, a row in both lists with its
    second place among the extra (rows, places)."""
    from mpigran.kernels.neighbors import ghost_slots
    rng = np.random.default_rng(4)
    n, cap = 200, 64
    idx0 = rng.choice(n, 40, replace=False)
    idx1 = np.concatenate([idx0[:7], rng.choice(np.setdiff1d(np.arange(n), idx0), 30,
                                                replace=False)])
    rng.shuffle(idx1)
    slot, rows, at = ghost_slots(n, idx0, idx1, cap)
    places = {}
    for i in range(n):
        if slot[i] >= 0:
            places.setdefault(i, []).append(slot[i])
    for i, a in zip(rows, at):
        places.setdefault(i, []).append(a)
    want = {}
    for k, i in enumerate(idx0):
        want.setdefault(i, []).append(k)
    for k, i in enumerate(idx1):
        want.setdefault(i, []).append(cap + k)
    assert {i: sorted(v) for i, v in places.items()} == {i: sorted(v) for i, v in want.items()}
    assert rows.size == 7


@pytest.mark.parametrize("seed", [1, 2])
def test_wall_pairs_are_the_brute_force_candidates(seed):
    """Grain-wall candidates: every (grain, wall grain) whose reference positions are
    closer than R_i + r_w + skin, grouped by grain in row order and by wall id within a
    grain; passing the radius bound (grains far from both walls skipped on position
    alone) changes nothing."""
    from mpigran.kernels.neighbors import find_wall_pairs
    from mpigran.walls import Walls
    G, C, ids, prm, L = broad_packing(1500, seed)
    n = ids.size
    w = Walls.regular(L, 0.3, L - 0.4, 1.0, 10 ** 6, 1.0)
    w.state[:, K.WOFF] = w.state[:, K.WOFFREF] = [0.37, -0.21]
    rw = w.radius
    # the largest grains just within reach of a wall grain, straight above or below
    # it: the grains a radius bound that ignored part of the reach would miss
    rmax = G[:, K.R].max()
    for k, (s, f) in enumerate([(0, 0.3), (0, 0.6), (0, 0.95), (1, 0.5), (1, 0.97)]):
        j = w.start[s] + 3 * k
        G[k, K.R] = rmax
        C[k, K.XREF] = (w.gx[j] + w.state[s, K.WOFFREF]) % L
        C[k, K.YREF] = w.state[s, K.WYREF] + (1 - 2 * s) * (rmax + rw + f * SKIN)
    side = np.repeat([0, 1], np.diff(w.start))
    dx = C[:n, None, K.XREF] - (w.gx[None, :] + w.state[side, K.WOFFREF][None, :])
    dx -= L * np.rint(dx / L)
    dy = C[:n, None, K.YREF] - w.state[side, K.WYREF][None, :]
    reach = G[:n, K.R, None] + rw + SKIN
    gi, wj = np.nonzero(dx * dx + dy * dy < reach * reach)
    order = np.lexsort((w.ids[wj], gi))
    want = (gi[order], wj[order])
    assert want[0].size > 50
    for rmax in (np.inf, float(G[:, K.R].max())):
        wi, wk = find_wall_pairs(G, C, n, w.gx, w.start, w.ids, w.state, L, rw, SKIN, rmax)
        assert np.array_equal(wi, want[0]) and np.array_equal(wk, want[1]), rmax
