"""One step and many: integrate, exchange, forces, walls.

The engine owns the grain store, the walls, the pair lists and the parameter vector. A
single-rank run hands whole stretches of steps to the compiled loop
(``kernels.loop.advance``) and returns to Python only to rebuild the neighbour lists; a
multi-rank run steps through the same kernels with the domain's halo exchange and global
wall-force reduction in between (``domain.py``). Either way the arithmetic per grain and
per pair is the same, which is what makes trajectories rank-count invariant.
"""
import math
import time

import numpy as np

from .kernels import layout as K
from .kernels.exact import FIX_LEN
from .kernels.loop import advance as _advance, local_forces, set_wall_forces, REBUILD
from .kernels.integrate import close_step
from .kernels.contact import affine_shear as _affine_shear
from .kernels.neighbors import (find_pairs, split_radius, find_wall_pairs, owned_order,
                                carry_pair_history, carry_wall_history,
                                history_table, lookup_history, max_jump2, id_set,
                                lost_histories, row_maps, lookup_new_rows, filter_pairs,
                                carry_by_master, displacement_extremes, master_skin_for)


def history_rows(ids, n, pa, pb, S, wi, wk, WS, wall_ids):
    """(owner id, partner id, s) of every history copy of the n owned grains, sorted."""
    nz = S != 0.0
    pa, pb, sv = pa[nz], pb[nz], S[nz]
    own_a, own_b = pa < n, pb < n
    wnz = WS != 0.0
    hi = np.concatenate([ids[pa[own_a]], ids[pb[own_b]], ids[wi[wnz]]])
    hj = np.concatenate([ids[pb[own_a]], ids[pa[own_b]], wall_ids[wk[wnz]]])
    hs = np.concatenate([sv[own_a], sv[own_b], WS[wnz]])
    order = np.lexsort((hj, hi))
    return hi[order], hj[order], hs[order]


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

# the grains are stored in the global order (memory locality) at every this many
# neighbour-list builds, not at each: the order of the pair list, which alone decides
# every grain's summation order, is the global one at every build whatever the storage
# order (no bit depends on it), and sorting a sheared box moves nearly every row
SORT_EVERY = 16
_NO_HISTORY = (np.zeros(0, np.int64), np.zeros(0))


class Engine:
    """The state of a run on one rank and the means to advance it.

    ``rmax`` is the largest grain radius of the whole system (a global quantity: it
    sets the cell grid whose order every rank shares)."""

    def __init__(self, grains, walls, length, kn, ks, gamma, mu, dt, skin,
                 clamp_attraction=False, history=None, domain=None, rmax=None,
                 y_origin=0.0, from_refs=False, prime=True, audit=True, master_skin=None,
                 master_refs=None):
        self.grains = grains
        self.walls = walls
        self.L = float(length)
        self.skin = float(skin)
        self.domain = domain
        if rmax is None:
            rmax = float(grains.col(K.R).max()) if grains.n_own else 0.5
        prm = np.zeros(K.NPARAM)
        prm[K.P_KN], prm[K.P_KS], prm[K.P_GAMMA], prm[K.P_MU] = kn, ks, gamma, mu
        prm[K.P_CLAMP] = 1.0 if clamp_attraction else 0.0
        prm[K.P_DT] = dt
        prm[K.P_L] = self.L
        prm[K.P_SKIN] = skin
        prm[K.P_WALLR] = walls.radius
        prm[K.P_CELL] = 2.0 * rmax + skin
        self.rmax = float(rmax)
        prm[K.P_Y0] = y_origin
        self.prm = prm
        # a frictionless scene carries no spin and no history
        self.frictional = bool(mu > 0.0 and ks > 0.0)
        # the energy audit (dashpot, slip and opening losses) costs ~15% of the pair
        # loop; without it numba compiles loops that skip it, trajectories unchanged
        self.audit = bool(audit)
        self.accs = np.zeros((4, FIX_LEN), np.int64)
        self.step = 0
        self.rebuilds = 0
        self.rebuild_seconds = 0.0      # one rank: wall-clock time in rebuilds (bench)
        # steps whose integrator pass did not track the displacements, their bound ruling
        # a rebuild out (``integrate.grown_bound``)
        self.untracked_steps = 0
        empty = np.zeros(0, np.int64)
        self.pa = self.pb = self.wi = self.wk = empty
        self.runs = (empty, empty)         # each grain's run of the pair list
        self.S = np.zeros(0)
        self.WS = np.zeros(0)
        self.F = np.zeros((grains.ids.size, K.NF))
        self.A = np.zeros((grains.ids.size, K.NA))
        # radii never change: the neighbour search's split into small and large grains
        # is chosen once (it changes the cost of a search, never the list)
        self._rsplit = split_radius(grains.col(K.R), self.skin)
        self._unsorted = SORT_EVERY
        # a two-level list (``neighbors.master_skin_for``): a master list of a wider
        # skin, searched only when the displacements since its build may have brought in
        # a pair it lacks, and the working list filtered from it at every build
        # (ARCHITECTURE.md). On several ranks the domain's (its halos are sized for it);
        # on one, ``master_skin`` None asks the rule, 0 is a single list.
        if domain is not None:
            master_skin = domain.master_skin
        elif master_skin is None:
            master_skin = master_skin_for(self.skin, grains.n_own, self.L, rmax)
        self.master_skin = master_skin if master_skin and master_skin > self.skin else None
        self.mpa = None
        self.mk = empty
        # a restart's master references (the owned rows' positions at the master build
        # of the interrupted run), used once by the build below
        self._restart_mref = master_refs if self.master_skin is not None else None
        self.master_builds = 0
        if history is None:
            history = (np.zeros(0, np.int64), np.zeros(0))
        self.rebuild(history, from_refs=from_refs)
        if prime:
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
    def history_rows(self):
        """One row per (owned grain, partner) copy: (owner id, partner id, s), sorted."""
        g = self.grains
        return history_rows(g.ids, g.n_own, self.pa, self.pb, self.S, self.wi, self.wk,
                            self.WS, self.walls.ids)

    def saved_state(self):
        """Copies of everything a checkpoint of this moment needs (per rank, cheap: no
        sorting), for ``Simulation`` to write the last good state after a failure."""
        g = self.grains
        n = g.n_own
        return {"ids": g.ids[:g.n_tot].copy(), "n_own": n, "G": g.G[:n].copy(),
                "C": g.C[:n].copy(), "F": self.force_rows(slice(0, n)),
                "pa": self.pa.copy(), "pb": self.pb.copy(), "S": self.S.copy(),
                "wi": self.wi.copy(), "wk": self.wk.copy(), "WS": self.WS.copy(),
                "walls": self.walls.state.copy(), "step": self.step,
                "rebuilds": self.rebuilds, "MR": self.master_refs()}

    def master_refs(self):
        """A copy of the owned rows' master references (two-level list), or None."""
        if self.master_skin is None or self.mpa is None:
            return None
        return self._mref.copy()

    def _strip_geometry(self):
        if self.domain is None:
            return 0.0, self.L, True
        return self.domain.cell_range()

    def rebuild(self, history=None, from_refs=False, moved2=None, master=False):
        """New neighbour lists from the current positions, or, with ``from_refs``, from
        the reference positions of the last build (a restart rebuilds exactly the list
        the interrupted run had). ``moved2``: the largest squared displacement of any
        grain (on any rank) since the last build, when the caller has it from the step's
        extremes (``rebuild_needed``'s); the far-jump check then needs no pass over the
        grains and no collective. ``master``: a master build even where the master list
        would still do (``bench``'s warm-up)."""
        g, w = self.grains, self.walls
        carry = None
        will_sort = self._unsorted + 1 >= SORT_EVERY
        # a working build (two-level list): the master list still holds every pair the
        # working list can need (the pair displacement bound since the master's build
        # within the skins' difference)
        working = False
        if (self.master_skin is not None and not from_refs and self.mpa is not None
                and not master):
            assert self._mref.shape[0] == g.n_own     # no row moves between master builds
            ext = displacement_extremes(g.G, g.C, self._mref, g.n_own, self.L)
            if self.domain is not None:
                ext = self.domain.world.max_array(ext)
            sd = self.master_skin - self.skin
            working = (4.0 * ext[4] <= sd * sd
                       or (ext[0] + ext[1]) ** 2 + (ext[2] + ext[3]) ** 2 <= sd * sd)
        if working:
            will_sort = False
        if history is None:
            if self.frictional:
                # the old lists' histories are carried into the new ones by rows, both
                # lists in the global order (no hash table): the rows they were built on
                carry = (self.pa, self.pb, self.runs, self.S, self.wi, self.wk, self.WS,
                         g.ids[:g.n_tot].copy(), g.n_own)
                omk = self.mk
            else:
                history = _NO_HISTORY
        if not from_refs:
            n = g.n_own
            if moved2 is not None:
                jump = moved2 > self.prm[K.P_CELL] ** 2
            else:
                jump = max_jump2(g.G, g.C, n, self.L) > self.prm[K.P_CELL] ** 2
                if self.domain is not None:
                    jump = self.domain.world.any(jump)
            if jump:
                dx = g.G[:n, K.X] - g.C[:n, K.XREF]
                dx -= self.L * np.rint(dx / self.L)
                dy = g.G[:n, K.Y] - g.C[:n, K.YREF]
                far = dx * dx + dy * dy > self.prm[K.P_CELL] ** 2
                raise SimulationError(
                    f"step {self.step}: grain(s) {g.ids[:n][far][:5].tolist()} moved "
                    "farther than a neighbour cutoff since the last neighbour-list build"
                    + self._speed_note())
            g.C[:n, K.XREF] = g.G[:n, K.X]
            g.C[:n, K.YREF] = g.G[:n, K.Y]
            w.state[:, K.WYREF] = w.state[:, K.WY]
            w.state[:, K.WOFFREF] = w.state[:, K.WOFF]
        kept = None
        # a restart of a two-level list: the master list is rebuilt from the master
        # references (ghosts, order and pairs as at the interrupted run's master build),
        # the working references put back afterwards
        wref = None
        if from_refs and self._restart_mref is not None:
            n = g.n_own
            wref = g.C[:n][:, [K.XREF, K.YREF]].copy()
            g.C[:n, K.XREF] = self._restart_mref[:, 0]
            g.C[:n, K.YREF] = self._restart_mref[:, 1]
            self._restart_mref = None
            moved_before = self.domain.migrated if self.domain is not None else 0
        if self.domain is not None and not working:
            if not from_refs:
                self.domain.rebalance(self.step)
            history, kept = self.domain.migrate(self, history)
            if wref is not None and (self.domain.migrated != moved_before
                                     or g.n_own != wref.shape[0]):
                raise SimulationError("restart: a grain left the strip of its master "
                                      "reference position")
        self.ensure_force_capacity()
        if not working:
            self._unsorted += 1
        if will_sort:
            # F and A travel with their grains: A holds their energy audit, and their
            # forces matter when a rebuild is asked for between two advances
            perm = owned_order(g.C, g.ids, g.n_own, self.prm)
            g.permute_owned(perm, self.F, self.A)
            self._unsorted = 0
            if wref is not None:
                wref = wref[perm]
            if carry is not None:
                inv = np.empty(perm.size, np.int64)
                inv[perm] = np.arange(perm.size)
                kept = inv if kept is None else np.where(kept >= 0, inv[kept], -1)
        if self.domain is not None and not working:
            self.domain.borders(self)
        self.ensure_force_capacity()
        xo, width, periodic = self._strip_geometry()
        if self.master_skin is None:
            self.pa, self.pb, self.runs = find_pairs(g.G, g.C, g.ids, g.n_own, g.n_tot,
                                                     self.prm, self.skin, xo, width,
                                                     periodic, self._rsplit)
        else:
            if not working:
                self.mpa, self.mpb, self.mruns = find_pairs(
                    g.G, g.C, g.ids, g.n_own, g.n_tot, self.prm, self.master_skin, xo,
                    width, periodic, self._rsplit)
                self._mref = g.C[:g.n_own][:, [K.XREF, K.YREF]].copy()
                self.master_builds += 1
            if wref is not None:
                n = g.n_own
                g.C[:n, K.XREF] = wref[:, 0]
                g.C[:n, K.YREF] = wref[:, 1]
                if self.domain is not None:
                    self.domain.ghost_refs(self)
            self.pa, self.pb, self.runs, self.mk = filter_pairs(
                g.G, g.C, self.mpa, self.mpb, *self.mruns, self.skin, self.L, from_refs)
        self.wi, self.wk = find_wall_pairs(g.G, g.C, g.n_own, w.gx, w.start, w.ids, w.state,
                                           self.L, w.radius, self.skin, self.rmax)
        self.S = np.zeros(self.pa.size)
        self.WS = np.zeros(self.wi.size)
        if carry is not None and working:
            # the old and the new working lists are subsequences of one master list
            lost = carry_by_master(omk, carry[3], self.mk, self.S)
            same = np.zeros(0, np.int64)
            lost += carry_wall_history(same, same, g.n_own, carry[4], carry[5], carry[6],
                                       self.wi, self.wk, self.WS)
        elif carry is not None:
            lost = self._carry(carry, kept, history)
        else:
            lost = self._look_up(history)
        if self.domain is not None and self.frictional:
            lost = int(self.domain.world.int_sum(np.array([lost]))[0])
        if lost:
            raise SimulationError(
                f"step {self.step}: {lost} contact histories lost at a "
                "neighbour-list rebuild (two grains' displacements since the last build "
                "differed by more than the skin)"
                + self._speed_note())
        self.rebuilds += 1

    def _carry(self, carry, kept, arrived):
        """Carry the old lists' histories into the new ones by rows (``kept``: each old
        owned row's new row, None when no row moved), then give the grains that arrived
        the histories they brought (``arrived``: keys and values). Returns the number of
        histories of owned grains not found again."""
        g, w = self.grains, self.walls
        opa, opb, (ostart, oend), oS, owi, owk, oWS, old_ids, n_old_own = carry
        if kept is None and old_ids.size == g.n_tot:
            oldrow = newrow = np.zeros(0, np.int64)      # the same rows
        else:
            if kept is None:
                kept = np.arange(n_old_own)
            newrow, oldrow = row_maps(old_ids, n_old_own, kept, g.ids, g.n_tot)
        n = g.n_own
        lost = carry_pair_history(oldrow, newrow, n, ostart, oend, opa, opb, oS,
                                  *self.runs, self.pa, self.pb, self.S)
        lost += carry_wall_history(oldrow, newrow, n, owi, owk, oWS, self.wi, self.wk,
                                   self.WS)
        keys, s = arrived if arrived is not None else _NO_HISTORY
        if keys.size:
            # every history a migrant brought is of a grain owned here now, so it must
            # be found in the new lists (most were carried already: equal values)
            new = np.zeros(g.n_tot, np.bool_)
            new[:n] = (oldrow[:n] < 0) | (oldrow[:n] >= n_old_own)
            tk, ts = history_table(keys, s)
            found = np.zeros(tk.size, np.bool_)
            lookup_new_rows(new, g.ids, g.ids, self.pa, self.pb, tk, ts, self.S, found,
                            False)
            lookup_new_rows(new, g.ids, w.ids, self.wi, self.wk, tk, ts, self.WS, found,
                            True)
            lost += int(np.count_nonzero(tk != -1)) - int(np.count_nonzero(found))
        return lost

    def _look_up(self, history):
        """Histories from a table of (key, s) (a restart; frictionless: none). Returns
        the number of histories of owned grains not found again."""
        g, w = self.grains, self.walls
        keys, s = history
        if not (self.frictional and keys.size):
            return 0
        tk, ts = history_table(keys, s)
        found = np.zeros(tk.size, np.bool_)
        f1 = lookup_history(g.ids[self.pa], g.ids[self.pb], tk, ts, self.S, found)
        f2 = lookup_history(g.ids[self.wi], w.ids[self.wk], tk, ts, self.WS, found)
        if self.domain is None:
            return keys.size - f1 - f2
        # a rank holds histories of pairs it no longer lists; those of pairs with an
        # owned grain must all be found again
        return lost_histories(tk, found, id_set(g.ids[:g.n_own]))

    def _speed_note(self):
        """The diagnosis of a grain that outran the lists: its speed against the skin."""
        g = self.grains
        n = g.n_own
        v2 = float(np.max(g.G[:n, K.VX] ** 2 + g.G[:n, K.VY] ** 2, initial=0.0))
        if self.domain is not None:
            v2 = self.domain.world.max(v2)
        step = math.sqrt(v2) * self.dt
        return (f"; the fastest grain moves {step:.3g} per step (skin/2 = "
                f"{0.5 * self.skin:g}): an unstable integration — reduce run.dt (now "
                f"{self.dt:.4g}) — or a grain shot out by a huge overlap")

    def ensure_force_capacity(self):
        """F and A with a row for every row of the grain store (grown together)."""
        cap = self.grains.ids.size
        if self.F.shape[0] < cap:
            self.F, self.A = (np.concatenate([X, np.zeros((cap - X.shape[0], X.shape[1]))])
                              for X in (self.F, self.A))

    def force_rows(self, sel):
        """Rows ``sel`` of F and A as one row of eight (``layout.N_FORCE_ROW``), for
        checkpoints and migration (a copy)."""
        return np.concatenate([self.F[sel, :3], self.A[sel]], axis=1)

    def put_force_rows(self, lo, rows):
        """Store rows of eight (``force_rows``) at rows lo, lo + 1, ... of F and A."""
        m = rows.shape[0]
        self.F[lo:lo + m, :3] = rows[:, :3]
        self.A[lo:lo + m] = rows[:, 3:]

    # ---- stepping ------------------------------------------------------------------
    @property
    def audit_rows(self):
        """What the force kernels take as their audit argument ``A``."""
        return self.A if self.audit else None

    def forces(self, advance_history=True):
        g, w = self.grains, self.walls
        if advance_history:
            S, WS, dth, A = self.S, self.WS, self.prm[K.P_DT], self.audit_rows
        else:
            # the kernels reset and truncate the histories they are given: give copies
            S, WS, dth, A = self.S.copy(), self.WS.copy(), 0.0, None
        local_forces(g.G, self.F, g.n_tot, self.pa, self.pb, S, self.wi, self.wk,
                     WS, w.gx, w.side, w.state, self.prm, self.frictional, self.accs,
                     dth, A)
        if self.domain is None:
            set_wall_forces(w.state, self.accs)
        else:
            self.domain.reduce_wall_forces(w.state, self.accs)

    def prime(self):
        """Forces and torques of the current state, without moving anything and without
        advancing the shear histories or the energy audit. On several ranks the ghosts
        are refreshed first: between steps their velocities are the half-step ones of
        the last exchange, and the dashpot of a contact across a strip edge would then
        differ from one rank's (the step strain's G did, by 1e-8 relative)."""
        if self.domain is not None:
            self.domain.forward(self)
        self.forces(advance_history=False)
        g = self.grains
        close_step(g.G, self.F, g.C, g.n_own, self.prm, self.frictional, False, False)

    def affine_shear(self, eps, yb):
        """Homogeneous shear step of grains and top wall; histories follow (SPEC §7).
        Forces are stale afterwards: call ``prime``."""
        g, w = self.grains, self.walls
        h = w.h
        _affine_shear(g.G, g.n_tot, self.pa, self.pb, self.S, self.wi, self.wk, self.WS,
                      w.gx, w.side, w.state, self.prm, eps, yb, h)
        w.state[1, K.WOFF] += eps * h

    def advance(self, nsteps):
        """Advance ``nsteps`` whole steps; afterwards velocities and forces are those of
        the final positions (a synchronised state, fit for measuring and checkpoints)."""
        if self.domain is not None:
            return self.domain.advance(self, nsteps)
        g, w = self.grains, self.walls
        remaining = int(nsteps)
        phase = 0
        while remaining > 0:
            done, status, moved2, untracked = _advance(
                g.G, self.F, g.C, g.n_own, self.pa, self.pb, self.S, self.wi, self.wk,
                self.WS, w.gx, w.side, w.state, self.prm, self.frictional, self.accs,
                remaining, phase, self.audit_rows)
            remaining -= done
            self.untracked_steps += untracked
            self.step += done
            if status == REBUILD:
                t0 = time.perf_counter()
                self.rebuild(moved2=moved2)
                self.rebuild_seconds += time.perf_counter() - t0
                phase = 1
            else:
                phase = 0
