"""Velocity Verlet for grains and walls (forces at step n+1 from positions at n+1 and
half-step velocities, as LAMMPS does).

The closing half kick of step n and the opening half kick of step n+1 use the same
force, so one pass over the grains does both (as two separate additions, so the bits are
those of the unfused scheme) together with the drift, the wrap into [0, l) on the very
step a grain leaves it, and the displacement check for the neighbour list.
"""
from numba import njit

from .layout import (X, Y, VX, VY, W, R, IM, II, FX, FY, TQ, FDX, FDY, A_DAMP, M, XREF,
                     YREF, A_VISC, P_DT, P_L, P_VISC,
                     WY, WVX, WVY, WOFF, WMASS, WMODE, WNSTRESS, WFX, WFY, WYREF, WOFFREF,
                     WWORK, FREE_X, CFBC)


@njit(cache=True, error_model="numpy", inline="always")
def _drift(G, C, i, vx, vy, dt, L):
    x = G[i, X] + dt * vx
    y = G[i, Y] + dt * vy
    while x < 0.0:
        x += L
    while x >= L:
        x -= L
    G[i, X] = x
    G[i, Y] = y
    # displacement since the last build, by minimum image across the seam
    ddx = x - C[i, XREF]
    if ddx > 0.5 * L:
        ddx -= L
    elif ddx < -0.5 * L:
        ddx += L
    ddy = y - C[i, YREF]
    return ddx * ddx + ddy * ddy


@njit(cache=True, error_model="numpy")
def close_step(G, F, C, n_own, prm, frictional, fused, kick, A=None):
    """Turn the accumulated contact forces into totals (contacts, then the background
    viscous force), close the step with a half kick and, if ``fused``, open the next
    (half kick, drift, wrap). Returns the largest squared displacement since the last
    build (0 unless fused). ``kick=False`` only forms the totals (the start of a run).

    The closing kick books the audit's dashpot and viscous losses as the work of those
    forces over the step, -F . v dt with the closing velocity v^(n+1): the forces see the
    half-step velocity, and F(v^(n+1/2)) . v^(n+1) dt is what velocity Verlet really
    dissipates, to second order in dt (|F| |v| dt with the half-step velocity squared
    would book a first-order surplus of its own, ~2.5% of a pair's loss at t_col/50).

    A fused pass leaves the owned rows' per-step accumulators cleared for the next force
    evaluation (the totals are spent by then): one pass over F less per step.

    ``A``: ``F`` when the force kernels accumulate the energy audit, or None: then the
    dashpot columns FDX, FDY stay zero (cleared once by the first force evaluation of
    an advance) and numba compiles a pass that neither books nor clears them."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    c = prm[P_VISC]
    dmax = 0.0
    for i in range(n_own):
        vx = G[i, VX]
        vy = G[i, VY]
        fx = F[i, FX]
        fy = F[i, FY]
        cm = 0.0
        if c != 0.0:
            cm = c * C[i, M]
            fx -= cm * vx
            fy -= cm * vy
        F[i, FX] = fx
        F[i, FY] = fy
        tq = 0.0
        w = 0.0
        ii = 0.0
        ci = 0.0
        if frictional:
            tq = -G[i, R] * F[i, TQ]
            if c != 0.0:
                # the background damping also stops spin: a rattler spinning freely would
                # otherwise keep a relaxation from ever reaching its kinetic threshold
                w = G[i, W]
                ci = c / G[i, II]
                tq -= ci * w
            F[i, TQ] = tq
        if not kick:
            continue
        im = G[i, IM]
        vxh = vx
        vyh = vy
        vx = vx + h * fx * im
        vy = vy + h * fy * im
        if A is not None:
            A[i, A_DAMP] -= (A[i, FDX] * vx + A[i, FDY] * vy) * dt
        if c != 0.0:
            C[i, A_VISC] += cm * (vxh * vx + vyh * vy) * dt
        if frictional:
            ii = G[i, II]
            wh = G[i, W]
            w = wh + h * tq * ii
            if c != 0.0:
                C[i, A_VISC] += ci * wh * w * dt
        if fused:
            vx = vx + h * fx * im
            vy = vy + h * fy * im
            d2 = _drift(G, C, i, vx, vy, dt, L)
            if d2 > dmax:
                dmax = d2
            if frictional:
                w = w + h * tq * ii
            F[i, FX] = 0.0
            F[i, FY] = 0.0
            F[i, TQ] = 0.0
            if A is not None:
                A[i, FDX] = 0.0
                A[i, FDY] = 0.0
        G[i, VX] = vx
        G[i, VY] = vy
        if frictional:
            G[i, W] = w
    return dmax


@njit(cache=True, error_model="numpy")
def open_step(G, F, C, n_own, prm, frictional):
    """Open a step from the stored totals: half kick, drift, wrap. Returns the largest
    squared displacement since the last build."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    dmax = 0.0
    for i in range(n_own):
        im = G[i, IM]
        vx = G[i, VX] + h * F[i, FX] * im
        vy = G[i, VY] + h * F[i, FY] * im
        G[i, VX] = vx
        G[i, VY] = vy
        if frictional:
            G[i, W] = G[i, W] + h * F[i, TQ] * G[i, II]
        d2 = _drift(G, C, i, vx, vy, dt, L)
        if d2 > dmax:
            dmax = d2
    return dmax


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def walls_open(Wst, prm):
    """Half kick and drift of both walls; returns the larger squared wall displacement
    since the last build."""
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


@njit(cache=True, error_model="numpy")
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
