"""Verlet pair lists with a skin, in a global order, and the carrying of shear history
across rebuilds by partner id.

The pair list is built from the positions at the build (``XREF``, ``YREF``) and comes
out in one global order that does not depend on the decomposition: grains are ordered
by the key of ``order_keys`` (row of a fixed global grid of cells, column, id); each
pair belongs to the run of its grain earlier in that order, the runs follow the order,
and each run lists its partners in the order too. The search visits grains and cells
in key order, so the list comes out ordered and is never sorted as a whole. Each pair
is stored lower id first (the orientation of its forces and shear history). Summing
pair forces in list order therefore adds each grain's contributions in the same
sequence on any number of ranks. Because the list is a function of the reference
positions only, a restart rebuilds exactly the list the interrupted run was using.
"""
import os

import numpy as np
from numba import njit

from .contact import seam

from .layout import X, Y, R, XREF, YREF, WYREF, WOFFREF, P_L, P_Y0

KEY_SHIFT = np.int64(1) << np.int64(31)

# the two-level list: the master list's skin is this many times the working list's
# (docs/BENCHMARKS.md, session 14: 0.6 at the skin 0.2 of the bench states; 0.5 gave
# nothing at 10^6 grains, 0.7 the same as 0.6)
MASTER_SKIN_FACTOR = 3.0
# ... and it is the default for systems of at least this many grains (docs/BENCHMARKS.md,
# session 15: at 576 grains a master search costs more than the working builds it saves;
# at 10^4 frictional even and frictionless 6-15% faster, at 10^5 and 10^6 the rebuild a
# fifth cheaper) in boxes at least this many master cutoffs wide (a strip's halo grows by
# the skins' difference: such a box still allows as many ranks as this)
MASTER_MIN_GRAINS = 10000
MASTER_MIN_CUTOFFS = 16


def master_skin_for(skin, n_grains, length, rmax):
    """The skin of the master list of a two-level neighbour list for a system of
    ``n_grains`` grains of largest radius ``rmax`` in a box ``length`` wide, or None for
    a single list. A property of the system alone, never of the rank count (it decides
    the pair order, hence every bit). The environment's ``MPIGRAN_MASTER_SKIN`` decides:
    "auto" (or unset) for the rule above, "on" for ``MASTER_SKIN_FACTOR`` x ``skin``
    whatever the size, "off", or a skin. Raises ValueError for anything else."""
    v = os.environ.get("MPIGRAN_MASTER_SKIN", "").strip().lower() or "auto"
    m = MASTER_SKIN_FACTOR * skin
    if v == "auto":
        big = n_grains >= MASTER_MIN_GRAINS and length >= MASTER_MIN_CUTOFFS * (2.0 * rmax + m)
        return m if big else None
    if v == "off":
        return None
    if v != "on":
        try:
            m = float(v)
        except ValueError:
            raise ValueError(f"expected auto, on, off or a master skin (a number), not "
                             f"{v!r}") from None
    return m if m > skin else None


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
        cx = min(max(int(C[i, XREF] / cw), 0), ncx - 1)
        cy = min(max(int(np.floor((C[i, YREF] - prm[P_Y0]) / cw)), 0), 65535)
        z = np.int64(cy) * ncx + cx
        key[i] = z * KEY_SHIFT + ids[i]
    return key


@njit(cache=True)
def _key_cells(C, ids, n_tot, L, y0, xo, periodic):
    """The grains [0, n_tot) counted into the cells of ``order_keys``'s global grid, each
    cell's grains by id, so that the sorted rows run through each cell in key order.
    The rank's cells are addressed by row and local column: global column minus the
    column of ``xo`` (modulo the columns), so a strip that straddles the seam keeps its
    columns adjacent; a periodic search (the whole box) uses the global columns.
    Returns (ncx, cw, cx0, ncl, row0, nrow, start, items): the global column count and
    width, the first local column's global column, the local column count, the first
    row and the row count, the cells' offsets into ``items``, and the rows sorted."""
    ncx = min(max(1, int(L)), 65535)
    cw = L / ncx
    cx0 = 0
    if not periodic:
        cx0 = min(int((xo - L * np.floor(xo / L)) / cw), ncx - 1)
    lcol = np.empty(n_tot, np.int64)
    row = np.empty(n_tot, np.int64)
    ncl = 1
    row0 = 65535
    row1 = 0
    for i in range(n_tot):
        lc = min(max(int(C[i, XREF] / cw), 0), ncx - 1) - cx0
        if lc < 0:
            lc += ncx
        lcol[i] = lc
        ncl = max(ncl, lc + 1)
        cy = min(max(int(np.floor((C[i, YREF] - y0) / cw)), 0), 65535)
        row[i] = cy
        row0 = min(row0, cy)
        row1 = max(row1, cy)
    if periodic:
        ncl = ncx
    if n_tot == 0:
        row0 = 0
        row1 = 0
    nrow = row1 - row0 + 1
    ncell = nrow * ncl
    start = np.zeros(ncell + 1, np.int64)
    cell = np.empty(n_tot, np.int64)
    for i in range(n_tot):
        c = (row[i] - row0) * ncl + lcol[i]
        cell[i] = c
        start[c + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    items = np.empty(n_tot, np.int64)
    for i in range(n_tot):
        c = cell[i]
        items[fill[c]] = i
        fill[c] += 1
    for c in range(ncell):
        # insertion sort of a cell's few grains by id
        for e in range(start[c] + 1, start[c + 1]):
            v = items[e]
            f = e - 1
            while f >= start[c] and ids[items[f]] > ids[v]:
                items[f + 1] = items[f]
                f -= 1
            items[f + 1] = v
    return ncx, cw, cx0, ncl, row0, nrow, start, items


@njit(cache=True, inline="always")
def _piece(k, clo, chi, ncl, periodic):
    """Piece k (0, 1, 2) of the window of local columns [clo, chi] as consecutive columns
    (a, b), empty when b < a: a periodic window wraps at most once on either side, or
    covers the row once; a strip's is clipped to its columns."""
    if not periodic:
        if k > 0:
            return 0, -1
        return max(clo, 0), min(chi, ncl - 1)
    if chi - clo + 1 >= ncl:
        if k > 0:
            return 0, -1
        return 0, ncl - 1
    if k == 0:
        return max(clo, 0), min(chi, ncl - 1)
    if k == 1:
        if clo >= 0:
            return 0, -1
        return clo + ncl, ncl - 1
    if chi < ncl:
        return 0, -1
    return 0, chi - ncl


@njit(cache=True, inline="always")
def _window(xi, yi, cut, cw, ncx, cx0, y0):
    """The cells a grain at (xi, yi) with cutoff ``cut`` reaches: its global column gcp,
    its local column lcp, the local columns [clo, chi] (unclipped), and its row ry
    (clamped as ``order_keys`` clamps)."""
    gcp = min(max(int(xi / cw), 0), ncx - 1)
    lcp = gcp - cx0
    if lcp < 0:
        lcp += ncx
    clo = lcp - (gcp - int(np.floor((xi - cut) / cw)))
    chi = lcp + (int(np.floor((xi + cut) / cw)) - gcp)
    ry = min(max(int(np.floor((yi - y0) / cw)), 0), 65535)
    return gcp, lcp, clo, chi, ry


@njit(cache=True)
def _large_pairs(sx, sy, sr, big, ghost, korder, start, ncx, cw, cx0, ncl, row0, nrow,
                 L, y0, skin, rmax, periodic, tiny):
    """The pairs with a large grain, each found from its large grain (of two large ones,
    from the earlier in key order) in the whole square within R_i + R_max + skin, and
    kept by their earlier grain in key order: (offsets per sorted row, partners)."""
    n = sx.size
    nbig = 0
    for p in range(n):
        if big[p]:
            nbig += 1
    cap = 16 * nbig + 16
    while True:
        first = np.empty(cap, np.int64)
        second = np.empty(cap, np.int64)
        m = 0
        for p in range(n):
            if not big[p]:
                continue
            xi = sx[p]
            yi = sy[p]
            if not (xi - xi == 0.0 and yi - yi == 0.0):
                continue  # a non-finite grain has no partner (the run stops on it)
            ri = sr[p] - skin
            cut = ri + rmax + skin + tiny
            gcp, lcp, clo, chi, ry = _window(xi, yi, cut, cw, ncx, cx0, y0)
            rb = max(min(int(np.floor((yi - y0 - cut) / cw)), ry), row0)
            rt = min(max(int(np.floor((yi - y0 + cut) / cw)), ry), row0 + nrow - 1)
            for yy in range(rb, rt + 1):
                base = (yy - row0) * ncl
                for k in range(3):
                    a, b = _piece(k, clo, chi, ncl, periodic)
                    if b < a:
                        continue
                    for q in range(start[base + a], start[base + b + 1]):
                        if q == p or (big[q] and korder[q] < korder[p]):
                            continue
                        if ghost[p] and ghost[q]:
                            continue
                        dx = seam(xi - sx[q], L)
                        dy = yi - sy[q]
                        rc = ri + sr[q]
                        if dx * dx + dy * dy < rc * rc:
                            if m < cap:
                                if korder[p] < korder[q]:
                                    first[m] = p
                                    second[m] = q
                                else:
                                    first[m] = q
                                    second[m] = p
                            m += 1
        if m <= cap:
            break
        cap = m
    off = np.zeros(n + 1, np.int64)
    for t in range(m):
        off[first[t] + 1] += 1
    for p in range(n):
        off[p + 1] += off[p]
    fill = off[:-1].copy()
    part = np.empty(m, np.int64)
    for t in range(m):
        part[fill[first[t]]] = second[t]
        fill[first[t]] += 1
    return off, part


@njit(cache=True)
def _scan_keyed(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit, pa, pb,
                rstart, rend):
    """Each close pair once, in the global order, found by its grain earlier in the key
    order. Grains are taken in key order (``order_keys``: row of cells, column, id); a
    small grain (radius at most ``rsplit``) tests, in its own row, the grains after it
    in its cell and the cells of later columns, and every cell of the rows above, within
    its own cutoff R_i + R_max(small) + skin; pairs with a large grain come from
    ``_large_pairs``. A grain's partners come out in key order (the cells are visited in
    it), merged with its large partners when it has any. Pairs are stored lower id
    first; grain i's run is [rstart[i], rend[i]). Fills pa, pb up to their size and
    returns the number of pairs (the caller retries if it is larger)."""
    L = prm[P_L]
    y0 = prm[P_Y0]
    rmax = 0.0
    for i in range(n_tot):
        rmax = max(rmax, G[i, R])
    rsplit = min(rsplit, rmax)
    if not periodic and width + 3.0 * (L / min(max(1, int(L)), 65535)) >= L:
        # a strip whose halos nearly close the ring: its first and last local columns
        # would be one global column, whose grains are neighbours of both ends; the
        # global columns, periodic, hold the same grains without that ambiguity
        periodic = True
    ncx, cw, cx0, ncl, row0, nrow, start, items = _key_cells(C, ids, n_tot, L, y0, xo,
                                                             periodic)
    # the local column where the global columns wrap to 0 (a strip over the seam)
    wsplit = ncl
    if cx0 > 0 and ncx - cx0 < ncl:
        wsplit = ncx - cx0
    sx = np.empty(n_tot)
    sy = np.empty(n_tot)
    sr = np.empty(n_tot)
    big = np.empty(n_tot, np.bool_)
    ghost = np.empty(n_tot, np.bool_)
    for p in range(n_tot):
        i = items[p]
        sx[p] = C[i, XREF]
        sy[p] = C[i, YREF]
        sr[p] = G[i, R] + skin
        big[p] = G[i, R] > rsplit
        ghost[p] = i >= n_own
    # key order of the sorted rows: each row from the local column of global column 0
    korder = np.empty(n_tot, np.int64)
    seq = np.empty(n_tot, np.int64)
    o = 0
    for rr in range(nrow):
        for part in range(2):
            a = wsplit if part == 0 else 0
            b = ncl if part == 0 else wsplit
            for p in range(start[rr * ncl + a], start[rr * ncl + b]):
                korder[p] = o
                seq[o] = p
                o += 1
    # a margin far above rounding and far below a grain: the window of a grain must
    # hold every cell a partner within the cutoff can sit in
    tiny = 1e-9 * (cw + L * 1e-6)
    eoff, epart = _large_pairs(sx, sy, sr, big, ghost, korder, start, ncx, cw, cx0, ncl,
                               row0, nrow, L, y0, skin, rmax, periodic, tiny)
    cap = pa.size
    hits = np.empty(n_tot + 1, np.int64)
    npair = 0
    for o in range(n_tot):
        p = seq[o]
        nh = 0
        ordered = True
        if not big[p] and sx[p] - sx[p] == 0.0 and sy[p] - sy[p] == 0.0:
            xi = sx[p]
            yi = sy[p]
            ri = sr[p] - skin
            cut = ri + rsplit + skin + tiny
            gcp, lcp, clo, chi, ry = _window(xi, yi, cut, cw, ncx, cx0, y0)
            if not periodic:
                clo = max(clo, 0)
                chi = min(chi, ncl - 1)
            rt = min(max(int(np.floor((yi - y0 + cut) / cw)), ry), row0 + nrow - 1)
            if clo >= 0 and chi < ncl and (chi < wsplit or clo >= wsplit):
                # no column wraps in the window: one run a row, in the grain's own row
                # the grains after it in its cell and the cells to its right; candidates
                # branch-free into a buffer (whether one is close is unpredictable),
                # unsigned indices (no wraparound)
                for yy in range(ry, rt + 1):
                    base = (yy - row0) * ncl
                    q0 = np.uint64(p + 1) if yy == ry else np.uint64(start[base + clo])
                    for qq in range(q0, np.uint64(start[base + chi + 1])):
                        q = np.uint64(qq)
                        dx = seam(xi - sx[q], L)
                        dy = yi - sy[q]
                        rc = ri + sr[q]
                        hits[nh] = q
                        nh += dx * dx + dy * dy < rc * rc
            else:
                # the window wraps: in the grain's own row, only cells of later global
                # columns (the global column is the local one plus cx0, minus ncx from
                # wsplit on), then its own cell after it
                ordered = False
                for yy in range(ry, rt + 1):
                    same = yy == ry
                    base = (yy - row0) * ncl
                    for k in range(3):
                        a, b = _piece(k, clo, chi, ncl, periodic)
                        for sub in range(2):
                            ra = a
                            rb = b
                            if same:
                                if sub == 0:
                                    rb = min(b, wsplit - 1)
                                    ra = max(a, gcp - cx0 + 1)
                                else:
                                    ra = max(max(a, wsplit), gcp - cx0 + ncx + 1)
                            elif sub == 1:
                                break
                            if rb < ra:
                                continue
                            for q in range(start[base + ra], start[base + rb + 1]):
                                dx = seam(xi - sx[q], L)
                                dy = yi - sy[q]
                                rc = ri + sr[q]
                                hits[nh] = q
                                nh += dx * dx + dy * dy < rc * rc
                c = (ry - row0) * ncl + lcp
                for q in range(p + 1, start[c + 1]):
                    dx = seam(xi - sx[q], L)
                    dy = yi - sy[q]
                    rc = ri + sr[q]
                    hits[nh] = q
                    nh += dx * dx + dy * dy < rc * rc
            # large partners come from _large_pairs; pairs of two ghosts are their
            # owners'
            m = 0
            gp = ghost[p]
            for t in range(nh):
                q = hits[t]
                if not (big[q] or (gp and ghost[q])):
                    hits[m] = q
                    m += 1
            nh = m
        if eoff[p + 1] > eoff[p]:
            ordered = False
            for t in range(eoff[p], eoff[p + 1]):
                hits[nh] = epart[t]
                nh += 1
        if not ordered:
            # insertion sort of the grain's few partners into key order
            for t in range(1, nh):
                v = hits[t]
                f = t - 1
                while f >= 0 and korder[hits[f]] > korder[v]:
                    hits[f + 1] = hits[f]
                    f -= 1
                hits[f + 1] = v
        i = items[p]
        rstart[i] = npair
        for t in range(nh):
            j = items[hits[t]]
            if npair < cap:
                if ids[i] < ids[j]:
                    pa[npair] = i
                    pb[npair] = j
                else:
                    pa[npair] = j
                    pb[npair] = i
            npair += 1
        rend[i] = npair
    return npair


def find_pairs(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit=np.inf):
    """Half pair list of grains whose reference positions are closer than
    R_i + R_j + skin, each pair stored lower id first, in the global order (module
    docstring); pairs of two ghosts are left to their owners. ``xo``, ``width``: the x
    range searched (a strip with its halos, or the whole box when ``periodic``).
    ``rsplit``: grains larger than this are searched separately (``split_radius``).
    Returns (pa, pb, runs): int64 rows, and (rstart, rend): the pairs of grain i's run
    (those whose earlier grain in the key order it is) are [rstart[i], rend[i])."""
    cap = 4 * n_tot + 16
    rstart = np.empty(n_tot, np.int64)
    rend = np.empty(n_tot, np.int64)
    while True:
        pa = np.empty(cap, np.int64)
        pb = np.empty(cap, np.int64)
        n = _scan_keyed(G, C, ids, n_own, n_tot, prm, skin, xo, width, periodic, rsplit, pa,
                        pb, rstart, rend)
        if n <= cap:
            return pa[:n], pb[:n], (rstart, rend)
        cap = n


def split_radius(radii, skin):
    """The radius above which grains are searched as 'large' (LAMMPS's neighbor multi, in
    two classes). Cells sized by the largest grain of a broad distribution (the bench
    states' Gaussian tail reaches 3.2 R̄) hold ten grains and most candidates are far
    apart; windows sized for all but the largest 1%, with each large grain scanning the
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
def carry_pair_history(oldrow, newrow, n_own, ostart, oend, opa, opb, oS, nstart, nend,
                       pa, pb, S):
    """S[k] = the shear displacement the old list (opa, opb, oS, grain o's run at
    [ostart[o], oend[o])) held for the pair (pa[k], pb[k]), 0 if none. The rows may have
    changed between the lists (migration, reordering): ``oldrow`` gives each new row's
    old row and ``newrow`` each old row's new one (-1 where the grain was, or is, not
    here). Grain by grain, its new run is walked beside its old one, usually the same
    pairs in the same order; a pair not next in the old run is looked for in the whole
    run, then (the two grains' key order has turned since) in its partner's. No hash
    table. Empty maps: the rows did not change. Returns the number of nonzero old
    entries with a grain now among the first ``n_own`` rows (owned) that were not found
    again."""
    if oldrow.size == 0:
        return _carry_pairs(oldrow, newrow, n_own, ostart, oend, opa, opb, oS, nstart,
                            nend, pa, pb, S, True)
    return _carry_pairs(oldrow, newrow, n_own, ostart, oend, opa, opb, oS, nstart, nend,
                        pa, pb, S, False)


@njit(cache=True, inline="always")
def _carry_pairs(oldrow, newrow, n_own, ostart, oend, opa, opb, oS, nstart, nend, pa, pb,
                 S, same):
    need = 0
    for e in range(oS.size):
        if oS[e] != 0.0:
            if same:
                need += 1
                continue
            a = newrow[opa[e]]
            b = newrow[opb[e]]
            if (a >= 0 and a < n_own) or (b >= 0 and b < n_own):
                need += 1
    found = 0
    for r in range(nstart.size):
        o = r if same else oldrow[r]
        if o < 0:
            continue  # a grain new here: no pair of its was listed here
        e = ostart[o]
        e1 = oend[o]
        for k in range(nstart[r], nend[r]):
            a = pa[k] if same else oldrow[pa[k]]
            b = pb[k] if same else oldrow[pb[k]]
            if a < 0 or b < 0:
                continue
            v = 0.0
            if e < e1 and opa[e] == a and opb[e] == b:
                v = oS[e]
                e += 1
            else:
                hit = False
                for f in range(ostart[o], e1):
                    if opa[f] == a and opb[f] == b:
                        v = oS[f]
                        hit = True
                        break
                if not hit:
                    q = b if a == o else a
                    for f in range(ostart[q], oend[q]):
                        if opa[f] == a and opb[f] == b:
                            v = oS[f]
                            break
            S[k] = v
            found += v != 0.0
    return need - found


@njit(cache=True)
def carry_wall_history(oldrow, newrow, n_own, owi, owk, oWS, wi, wk, WS):
    """The same for the wall contacts: the old list is in (grain row, wall) order, so
    each old row's wall contacts are one run (empty maps: the same rows). Returns the number of nonzero old entries
    of a grain now owned that were not found again."""
    same = oldrow.size == 0
    n_old = n_own if same else newrow.size
    ostart = np.zeros(n_old, np.int64)
    oend = np.zeros(n_old, np.int64)
    need = 0
    for e in range(owi.size):
        o = owi[e]
        if e == 0 or owi[e - 1] != o:
            ostart[o] = e
        oend[o] = e + 1
        if oWS[e] != 0.0 and (same or (newrow[o] >= 0 and newrow[o] < n_own)):
            need += 1
    found = 0
    for t in range(wi.size):
        o = wi[t] if same else oldrow[wi[t]]
        if o < 0:
            continue
        for e in range(ostart[o], oend[o]):
            if owk[e] == wk[t]:
                WS[t] = oWS[e]
                found += oWS[e] != 0.0
                break
    return need - found


@njit(cache=True)
def row_maps(old_ids, n_old_own, kept, ids, n_tot):
    """(newrow, oldrow): each old row's new row and each new row's old one (-1: not
    here). ``kept[o]`` is the new row of old owned row o that stayed owned (-1 if it
    left); the other grains (arrivals, ghosts, grains that left but are ghosts now) are
    matched by id through a hash of the new rows no kept grain holds."""
    n_old = old_ids.size
    newrow = np.full(n_old, -1, np.int64)
    oldrow = np.full(n_tot, -1, np.int64)
    for o in range(n_old_own):
        r = kept[o]
        if r >= 0:
            newrow[o] = r
            oldrow[r] = o
    m = 0
    for r in range(n_tot):
        if oldrow[r] < 0:
            m += 1
    cap = 16
    while cap < 2 * m:
        cap *= 2
    mask = cap - 1
    tid = np.full(cap, -1, np.int64)
    trow = np.empty(cap, np.int64)
    for r in range(n_tot):
        if oldrow[r] < 0:
            h = _slot(ids[r], mask)
            while tid[h] != -1:
                h = (h + 1) & mask
            tid[h] = ids[r]
            trow[h] = r
    for o in range(n_old):
        if newrow[o] >= 0:
            continue
        v = old_ids[o]
        h = _slot(v, mask)
        while tid[h] != -1:
            if tid[h] == v:
                newrow[o] = trow[h]
                oldrow[trow[h]] = o
                break
            h = (h + 1) & mask
    return newrow, oldrow


@njit(cache=True)
def kept_rows(stay_mask, n):
    """The new row of each of rows [0, n) under ``fill_holes`` with this mask (-1 for
    the rows that leave): the same two pointers, moving nothing."""
    out = np.full(n, -1, np.int64)
    lo = 0
    hi = n - 1
    while True:
        while lo <= hi and stay_mask[lo]:
            out[lo] = lo
            lo += 1
        while hi >= lo and not stay_mask[hi]:
            hi -= 1
        if lo >= hi:
            break
        out[hi] = lo
        lo += 1
        hi -= 1
    return out


@njit(cache=True)
def leaving_histories(ids, wids, dest, r, pa, pb, S, wi, wk, WS):
    """(canonical pair key, s) of the histories that go with the grains migrating to
    rank r: the nonzero entries touching a row whose ``dest`` is r (-1 for rows that
    stay, and for ghosts). One pass over the lists, testing a byte per row (the rows
    marked first: a few hundred of 10^5 leave at a build)."""
    mark = np.zeros(dest.size, np.uint8)
    for i in range(dest.size):
        if dest[i] == r:
            mark[i] = 1
    # at most one entry per listed pair: the pages of the unused tail are never touched
    keys = np.empty(pa.size + wi.size, np.int64)
    s = np.empty(pa.size + wi.size)
    n = 0
    for k in range(pa.size):
        if mark[pa[k]] | mark[pb[k]]:
            if S[k] != 0.0:
                a = ids[pa[k]]
                b = ids[pb[k]]
                keys[n] = min(a, b) * KEY_SHIFT + max(a, b)
                s[n] = S[k]
                n += 1
    for k in range(wi.size):
        if mark[wi[k]] and WS[k] != 0.0:
            a = ids[wi[k]]
            b = wids[wk[k]]
            keys[n] = min(a, b) * KEY_SHIFT + max(a, b)
            s[n] = WS[k]
            n += 1
    return keys[:n].copy(), s[:n].copy()


@njit(cache=True)
def strip_owners(x, edges):
    """The rank whose strip [edges[r], edges[r + 1]) holds each x (reference x of the
    rows, in one pass; ``StripDomain.owner``)."""
    P = edges.size - 1
    n = x.size
    dest = np.empty(n, np.int64)
    for i in range(n):
        xi = x[i]
        lo = 0
        hi = P - 1
        # the last edge index e in [1, P-1] with edges[e] <= x (0 if none), by bisection
        while lo < hi:
            mid = (lo + hi + 1) >> 1
            if edges[mid] <= xi:
                lo = mid
            else:
                hi = mid - 1
        dest[i] = lo
    return dest


@njit(cache=True)
def edge_ghosts(G, C, n, lo, hi, add, rmax, lo_mask, hi_mask, mask_a, mask_b):
    """The rows of the first n (owned) grains within R_i + ``add`` of the strip's low
    edge (flag ``lo_mask``) or high edge (``hi_mask``) at their reference x, as two
    ascending index lists: the rows whose flags meet ``mask_a``, and ``mask_b`` (the two
    neighbour strips; one list when both edges face the same one). A grain's radius is
    read only when it lies within ``rmax`` + ``add`` of an edge (the pass is bound by
    the rows it loads)."""
    na = 0
    nb = 0
    code = np.zeros(n, np.uint8)
    far = rmax + add
    for i in range(n):
        xr = C[i, XREF]
        if xr - lo >= far and hi - xr >= far:
            continue
        reach = G[i, R] + add
        c = 0
        if xr - lo < reach:
            c |= lo_mask
        if hi - xr < reach:
            c |= hi_mask
        code[i] = c
        if c & mask_a:
            na += 1
        if c & mask_b:
            nb += 1
    ia = np.empty(na, np.int64)
    ib = np.empty(nb, np.int64)
    na = 0
    nb = 0
    for i in range(n):
        c = code[i]
        if c & mask_a:
            ia[na] = i
            na += 1
        if c & mask_b:
            ib[nb] = i
            nb += 1
    return ia, ib


@njit(cache=True)
def lookup_new_rows(new, ids_a, ids_b, ra, rb, tk, ts, out, found, walls):
    """``lookup_history`` for the listed pairs (rows ra, rb; ids through ids_a, ids_b)
    with a grain whose row is marked in ``new`` (grains that arrived at this build);
    the others keep their value. ``walls``: rb are walls, only ra is a grain's row.
    Returns the number found."""
    mask = tk.size - 1
    nfound = 0
    for k in range(ra.size):
        if not (new[ra[k]] or (not walls and new[rb[k]])):
            continue
        a = ids_a[ra[k]]
        b = ids_b[rb[k]]
        key = min(a, b) * KEY_SHIFT + max(a, b)
        h = _pair_slot(key, mask)
        while tk[h] != -1:
            if tk[h] == key:
                out[k] = ts[h]
                nfound += 1
                found[h] = True
                break
            h = (h + 1) & mask
    return nfound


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


def find_wall_pairs(G, C, n_own, wgx, wstart, wids, Wst, L, rw, skin, rmax=np.inf):
    """Candidate contacts of owned grains with wall grains (see ``_wall_pairs``).
    ``rmax``: a bound on the grains' radii (a grain farther than rmax + rw + skin from
    both walls is passed over without reading its radius)."""
    cap = 2 * wgx.size + 16
    while True:
        wi = np.empty(cap, np.int64)
        wk = np.empty(cap, np.int64)
        n = _wall_pairs(G, C, n_own, wgx, wstart, wids, Wst, L, rw, skin, rmax, wi, wk)
        if n <= cap:
            return wi[:n], wk[:n]
        cap = n


@njit(cache=True)
def _wall_pairs(G, C, n_own, wgx, wstart, wids, Wst, L, rw, skin, rmax, wi, wk):
    """Candidate contacts of owned grains with wall grains from reference positions,
    grouped by grain in memory order and by wall id within a grain; wall grains of side
    s are [wstart[s], wstart[s+1]). A side's grains are looked up in a window of their
    base x sorted once, so the cost grows with the grains near the walls, not with their
    product with the wall length. Fills wi, wk up to their size and returns the number of
    candidates (the caller retries if it is larger). A grain farther from both walls'
    lines than rmax + rw + skin is skipped on its position alone (the sum is formed as
    each grain's reach is, so the bound is exact): at 10^6 grains the radius read (a
    line of G per grain) was half of this pass's time."""
    nwall = wgx.size
    far = rmax + rw + skin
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
        yi = C[i, YREF]
        near = False
        for side in range(wstart.size - 1):
            near |= abs(yi - Wst[side, WYREF]) < far
        if not near:
            continue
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
def pack_rows_at(A, idx, at, ncol, buf):
    """buf[at[k]] = A[idx[k], :ncol]."""
    for k in range(idx.size):
        for c in range(ncol):
            buf[at[k], c] = A[idx[k], c]


@njit(cache=True)
def ghost_slots(n_own, idx0, idx1, cap):
    """Where each owned row goes in a flat send buffer of two slots of ``cap`` rows
    (``idx0``, ``idx1``: the rows sent to each neighbour, in order): slot[i] = the
    first place of row i, -1 if it is no ghost; a row sent to both neighbours (a strip
    narrower than two halos) has its second place in (rows, places)."""
    slot = np.full(n_own, -1, np.int64)
    nd = 0
    for k in range(idx0.size):
        slot[idx0[k]] = k
    for k in range(idx1.size):
        if slot[idx1[k]] >= 0:
            nd += 1
        else:
            slot[idx1[k]] = cap + k
    rows = np.empty(nd, np.int64)
    at = np.empty(nd, np.int64)
    d = 0
    for k in range(idx1.size):
        if slot[idx1[k]] != cap + k:
            rows[d] = idx1[k]
            at[d] = cap + k
            d += 1
    return slot, rows, at


@njit(cache=True)
def unpack_rows(A, start, ncol, buf):
    for k in range(buf.shape[0]):
        for c in range(ncol):
            A[start + k, c] = buf[k, c]


@njit(cache=True)
def filter_pairs(G, C, mpa, mpb, mstart, mend, skin, L, refs):
    """The working list of a two-level list: the pairs of the master list (mpa, mpb,
    each grain's run [mstart[i], mend[i])) whose reference positions are closer than
    R_i + R_j + ``skin``, in the master's order. ``refs``: read the reference positions
    from C; else from G's positions (a build from the current positions, where they are
    equal: one row a grain read instead of two). Returns (pa, pb, (rstart, rend), mk):
    mk[k] is working pair k's index in the master list."""
    npm = mpa.size
    pos = np.empty(npm + 1, np.int64)
    pa = np.empty(npm, np.int64)
    pb = np.empty(npm, np.int64)
    mk = np.empty(npm, np.int64)
    m = 0
    for k in range(npm):
        a = np.uint64(mpa[k])
        b = np.uint64(mpb[k])
        if refs:
            dx = seam(C[a, XREF] - C[b, XREF], L)
            dy = C[a, YREF] - C[b, YREF]
        else:
            dx = seam(G[a, X] - G[b, X], L)
            dy = G[a, Y] - G[b, Y]
        rc = G[a, R] + G[b, R] + skin
        pos[k] = m
        pa[m] = mpa[k]
        pb[m] = mpb[k]
        mk[m] = k
        m += dx * dx + dy * dy < rc * rc
    pos[npm] = m
    rstart = np.empty(mstart.size, np.int64)
    rend = np.empty(mend.size, np.int64)
    for i in range(mstart.size):
        rstart[i] = pos[mstart[i]]
        rend[i] = pos[mend[i]]
    return pa[:m].copy(), pb[:m].copy(), (rstart, rend), mk[:m].copy()


@njit(cache=True)
def carry_by_master(omk, oS, mk, S):
    """S[k] = the old working list's value for the same master pair (both lists are
    subsequences of one master list, in its order: a merge), 0 if it had none. Returns
    the number of nonzero old values whose pair is no longer listed."""
    e = 0
    lost = 0
    for k in range(mk.size):
        while e < omk.size and omk[e] < mk[k]:
            if oS[e] != 0.0:
                lost += 1
            e += 1
        if e < omk.size and omk[e] == mk[k]:
            S[k] = oS[e]
            e += 1
        else:
            S[k] = 0.0
    while e < omk.size:
        if oS[e] != 0.0:
            lost += 1
        e += 1
    return lost


@njit(cache=True)
def displacement_extremes(G, C, MREF, n, L):
    """The extremes (``integrate.N_EXT`` order: largest x, -x, y, -y, squared length)
    of grains [0, n)'s displacements from ``MREF`` (the master list's build positions)."""
    ext = np.zeros(5)
    for i in range(n):
        dx = G[i, X] - MREF[i, 0]
        if dx > 0.5 * L:
            dx -= L
        elif dx < -0.5 * L:
            dx += L
        dy = G[i, 1] - MREF[i, 1]
        ext[0] = max(ext[0], dx)
        ext[1] = max(ext[1], -dx)
        ext[2] = max(ext[2], dy)
        ext[3] = max(ext[3], -dy)
        ext[4] = max(ext[4], dx * dx + dy * dy)
    return ext
