"""Contact law of SPEC §1: linear spring-dashpot normal force with m_eff, Cundall-Strack
tangential spring with Coulomb truncation, over a half pair list.

Every pair is evaluated once, with its grains in canonical order (lower global id first),
and its force is stored per pair; the grain loop then sums the pair forces of each grain
in partner-id order. The same pair therefore gives the same bits on whichever rank
evaluates it, and a grain's force does not depend on how grains are laid out in memory.
"""
import numpy as np
from numba import njit

from .layout import (X, Y, VX, VY, W, R, IM, PS, PFX, PFY, PFT, PDAMP, PLOSS,
                     WY, WVX, WVY, WOFF, P_KN, P_KS, P_GAMMA, P_MU, P_CLAMP, P_DT, P_L,
                     P_WALLR)
from .exact import acc_add


@njit(cache=True, inline="always")
def _seam(dx, L):
    # minimum image; both positions are wrapped into [0, L) so one correction suffices
    if dx > 0.5 * L:
        return dx - L
    if dx < -0.5 * L:
        return dx + L
    return dx


@njit(cache=True, inline="always")
def _tangential(s, vt, fn, ks, mu, dt):
    """Advance the shear displacement by vt dt and truncate at the Coulomb limit.

    Returns (new s, tangential force, energy lost to slip this step)."""
    s = s + vt * dt
    ft = -ks * s
    cap = mu * abs(fn)
    if abs(ft) > cap:
        s_new = cap / ks if s > 0.0 else -cap / ks
        loss = 0.5 * ks * (s * s - s_new * s_new)
        return s_new, -ks * s_new, loss
    return s, ft, 0.0


@njit(cache=True)
def pair_forces_frictional(G, pa, pb, P, npair, prm):
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    mu = prm[P_MU]
    clamp = prm[P_CLAMP] != 0.0
    dt = prm[P_DT]
    L = prm[P_L]
    for k in range(npair):
        a = pa[k]
        b = pb[k]
        dx = _seam(G[X, a] - G[X, b], L)
        dy = G[Y, a] - G[Y, b]
        rs = G[R, a] + G[R, b]
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            s = P[PS, k]
            P[PLOSS, k] = -0.5 * ks * s * s
            P[PS, k] = 0.0
            P[PDAMP, k] = 0.0
            P[PFX, k] = 0.0
            P[PFY, k] = 0.0
            P[PFT, k] = 0.0
            continue
        d = np.sqrt(d2)
        nx = dx / d
        ny = dy / d
        dvx = G[VX, a] - G[VX, b]
        dvy = G[VY, a] - G[VY, b]
        vn = dvx * nx + dvy * ny
        vt = dvy * nx - dvx * ny - (G[R, a] * G[W, a] + G[R, b] * G[W, b])
        meff = 1.0 / (G[IM, a] + G[IM, b])
        fn = kn * (rs - d) - gam * meff * vn
        if clamp and fn < 0.0:
            fn = 0.0
        P[PDAMP, k] = gam * meff * vn * vn * dt
        s, ft, loss = _tangential(P[PS, k], vt, fn, ks, mu, dt)
        P[PS, k] = s
        P[PLOSS, k] = loss
        P[PFX, k] = fn * nx - ft * ny
        P[PFY, k] = fn * ny + ft * nx
        P[PFT, k] = ft


@njit(cache=True)
def pair_forces_frictionless(G, pa, pb, P, npair, prm):
    kn = prm[P_KN]
    gam = prm[P_GAMMA]
    clamp = prm[P_CLAMP] != 0.0
    dt = prm[P_DT]
    L = prm[P_L]
    for k in range(npair):
        a = pa[k]
        b = pb[k]
        dx = _seam(G[X, a] - G[X, b], L)
        dy = G[Y, a] - G[Y, b]
        rs = G[R, a] + G[R, b]
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            P[PFX, k] = 0.0
            P[PFY, k] = 0.0
            P[PDAMP, k] = 0.0
            continue
        d = np.sqrt(d2)
        nx = dx / d
        ny = dy / d
        vn = (G[VX, a] - G[VX, b]) * nx + (G[VY, a] - G[VY, b]) * ny
        meff = 1.0 / (G[IM, a] + G[IM, b])
        fn = kn * (rs - d) - gam * meff * vn
        if clamp and fn < 0.0:
            fn = 0.0
        P[PDAMP, k] = gam * meff * vn * vn * dt
        P[PFX, k] = fn * nx
        P[PFY, k] = fn * ny


@njit(cache=True)
def wall_forces(G, wi, wk, WP, nwp, wgx, wside, Wst, prm, frictional, accs):
    """Contacts of free grains with wall grains (glued, not rotating, m_eff = m_i).

    ``accs[2*side]``, ``accs[2*side+1]``: exact accumulators of the x and y force of the
    grains on that wall (the reaction of the force on the grains)."""
    kn = prm[P_KN]
    ks = prm[P_KS]
    gam = prm[P_GAMMA]
    mu = prm[P_MU]
    clamp = prm[P_CLAMP] != 0.0
    dt = prm[P_DT]
    L = prm[P_L]
    rw = prm[P_WALLR]
    for k in range(nwp):
        i = wi[k]
        j = wk[k]
        side = wside[j]
        dx = G[X, i] - (wgx[j] + Wst[side, WOFF])
        dx -= L * np.rint(dx / L)
        dy = G[Y, i] - Wst[side, WY]
        rs = G[R, i] + rw
        d2 = dx * dx + dy * dy
        if d2 >= rs * rs:
            s = WP[PS, k]
            WP[PLOSS, k] = -0.5 * ks * s * s
            WP[PS, k] = 0.0
            WP[PDAMP, k] = 0.0
            WP[PFX, k] = 0.0
            WP[PFY, k] = 0.0
            WP[PFT, k] = 0.0
            continue
        d = np.sqrt(d2)
        nx = dx / d
        ny = dy / d
        dvx = G[VX, i] - Wst[side, WVX]
        dvy = G[VY, i] - Wst[side, WVY]
        vn = dvx * nx + dvy * ny
        meff = 1.0 / G[IM, i]
        fn = kn * (rs - d) - gam * meff * vn
        if clamp and fn < 0.0:
            fn = 0.0
        WP[PDAMP, k] = gam * meff * vn * vn * dt
        if frictional:
            vt = dvy * nx - dvx * ny - G[R, i] * G[W, i]
            s, ft, loss = _tangential(WP[PS, k], vt, fn, ks, mu, dt)
            WP[PS, k] = s
            WP[PLOSS, k] = loss
        else:
            ft = 0.0
            WP[PLOSS, k] = 0.0
        fx = fn * nx - ft * ny
        fy = fn * ny + ft * nx
        WP[PFX, k] = fx
        WP[PFY, k] = fy
        WP[PFT, k] = ft
        acc_add(accs[2 * side], -fx)
        acc_add(accs[2 * side + 1], -fy)
