"""The compiled time loop of a single-rank run: many steps per call, no Python per step.

A multi-rank run calls the same kernels one step at a time with the halo exchange and
the global wall-force reduction in between (``domain.py``); the arithmetic is the same.
"""
import numpy as np
from numba import njit

from .layout import WFX, WFY, P_DT, P_SKIN, P_CELL, P_L
from .contact import clear_forces, pair_forces_frictional, pair_forces_frictionless, wall_forces
from .exact import fix_value
from .integrate import (close_step, open_step, walls_open, walls_close, rebuild_needed,
                        ref_extremes, grown_bound, bound_safe, next_tracks, N_EXT)

DONE, REBUILD = 0, 1


@njit(cache=True)
def local_forces(G, F, n_tot, pa, pb, S, wi, wk, WS, wgx, wside, Wst, prm, frictional, accs,
                 dth, A, clear_from=0):
    """Pair and wall-contact forces of this rank; leaves the wall totals of this rank in
    the fixed-point accumulators ``accs``. ``dth``: how far the shear histories advance
    (dt, or 0); ``A``: the audit rows to accumulate the energy audit in, or None
    (compiled without).
    ``clear_from``: the first row whose accumulators need clearing (n_own after a fused
    ``close_step``, which leaves the owned rows cleared; 0 otherwise)."""
    clear_forces(F, A, clear_from, n_tot)
    if frictional:
        pair_forces_frictional(G, F, pa, pb, S, prm, dth, A)
    else:
        pair_forces_frictionless(G, F, pa, pb, prm, A)
    for a in range(accs.shape[0]):
        for c in range(accs.shape[1]):
            accs[a, c] = 0
    wall_forces(G, F, wi, wk, WS, wgx, wside, Wst, prm, frictional, accs, dth, A)


@njit(cache=True)
def set_wall_forces(Wst, accs):
    for side in range(Wst.shape[0]):
        Wst[side, WFX] = fix_value(accs[2 * side])
        Wst[side, WFY] = fix_value(accs[2 * side + 1])


@njit(cache=True)
def advance(G, F, C, n_own, pa, pb, S, wi, wk, WS, wgx, wside, Wst, prm, frictional, accs,
            nsteps, phase, A):
    """Advance ``nsteps`` whole steps from a synchronised state (phase 0) or from a state
    drifted and rebuilt but awaiting its forces (phase 1). Stops early, drifted, when the
    lists may miss a contact (``rebuild_needed``). ``A``: the audit rows, or None for a loop
    without the energy audit. Returns (steps completed, DONE or REBUILD, the largest
    squared displacement since the last build: at REBUILD that of the drifted positions
    the rebuild will see, which spares the rebuild its own pass over the grains, and how
    many of the steps' passes did not track the displacements, their bound ruling a
    rebuild out)."""
    done = 0
    untracked = 0
    if nsteps <= 0:
        return 0, DONE, 0.0, 0
    skin = prm[P_SKIN]
    cap = 0.5 * prm[P_CELL]
    dt = prm[P_DT]
    L = prm[P_L]
    ext = np.empty(N_EXT)
    # the bound on the displacements since the build (``integrate.grown_bound``) and
    # the largest squared speed of the last untracked pass; after a rebuild (phase 1)
    # the grains are at their build positions
    D = 0.0
    v2 = 0.0
    if phase == 0:
        open_step(G, F, C, n_own, prm, frictional, ext)
        walls_open(Wst, prm)
        if rebuild_needed(ext, Wst, skin, cap):
            return 0, REBUILD, ext[4], 0
        D = np.sqrt(ext[4])
        v2 = ext[5]
    clear_from = 0
    while True:
        local_forces(G, F, n_own, pa, pb, S, wi, wk, WS, wgx, wside, Wst, prm, frictional,
                     accs, prm[P_DT], A, clear_from)
        clear_from = n_own
        set_wall_forces(Wst, accs)
        done += 1
        if done == nsteps:
            close_step(G, F, C, n_own, prm, frictional, False, True, A, ext)
            walls_close(Wst, prm)
            return done, DONE, ext[4], untracked
        track = next_tracks(D, v2, Wst, skin, cap, dt, L)
        close_step(G, F, C, n_own, prm, frictional, True, True, A, ext, None, None, track)
        walls_close(Wst, prm)
        walls_open(Wst, prm)
        if not track:
            untracked += 1
            v2 = ext[5]
            D = grown_bound(D, v2, Wst, dt, L)
            if bound_safe(D, Wst, skin, cap):
                continue
            ref_extremes(G, C, n_own, L, ext)
        if rebuild_needed(ext, Wst, skin, cap):
            return done, REBUILD, ext[4], untracked
        D = np.sqrt(ext[4])
