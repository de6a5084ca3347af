"""Velocity Verlet for grains and walls (forces at step n+1 from positions at n+1 and
half-step velocities, as LAMMPS does).

The closing half kick of step n and the opening half kick of step n+1 use the same
force, so the grain loop fuses them (two separate additions, so the bits are those of
the unfused scheme) together with the drift, the wrap into [0, l) and the
neighbour-list displacement check. The force on a grain is the sum of its pair forces in
partner-id order (the CSR built with the neighbour list), then its wall contacts in wall
id order: the order never depends on the memory layout or the rank count.
"""
import numpy as np
from numba import njit

from .layout import (X, Y, VX, VY, W, FX, FY, TQ, R, M, IM, II, XREF, YREF, A_VISC,
                     A_DAMP, A_FRIC, A_OPEN, PFX, PFY, PFT, PDAMP, PLOSS, P_DT, P_L, P_VISC, WY, WVX, WVY, WOFF, WMASS, WMODE,
                     WNSTRESS, WFX, WFY, WYREF, WOFFREF, WWORK, FREE_X, CFBC)


@njit(cache=True)
def gather_kick(G, n_own, coff, cpair, csign, woff, P, WP, prm, frictional, fused, kick=True):
    """Sum pair forces onto grains, close the step with a half kick; if ``fused`` also
    open the next step (half kick + drift + wrap). Returns the largest squared
    displacement since the last neighbour-list build (0 if not fused). With
    ``kick=False`` it only stores forces and torques (the start of a run)."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    c = prm[P_VISC]
    dmax = 0.0
    for i in range(n_own):
        fx = 0.0
        fy = 0.0
        ft = 0.0
        tq = 0.0
        w = 0.0
        damp = 0.0
        fric = 0.0
        opn = 0.0
        for e in range(coff[i], coff[i + 1]):
            k = cpair[e]
            sg = csign[e]
            fx += sg * P[PFX, k]
            fy += sg * P[PFY, k]
            damp += P[PDAMP, k]
            if frictional:
                ft += P[PFT, k]
                sl = P[PLOSS, k]
                if sl > 0.0:
                    fric += sl
                elif sl < 0.0:
                    opn -= sl
        # a free pair's loss is shared by its two grains, a wall contact's is the grain's
        damp = 0.5 * damp
        fric = 0.5 * fric
        opn = 0.5 * opn
        for k in range(woff[i], woff[i + 1]):
            fx += WP[PFX, k]
            fy += WP[PFY, k]
            damp += WP[PDAMP, k]
            if frictional:
                ft += WP[PFT, k]
                sl = WP[PLOSS, k]
                if sl > 0.0:
                    fric += sl
                elif sl < 0.0:
                    opn -= sl
        vx = G[VX, i]
        vy = G[VY, i]
        if c != 0.0:
            cm = c * G[M, i]
            fx -= cm * vx
            fy -= cm * vy
        G[FX, i] = fx
        G[FY, i] = fy
        if frictional:
            tq = -G[R, i] * ft
            G[TQ, i] = tq
        if not kick:
            continue
        G[A_DAMP, i] += damp
        if frictional:
            G[A_FRIC, i] += fric
            G[A_OPEN, i] += opn
        if c != 0.0:
            G[A_VISC, i] += c * G[M, i] * (vx * vx + vy * vy) * dt
        im = G[IM, i]
        vx = vx + h * fx * im
        vy = vy + h * fy * im
        if frictional:
            w = G[W, i] + h * tq * G[II, i]
        if fused:
            vx = vx + h * fx * im
            vy = vy + h * fy * im
            x = G[X, i] + dt * vx
            y = G[Y, i] + dt * vy
            if x < 0.0:
                x += L
                G[XREF, i] += L
            if x >= L:
                x -= L
                G[XREF, i] -= L
            G[X, i] = x
            G[Y, i] = y
            if frictional:
                w = w + h * tq * G[II, i]
            ddx = x - G[XREF, i]
            ddy = y - G[YREF, i]
            d2 = ddx * ddx + ddy * ddy
            if d2 > dmax:
                dmax = d2
        G[VX, i] = vx
        G[VY, i] = vy
        if frictional:
            G[W, i] = w
    return dmax


@njit(cache=True)
def kick_drift(G, n_own, prm, frictional):
    """Open a step from stored forces: half kick, drift, wrap. Returns the largest squared
    displacement since the last neighbour-list build."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    dmax = 0.0
    for i in range(n_own):
        im = G[IM, i]
        vx = G[VX, i] + h * G[FX, i] * im
        vy = G[VY, i] + h * G[FY, i] * im
        x = G[X, i] + dt * vx
        y = G[Y, i] + dt * vy
        if x < 0.0:
            x += L
            G[XREF, i] += L
        if x >= L:
            x -= L
            G[XREF, i] -= L
        G[X, i] = x
        G[Y, i] = y
        G[VX, i] = vx
        G[VY, i] = vy
        if frictional:
            G[W, i] = G[W, i] + h * G[TQ, i] * G[II, i]
        ddx = x - G[XREF, i]
        ddy = y - G[YREF, i]
        d2 = ddx * ddx + ddy * ddy
        if d2 > dmax:
            dmax = d2
    return dmax


@njit(cache=True)
def _wall_accel(Wst, side, L):
    """Acceleration (x, y) of a wall from the force of the grains on it."""
    mode = Wst[side, WMODE]
    m = Wst[side, WMASS]
    if mode == FREE_X:
        return Wst[side, WFX] / m, 0.0
    if mode == CFBC:
        # the applied normal stress pushes the top wall down, the grains push it up
        return 0.0, (Wst[side, WFY] - Wst[side, WNSTRESS] * L) / m
    return 0.0, 0.0


@njit(cache=True)
def walls_open(Wst, prm):
    """Half kick and drift of both walls; returns the larger squared wall displacement
    since the last neighbour-list build."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    dmax = 0.0
    for side in range(Wst.shape[0]):
        ax, ay = _wall_accel(Wst, side, L)
        Wst[side, WVX] = Wst[side, WVX] + h * ax
        Wst[side, WVY] = Wst[side, WVY] + h * ay
        # trapezoidal work of the wall on the grains: first half with the old force
        Wst[side, WWORK] -= 0.5 * dt * (Wst[side, WFX] * Wst[side, WVX]
                                        + Wst[side, WFY] * Wst[side, WVY])
        Wst[side, WOFF] = Wst[side, WOFF] + dt * Wst[side, WVX]
        Wst[side, WY] = Wst[side, WY] + dt * Wst[side, WVY]
        ddx = Wst[side, WOFF] - Wst[side, WOFFREF]
        ddy = Wst[side, WY] - Wst[side, WYREF]
        d2 = ddx * ddx + ddy * ddy
        if d2 > dmax:
            dmax = d2
    return dmax


@njit(cache=True)
def walls_close(Wst, prm):
    """Closing half kick of both walls, once WFX, WFY hold the new force of the grains."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    for side in range(Wst.shape[0]):
        Wst[side, WWORK] -= 0.5 * dt * (Wst[side, WFX] * Wst[side, WVX]
                                        + Wst[side, WFY] * Wst[side, WVY])
        ax, ay = _wall_accel(Wst, side, L)
        Wst[side, WVX] = Wst[side, WVX] + h * ax
        Wst[side, WVY] = Wst[side, WVY] + h * ay
