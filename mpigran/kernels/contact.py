"""Contact law of SPEC §1: linear spring-dashpot normal force with m_eff, Cundall-Strack
tangential spring with Coulomb truncation, over a half pair list.

Each pair is evaluated once with its grains in canonical order (lower global id first)
and its force is added to both grains at once. The pair list is in a global order
(``neighbors.find_pairs``) that every rank shares, so each grain receives its
contributions in the same sequence on any number of ranks: a pair gives the same bits
wherever it is evaluated and a grain's force the same sum.
"""
import numpy as np
from numba import njit

from .layout import (X, Y, VX, VY, W, R, IM, FX, FY, TQ, FDX, FDY, FDAMP, FFRIC, FOPEN,
                     WY, WVX, WVY, WOFF, P_KN, P_KS, P_GAMMA, P_MU, P_CLAMP,
                     P_DT, P_L, P_WALLR)
from .exact import fix_add


@njit(cache=True, error_model="numpy", inline="always")
def seam(dx, L):
    """Minimum image of a difference of two positions wrapped into [0, L)."""
    if dx > 0.5 * L:
        return dx - L
    if dx < -0.5 * L:
        return dx + L
    return dx


@njit(cache=True, error_model="numpy", inline="always")
def _tangential(s, vt, fn, ks, mu_over_ks, dt):
    """Advance the shear displacement by vt dt and truncate it at the Coulomb limit
    |k_s s| <= mu |F_n| (clamping s is what makes sliding dissipate). Returns (new s,
    tangential force, energy lost to slip this step). Branch-free: whether a contact
    sticks or slips is unpredictable from one pair to the next.

    The slip loss is the work of the tangential force against the slip, with the force
    averaged over the step (trapezoid: k_s (s_old + s_new)/2 times the slip s_trial -
    s_new). That is how velocity Verlet moves energy between the grains and the spring:
    the kinetic energy changes by the step-averaged force times the displacement, so this
    quadrature closes the balance to second order in dt, where the spring energy dropped
    at truncation, k_s (s_trial^2 - s_new^2)/2, leaves a first-order residual."""
    st = s + vt * dt
    smax = mu_over_ks * abs(fn)
    sc = min(max(st, -smax), smax)
    return sc, -ks * sc, 0.5 * ks * (st - sc) * (s + sc)


@njit(cache=True, error_model="numpy", inline="always")
def _opening_loss(s, vt, ks, dt):
    """Energy lost when a contact with shear displacement s opens during a step: its
    spring energy less the work its force, averaged over the step (k_s s / 2 at the
    start, 0 at the end), did on the last relative displacement vt dt. The same
    trapezoid as the slip loss in ``_tangential``."""
    return 0.5 * ks * s * (s + vt * dt)


@njit(cache=True, error_model="numpy")
def clear_forces(F, A, lo, n):
    """Clear the per-step accumulators of rows [lo, n) (``clear_row``)."""
    for i in range(lo, n):
        clear_row(F, A, i)


@njit(cache=True, error_model="numpy", inline="always")
def clear_row(F, A, i):
    """Clear row i's per-step accumulators: F's, and the dashpot columns of the audit
    rows ``A`` (None: compiled without)."""
    F[i, FX] = 0.0
    F[i, FY] = 0.0
    F[i, TQ] = 0.0
    if A is not None:
        A[i, FDX] = 0.0
        A[i, FDY] = 0.0


@njit(cache=True, error_model="numpy")
def pair_forces_frictional(G, F, pa, pb, S, prm, dth, A):
    """Forces of the listed pairs, added to both grains. ``dth``: the time by which the
    shear histories advance (dt; 0 to evaluate the current state, as LAMMPS's setup
    does). ``A``: the audit rows (``layout``), to accumulate the energy audit — each
    grain's dashpot force (the integrator books its work over the step), and each pair's
    slip and opening losses on its lower-id grain, so that every pair is counted once on
    any number of ranks — or None: numba compiles a loop without the audit."""
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    muk = prm[P_MU] / ks
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    L = prm[P_L]
    for k in range(pa.size):
        # unsigned rows: numba then drops the negative-index wraparound of every
        # access (12-15% of the loop)
        a = np.uint64(pa[k])
        b = np.uint64(pb[k])
        dx = seam(G[a, X] - G[b, X], L)
        dy = G[a, Y] - G[b, Y]
        rs = G[a, R] + G[b, R]
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            if A is not None:
                s = S[k]
                if s != 0.0:
                    inv = 1.0 / np.sqrt(d2)
                    vt = ((G[a, VY] - G[b, VY]) * dx - (G[a, VX] - G[b, VX]) * dy) * inv \
                        - (G[a, R] * G[a, W] + G[b, R] * G[b, W])
                    A[a, FOPEN] += _opening_loss(s, vt, ks, dth)
            # a store without the load and test before it (a few % of the loop)
            S[k] = 0.0
            continue
        # the dashpot force and the tangential velocity from the unnormalised normal
        # (dx, dy), so that they are formed while the root and the division run: the
        # loop is bound by the latency of one pair's chain (root, division, force,
        # Coulomb clamp), and this takes two multiplications off it (whole steps 6-8%
        # faster on an AMD EPYC, docs/BENCHMARKS.md)
        dvx = G[a, VX] - G[b, VX]
        dvy = G[a, VY] - G[b, VY]
        cn = gam / (G[a, IM] + G[b, IM]) * (dvx * dx + dvy * dy)
        ct = dvy * dx - dvx * dy
        spin = G[a, R] * G[a, W] + G[b, R] * G[b, W]
        d = np.sqrt(d2)
        inv = 1.0 / d
        nx = dx * inv
        ny = dy * inv
        vt = ct * inv - spin
        fd = cn * inv
        # max(): the optional clamp of attraction without a branch
        fn = max(kn * (rs - d) - fd, fmin)
        s, ft, loss = _tangential(S[k], vt, fn, ks, muk, dth)
        S[k] = s
        fx = fn * nx - ft * ny
        fy = fn * ny + ft * nx
        F[a, FX] += fx
        F[a, FY] += fy
        F[a, TQ] += ft
        if A is not None:
            A[a, FDX] -= fd * nx
            A[a, FDY] -= fd * ny
            A[a, FFRIC] += loss
            A[b, FDX] += fd * nx
            A[b, FDY] += fd * ny
        F[b, FX] -= fx
        F[b, FY] -= fy
        F[b, TQ] += ft


@njit(cache=True, error_model="numpy")
def pair_forces_frictionless(G, F, pa, pb, prm, A):
    """mu = 0 or k_s = 0: no tangential force, no spin, no history. ``A`` as in
    ``pair_forces_frictional``.

    A listed pair that does not touch (about 30% of them, unpredictably) is skipped by a
    branch. Which is faster depends on the CPU: on the Intel Xeon of docs/BENCHMARKS.md a
    branch-free loop (the law computed for every pair, a zero force added) was 8%
    faster at 10^4 grains; on the AMD EPYC (Zen 1) the branch is 7-9% faster at 10^4 and
    10^5 with the dashpot off the root's chain (paired A/B in one process), as it is for
    the frictional loop on both."""
    kn = prm[P_KN]
    gam = prm[P_GAMMA]
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    L = prm[P_L]
    for k in range(pa.size):
        # unsigned rows: numba then drops the negative-index wraparound of every
        # access (12-15% of the loop)
        a = np.uint64(pa[k])
        b = np.uint64(pb[k])
        dx = seam(G[a, X] - G[b, X], L)
        dy = G[a, Y] - G[b, Y]
        rs = G[a, R] + G[b, R]
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            continue
        # the dashpot from the unnormalised normal, as in the frictional loop
        cn = gam / (G[a, IM] + G[b, IM]) * ((G[a, VX] - G[b, VX]) * dx
                                            + (G[a, VY] - G[b, VY]) * dy)
        d = np.sqrt(d2)
        inv = 1.0 / d
        nx = dx * inv
        ny = dy * inv
        fd = cn * inv
        fn = max(kn * (rs - d) - fd, fmin)
        fx = fn * nx
        fy = fn * ny
        F[a, FX] += fx
        F[a, FY] += fy
        if A is not None:
            A[a, FDX] -= fd * nx
            A[a, FDY] -= fd * ny
            A[b, FDX] += fd * nx
            A[b, FDY] += fd * ny
        F[b, FX] -= fx
        F[b, FY] -= fy


@njit(cache=True, error_model="numpy", inline="always")
def wall_grain_dx(xi, wgx_j, woff, L):
    dx = xi - (wgx_j + woff)
    return dx - L * np.rint(dx / L)


@njit(cache=True, error_model="numpy", inline="always")
def pair_gap(G, a, b, L):
    """(dx, dy, R_a + R_b, d^2) of a pair, minimum image in x. For the loops off the hot
    path (the force loops write it out: see ARCHITECTURE.md on numba inlining)."""
    dx = seam(G[a, X] - G[b, X], L)
    dy = G[a, Y] - G[b, Y]
    rs = G[a, R] + G[b, R]
    return dx, dy, rs, dx * dx + dy * dy


@njit(cache=True, error_model="numpy", inline="always")
def wall_gap(G, i, j, wgx, wside, Wst, L, rw):
    """(dx, dy, R_i + R_wall, d^2, side) of grain i and wall grain j."""
    side = wside[j]
    dx = wall_grain_dx(G[i, X], wgx[j], Wst[side, WOFF], L)
    dy = G[i, Y] - Wst[side, WY]
    rs = G[i, R] + rw
    return dx, dy, rs, dx * dx + dy * dy, side


@njit(cache=True, error_model="numpy")
def wall_forces(G, F, wi, wk, WS, wgx, wside, Wst, prm, frictional, accs, dth, A):
    """Contacts of free grains with wall grains (glued, not rotating, m_eff = m_i), after
    all free pairs, in grain order and wall-id order within a grain.

    ``accs[2*side]``, ``accs[2*side+1]``: order-independent fixed-point accumulators
    (``exact.fix_add``) of the x and y force of the grains on that wall (the reaction of
    the force on the grains). ``dth`` and ``A`` as in ``pair_forces_frictional``."""
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    # frictional is False whenever ks = 0
    muk = prm[P_MU] / ks if frictional else 0.0
    fmin = 0.0 if prm[P_CLAMP] != 0.0 else -np.inf
    dt = prm[P_DT]
    L = prm[P_L]
    rw = prm[P_WALLR]
    for k in range(wi.size):
        i = np.uint64(wi[k])
        j = np.uint64(wk[k])
        side = wside[j]
        dx = wall_grain_dx(G[i, X], wgx[j], Wst[side, WOFF], L)
        dy = G[i, Y] - Wst[side, WY]
        rs = G[i, R] + rw
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            s = WS[k]
            if s != 0.0:
                if A is not None:
                    inv = 1.0 / np.sqrt(d2)
                    vt = ((G[i, VY] - Wst[side, WVY]) * dx - (G[i, VX] - Wst[side, WVX]) * dy) \
                        * inv - G[i, R] * G[i, W]
                    A[i, FOPEN] += _opening_loss(s, vt, ks, dth)
                WS[k] = 0.0
            continue
        d = np.sqrt(d2)
        nx = dx / d
        ny = dy / d
        dvx = G[i, VX] - Wst[side, WVX]
        dvy = G[i, VY] - Wst[side, WVY]
        vn = dvx * nx + dvy * ny
        meff = 1.0 / G[i, IM]
        fn = max(kn * (rs - d) - gam * meff * vn, fmin)
        if A is not None:
            # the dashpot's work on the relative motion, as for pairs: its force goes to
            # FDX, FDY (the closing kick books -F_d . v_i dt) and its work on the wall's
            # motion, F_d . v_wall dt, is booked here (the wall's velocity is that of the
            # whole step under CVBC and to first order under CFBC)
            fd = gam * meff * vn
            A[i, FDX] -= fd * nx
            A[i, FDY] -= fd * ny
            A[i, FDAMP] -= fd * (nx * Wst[side, WVX] + ny * Wst[side, WVY]) * dt
        ft = 0.0
        if frictional:
            vt = dvy * nx - dvx * ny - G[i, R] * G[i, W]
            s, ft, loss = _tangential(WS[k], vt, fn, ks, muk, dth)
            WS[k] = s
            F[i, TQ] += ft
            if A is not None:
                A[i, FFRIC] += loss
        fx = fn * nx - ft * ny
        fy = fn * ny + ft * nx
        F[i, FX] += fx
        F[i, FY] += fy
        fix_add(accs[2 * side], -fx)
        fix_add(accs[2 * side + 1], -fy)


@njit(cache=True, error_model="numpy")
def affine_shear(G, n_tot, pa, pb, S, wi, wk, WS, wgx, wside, Wst, prm, eps, yb, h):
    """A homogeneous shear step x += eps (y - yb) of the grains (and eps h of the top
    wall, done by the caller): every contact's shear displacement grows by the relative
    tangential displacement of its contact points in the step (SPEC §7), taken with the
    geometry before the step."""
    L = prm[P_L]
    for k in range(pa.size):
        dx, dy, rs, d2 = pair_gap(G, pa[k], pb[k], L)
        if d2 >= rs * rs:
            continue
        ny = dy / np.sqrt(d2)
        # t = (-n_y, n_x) and the relative displacement is along x
        S[k] += -eps * dy * ny
    rw = prm[P_WALLR]
    for k in range(wi.size):
        i = wi[k]
        dx, dy, rs, d2, side = wall_gap(G, i, wk[k], wgx, wside, Wst, L, rw)
        if d2 >= rs * rs:
            continue
        ny = dy / np.sqrt(d2)
        du = eps * (G[i, Y] - yb) - (eps * h if side == 1 else 0.0)
        WS[k] += -du * ny
    for i in range(n_tot):
        x = G[i, X] + eps * (G[i, Y] - yb)
        x -= L * np.floor(x / L)
        if x >= L:
            x -= L
        G[i, X] = x
