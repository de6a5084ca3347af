"""One step and many: integrate, exchange, forces, walls.

The engine owns the grain store, the walls, the pair lists and the parameter vector. A
single-rank run hands whole stretches of steps to the compiled loop
(``kernels.loop.advance``) and returns to Python only to rebuild the neighbour lists; a
multi-rank run steps through the same kernels with the domain's halo exchange and global
wall-force reduction in between (``domain.py``). Either way the arithmetic per grain and
per pair is the same, which is what makes trajectories rank-count invariant.
"""
import math

import numpy as np

from .kernels import layout as K
from .kernels.exact import ACC_LEN
from .kernels.loop import advance as _advance, local_forces, set_wall_forces, REBUILD
from .kernels.integrate import gather_kick
from .kernels.neighbors import (find_pairs, gather_lists, find_wall_pairs, spatial_order,
                                search_cell_size, nonzero_history, history_table,
                                lookup_history)


class SimulationError(RuntimeError):
    """A run that cannot go on (instability, a lost grain or contact)."""


def collision_time(kn, gamma, meff):
    """Duration of a binary collision with the linear spring-dashpot law (SPEC §1);
    None when the dashpot is overcritical and the formula no longer applies."""
    w2 = kn / meff - 0.25 * gamma * gamma
    if w2 <= 0.0:
        return None
    return math.pi / math.sqrt(w2)


def stability_limit(kn, ks, gamma, m_min, r_min=None):
    """Largest stable dt of velocity Verlet for the stiffest single mode present: the
    normal mode of the lightest pair with its dashpot (2 / (gamma/2 + sqrt(gamma^2/4 +
    kn/m_eff))) and the tangential-rotational mode of the lightest pair of disks (the
    contact point of two disks has effective mass m/6 along the tangent)."""
    meff = 0.5 * m_min
    lim_n = 2.0 / (0.5 * gamma + math.sqrt(0.25 * gamma * gamma + kn / meff))
    lim_t = math.inf
    if ks > 0:
        lim_t = 2.0 / math.sqrt(6.0 * ks / m_min)
    return min(lim_n, lim_t)


# dense packings have modes a few times stiffer than one pair (a grain pressed by six
# neighbours); refuse a dt above this fraction of the single-pair limit
DENSE_SAFETY = 0.3


class Engine:
    def __init__(self, grains, walls, length, kn, ks, gamma, mu, dt, skin,
                 clamp_attraction=False, history=None, domain=None):
        self.grains = grains
        self.walls = walls
        self.L = float(length)
        self.skin = float(skin)
        self.domain = domain
        prm = np.zeros(K.NPARAM)
        prm[K.P_KN], prm[K.P_KS], prm[K.P_GAMMA], prm[K.P_MU] = kn, ks, gamma, mu
        prm[K.P_CLAMP] = 1.0 if clamp_attraction else 0.0
        prm[K.P_DT] = dt
        prm[K.P_L] = self.L
        prm[K.P_SKIN] = skin
        prm[K.P_WALLR] = walls.radius
        self.prm = prm
        # a frictionless scene carries no spin and no history
        self.frictional = bool(mu > 0.0 and ks > 0.0)
        self.accs = np.zeros((4, ACC_LEN))
        self.step = 0
        self.rebuilds = 0
        self._lim2 = (0.5 * skin) ** 2
        empty = np.zeros(0, np.int64)
        self.pa = self.pb = self.wi = self.wk = empty
        self.P = np.zeros((K.NP, 0))
        self.WP = np.zeros((K.NP, 0))
        if history is None:
            history = (np.zeros(0, np.int64), np.zeros(0))
        self.rebuild(history)
        self.prime()

    # ---- parameters the protocols change -------------------------------------------
    @property
    def dt(self):
        return self.prm[K.P_DT]

    def set_damping(self, rate):
        self.prm[K.P_VISC] = rate

    @property
    def time(self):
        return self.step * self.dt

    # ---- neighbour lists -----------------------------------------------------------
    def history(self):
        """(canonical pair key, s) of every contact with a shear displacement (walls
        included), the form in which history survives rebuilds and migration."""
        g = self.grains
        return nonzero_history(g.ids, self.pa, self.pb, self.P, self.wi, self.wk, self.WP,
                               self.walls.ids)

    def history_rows(self):
        """One row per (owned grain, partner) copy: (owner id, partner id, s)."""
        g = self.grains
        n = g.n_own
        s = self.P[K.PS]
        nz = s != 0.0
        ia, ib, sv = g.ids[self.pa[nz]], g.ids[self.pb[nz]], s[nz]
        own_a = self.pa[nz] < n
        own_b = self.pb[nz] < n
        ws = self.WP[K.PS]
        wnz = ws != 0.0
        hi = np.concatenate([ia[own_a], ib[own_b], g.ids[self.wi[wnz]]])
        hj = np.concatenate([ib[own_a], ia[own_b], self.walls.ids[self.wk[wnz]]])
        hs = np.concatenate([sv[own_a], sv[own_b], ws[wnz]])
        order = np.lexsort((hj, hi))
        return hi[order], hj[order], hs[order]

    def _strip_geometry(self):
        if self.domain is None:
            return 0.0, self.L, True
        return self.domain.cell_range()

    def rebuild(self, history=None):
        if history is None:
            history = self.history()
        g = self.grains
        xo, width, periodic = self._strip_geometry()
        cs = search_cell_size(g.G, g.n_own, self.skin)
        perm = spatial_order(g.G, g.n_own, self.L, xo, width, periodic, cs)
        g.permute_owned(perm)
        if self.domain is not None:
            self.domain.borders(self)
        self.pa, self.pb = find_pairs(g.G, g.ids, g.n_own, g.n_tot, self.L, self.skin,
                                      xo, width, periodic)
        self.coff, self.cpair, self.csign = gather_lists(g.ids, g.n_own, self.pa, self.pb)
        w = self.walls
        self.wi, self.wk, self.woff = find_wall_pairs(g.G, g.n_own, w.gx, w.start, w.ids,
                                                      w.state, self.L, w.radius, self.skin)
        self.P = np.zeros((K.NP, self.pa.size))
        self.WP = np.zeros((K.NP, self.wi.size))
        keys, s = history
        if self.frictional and keys.size:
            tk, ts = history_table(keys, s)
            f1 = lookup_history(g.ids[self.pa], g.ids[self.pb], tk, ts, self.P[K.PS])
            f2 = lookup_history(g.ids[self.wi], w.ids[self.wk], tk, ts, self.WP[K.PS])
            if self.domain is None and f1 + f2 != keys.size:
                raise SimulationError(
                    f"step {self.step}: {keys.size - f1 - f2} contact histories lost at a "
                    "neighbour-list rebuild (a grain moved farther than the skin)")
        G = g.G
        G[K.XREF, :g.n_tot] = G[K.X, :g.n_tot]
        G[K.YREF, :g.n_tot] = G[K.Y, :g.n_tot]
        w.state[:, K.WYREF] = w.state[:, K.WY]
        w.state[:, K.WOFFREF] = w.state[:, K.WOFF]
        self.rebuilds += 1

    # ---- stepping ------------------------------------------------------------------
    def _forces(self):
        g, w = self.grains, self.walls
        local_forces(g.G, self.pa, self.pb, self.P, self.WP, self.wi, self.wk, w.gx,
                     w.side, w.state, self.prm, self.frictional, self.accs)
        if self.domain is None:
            set_wall_forces(w.state, self.accs)
        else:
            self.domain.reduce_wall_forces(w.state, self.accs)

    def prime(self):
        """Forces and torques for the current positions, without moving anything."""
        self._forces()
        g = self.grains
        gather_kick(g.G, g.n_own, self.coff, self.cpair, self.csign, self.woff, self.P,
                    self.WP, self.prm, self.frictional, False, False)

    def advance(self, nsteps):
        """Advance ``nsteps`` whole steps; afterwards velocities and forces are those of
        the final positions (a synchronised state, fit for measuring and checkpoints)."""
        if self.domain is not None:
            return self.domain.advance(self, nsteps)
        g, w = self.grains, self.walls
        remaining = int(nsteps)
        phase = 0
        while remaining > 0:
            done, status = _advance(g.G, g.n_own, self.pa, self.pb, self.P, self.coff,
                                    self.cpair, self.csign, self.WP, self.wi, self.wk,
                                    self.woff, w.gx, w.side, w.state, self.prm,
                                    self.frictional, self.accs, remaining, phase, self._lim2)
            remaining -= done
            self.step += done
            if status == REBUILD:
                self.rebuild()
                phase = 1
            else:
                phase = 0
