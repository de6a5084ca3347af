"""Per-grain and per-pair quantities behind the measurements of SPEC §3 (reduced
globally and exactly by the caller)."""
import numpy as np
from numba import njit

from .contact import pair_gap, wall_gap
from .layout import (Y, VX, VY, W, R, M, IM, II, WVX, WVY, P_KN, P_KS, P_GAMMA, P_L,
                     P_WALLR)


@njit(cache=True)
def contacts(G, ids, n_own, pa, pb, S, wi, wk, WS, wgx, wside, Wst, prm):
    """Contacts (delta > 0) of owned grains.

    Returns per owned grain its number of free and of wall contacts; the contacting free
    pairs as (id_a, id_b, weight) with weight 1 when both grains are owned here and 1/2
    when one is a ghost (its owner counts the other half); and the elastic energy of each
    contact times its weight, for an exact global sum."""
    L = prm[P_L]
    kn = prm[P_KN]
    ks = prm[P_KS]
    rw = prm[P_WALLR]
    nfree = np.zeros(n_own, np.int64)
    nwall = np.zeros(n_own, np.int64)
    npair = pa.size
    ea = np.empty(npair, np.int64)
    eb = np.empty(npair, np.int64)
    ew = np.empty(npair)
    energy = np.empty(npair + wi.size)
    ne = 0
    for k in range(npair):
        a = pa[k]
        b = pb[k]
        dx, dy, rs, d2 = pair_gap(G, a, b, L)
        if d2 >= rs * rs:
            continue
        delta = rs - np.sqrt(d2)
        wgt = 1.0
        if a < n_own:
            nfree[a] += 1
        else:
            wgt = 0.5
        if b < n_own:
            nfree[b] += 1
        else:
            wgt = 0.5
        s = S[k]
        ea[ne] = ids[a]
        eb[ne] = ids[b]
        ew[ne] = wgt
        energy[ne] = wgt * (0.5 * kn * delta * delta + 0.5 * ks * s * s)
        ne += 1
    nen = ne
    for k in range(wi.size):
        i = wi[k]
        j = wk[k]
        dx, dy, rs, d2, side = wall_gap(G, i, j, wgx, wside, Wst, L, rw)
        if d2 >= rs * rs:
            continue
        delta = rs - np.sqrt(d2)
        nwall[i] += 1
        s = WS[k]
        energy[nen] = 0.5 * kn * delta * delta + 0.5 * ks * s * s
        nen += 1
    return nfree, nwall, ea[:ne].copy(), eb[:ne].copy(), ew[:ne].copy(), energy[:nen].copy()


@njit(cache=True)
def kinetic(G, C, n_own):
    e = np.empty(n_own)
    for i in range(n_own):
        m = C[i, M]
        w = G[i, W]
        iner = 1.0 / G[i, II]
        e[i] = 0.5 * m * (G[i, VX] ** 2 + G[i, VY] ** 2) + 0.5 * iner * w * w
    return e


@njit(cache=True)
def non_rattler_coordination(gid, nwall, ea, eb):
    """Z without rattlers: grains with fewer than 3 contacts (wall contacts included) are
    removed, and their contacts with them, until none is left; then the mean contact
    number of the remaining interior grains (no wall contact). ``gid`` sorted."""
    n = gid.size
    ia = np.searchsorted(gid, ea)
    ib = np.searchsorted(gid, eb)
    deg = nwall.copy()
    for e in range(ea.size):
        deg[ia[e]] += 1
        deg[ib[e]] += 1
    # adjacency in CSR
    off = np.zeros(n + 1, np.int64)
    for e in range(ea.size):
        off[ia[e] + 1] += 1
        off[ib[e] + 1] += 1
    for i in range(n):
        off[i + 1] += off[i]
    fill = off[:-1].copy()
    adj = np.empty(off[n], np.int64)
    for e in range(ea.size):
        adj[fill[ia[e]]] = ib[e]
        fill[ia[e]] += 1
        adj[fill[ib[e]]] = ia[e]
        fill[ib[e]] += 1
    alive = np.ones(n, np.bool_)
    stack = np.empty(n, np.int64)
    top = 0
    for i in range(n):
        if deg[i] < 3:
            alive[i] = False
            stack[top] = i
            top += 1
    while top > 0:
        top -= 1
        i = stack[top]
        for e in range(off[i], off[i + 1]):
            j = adj[e]
            if alive[j]:
                deg[j] -= 1
                if deg[j] < 3:
                    alive[j] = False
                    stack[top] = j
                    top += 1
    tot = 0
    cnt = 0
    for i in range(n):
        if alive[i] and nwall[i] == 0:
            tot += deg[i]
            cnt += 1
    return tot, cnt


@njit(cache=True, inline="always")
def _normal_force(kn, gam, meff, delta, vn, clamp):
    f = kn * delta - gam * meff * vn
    if clamp and f < 0.0:
        return 0.0
    return f


@njit(cache=True)
def contact_forces(G, ids, n_own, pa, pb, S, wi, wk, WS, wgx, wside, wids, Wst, prm,
                   clamp):
    """Every contact once (free pairs by the rank owning their lower-id grain), with its
    normal force (spring + dashpot at the current velocities) and tangential force."""
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    L = prm[P_L]
    rw = prm[P_WALLR]
    n = pa.size + wi.size
    ci = np.empty(n, np.int64)
    cj = np.empty(n, np.int64)
    fn = np.empty(n)
    ft = np.empty(n)
    m = 0
    for k in range(pa.size):
        a = pa[k]
        b = pb[k]
        if a >= n_own:
            continue
        dx, dy, rs, d2 = pair_gap(G, a, b, L)
        if d2 >= rs * rs:
            continue
        d = np.sqrt(d2)
        vn = ((G[a, VX] - G[b, VX]) * dx + (G[a, VY] - G[b, VY]) * dy) / d
        ci[m] = ids[a]
        cj[m] = ids[b]
        fn[m] = _normal_force(kn, gam, 1.0 / (G[a, IM] + G[b, IM]), rs - d, vn, clamp)
        ft[m] = -ks * S[k]
        m += 1
    for k in range(wi.size):
        i = wi[k]
        j = wk[k]
        dx, dy, rs, d2, side = wall_gap(G, i, j, wgx, wside, Wst, L, rw)
        if d2 >= rs * rs:
            continue
        d = np.sqrt(d2)
        vn = ((G[i, VX] - Wst[side, WVX]) * dx + (G[i, VY] - Wst[side, WVY]) * dy) / d
        ci[m] = ids[i]
        cj[m] = wids[j]
        fn[m] = _normal_force(kn, gam, 1.0 / G[i, IM], rs - d, vn, clamp)
        ft[m] = -ks * WS[k]
        m += 1
    return ci[:m].copy(), cj[:m].copy(), fn[:m].copy(), ft[:m].copy()


@njit(cache=True)
def insane_grains(G, n_own, y_bottom, y_top):
    """Owned grains with a non-finite position, velocity or spin, or whose centre has
    left the space between the walls' centre lines (squeezed through a wall). Returns
    (indices, kind) with kind 1 non-finite, 2 outside the walls."""
    out = np.empty(n_own, np.int64)
    kind = np.empty(n_own, np.int64)
    m = 0
    for i in range(n_own):
        ok = True
        for c in range(5):
            v = G[i, c]
            if not (v - v == 0.0):
                ok = False
        if not ok:
            out[m] = i
            kind[m] = 1
            m += 1
        elif G[i, Y] < y_bottom or G[i, Y] > y_top:
            out[m] = i
            kind[m] = 2
            m += 1
    return out[:m].copy(), kind[:m].copy()


@njit(cache=True)
def worst_overlap(G, n_own, pa, pb, wi, wk, wgx, wside, Wst, prm):
    """The largest overlap of a contact with an owned grain, relative to the smaller
    radius of the two: (ratio, row a, row or wall index b, 1 if b is a wall grain)."""
    L = prm[P_L]
    rw = prm[P_WALLR]
    best, ba, bb, bw = 0.0, -1, -1, 0
    for k in range(pa.size):
        a = pa[k]
        b = pb[k]
        if a >= n_own and b >= n_own:
            continue
        dx, dy, rs, d2 = pair_gap(G, a, b, L)
        if d2 < rs * rs:
            q = (rs - np.sqrt(d2)) / min(G[a, R], G[b, R])
            if q > best:
                best, ba, bb, bw = q, a, b, 0
    for k in range(wi.size):
        i = wi[k]
        dx, dy, rs, d2, side = wall_gap(G, i, wk[k], wgx, wside, Wst, L, rw)
        if d2 < rs * rs:
            q = (rs - np.sqrt(d2)) / min(G[i, R], rw)
            if q > best:
                best, ba, bb, bw = q, i, wk[k], 1
    return best, ba, bb, bw

