"""Cell lists, Verlet pair lists with a skin, per-grain gather lists, spatial sorting and
the carrying of shear history across rebuilds by partner id.

A rebuild never changes a trajectory: positions are wrapped every step, pair forces
depend only on geometry and on the history found by id, and each grain sums its pair
forces in partner-id order, so the list only decides which zeros are added.
"""
import numpy as np
from numba import njit

from .layout import X, Y, R, PS, WY, WOFF

KEY_SHIFT = np.int64(1) << np.int64(31)


@njit(cache=True, inline="always")
def _seam(dx, L):
    if dx > 0.5 * L:
        return dx - L
    if dx < -0.5 * L:
        return dx + L
    return dx


@njit(cache=True)
def _cell_grid(G, n_tot, L, xo, width, periodic, cs):
    """Counting sort of grains [0, n_tot) into square-ish cells of side >= cs over the
    x range [xo, xo + width) (periodic when it is the whole box) and the y range present."""
    ymin = np.inf
    ymax = -np.inf
    for i in range(n_tot):
        y = G[Y, i]
        if y < ymin:
            ymin = y
        if y > ymax:
            ymax = y
    if n_tot == 0:
        ymin = 0.0
        ymax = 0.0
    ncx = max(1, int(width / cs))
    ncy = max(1, int((ymax - ymin) / cs) + 1)
    cwx = width / ncx
    cell = np.empty(n_tot, np.int64)
    for i in range(n_tot):
        u = G[X, i] - xo
        if not periodic:
            u -= L * np.floor(u / L)
        cx = int(u / cwx)
        if cx < 0:
            cx = 0
        if cx >= ncx:
            cx = ncx - 1
        cy = int((G[Y, i] - ymin) / cs)
        if cy >= ncy:
            cy = ncy - 1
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


@njit(cache=True)
def spatial_order(G, n, L, xo, width, periodic, cs):
    """Permutation that sorts grains [0, n) by cell (rows of cells), for memory locality."""
    ncx, ncy, cell, start, items = _cell_grid(G, n, L, xo, width, periodic, cs)
    return items


@njit(cache=True)
def _x_offsets(ncx, periodic):
    if periodic and ncx == 1:
        return np.array([0])
    if periodic and ncx == 2:
        return np.array([0, 1])
    return np.array([-1, 0, 1])


@njit(cache=True)
def search_cell_size(G, n_tot, skin):
    rmax = 0.0
    for i in range(n_tot):
        if G[R, i] > rmax:
            rmax = G[R, i]
    return 2.0 * rmax + skin


def find_pairs(G, ids, n_own, n_tot, L, skin, xo, width, periodic):
    """Half pair list of grains closer than R_i + R_j + skin, each pair once, oriented
    with the lower global id first; pairs of two ghosts are left to their owners.
    Returns (pa, pb) as int64 arrays, in cell order."""
    cap = 4 * n_tot + 16
    while True:
        pa = np.empty(cap, np.int64)
        pb = np.empty(cap, np.int64)
        n = _find_pairs(G, ids, n_own, n_tot, L, skin, xo, width, periodic, pa, pb)
        if n <= cap:
            return pa[:n], pb[:n]
        cap = n


@njit(cache=True)
def _find_pairs(G, ids, n_own, n_tot, L, skin, xo, width, periodic, pa, pb):
    # fills pa, pb up to their size and returns the number of pairs (which may exceed
    # it: the caller retries); arrays are never reallocated inside the loop, which
    # would cost reference counting on every candidate
    cs = search_cell_size(G, n_tot, skin)
    ncx, ncy, cell, start, items = _cell_grid(G, n_tot, L, xo, width, periodic, cs)
    offs = _x_offsets(ncx, periodic)
    # candidates are scanned in cell order from contiguous copies
    sx = np.empty(n_tot)
    sy = np.empty(n_tot)
    sr = np.empty(n_tot)
    for p in range(n_tot):
        i = items[p]
        sx[p] = G[X, i]
        sy[p] = G[Y, i]
        sr[p] = G[R, i]
    cap = pa.size
    npair = 0
    for p in range(n_tot):
        i = items[p]
        ci = cell[i]
        cy = ci // ncx
        cx = ci - cy * ncx
        xi = sx[p]
        yi = sy[p]
        ri = sr[p] + skin
        ghost_i = i >= n_own
        for dcy in range(-1, 2):
            ny = cy + dcy
            if ny < 0 or ny >= ncy:
                continue
            for dcx in offs:
                nx = cx + dcx
                if periodic:
                    nx = nx % ncx
                elif nx < 0 or nx >= ncx:
                    continue
                c = ny * ncx + nx
                q0 = start[c]
                if q0 <= p:
                    q0 = p + 1
                for q in range(q0, start[c + 1]):
                    dx = _seam(xi - sx[q], L)
                    dy = yi - sy[q]
                    rc = ri + sr[q]
                    if dx * dx + dy * dy < rc * rc:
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


@njit(cache=True)
def gather_lists(ids, n_own, pa, pb):
    """Per owned grain, its pairs sorted by partner id, with the sign of the pair force
    on it (+1 as the pair's first grain, -1 as its second). CSR: (offsets, pair, sign)."""
    npair = pa.size
    off = np.zeros(n_own + 1, np.int64)
    for k in range(npair):
        if pa[k] < n_own:
            off[pa[k] + 1] += 1
        if pb[k] < n_own:
            off[pb[k] + 1] += 1
    for i in range(n_own):
        off[i + 1] += off[i]
    fill = off[:-1].copy()
    pair = np.empty(off[n_own], np.int64)
    sign = np.empty(off[n_own], np.float64)
    partner = np.empty(off[n_own], np.int64)
    for k in range(npair):
        a = pa[k]
        b = pb[k]
        if a < n_own:
            e = fill[a]
            pair[e] = k
            sign[e] = 1.0
            partner[e] = ids[b]
            fill[a] += 1
        if b < n_own:
            e = fill[b]
            pair[e] = k
            sign[e] = -1.0
            partner[e] = ids[a]
            fill[b] += 1
    for i in range(n_own):
        # insertion sort of a short segment by partner id
        for e in range(off[i] + 1, off[i + 1]):
            pk = pair[e]
            ps = sign[e]
            pp = partner[e]
            f = e - 1
            while f >= off[i] and partner[f] > pp:
                pair[f + 1] = pair[f]
                sign[f + 1] = sign[f]
                partner[f + 1] = partner[f]
                f -= 1
            pair[f + 1] = pk
            sign[f + 1] = ps
            partner[f + 1] = pp
    return off, pair, sign


@njit(cache=True)
def find_wall_pairs(G, n_own, wgx, wstart, wids, Wst, L, rw, skin):
    """Candidate contacts of owned grains with wall grains, grouped by grain in memory
    order and sorted by wall id within a grain; wall grains of side s are
    [wstart[s], wstart[s+1]). Returns (wi, wk, offsets)."""
    nwall = wgx.size
    off = np.zeros(n_own + 1, np.int64)
    wi = np.empty(max(16, 2 * nwall), np.int64)
    wk = np.empty(wi.size, np.int64)
    nwp = 0
    cand = np.empty(nwall, np.int64)
    for i in range(n_own):
        ri = G[R, i] + rw + skin
        nc = 0
        for side in range(wstart.size - 1):
            dy = G[Y, i] - Wst[side, WY]
            if abs(dy) >= ri:
                continue
            for j in range(wstart[side], wstart[side + 1]):
                dx = G[X, i] - (wgx[j] + Wst[side, WOFF])
                dx -= L * np.rint(dx / L)
                if dx * dx + dy * dy < ri * ri:
                    cand[nc] = j
                    nc += 1
        for a in range(1, nc):
            v = cand[a]
            f = a - 1
            while f >= 0 and wids[cand[f]] > wids[v]:
                cand[f + 1] = cand[f]
                f -= 1
            cand[f + 1] = v
        if nwp + nc > wi.size:
            wi2 = np.empty(2 * wi.size + nc, np.int64)
            wk2 = np.empty(wi2.size, np.int64)
            wi2[:nwp] = wi[:nwp]
            wk2[:nwp] = wk[:nwp]
            wi = wi2
            wk = wk2
        for a in range(nc):
            wi[nwp] = i
            wk[nwp] = cand[a]
            nwp += 1
        off[i + 1] = nwp
    return wi[:nwp].copy(), wk[:nwp].copy(), off


@njit(cache=True)
def pair_keys(ida, idb):
    lo = np.minimum(ida, idb)
    hi = np.maximum(ida, idb)
    return lo * KEY_SHIFT + hi


@njit(cache=True)
def nonzero_history(ids, pa, pb, P, wi, wk, WP, wids):
    """(canonical pair key, s) of every contact that carries a shear displacement."""
    n = 0
    for k in range(pa.size):
        if P[PS, k] != 0.0:
            n += 1
    for k in range(wi.size):
        if WP[PS, k] != 0.0:
            n += 1
    keys = np.empty(n, np.int64)
    s = np.empty(n)
    n = 0
    for k in range(pa.size):
        if P[PS, k] != 0.0:
            a = ids[pa[k]]
            b = ids[pb[k]]
            keys[n] = min(a, b) * KEY_SHIFT + max(a, b)
            s[n] = P[PS, k]
            n += 1
    for k in range(wi.size):
        if WP[PS, k] != 0.0:
            a = ids[wi[k]]
            b = wids[wk[k]]
            keys[n] = min(a, b) * KEY_SHIFT + max(a, b)
            s[n] = WP[PS, k]
            n += 1
    return keys, s


@njit(cache=True, inline="always")
def _slot(key, mask):
    # Fibonacci hashing of the 64-bit key
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    return np.int64((h >> np.uint64(20)) & np.uint64(mask))


@njit(cache=True)
def history_table(keys, s):
    """Open-addressing hash table of (key, s); keys are unique. Returns (tkeys, ts)."""
    cap = 16
    while cap < 2 * keys.size:
        cap *= 2
    mask = cap - 1
    tk = np.full(cap, -1, np.int64)
    ts = np.zeros(cap)
    for n in range(keys.size):
        h = _slot(keys[n], mask)
        while tk[h] != -1 and tk[h] != keys[n]:
            h = (h + 1) & mask
        tk[h] = keys[n]
        ts[h] = s[n]
    return tk, ts


@njit(cache=True)
def lookup_history(ids_a, ids_b, tk, ts, out):
    """out[k] = s of the pair (ids_a[k], ids_b[k]) in the table, 0 if absent.
    Returns the number found."""
    mask = tk.size - 1
    found = 0
    for k in range(ids_a.size):
        a = ids_a[k]
        b = ids_b[k]
        key = min(a, b) * KEY_SHIFT + max(a, b)
        h = _slot(key, mask)
        v = 0.0
        while tk[h] != -1:
            if tk[h] == key:
                v = ts[h]
                found += 1
                break
            h = (h + 1) & mask
        out[k] = v
    return found
