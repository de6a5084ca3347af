"""Verlet pair lists with a skin, in a global order, and the carrying of shear history
across rebuilds by partner id.

The pair list is built from the positions at the build (``XREF``, ``YREF``) and comes
out in one global order that does not depend on the decomposition: grains are taken in
the order of (cell of a fixed global grid, id), and each grain's pairs with
higher-id partners in partner-id order. Summing pair forces in list order therefore adds
each grain's contributions in the same sequence on any number of ranks. Because the
list is a function of the reference positions only, a restart rebuilds exactly the list
the interrupted run was using.
"""
import numpy as np
from numba import njit

from .contact import seam

from .layout import X, R, XREF, YREF, WYREF, WOFFREF, P_L, P_Y0

KEY_SHIFT = np.int64(1) << np.int64(31)
_CY_OFFSET = 1 << 20


@njit(cache=True)
def order_keys(C, ids, n, prm):
    """Global sort key of each grain: the row-major index of its cell on a fixed global
    grid of cells about one grain wide, at its reference position, then its id. Rows
    one grain tall keep the force loop's working set to about two rows of grains (a few
    hundred KiB for a box 3000 wide), and the neighbour search, which runs over rows of
    its own cells, gathers its grains nearly in memory order. Measured against Z-order
    (Morton) of the same cells (docs/SCALING.md): equal at 10^4 grains, 4% faster at
    10^5 and 7% at 10^6 on one rank, rebuilds included."""
    L = prm[P_L]
    ncx = min(max(1, int(L)), 65535)
    cw = L / ncx
    key = np.empty(n, np.int64)
    for i in range(n):
        cx = min(int(C[i, XREF] / cw), ncx - 1)
        cy = min(max(int(np.floor((C[i, YREF] - prm[P_Y0]) / cw)), 0), 65535)
        z = np.int64(cy) * ncx + cx
        key[i] = z * KEY_SHIFT + ids[i]
    return key


@njit(cache=True)
def _cell_grid(C, n_tot, L, xo, width, periodic, cs, ncx):
    """Counting sort of grains [0, n_tot) by reference position into ``ncx`` columns over
    the x range [xo, xo + width) (periodic when that is the whole box) and rows of
    height cs."""
    ymin = np.inf
    ymax = -np.inf
    for i in range(n_tot):
        y = C[i, YREF]
        ymin = min(ymin, y)
        ymax = max(ymax, y)
    if n_tot == 0:
        ymin = 0.0
        ymax = 0.0
    ncy = max(1, int((ymax - ymin) / cs) + 1)
    cwx = width / ncx
    cell = np.empty(n_tot, np.int64)
    for i in range(n_tot):
        u = C[i, XREF] - xo
        if not periodic:
            u -= L * np.floor(u / L)
        cx = min(max(int(u / cwx), 0), ncx - 1)
        cy = min(int((C[i, YREF] - ymin) / cs), ncy - 1)
        cell[i] = cy * ncx + cx
    start = np.zeros(ncx * ncy + 1, np.int64)
    for i in range(n_tot):
        start[cell[i] + 1] += 1
    for c in range(ncx * ncy):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    items = np.empty(n_tot, np.int64)
    for i in range(n_tot):
        c = cell[i]
        items[fill[c]] = i
        fill[c] += 1
    return ncx, ncy, cell, start, items


def find_pairs(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit=np.inf):
    """Half pair list of grains whose reference positions are closer than
    R_i + R_j + skin, oriented with the lower global id first, in the global order;
    pairs of two ghosts are left to their owners. ``rsplit``: grains larger than this are
    searched separately (``split_radius``). Returns (pa, pb) as int64 arrays."""
    cap = 4 * n_tot + 16
    rmax = float(G[:n_tot, R].max()) if n_tot else 0.0
    scan = (_scan_windows if _windows_fit(width, periodic, rmax, rsplit, skin)
            else _scan_pairs)
    while True:
        pa = np.empty(cap, np.int64)
        pb = np.empty(cap, np.int64)
        n = scan(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit, pa, pb)
        if n <= cap:
            return _global_order(C, ids, n_own, n_tot, prm, pa[:n], pb[:n])
        cap = n


def split_radius(radii, skin):
    """The radius above which grains are searched as 'large' (LAMMPS's neighbor multi, in
    two classes). Cells sized by the largest grain of a broad distribution (the bench
    states' Gaussian tail reaches 3.2 R̄) hold ten grains and most candidates are far
    apart; cells sized for all but the largest 1%, with each large grain scanning the
    wider square it needs, make the search of those states 20% faster. Measured on
    them, splitting lower costs more in the large grains' scans than it saves. The
    choice changes the search, never the list."""
    r = np.asarray(radii, dtype=np.float64)
    if r.size < 100:
        return np.inf
    r99 = float(np.quantile(r, 0.99))
    rmax = float(r.max())
    return r99 if 2.0 * r99 + skin < 0.85 * (2.0 * rmax + skin) else np.inf


@njit(cache=True)
def _scan_pairs(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit, pa, pb):
    """Each close pair once, oriented lower id first. Pairs of two small grains (radius
    at most ``rsplit``) come from the forward half of the 3 x 3 stencil of cells
    2 rsplit + skin wide; each large grain scans every cell within its own reach and
    takes its pairs with small grains and with later large ones. Fills pa, pb up to
    their size and returns the number of pairs (the caller retries if it is larger); the
    arrays are never reallocated inside the loop, which would cost reference counting
    per candidate."""
    L = prm[P_L]
    rmax = 0.0
    for i in range(n_tot):
        rmax = max(rmax, G[i, R])
    rsplit = min(rsplit, rmax)
    cs = 2.0 * rsplit + skin
    ncx = max(1, int(width / cs))
    if periodic and ncx < 3:
        ncx = 1  # one column: the minimum image finds pairs across the seam
    ncx, ncy, cell, start, items = _cell_grid(C, n_tot, L, xo, width, periodic, cs, ncx)
    sx = np.empty(n_tot)
    sy = np.empty(n_tot)
    sr = np.empty(n_tot)
    big = np.empty(n_tot, np.bool_)
    for p in range(n_tot):
        i = items[p]
        sx[p] = C[i, XREF]
        sy[p] = C[i, YREF]
        sr[p] = G[i, R] + skin
        big[p] = G[i, R] > rsplit
    cap = pa.size
    npair = 0
    # small pairs. The candidate cells of a cell as ranges of consecutive cells
    # [lo, hi); the first range starts with the cell itself (its grains after p). Away
    # from the first and last column the forward stencil is two such ranges: the cell
    # and its right neighbour, and the three cells above (fewer, longer inner loops)
    ox = np.array([1, -1, 0, 1])
    oy = np.array([0, 1, 1, 1])
    rlo = np.empty(5, np.int64)
    rhi = np.empty(5, np.int64)
    for c in range(ncx * ncy):
        cy = c // ncx
        cx = c - cy * ncx
        nr = 1
        rlo[0] = c
        rhi[0] = c + 1
        if ncx >= 3 and 0 < cx < ncx - 1:
            rhi[0] = c + 2
            if cy + 1 < ncy:
                rlo[1] = c + ncx - 1
                rhi[1] = c + ncx + 2
                nr = 2
        else:
            for nb in range(4):
                if ncx == 1 and ox[nb] != 0:
                    continue
                ny = cy + oy[nb]
                if ny >= ncy:
                    continue
                nx = cx + ox[nb]
                if periodic:
                    nx = nx % ncx
                elif nx < 0 or nx >= ncx:
                    continue
                rlo[nr] = ny * ncx + nx
                rhi[nr] = rlo[nr] + 1
                nr += 1
        for p in range(start[c], start[c + 1]):
            if big[p]:
                continue
            xi = sx[p]
            yi = sy[p]
            ri = sr[p] - skin
            ghost_i = items[p] >= n_own
            for r in range(nr):
                q0 = p + 1 if r == 0 else start[rlo[r]]
                for q in range(q0, start[rhi[r]]):
                    dx = seam(xi - sx[q], L)
                    dy = yi - sy[q]
                    rc = ri + sr[q]
                    if dx * dx + dy * dy < rc * rc and not big[q]:
                        i = items[p]
                        j = items[q]
                        if ghost_i and j >= n_own:
                            continue
                        if npair < cap:
                            if ids[i] < ids[j]:
                                pa[npair] = i
                                pb[npair] = j
                            else:
                                pa[npair] = j
                                pb[npair] = i
                        npair += 1
    # pairs with a large grain: the whole square of cells within its reach, each column
    # and row once. (The append below repeats the one above on purpose: as an
    # inline="always" helper taking the arrays it makes the whole search 37% slower.)
    for p in range(n_tot):
        if not big[p]:
            continue
        xi = sx[p]
        yi = sy[p]
        ri = sr[p] - skin
        ghost_i = items[p] >= n_own
        c = cell[items[p]]
        cy = c // ncx
        cx = c - cy * ncx
        reach = int(np.ceil((ri + rmax + skin) / cs))
        if periodic:
            x0 = cx - reach
            ncol = min(2 * reach + 1, ncx)
        else:
            x0 = max(cx - reach, 0)
            ncol = min(cx + reach, ncx - 1) - x0 + 1
        for yy in range(max(cy - reach, 0), min(cy + reach, ncy - 1) + 1):
            for k in range(ncol):
                nx = (x0 + k) % ncx
                cc = yy * ncx + nx
                for q in range(start[cc], start[cc + 1]):
                    if big[q] and q <= p:
                        continue
                    dx = seam(xi - sx[q], L)
                    dy = yi - sy[q]
                    rc = ri + sr[q]
                    if dx * dx + dy * dy < rc * rc:
                        i = items[p]
                        j = items[q]
                        if ghost_i and j >= n_own:
                            continue
                        if npair < cap:
                            if ids[i] < ids[j]:
                                pa[npair] = i
                                pb[npair] = j
                            else:
                                pa[npair] = j
                                pb[npair] = i
                        npair += 1
    return npair


# search cells of the windowed scan, in units of the cutoff of two small grains
# (2 rsplit + skin): about two mean grains wide for the bench states. Measured on them
# (0.35 to 1.6): smaller cells mean fewer distance tests but more, shorter runs; 0.8 is
# 7% faster than 0.45 and 10% faster than 1.6
WINDOW_CELL = 0.8


@njit(cache=True)
def _scan_windows(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit, pa, pb):
    """The pairs of ``_scan_pairs`` (the same set: the same distance test on the same
    differences), found through cells about two grains wide and a window per grain: a
    grain scans, in each row of cells its reach touches, the one run of consecutive
    cells within its own cutoff R_i + R_max(small) + skin, forward of itself (its own
    cell after it, the cells to its right in its row, the rows above). The runs are
    contiguous in the cell-sorted arrays, so a grain's candidates are a few linear
    sweeps, and a small grain's window is sized by its own radius, not by the largest:
    0.6 of the distance tests of a 3 x 3 stencil of cells 2 R_max + skin wide. Large grains
    (radius above ``rsplit``) scan the whole square within R_i + R_max + skin and take
    their pairs with small grains and with later large ones. Needs a box at least
    2 (2 R_max + skin) + 3 cells wide when periodic (the caller checks:
    ``_windows_fit``). Fills pa, pb up to their size and returns the number of pairs."""
    L = prm[P_L]
    rmax = 0.0
    for i in range(n_tot):
        rmax = max(rmax, G[i, R])
    rsplit = min(rsplit, rmax)
    cs = WINDOW_CELL * (2.0 * rsplit + skin)
    ncx = max(1, int(width / cs))
    ncx, ncy, cell, start, items = _cell_grid(C, n_tot, L, xo, width, periodic, cs, ncx)
    cwx = width / ncx
    ymin = np.inf
    for i in range(n_tot):
        ymin = min(ymin, C[i, YREF])
    sx = np.empty(n_tot)
    sy = np.empty(n_tot)
    sr = np.empty(n_tot)
    big = np.empty(n_tot, np.bool_)
    for p in range(n_tot):
        i = items[p]
        sx[p] = C[i, XREF]
        sy[p] = C[i, YREF]
        sr[p] = G[i, R] + skin
        big[p] = G[i, R] > rsplit
    # a margin far above rounding and far below a grain: the window of a grain must
    # hold every cell a partner within the cutoff can sit in
    tiny = 1e-9 * (cs + L * 1e-6)
    cap = pa.size
    hits = np.empty(n_tot + 1, np.int64)
    npair = 0
    for c in range(ncx * ncy):
        cy = c // ncx
        for p in range(start[c], start[c + 1]):
            bp = big[p]
            xi = sx[p]
            yi = sy[p]
            ri = sr[p] - skin
            cut = ri + (rmax if bp else rsplit) + skin + tiny
            u = xi - xo
            if not periodic:
                u -= L * np.floor(u / L)
            clo = int(np.floor((u - cut) / cwx))
            chi = int(np.floor((u + cut) / cwx))
            rtop = min(int(np.floor((yi - ymin + cut) / cs)), ncy - 1)
            rbot = cy
            if bp:
                rbot = max(int(np.floor((yi - ymin - cut) / cs)), 0)
            if not periodic:
                clo = max(clo, 0)
                chi = min(chi, ncx - 1)
            ghost_i = items[p] >= n_own
            cx = c - cy * ncx
            nh = 0
            for yy in range(rbot, rtop + 1):
                # the run of cells of this row: the whole window, or in a small grain's
                # own row the cells after its own (its own cell from the grain after it)
                a0 = clo
                if yy == cy and not bp:
                    a0 = cx
                a1 = chi
                # at most two pieces of consecutive cells (a periodic row wraps)
                for piece in range(2):
                    if piece == 0:
                        lo_c = a0
                        hi_c = a1
                        if periodic and lo_c < 0:
                            lo_c = 0
                        if periodic and hi_c >= ncx:
                            hi_c = ncx - 1
                    else:
                        if not periodic:
                            break
                        if a0 < 0:
                            lo_c = a0 + ncx
                            hi_c = ncx - 1
                        elif a1 >= ncx:
                            lo_c = 0
                            hi_c = a1 - ncx
                        else:
                            break
                    if hi_c < lo_c:
                        continue
                    q0 = start[yy * ncx + lo_c]
                    q1 = start[yy * ncx + hi_c + 1]
                    if yy == cy and not bp and piece == 0:
                        q0 = p + 1
                    # candidates branch-free into a buffer (whether one is close is
                    # unpredictable; 10-18% faster), unsigned indices (no wraparound)
                    for qq in range(np.uint64(q0), np.uint64(q1)):
                        q = np.uint64(qq)
                        dx = seam(xi - sx[q], L)
                        dy = yi - sy[q]
                        rc = ri + sr[q]
                        hits[nh] = q
                        nh += dx * dx + dy * dy < rc * rc
            i = items[p]
            for t in range(nh):
                q = hits[t]
                if big[q]:
                    # a large partner: found from the large grain (the earlier of two
                    # large ones)
                    if not bp or q <= p:
                        continue
                j = items[q]
                if ghost_i and j >= n_own:
                    continue
                if npair < cap:
                    if ids[i] < ids[j]:
                        pa[npair] = i
                        pb[npair] = j
                    else:
                        pa[npair] = j
                        pb[npair] = i
                npair += 1
    return npair


def _windows_fit(width, periodic, rmax, rsplit, skin):
    """Whether ``_scan_windows`` applies: a periodic box must be wide enough that no
    window wraps onto itself."""
    if not periodic:
        return True
    rs = min(rsplit, rmax)
    cs = WINDOW_CELL * (2.0 * rs + skin)
    ncx = int(width / cs)
    reach = int(np.ceil((2.0 * rmax + skin) / cs)) + 2
    return ncx >= 2 * reach + 3


def _global_order(C, ids, n_own, n_tot, prm, pa, pb):
    """Put pairs in the global order: by the (cell row, id) key of their first grain,
    then by the id of the second. The grains need not be stored in that order (they are
    reordered only every few builds: ``SORT_EVERY``); numpy's stable sort of their keys,
    nearly sorted, is close to linear."""
    return _order_pairs(ids, n_tot, global_positions(C, ids, n_tot, prm), pa, pb)


def global_positions(C, ids, n_tot, prm):
    """Each grain's place in the global (cell row, id) order: a counting sort by cell
    where this rank's cells span a range of a few times its grains (one or two strips),
    numpy's sort of the keys otherwise."""
    key = order_keys(C, ids, n_tot, prm)
    pos = np.empty(n_tot, np.int64)
    if not _positions_by_cell(key, pos):
        pos[np.argsort(key, kind="stable")] = np.arange(n_tot)
    return pos


@njit(cache=True)
def _positions_by_cell(key, pos):
    """pos[i] = rank of key[i] among the keys (cell * KEY_SHIFT + id, all distinct), by
    counting the keys into their cells and sorting each cell's few by key; False (pos
    untouched) when the cells span more than 4 n + 4096."""
    n = key.size
    if n == 0:
        return True
    zmin = key[0] // KEY_SHIFT
    zmax = zmin
    for i in range(n):
        z = key[i] // KEY_SHIFT
        zmin = min(zmin, z)
        zmax = max(zmax, z)
    nz = zmax - zmin + 1
    if nz > 4 * n + 4096:
        return False
    off = np.zeros(nz + 1, np.int64)
    for i in range(n):
        off[key[i] // KEY_SHIFT - zmin + 1] += 1
    for c in range(nz):
        off[c + 1] += off[c]
    fill = off[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        c = key[i] // KEY_SHIFT - zmin
        order[fill[c]] = i
        fill[c] += 1
    for c in range(nz):
        for e in range(off[c] + 1, off[c + 1]):
            v = order[e]
            f = e - 1
            while f >= off[c] and key[order[f]] > key[v]:
                order[f + 1] = order[f]
                f -= 1
            order[f + 1] = v
    for o in range(n):
        pos[order[o]] = o
    return True


@njit(cache=True)
def _order_pairs(ids, n_tot, pos, pa, pb):
    """Counting sort of the pairs by the global position ``pos`` of their first grain,
    then insertion sort of each grain's few partners by id."""
    off = np.zeros(n_tot + 1, np.int64)
    for k in range(pa.size):
        off[pos[pa[k]] + 1] += 1
    for o in range(n_tot):
        off[o + 1] += off[o]
    fill = off[:-1].copy()
    qa = np.empty(pa.size, np.int64)
    qb = np.empty(pa.size, np.int64)
    for k in range(pa.size):
        o = pos[pa[k]]
        e = fill[o]
        qa[e] = pa[k]
        qb[e] = pb[k]
        fill[o] += 1
    for o in range(n_tot):
        # insertion sort of a grain's few partners by id
        for e in range(off[o] + 1, off[o + 1]):
            v = qb[e]
            f = e - 1
            while f >= off[o] and ids[qb[f]] > ids[v]:
                qb[f + 1] = qb[f]
                f -= 1
            qb[f + 1] = v
    return qa, qb


@njit(cache=True)
def carry_pair_history(ids, n_tot, opa, opb, oS, pa, pb, S):
    """S[k] = the shear displacement the old list (opa, opb, oS) held for the pair
    (pa[k], pb[k]), 0 if none: both lists over the same rows (the grains were neither
    reordered nor migrated in between) and in a global order, so each grain's pairs as
    first grain are one run in each, in partner-id order: a merge of the two runs, with
    no copy of the old list. Returns the number of nonzero old entries not found again."""
    ostart = np.zeros(n_tot, np.int64)
    oend = np.zeros(n_tot, np.int64)
    nz = 0
    for k in range(opa.size):
        a = opa[k]
        if k == 0 or opa[k - 1] != a:
            ostart[a] = k
        oend[a] = k + 1
        if oS[k] != 0.0:
            nz += 1
    found = 0
    e = 0
    e1 = 0
    for k in range(pa.size):
        a = pa[k]
        if k == 0 or pa[k - 1] != a:
            e = ostart[a]
            e1 = oend[a]
        j = pb[k]
        b = ids[j]
        while e < e1 and ids[opb[e]] < b:
            e += 1
        if e < e1 and opb[e] == j:
            v = oS[e]
            S[k] = v
            if v != 0.0:
                found += 1
            e += 1
    return nz - found


@njit(cache=True)
def carry_wall_history(wids, owi, owk, oWS, wi, wk, WS):
    """The same for the wall contacts, whose lists are both in (grain row, wall id)
    order. Returns the number of nonzero old entries not found again."""
    nz = 0
    for e in range(owi.size):
        if oWS[e] != 0.0:
            nz += 1
    found = 0
    e = 0
    for t in range(wi.size):
        i = wi[t]
        w = wids[wk[t]]
        while e < owi.size and (owi[e] < i or (owi[e] == i and wids[owk[e]] < w)):
            e += 1
        if e < owi.size and owi[e] == i and owk[e] == wk[t]:
            if oWS[e] != 0.0:
                WS[t] = oWS[e]
                found += 1
            e += 1
    return nz - found


def owned_order(C, ids, n_own, prm):
    """Permutation that puts owned grains in the global order (memory locality). The
    order changes little between builds: a stable (merge) sort of nearly sorted keys is
    close to linear."""
    return np.argsort(order_keys(C, ids, n_own, prm), kind="stable")


@njit(cache=True, inline="always")
def _lower_bound(a, lo, hi, v):
    """First index in [lo, hi) of sorted a with a[index] >= v."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


def find_wall_pairs(G, C, n_own, wgx, wstart, wids, Wst, L, rw, skin):
    """Candidate contacts of owned grains with wall grains (see ``_wall_pairs``)."""
    cap = 2 * wgx.size + 16
    while True:
        wi = np.empty(cap, np.int64)
        wk = np.empty(cap, np.int64)
        n = _wall_pairs(G, C, n_own, wgx, wstart, wids, Wst, L, rw, skin, wi, wk)
        if n <= cap:
            return wi[:n], wk[:n]
        cap = n


@njit(cache=True)
def _wall_pairs(G, C, n_own, wgx, wstart, wids, Wst, L, rw, skin, wi, wk):
    """Candidate contacts of owned grains with wall grains from reference positions,
    grouped by grain in memory order and by wall id within a grain; wall grains of side
    s are [wstart[s], wstart[s+1]). A side's grains are looked up in a window of their
    base x sorted once, so the cost grows with the grains near the walls, not with their
    product with the wall length. Fills wi, wk up to their size and returns the number of
    candidates (the caller retries if it is larger)."""
    nwall = wgx.size
    sx = np.empty(nwall)
    sj = np.empty(nwall, np.int64)
    for side in range(wstart.size - 1):
        lo = wstart[side]
        hi = wstart[side + 1]
        order = np.argsort(wgx[lo:hi]) + lo
        for t in range(hi - lo):
            sj[lo + t] = order[t]
            sx[lo + t] = wgx[order[t]]
    cap = wi.size
    nwp = 0
    cand = np.empty(nwall + 1, np.int64)
    for i in range(n_own):
        ri = G[i, R] + rw + skin
        nc = 0
        for side in range(wstart.size - 1):
            dy = C[i, YREF] - Wst[side, WYREF]
            if abs(dy) >= ri:
                continue
            lo = wstart[side]
            hi = wstart[side + 1]
            if hi == lo:
                continue
            # base-x window [u - ri, u + ri] around the grain's position in wall coordinates
            u = C[i, XREF] - Wst[side, WOFFREF]
            u -= L * np.floor(u / L)
            for shift in (-L, 0.0, L):
                a = _lower_bound(sx, lo, hi, u + shift - ri)
                b = _lower_bound(sx, a, hi, u + shift + ri)
                for t in range(a, b):
                    j = sj[t]
                    dx = C[i, XREF] - (wgx[j] + Wst[side, WOFFREF])
                    dx -= L * np.rint(dx / L)
                    if dx * dx + dy * dy < ri * ri:
                        dup = False
                        for f in range(nc):
                            if cand[f] == j:
                                dup = True
                        if dup:
                            continue
                        f = nc
                        while f > 0 and wids[cand[f - 1]] > wids[j]:
                            cand[f] = cand[f - 1]
                            f -= 1
                        cand[f] = j
                        nc += 1
        for a in range(nc):
            if nwp < cap:
                wi[nwp] = i
                wk[nwp] = cand[a]
            nwp += 1
    return nwp


@njit(cache=True)
def nonzero_history(ids, pa, pb, S, wi, wk, WS, wids):
    """(canonical pair key, s) of every contact that carries a shear displacement."""
    n = 0
    for k in range(pa.size):
        if S[k] != 0.0:
            n += 1
    for k in range(wi.size):
        if WS[k] != 0.0:
            n += 1
    keys = np.empty(n, np.int64)
    s = np.empty(n)
    n = 0
    for k in range(pa.size):
        if S[k] != 0.0:
            a = ids[pa[k]]
            b = ids[pb[k]]
            keys[n] = min(a, b) * KEY_SHIFT + max(a, b)
            s[n] = S[k]
            n += 1
    for k in range(wi.size):
        if WS[k] != 0.0:
            a = ids[wi[k]]
            b = wids[wk[k]]
            keys[n] = min(a, b) * KEY_SHIFT + max(a, b)
            s[n] = WS[k]
            n += 1
    return keys, s


@njit(cache=True)
def histories_to(dest, r, pa, pb, S, wi, WS):
    """Mask over the keys of ``nonzero_history`` (same lists, same order: nonzero pairs in
    list order, then nonzero wall contacts) of the histories that touch a grain whose
    row has ``dest`` r: those that go with the grains migrating to rank r. ``dest``: the
    destination rank of every row (-1 for rows that stay or are ghosts)."""
    n = 0
    for k in range(pa.size):
        if S[k] != 0.0:
            n += 1
    for k in range(wi.size):
        if WS[k] != 0.0:
            n += 1
    out = np.zeros(n, np.bool_)
    n = 0
    for k in range(pa.size):
        if S[k] != 0.0:
            out[n] = dest[pa[k]] == r or dest[pb[k]] == r
            n += 1
    for k in range(wi.size):
        if WS[k] != 0.0:
            out[n] = dest[wi[k]] == r
            n += 1
    return out


@njit(cache=True)
def fill_holes(A, stay_mask, n):
    """Compact rows [0, n) of A onto the rows whose mask is set, moving rows from the
    end into the holes (the storage order is free: no bit depends on it). Returns the
    new row count; the same calls on several arrays move the same rows."""
    lo = 0
    hi = n - 1
    while True:
        while lo <= hi and stay_mask[lo]:
            lo += 1
        while hi >= lo and not stay_mask[hi]:
            hi -= 1
        if lo >= hi:
            break
        for c in range(A.shape[1]):
            A[lo, c] = A[hi, c]
        lo += 1
        hi -= 1
    return lo


@njit(cache=True, inline="always")
def _slot(key, mask):
    # Fibonacci hashing of the 64-bit key
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    return np.int64((h >> np.uint64(20)) & np.uint64(mask))


@njit(cache=True, inline="always")
def _pair_slot(key, mask):
    # by the lower id first: a grain's few histories share a cache line, and the lookups,
    # made in the list's spatial order, touch the table where neighbours' ids fall
    # (ids are spatially correlated in generated and LAMMPS-made states) instead of at
    # random; linear probing absorbs the clustering (load <= 1/2)
    a = key >> 31
    return np.int64(((a << 2) + (key & 3)) & mask)


@njit(cache=True)
def history_table(keys, s):
    """Open-addressing hash table of (key, s); a repeated key (the two grains' copies of
    one history, equal) is stored once. Returns (tkeys, ts)."""
    cap = 16
    while cap < 2 * keys.size:
        cap *= 2
    mask = cap - 1
    tk = np.full(cap, -1, np.int64)
    ts = np.zeros(cap)
    for n in range(keys.size):
        h = _pair_slot(keys[n], mask)
        while tk[h] != -1 and tk[h] != keys[n]:
            h = (h + 1) & mask
        tk[h] = keys[n]
        ts[h] = s[n]
    return tk, ts


@njit(cache=True)
def lookup_history(ids_a, ids_b, tk, ts, out, found):
    """out[k] = s of the pair (ids_a[k], ids_b[k]) in the table, 0 if absent; marks the
    table slots found. Returns the number found."""
    mask = tk.size - 1
    nfound = 0
    for k in range(ids_a.size):
        a = ids_a[k]
        b = ids_b[k]
        key = min(a, b) * KEY_SHIFT + max(a, b)
        h = _pair_slot(key, mask)
        v = 0.0
        while tk[h] != -1:
            if tk[h] == key:
                v = ts[h]
                nfound += 1
                found[h] = True
                break
            h = (h + 1) & mask
        out[k] = v
    return nfound


@njit(cache=True)
def id_set(ids):
    """Open-addressing hash set of non-negative ids."""
    cap = 16
    while cap < 2 * ids.size:
        cap *= 2
    t = np.full(cap, -1, np.int64)
    mask = cap - 1
    for v in ids:
        h = _slot(v, mask)
        while t[h] != -1 and t[h] != v:
            h = (h + 1) & mask
        t[h] = v
    return t


@njit(cache=True, inline="always")
def _in_set(t, v):
    mask = t.size - 1
    h = _slot(v, mask)
    while t[h] != -1:
        if t[h] == v:
            return True
        h = (h + 1) & mask
    return False


@njit(cache=True)
def keys_touching(keys, t):
    """Mask of the pair keys with at least one id in the id set t."""
    out = np.zeros(keys.size, np.bool_)
    for k in range(keys.size):
        lo = keys[k] // KEY_SHIFT
        hi = keys[k] - lo * KEY_SHIFT
        out[k] = _in_set(t, lo) or _in_set(t, hi)
    return out


@njit(cache=True)
def lost_histories(tk, found, t):
    """Table entries never found again although they involve an id of the set t."""
    n = 0
    for h in range(tk.size):
        key = tk[h]
        if key != -1 and not found[h]:
            lo = key // KEY_SHIFT
            if _in_set(t, lo) or _in_set(t, key - lo * KEY_SHIFT):
                n += 1
    return n


@njit(cache=True)
def permute_rows(A, perm):
    """A[:n] = A[perm] for n = perm.size. Between two builds few grains change places in
    the order, so only the rows that move are copied (through a buffer)."""
    n = perm.size
    moved = 0
    for i in range(n):
        if perm[i] != i:
            moved += 1
    if moved == 0:
        return
    buf = np.empty((moved, A.shape[1]))
    k = 0
    for i in range(n):
        if perm[i] != i:
            for c in range(A.shape[1]):
                buf[k, c] = A[perm[i], c]
            k += 1
    k = 0
    for i in range(n):
        if perm[i] != i:
            for c in range(A.shape[1]):
                A[i, c] = buf[k, c]
            k += 1


@njit(cache=True)
def max_jump2(G, C, n, L):
    """Largest squared displacement of grains [0, n) since the last build (minimum image
    across the seam)."""
    m = 0.0
    for i in range(n):
        dx = G[i, X] - C[i, XREF]
        dx -= L * np.rint(dx / L)
        dy = G[i, 1] - C[i, YREF]
        d2 = dx * dx + dy * dy
        if d2 > m:
            m = d2
    return m


@njit(cache=True)
def pack_rows(A, idx, ncol, buf):
    """buf[k] = A[idx[k], :ncol] (ghost data for a neighbour)."""
    for k in range(idx.size):
        for c in range(ncol):
            buf[k, c] = A[idx[k], c]


@njit(cache=True)
def unpack_rows(A, start, ncol, buf):
    for k in range(buf.shape[0]):
        for c in range(ncol):
            A[start + k, c] = buf[k, c]
