"""Velocity Verlet for grains and walls (forces at step n+1 from positions at n+1 and
half-step velocities, as LAMMPS does).

The closing half kick of step n and the opening half kick of step n+1 use the same
force, so one pass over the grains does both (as two separate additions, so the bits are
those of the unfused scheme) together with the drift, the wrap into [0, l) on the very
step a grain leaves it, and the displacement check for the neighbour list.
"""
import numpy as np
from numba import njit

from .layout import (X, Y, VX, VY, W, R, IM, II, FX, FY, TQ, FDX, FDY, A_DAMP, M, XREF,
                     YREF, A_VISC, P_DT, P_L, P_VISC,
                     WY, WVX, WVY, WOFF, WMASS, WMODE, WNSTRESS, WFX, WFY, WYREF, WOFFREF,
                     WWORK, FREE_X, CFBC)
from .contact import clear_row


@njit(cache=True, error_model="numpy", inline="always")
def _move(G, i, vx, vy, dt, L):
    """Drift row i by (vx, vy) dt and wrap it into [0, L); returns the new (x, y)."""
    x = G[i, X] + dt * vx
    y = G[i, Y] + dt * vy
    while x < 0.0:
        x += L
    while x >= L:
        x -= L
    G[i, X] = x
    G[i, Y] = y
    return x, y


@njit(cache=True, error_model="numpy", inline="always")
def _from_ref(C, i, x, y, L):
    """Row i's displacement since the last build, by minimum image across the seam."""
    ddx = x - C[i, XREF]
    if ddx > 0.5 * L:
        ddx -= L
    elif ddx < -0.5 * L:
        ddx += L
    return ddx, y - C[i, YREF]


@njit(cache=True, error_model="numpy", inline="always")
def _drift(G, C, i, vx, vy, dt, L):
    x, y = _move(G, i, vx, vy, dt, L)
    return _from_ref(C, i, x, y, L)


# the extremes of the grains' displacements since the last build that decide a rebuild:
# largest x, largest -x, largest y, largest -y, largest squared length, and the largest
# squared drift velocity of a pass that did not track them (``grown_bound``; all maxima,
# so that several ranks' combine by a max)
N_EXT = 6


@njit(cache=True, inline="always")
def _extend(x0, x1, y0, y1, m2, ddx, ddy):
    """The running extremes of the displacements, extended by (ddx, ddy)."""
    d2 = ddx * ddx + ddy * ddy
    return (ddx if ddx > x0 else x0, -ddx if -ddx > x1 else x1,
            ddy if ddy > y0 else y0, -ddy if -ddy > y1 else y1, d2 if d2 > m2 else m2)


@njit(cache=True, inline="always")
def _store_extremes(ext, x0, x1, y0, y1, m2, v2):
    ext[0] = x0
    ext[1] = x1
    ext[2] = y0
    ext[3] = y1
    ext[4] = m2
    ext[5] = v2


@njit(cache=True, error_model="numpy")
def ref_extremes(G, C, n_own, L, ext):
    """The displacement extremes of rows [0, n_own) at their current positions, the very
    values a tracking pass leaves (``close_step``): for a pass that did not track, when
    its bound no longer rules a rebuild out. ext[5] is left as it is."""
    x0 = x1 = y0 = y1 = -np.inf
    m2 = 0.0
    for i in range(n_own):
        ddx, ddy = _from_ref(C, i, G[i, X], G[i, Y], L)
        x0, x1, y0, y1, m2 = _extend(x0, x1, y0, y1, m2, ddx, ddy)
    _store_extremes(ext, x0, x1, y0, y1, m2, ext[5])


# A pass need not track the displacements while a bound on them rules a rebuild out:
# after a tracking pass, no grain has moved farther than D = sqrt(ext[4]) since the
# build, and each step then adds at most dt times the largest speed of its drift
# (ext[5]) to any grain's displacement, and rounding: a position's sum rounds by half
# an ulp a step (at most 2^-53 of the box's extent), the displacement's difference
# once more; 2^-48 of the extent a step, and 1e-9 of the speed, are far above both.
# A bound that says no rebuild is then what the tracked extremes would say too, so the
# rebuilds come on the very steps they came before, on any number of ranks (every rank
# holds the same global bound).
BOUND_SLACK = 1e-9
ROUND_SLACK = 2.0 ** -48


@njit(cache=True, error_model="numpy")
def grown_bound(D, v2, Wst, dt, L):
    """The bound on every displacement since the build after a step whose largest
    squared drift speed was v2, from the bound D before it."""
    extent = L + abs(Wst[0, WY]) + abs(Wst[Wst.shape[0] - 1, WY])
    return D + dt * np.sqrt(v2) * (1.0 + BOUND_SLACK) + ROUND_SLACK * extent


@njit(cache=True, error_model="numpy")
def bound_safe(D, Wst, skin, cap):
    """Whether ``rebuild_needed`` is False for every set of displacements of length at
    most D (each of its three tests, with a margin for its own rounding)."""
    Dm = D * (1.0 + BOUND_SLACK)
    lim = 1.0 - BOUND_SLACK
    if Dm * Dm > cap * cap * lim or 4.0 * Dm * Dm > skin * skin * lim:
        return False
    for side in range(Wst.shape[0]):
        wdx = Wst[side, WOFF] - Wst[side, WOFFREF]
        wdy = Wst[side, WY] - Wst[side, WYREF]
        a = Dm + np.sqrt(wdx * wdx + wdy * wdy)
        if a * a > skin * skin * lim:
            return False
    return True


@njit(cache=True, error_model="numpy")
def next_tracks(D, v2, Wst, skin, cap, dt, L):
    """Whether the next pass should track the displacements: unless the bound, grown
    by a step at twice the speed v2 of the last untracked pass (0 when there was none
    since the build), would still rule a rebuild out. A guess: a pass that did not
    track and finds its bound too loose is followed by ``ref_extremes``."""
    return not bound_safe(grown_bound(D, 4.0 * v2, Wst, dt, L), Wst, skin, cap)


@njit(cache=True, error_model="numpy")
def rebuild_needed(ext, Wst, skin, cap):
    """Whether the lists built at the reference positions may miss a contact.

    A pair can only come into contact unlisted if the difference of its two
    displacements since the build exceeds the skin. LAMMPS's test bounds that difference
    by twice the largest displacement (rebuild when a grain has moved skin/2); it also
    never exceeds the diagonal of the box bounding all the displacements, which is far
    smaller when the grains move together (a layer drifting or breathing as a block: in
    the bench's sheared states the mean displacement is half the largest). The lists
    stay valid while either bound holds. A wall contact is bounded likewise: the
    grain's displacement plus the wall's, or the farthest corner of the box from the
    wall's displacement. ``cap``: a rebuild also comes once any grain has moved this far
    (half a cutoff), so that migration and the far-jump checks keep their meaning.
    ``ext``: the global extremes (``N_EXT``)."""
    m2 = ext[4]
    if m2 > cap * cap:
        return True
    s2 = skin * skin
    if 4.0 * m2 > s2:
        bx = ext[0] + ext[1]
        by = ext[2] + ext[3]
        if bx * bx + by * by > s2:
            return True
    m = np.sqrt(m2)
    for side in range(Wst.shape[0]):
        wdx = Wst[side, WOFF] - Wst[side, WOFFREF]
        wdy = Wst[side, WY] - Wst[side, WYREF]
        a = m + np.sqrt(wdx * wdx + wdy * wdy)
        if a * a > s2:
            fx = max(ext[0] - wdx, wdx + ext[1])
            fy = max(ext[2] - wdy, wdy + ext[3])
            if fx * fx + fy * fy > s2:
                return True
    return False


@njit(cache=True, error_model="numpy")
def close_step(G, F, C, n_own, prm, frictional, fused, kick, A=None, ext=None, slot=None,
               sbuf=None, track=True):
    """Turn the accumulated contact forces into totals (contacts, then the background
    viscous force), close the step with a half kick and, if ``fused``, open the next
    (half kick, drift, wrap), leaving the extremes of the displacements since the last
    build in ``ext`` (a fused pass needs it; they are -inf unless fused).
    ``track=False``: a fused pass that leaves instead the largest squared velocity of
    its drift in ext[5] (the extremes -inf), for a step whose displacement bound may
    rule a rebuild out (``grown_bound``): it spares the pass the build positions' reads
    (ext[5] is 0 after a tracked pass).
    ``kick=False`` only forms the totals (the start of a run).

    The closing kick books the audit's dashpot and viscous losses as the work of those
    forces over the step, -F . v dt with the closing velocity v^(n+1): the forces see the
    half-step velocity, and F(v^(n+1/2)) . v^(n+1) dt is what velocity Verlet really
    dissipates, to second order in dt (|F| |v| dt with the half-step velocity squared
    would book a first-order surplus of its own, ~2.5% of a pair's loss at t_col/50).

    A fused pass leaves the owned rows' per-step accumulators cleared for the next force
    evaluation (the totals are spent by then, so they are not stored): one pass over F
    less per step.

    ``A``: the audit rows when the force kernels accumulate the energy audit, or None:
    numba then compiles a pass that neither books nor clears them.

    ``slot``, ``sbuf`` (several ranks, a fused pass): owned row i with ``slot[i]`` >= 0
    is a neighbour's ghost, and its new X, Y, VX, VY, W go to ``sbuf[slot[i]]`` while
    the row is in cache (a gather of the border rows after the pass would fetch each
    from memory again: the halo's cost, docs/BENCHMARKS.md). None: numba compiles a
    pass without it.

    The fused pass of every step runs one of four loops compiled apart, frictional or
    not and with or without the background viscosity: the flags reach ``_close_row`` as
    constants, so each loop carries no test of them and stores no totals it clears
    (the pass 15% faster, a whole step 3% at 10^4 and 10^5 grains on the AMD EPYC,
    docs/BENCHMARKS.md).
    The arithmetic is the same in all."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    c = prm[P_VISC]
    if fused and kick and track:
        if frictional:
            if c != 0.0:
                e5 = _frictional_visc_tracked(G, F, C, n_own, h, dt, L, c, A,
                                              slot, sbuf)
            else:
                e5 = _frictional_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf)
        elif c != 0.0:
            e5 = _frictionless_visc_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf)
        else:
            e5 = _frictionless_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf)
    elif fused and kick:
        if frictional:
            if c != 0.0:
                e5 = _frictional_visc_untracked(G, F, C, n_own, h, dt, L, c, A,
                                                slot, sbuf)
            else:
                e5 = _frictional_untracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf)
        elif c != 0.0:
            e5 = _frictionless_visc_untracked(G, F, C, n_own, h, dt, L, c, A,
                                              slot, sbuf)
        else:
            e5 = _frictionless_untracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf)
    else:
        e5 = _close_general(G, F, C, n_own, h, dt, L, c, frictional, fused, kick, A,
                            slot, sbuf)
    if ext is not None:
        x0, x1, y0, y1, m2, v2 = e5
        _store_extremes(ext, x0, x1, y0, y1, m2, v2)


# the fused pass of each kind of step, tracked or not, and every other pass, each its
# own function: the flags are then constants of one loop (with two loops in one function,
# as with the other passes' loop inlined in close_step itself, the fused loops ran
# 8-15% slower)
@njit(cache=True, error_model="numpy")
def _close_general(G, F, C, n_own, h, dt, L, c, frictional, fused, kick, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, frictional, c != 0.0, fused, kick,
                       True, A, slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictional_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, True, False, True, True, True, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictional_untracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, True, False, True, True, False, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictional_visc_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, True, True, True, True, True, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictional_visc_untracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, True, True, True, True, False, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictionless_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, False, False, True, True, True, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictionless_untracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, False, False, True, True, False, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictionless_visc_tracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, False, True, True, True, True, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy")
def _frictionless_visc_untracked(G, F, C, n_own, h, dt, L, c, A, slot, sbuf):
    return _close_rows(G, F, C, n_own, h, dt, L, c, False, True, True, True, False, A,
                       slot, sbuf)


@njit(cache=True, error_model="numpy", inline="always")
def _close_rows(G, F, C, n_own, h, dt, L, c, frictional, visc, fused, kick, track, A,
                slot, sbuf):
    """``close_step``'s pass over the owned rows (``visc``: c != 0); returns the
    displacement extremes and the largest squared drift speed (in registers: stores to
    ext in the loop would be reloaded, numba cannot tell ext from G or C). The loop's
    body is written out here: arrays handed to a function inlined in the loop would be
    reference-counted at every row (the pass 2.5x slower with ``slot``, ``sbuf``)."""
    x0 = x1 = y0 = y1 = -np.inf
    m2 = 0.0
    v2 = 0.0
    for i in range(n_own):
        vx = G[i, VX]
        vy = G[i, VY]
        fx = F[i, FX]
        fy = F[i, FY]
        cm = 0.0
        if visc:
            cm = c * C[i, M]
            fx -= cm * vx
            fy -= cm * vy
        tq = 0.0
        w = 0.0
        ii = 0.0
        ci = 0.0
        if frictional:
            tq = -G[i, R] * F[i, TQ]
            if visc:
                # the background damping also stops spin: a rattler spinning freely would
                # otherwise keep a relaxation from ever reaching its kinetic threshold
                w = G[i, W]
                ci = c / G[i, II]
                tq -= ci * w
        if not (fused and kick):
            F[i, FX] = fx
            F[i, FY] = fy
            if frictional:
                F[i, TQ] = tq
        if kick:
            im = G[i, IM]
            vxh = vx
            vyh = vy
            vx = vx + h * fx * im
            vy = vy + h * fy * im
            if A is not None:
                A[i, A_DAMP] -= (A[i, FDX] * vx + A[i, FDY] * vy) * dt
            if visc:
                C[i, A_VISC] += cm * (vxh * vx + vyh * vy) * dt
            if frictional:
                ii = G[i, II]
                wh = G[i, W]
                w = wh + h * tq * ii
                if visc:
                    C[i, A_VISC] += ci * wh * w * dt
            if fused:
                vx = vx + h * fx * im
                vy = vy + h * fy * im
                x, y = _move(G, i, vx, vy, dt, L)
                if track:
                    ddx, ddy = _from_ref(C, i, x, y, L)
                    x0, x1, y0, y1, m2 = _extend(x0, x1, y0, y1, m2, ddx, ddy)
                else:
                    s2 = vx * vx + vy * vy
                    v2 = s2 if s2 > v2 else v2
                if frictional:
                    w = w + h * tq * ii
                clear_row(F, A, i)
            G[i, VX] = vx
            G[i, VY] = vy
            if frictional:
                G[i, W] = w
            if slot is not None and fused:
                s = slot[i]
                if s >= 0:
                    sbuf[s, X] = G[i, X]
                    sbuf[s, Y] = G[i, Y]
                    sbuf[s, VX] = vx
                    sbuf[s, VY] = vy
                    sbuf[s, W] = G[i, W]
    return x0, x1, y0, y1, m2, v2


@njit(cache=True, error_model="numpy")
def open_step(G, F, C, n_own, prm, frictional, ext):
    """Open a step from the stored totals: half kick, drift, wrap; leaves the extremes
    of the displacements since the last build in ``ext`` (``close_step``'s six)."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    x0 = x1 = y0 = y1 = -np.inf
    m2 = 0.0
    v2 = 0.0
    for i in range(n_own):
        im = G[i, IM]
        vx = G[i, VX] + h * F[i, FX] * im
        vy = G[i, VY] + h * F[i, FY] * im
        G[i, VX] = vx
        G[i, VY] = vy
        if frictional:
            G[i, W] = G[i, W] + h * F[i, TQ] * G[i, II]
        ddx, ddy = _drift(G, C, i, vx, vy, dt, L)
        x0, x1, y0, y1, m2 = _extend(x0, x1, y0, y1, m2, ddx, ddy)
        v2 = max(v2, vx * vx + vy * vy)
    _store_extremes(ext, x0, x1, y0, y1, m2, v2)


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
    """Half kick and drift of both walls (their displacement since the last build is
    read by ``rebuild_needed``)."""
    h = 0.5 * prm[P_DT]
    dt = prm[P_DT]
    L = prm[P_L]
    for side in range(Wst.shape[0]):
        ax, ay = _wall_accel(Wst, side, L)
        Wst[side, WVX] = Wst[side, WVX] + h * ax
        Wst[side, WVY] = Wst[side, WVY] + h * ay
        # trapezoidal work of the wall on the grains: first half with the old force
        Wst[side, WWORK] -= 0.5 * dt * (Wst[side, WFX] * Wst[side, WVX]
                                        + Wst[side, WFY] * Wst[side, WVY])
        Wst[side, WOFF] = Wst[side, WOFF] + dt * Wst[side, WVX]
        Wst[side, WY] = Wst[side, WY] + dt * Wst[side, WVY]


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
