"""The pair loops of a multi-rank step cut in two, so that most of a step's pairs are
computed while the ghosts' new rows and the step's collective are still on their way.

A grain's force is the sum of its pairs' contributions in list order (``contact``), on
any number of ranks. On a strip, the owned grains fall into two kinds: *border*
grains, with at least one ghost partner, and the rest. The pairs of a non-border grain
never involve a ghost, so its sum can be formed before the ghosts arrive, in its order;
a border grain's sum must wait for its ghost pairs, and its contributions from its
other pairs must be added in their places among them. So:

- ``late_pairs`` (at each list build) lists the *late* pairs — those with a ghost or a
  border grain — with a flag each: which of its grains is a border grain, and whether
  it has a ghost;
- the early pass (``early_pairs_*``, before the ghosts arrive) computes every pair but
  the ghost pairs, adds its contributions to non-border grains at once, and keeps a
  border grain's contribution in the pair's row of a small buffer;
- the late pass (``late_pairs_*``, after) walks the late pairs in list order, computes
  the ghost pairs and adds the kept contributions, so each border grain receives its
  contributions in list order too.

The arithmetic of a pair is the same as in ``contact`` (its laws are called), so a
trajectory is bitwise that of the one-pass loops, on any number of ranks. The early
pass writes the pairs' new shear histories into a second array (``S2``), not over the
current ones: when the step's collective then asks for a list rebuild, the early work
is dropped and the rebuild carries the histories of the step that was completed. The
passes are compiled without the energy audit only (its cumulative columns could not be
dropped so); an audited run steps in one pass.
"""
import numpy as np
from numba import njit

from .layout import X, Y, VX, VY, W, R, IM, FX, FY, TQ, P_KN, P_KS, P_GAMMA, P_MU, P_CLAMP, P_L
from .contact import seam, frictional_law, frictionless_law

# the flags of a late pair: grain a (b) is a border grain, the pair has a ghost
LATE_A, LATE_B, LATE_GHOST = 1, 2, 4
# a late pair's buffer row: fx, fy, ft, and whether it touched this step
B_FX, B_FY, B_FT, B_TOUCH = range(4)
NB = 4


@njit(cache=True)
def late_pairs(pa, pb, n_own):
    """(late, flags): the indices, in list order, of the pairs with a ghost (a row at or
    after ``n_own``) or a border grain (an owned grain with a ghost partner), and each
    one's ``LATE_*`` flags."""
    m = 0
    for k in range(pa.size):
        m = max(m, pa[k] + 1, pb[k] + 1)
    border = np.zeros(max(m, n_own), np.bool_)
    for k in range(pa.size):
        a, b = pa[k], pb[k]
        if a >= n_own:
            border[b] = True
        if b >= n_own:
            border[a] = True
    flags_all = np.zeros(pa.size, np.uint8)
    count = 0
    for k in range(pa.size):
        a, b = pa[k], pb[k]
        f = 0
        if a < n_own and border[a]:
            f |= LATE_A
        if b < n_own and border[b]:
            f |= LATE_B
        if a >= n_own or b >= n_own:
            f |= LATE_GHOST
        flags_all[k] = f
        if f != 0:
            count += 1
    late = np.empty(count, np.int64)
    flags = np.empty(count, np.uint8)
    j = 0
    for k in range(pa.size):
        if flags_all[k] != 0:
            late[j] = k
            flags[j] = flags_all[k]
            j += 1
    return late, flags


@njit(cache=True, error_model="numpy")
def early_pairs_frictional(G, F, pa, pb, S, S2, prm, dth, late, flags, buf):
    """The early pass of the frictional loop (module docstring): every pair without a
    ghost, its new shear history into ``S2``; the owned rows of F cleared before."""
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    muk = prm[P_MU] / ks
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    L = prm[P_L]
    npair = pa.size
    nlate = late.size
    p = 0
    nxt = late[0] if nlate else npair
    for k in range(npair):
        a = np.uint64(pa[k])
        b = np.uint64(pb[k])
        f = 0
        if k == nxt:
            f = flags[p] | 8
            p += 1
            nxt = late[p] if p < nlate else npair
            if f & LATE_GHOST:
                continue
        dx = seam(G[a, X] - G[b, X], L)
        dy = G[a, Y] - G[b, Y]
        rs = G[a, R] + G[b, R]
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            S2[k] = 0.0
            if f:
                buf[p - 1, B_TOUCH] = 0.0
            continue
        s, fx, fy, ft, fdx, fdy, loss = frictional_law(
            dx, dy, rs, d2, G[a, VX] - G[b, VX], G[a, VY] - G[b, VY], G[a, IM] + G[b, IM],
            G[a, R] * G[a, W] + G[b, R] * G[b, W], S[k], kn, ks, gam, muk, fmin, dth)
        S2[k] = s
        if f:
            q = p - 1
            buf[q, B_FX] = fx
            buf[q, B_FY] = fy
            buf[q, B_FT] = ft
            buf[q, B_TOUCH] = 1.0
            if not f & LATE_A:
                F[a, FX] += fx
                F[a, FY] += fy
                F[a, TQ] += ft
            if not f & LATE_B:
                F[b, FX] -= fx
                F[b, FY] -= fy
                F[b, TQ] += ft
            continue
        F[a, FX] += fx
        F[a, FY] += fy
        F[a, TQ] += ft
        F[b, FX] -= fx
        F[b, FY] -= fy
        F[b, TQ] += ft


@njit(cache=True, error_model="numpy")
def late_pairs_frictional(G, F, pa, pb, S, S2, prm, dth, late, flags, buf):
    """The late pass of the frictional loop: the ghost pairs computed (histories into
    ``S2``), the border grains' kept contributions added, in list order; the ghost rows
    of F cleared before."""
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    muk = prm[P_MU] / ks
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    L = prm[P_L]
    for q in range(late.size):
        k = late[q]
        f = flags[q]
        a = np.uint64(pa[k])
        b = np.uint64(pb[k])
        if f & LATE_GHOST:
            dx = seam(G[a, X] - G[b, X], L)
            dy = G[a, Y] - G[b, Y]
            rs = G[a, R] + G[b, R]
            d2 = dx * dx + dy * dy
            if d2 >= rs * rs:
                S2[k] = 0.0
                continue
            s, fx, fy, ft, fdx, fdy, loss = frictional_law(
                dx, dy, rs, d2, G[a, VX] - G[b, VX], G[a, VY] - G[b, VY],
                G[a, IM] + G[b, IM], G[a, R] * G[a, W] + G[b, R] * G[b, W], S[k], kn, ks,
                gam, muk, fmin, dth)
            S2[k] = s
            F[a, FX] += fx
            F[a, FY] += fy
            F[a, TQ] += ft
            F[b, FX] -= fx
            F[b, FY] -= fy
            F[b, TQ] += ft
            continue
        if buf[q, B_TOUCH] == 0.0:
            continue
        fx = buf[q, B_FX]
        fy = buf[q, B_FY]
        ft = buf[q, B_FT]
        if f & LATE_A:
            F[a, FX] += fx
            F[a, FY] += fy
            F[a, TQ] += ft
        if f & LATE_B:
            F[b, FX] -= fx
            F[b, FY] -= fy
            F[b, TQ] += ft


@njit(cache=True, error_model="numpy")
def early_pairs_frictionless(G, F, pa, pb, prm, late, flags, buf):
    """The early pass of the frictionless loop (``early_pairs_frictional``)."""
    kn = prm[P_KN]
    gam = prm[P_GAMMA]
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    L = prm[P_L]
    npair = pa.size
    nlate = late.size
    p = 0
    nxt = late[0] if nlate else npair
    for k in range(npair):
        a = np.uint64(pa[k])
        b = np.uint64(pb[k])
        f = 0
        if k == nxt:
            f = flags[p] | 8
            p += 1
            nxt = late[p] if p < nlate else npair
            if f & LATE_GHOST:
                continue
        dx = seam(G[a, X] - G[b, X], L)
        dy = G[a, Y] - G[b, Y]
        rs = G[a, R] + G[b, R]
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            if f:
                buf[p - 1, B_TOUCH] = 0.0
            continue
        fx, fy, fdx, fdy = frictionless_law(dx, dy, rs, d2, G[a, VX] - G[b, VX],
                                            G[a, VY] - G[b, VY], G[a, IM] + G[b, IM],
                                            kn, gam, fmin)
        if f:
            q = p - 1
            buf[q, B_FX] = fx
            buf[q, B_FY] = fy
            buf[q, B_TOUCH] = 1.0
            if not f & LATE_A:
                F[a, FX] += fx
                F[a, FY] += fy
            if not f & LATE_B:
                F[b, FX] -= fx
                F[b, FY] -= fy
            continue
        F[a, FX] += fx
        F[a, FY] += fy
        F[b, FX] -= fx
        F[b, FY] -= fy


@njit(cache=True, error_model="numpy")
def late_pairs_frictionless(G, F, pa, pb, prm, late, flags, buf):
    """The late pass of the frictionless loop (``late_pairs_frictional``)."""
    kn = prm[P_KN]
    gam = prm[P_GAMMA]
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    L = prm[P_L]
    for q in range(late.size):
        k = late[q]
        f = flags[q]
        a = np.uint64(pa[k])
        b = np.uint64(pb[k])
        if f & LATE_GHOST:
            dx = seam(G[a, X] - G[b, X], L)
            dy = G[a, Y] - G[b, Y]
            rs = G[a, R] + G[b, R]
            d2 = dx * dx + dy * dy
            if d2 >= rs * rs:
                continue
            fx, fy, fdx, fdy = frictionless_law(dx, dy, rs, d2, G[a, VX] - G[b, VX],
                                                G[a, VY] - G[b, VY], G[a, IM] + G[b, IM],
                                                kn, gam, fmin)
            F[a, FX] += fx
            F[a, FY] += fy
            F[b, FX] -= fx
            F[b, FY] -= fy
            continue
        if buf[q, B_TOUCH] == 0.0:
            continue
        fx = buf[q, B_FX]
        fy = buf[q, B_FY]
        if f & LATE_A:
            F[a, FX] += fx
            F[a, FY] += fy
        if f & LATE_B:
            F[b, FX] -= fx
            F[b, FY] -= fy
