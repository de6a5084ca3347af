"""Parallel layout: strips along x, ghosts, migration and global reductions.

The only module that imports mpi4py. ``World`` wraps the communicator with the
reductions the rest of mpigran needs (exact float sums, integer sums, gathers to rank
0); ``StripDomain`` cuts the periodic box into one strip per rank, keeps the ghosts of
each strip up to date every step and migrates grains at neighbour-list rebuilds.
"""
import os
import sys
import time

import numpy as np
from mpi4py import MPI

from .kernels.exact import exact_sum, exact_partials, fix_merge_ranks, FIX_LEN
from .kernels import layout as K
from .kernels.integrate import (open_step, close_step, walls_open, walls_close,
                                rebuild_needed, ref_extremes, grown_bound, bound_safe,
                                next_tracks, N_EXT)
from .kernels.loop import local_forces
from .kernels.neighbors import (id_set, keys_touching, pack_rows,
                                pack_rows_at,
                                ghost_slots, unpack_rows,
                                leaving_histories, kept_rows, fill_holes, strip_owners,
                                edge_ghosts)


class World:
    def __init__(self, comm=None):
        self.comm = comm if comm is not None else MPI.COMM_WORLD
        self.rank = self.comm.Get_rank()
        self.size = self.comm.Get_size()

    @property
    def root(self):
        return self.rank == 0

    def exact_sum(self, terms):
        """Correctly rounded global sum: the same bits on any number of ranks."""
        terms = np.ascontiguousarray(terms, dtype=np.float64)
        if self.size == 1:
            return float(exact_sum(terms))
        parts = self.comm.allgather(exact_partials(terms))
        return float(exact_sum(np.concatenate(parts)))

    def int_sum(self, a):
        return self._allreduce(np.asarray(a, dtype=np.int64), MPI.SUM)

    def _allreduce(self, a, op):
        if self.size == 1:
            return a
        out = np.empty_like(a)
        self.comm.Allreduce(np.ascontiguousarray(a), out, op=op)
        return out

    def max(self, x):
        return x if self.size == 1 else self.comm.allreduce(x, op=MPI.MAX)

    def max_array(self, a):
        """Elementwise maximum over the ranks (exact)."""
        return self._allreduce(np.asarray(a, dtype=np.float64), MPI.MAX)

    def any(self, flag):
        return bool(flag) if self.size == 1 else self.comm.allreduce(bool(flag), op=MPI.LOR)

    def gather(self, obj):
        """List of every rank's object on rank 0, None elsewhere."""
        if self.size == 1:
            return [obj]
        return self.comm.gather(obj, root=0)

    def bcast(self, obj):
        return obj if self.size == 1 else self.comm.bcast(obj, root=0)

    def allgather(self, obj):
        return [obj] if self.size == 1 else self.comm.allgather(obj)

    def alltoall(self, objs):
        """objs[r] goes to rank r; returns what every rank sent to this one."""
        return list(objs) if self.size == 1 else self.comm.alltoall(objs)

    # point to point, for streaming rows to the writer (``rows.stream``)
    _STREAM_TAG = 77

    def send_to_root(self, obj):
        self.comm.send(obj, dest=0, tag=self._STREAM_TAG)

    def recv_from(self, rank):
        return self.comm.recv(source=rank, tag=self._STREAM_TAG)

    def barrier(self):
        if self.size > 1:
            self.comm.Barrier()

    def abort(self, code=1):
        """End every rank at once (a failing rank must not leave the others hung)."""
        sys.stdout.flush()
        sys.stderr.flush()
        if self.size > 1:
            self.comm.Abort(code)
        os._exit(code)


_WORLD = None


def mpi_versions():
    """{"mpi4py": version, "MPI": the MPI library's own version line}, for provenance."""
    import mpi4py
    try:
        lib = MPI.Get_library_version().strip().splitlines()[0]
    except Exception:       # an MPI without the call: its standard version then
        lib = "MPI %d.%d" % MPI.Get_version()
    return {"mpi4py": mpi4py.__version__, "MPI": lib}


def self_world():
    """A one-rank world of this process alone (a serial run inside an MPI job)."""
    return World(MPI.COMM_SELF)


def world():
    global _WORLD
    if _WORLD is None:
        _WORLD = World()
    return _WORLD



class DecompositionError(ValueError):
    """A rank count the box cannot be cut into."""


# ghost fields refreshed every step (the first columns of G: X, Y, VX, VY, W)
_NFWD = 5
assert (K.X, K.Y, K.VX, K.VY, K.W) == tuple(range(_NFWD))


def _most_strips(length, halo):
    """The most strips of at least ``halo`` a box ``length`` wide cuts into (as the
    constructor divides: ``length / P >= halo``, in floating point)."""
    best = max(1, int(length // halo))
    while length / (best + 1) >= halo:
        best += 1
    while best > 1 and length / best < halo:
        best -= 1
    return best


class StripDomain:
    """One strip of the periodic box per rank, along x.

    Rank r owns the grains whose position at the last neighbour-list build lies in
    [r l/P, (r+1) l/P). Grains within R_i + R_max + skin of a strip edge (the farthest
    they can be listed with a grain across it) are ghosts of the neighbour strip,
    chosen at each build and refreshed every step at their owner's wrapped coordinates
    (the minimum image does the rest). Grains whose build position left the strip
    migrate at the build with their shear histories.
    """

    def __init__(self, world, length, rmax, skin, master_skin=None):
        self.world = world
        self.P = world.size
        self.rank = world.rank
        self.L = float(length)
        # a two-level list (``neighbors.master_skin_for``; None: a single list): halos
        # and ghosts for the master list's skin
        self.master_skin = master_skin if master_skin and master_skin > skin else None
        working = skin
        skin = self.master_skin or skin
        self.halo = 2.0 * rmax + skin
        self.rmax = float(rmax)
        self.skin = float(skin)
        self.width = self.L / self.P
        if self.width < self.halo:
            two = ""
            if self.master_skin is not None:
                two = (f" (with the two-level list's master skin {self.master_skin:.4g}; "
                       f"MPIGRAN_MASTER_SKIN=off: one list, at most "
                       f"{_most_strips(self.L, 2.0 * rmax + working)} ranks)")
            raise DecompositionError(
                f"{self.P} ranks: strips of width {self.width:.4g} are narrower than the "
                f"neighbour cutoff {self.halo:.4g} (2 R_max + skin); at most "
                f"{_most_strips(self.L, self.halo)} ranks fit this box{two}")
        # the strip edges: rank r owns [edges[r], edges[r + 1]); equal at the start,
        # moved at rebuilds so that the ranks' work is equal (``rebalance``)
        self.edges = np.array([r * self.width for r in range(self.P)] + [self.L])
        self.lo = self.edges[self.rank]
        self.hi = self.edges[self.rank + 1]
        # off unless asked for (``MPIGRAN_BALANCE=on``): see ``rebalance``
        self.balance = self.P > 1 and os.environ.get("MPIGRAN_BALANCE", "") in ("on", "1")
        self._busy_at = 0.0                # compute seconds at the last rebalance
        self._steps_at = 0
        self.rebalances = 0
        self.left = (self.rank - 1) % self.P
        self.right = (self.rank + 1) % self.P
        self.neighbours = self._slots_of(self.rank, self.P)
        self.send_idx = {}
        self.recv_slices = {}
        self.migrated = 0          # grains sent away, for diagnostics and tests
        self.timers = {"compute": 0.0, "halo": 0.0, "rebuild": 0.0, "reduce": 0.0,
                       "steps": 0}
        self.comm = world.comm
        self._shm_init()
        self._wall_buf = np.zeros((self.P, 4, FIX_LEN), np.int64)
        # the step's one collective: wall accumulators and the displacement extremes
        self._nrow_ext = -(-N_EXT // FIX_LEN)
        self._step_send = np.zeros((4 + self._nrow_ext, FIX_LEN), np.int64)
        self._step_recv = np.zeros((self.P, 4 + self._nrow_ext, FIX_LEN), np.int64)
        self._ext = np.zeros(N_EXT)
        self._ext_all = np.zeros(N_EXT)

    # ---- layout ----------------------------------------------------------------------
    def owner(self, x):
        """The rank whose strip holds each x in [0, L) (an array's shape, or a scalar's)."""
        a = np.asarray(x, np.float64)
        return strip_owners(a.reshape(-1), self.edges).reshape(a.shape)

    def rebalance(self, step):
        """Move the strip edges so that every rank's compute time per step would be
        equal, from each rank's measured compute seconds since the last move (at a
        neighbour-list build, before the migration, on every rank alike: every rank
        computes the same edges from the same gathered times). Since no bit of a
        trajectory depends on where the edges are, they may follow measured times. Each
        move goes half way to the balance, by at most a quarter halo per edge, and keeps
        every strip at least half its equal width and wider than the halo; differences
        below 1% are left alone.

        Off unless ``MPIGRAN_BALANCE=on``: it pays where one rank is slower for seconds
        at a time (a denser strip, a slower or busier core). On the 2-vCPU host of
        docs/BENCHMARKS.md (session 12) the strips of the bench states hold equal work
        to 1-2%, and which rank is slower changes every few tens of steps, faster than
        rebuilds come: the edges then chased the noise and two-rank runs were no faster
        (median of five paired ratios 0.95)."""
        if not self.balance:
            return False
        busy = self.timers["compute"] - self._busy_at
        steps = step - self._steps_at
        if busy < 0.0 or steps < 0:
            # the timers were reset (a benchmark's warm-up), or a restart: start again
            busy = steps = 0
        times = np.array(self.world.allgather(busy), dtype=np.float64)
        if steps < 20 or times.min() <= 0.0:
            if steps == 0:
                self._busy_at, self._steps_at = self.timers["compute"], step
            return False
        self._busy_at, self._steps_at = self.timers["compute"], step
        rate = times / steps                        # seconds per step on each rank
        if rate.max() < 1.01 * rate.min():
            return False
        w = np.diff(self.edges)
        # time per unit length on each strip; widths in inverse proportion balance it
        dens = rate / w
        target = self.L * (1.0 / dens) / np.sum(1.0 / dens)
        new = w + 0.5 * (target - w)
        wmin = max(0.5 * self.width, self.halo * (1.0 + 1e-6))
        edges = np.concatenate([[0.0], np.cumsum(new)])
        most = 0.25 * self.halo
        edges[1:-1] = np.clip(edges[1:-1], self.edges[1:-1] - most, self.edges[1:-1] + most)
        edges[-1] = self.L
        if np.diff(edges).min() < wmin:
            return False
        self.edges = edges
        self.lo = edges[self.rank]
        self.hi = edges[self.rank + 1]
        self.rebalances += 1
        return True

    def cell_range(self):
        if (self.hi - self.lo) + 2.0 * self.halo >= self.L:
            # two strips: the strip and its halos would wrap onto themselves
            return 0.0, self.L, True
        return self.lo - self.halo, (self.hi - self.lo) + 2.0 * self.halo, False

    # ---- the halo through shared memory (neighbours on this node) ----------------------
    def _shm_init(self):
        """Whether the every-step ghost refresh goes through shared memory: when every
        neighbour runs on this node (``MPI_COMM_TYPE_SHARED``), each rank packs the rows
        its neighbours need into a window of its own, which they copy from directly.
        ``MPIGRAN_HALO=messages`` keeps point-to-point messages (as between nodes). The
        windows live until MPI ends (freeing them is collective, and a failing rank must
        not leave the others waiting in it)."""
        self._win = None
        self._win_cap = 0
        self._peer_views = {}
        self.shm = False
        if self.comm is None:           # a layout without a communicator (tests)
            return
        want = bool(self.neighbours) and os.environ.get("MPIGRAN_HALO", "") != "messages"
        node = self.comm.Split_type(MPI.COMM_TYPE_SHARED)
        local = False
        if want:
            mine = MPI.Group.Translate_ranks(self.comm.Get_group(), self.neighbours,
                                             node.Get_group())
            local = all(r != MPI.UNDEFINED for r in mine)
        # every rank of the job takes the same path (the windows are collective)
        if self.comm.allreduce(1 if local else 0, op=MPI.MIN) != 1:
            node.Free()
            return
        self.shm = True
        self._node = node
        self._node_rank = dict(zip(self.neighbours, mine))

    @staticmethod
    def _slots_of(rank, P):
        """The neighbour strips of ``rank`` in order (one, or two): a rank's
        ``neighbours``, and the slots of its shared-memory window."""
        return sorted({(rank - 1) % P, (rank + 1) % P} - {rank})

    def _shm_fit(self):
        """(Re)allocate the windows, collectively, when a rank's sends outgrow them."""
        need = max((idx.size for idx in self.send_idx.values()), default=0)
        need = self.comm.allreduce(need, op=MPI.MAX)
        if self._win is not None and need <= self._win_cap:
            return
        if self._win is not None:
            self._win.Unlock_all()
            self._win.Free()
            self._win = None
        cap = int(1.25 * need) + 64
        nslot = len(self.neighbours)
        nbytes = 2 * nslot * cap * _NFWD * 8
        self._win = MPI.Win.Allocate_shared(nbytes, 8, comm=self._node)
        self._win.Lock_all(MPI.MODE_NOCHECK)
        self._win_cap = cap
        buf, _ = self._win.Shared_query(self._node.Get_rank())
        self._own_view = np.frombuffer(buf, np.float64).reshape(2, nslot, cap, _NFWD)
        # the same, each parity's slots as one flat table (``ghost_slots``' places)
        self._own_flat = self._own_view.reshape(2, nslot * cap, _NFWD)
        self._peer_views = {}
        for r in self.neighbours:
            rb, _ = self._win.Shared_query(self._node_rank[r])
            slots = self._slots_of(r, self.P)
            view = np.frombuffer(rb, np.float64).reshape(2, len(slots), cap, _NFWD)
            # the slot of r's window that holds this rank's ghosts
            self._peer_views[r] = view[:, slots.index(self.rank)]

    def shm_pack(self, e, parity):
        """Gather every ghost's row into this rank's window and publish it (the opening
        drift of a run of steps, which has no fused pass to write them)."""
        g = e.grains
        for j, r in enumerate(self.neighbours):
            idx = self.send_idx[r]
            pack_rows(g.G, idx, _NFWD, self._own_view[parity, j, :idx.size])
        self._win.Sync()

    def shm_pack_rest(self, e, parity):
        """After a fused ``close_step`` that wrote each ghost's row into this rank's
        window (``_slot``), the rows a second neighbour also needs; then the window is
        published (before the step's collective)."""
        if self._dup_rows.size:
            pack_rows_at(e.grains.G, self._dup_rows, self._dup_at, _NFWD,
                         self._own_flat[parity])
        self._win.Sync()

    def shm_unpack(self, e, parity):
        """Copy the ghosts' rows from the neighbours' windows (after the collective that
        followed their packing)."""
        g = e.grains
        self._win.Sync()
        for r in self.neighbours:
            sl = self.recv_slices[r]
            unpack_rows(g.G, sl.start, _NFWD, self._peer_views[r][parity, :sl.stop - sl.start])

    def select_owned(self, grains):
        """This rank's share of a full grain store (by reference position)."""
        from .state import Grains
        n = grains.n_own
        mine = np.nonzero(self.owner(grains.C[:n, K.XREF]) == self.rank)[0]
        return Grains(grains.G[mine].copy(), grains.C[mine].copy(), grains.ids[mine].copy(),
                      mine.size)

    # ---- migration and ghosts (at neighbour-list builds) -------------------------------
    def migrate(self, e, history=None):
        """Send owned grains whose build position left the strip to their new owner,
        with their shear histories (partner id, s) and audit accumulators.

        ``history`` None: the histories leaving with a grain are read from the current
        lists' rows (``leaving_histories``) and the rest stay in the lists, to be
        carried by rows (``engine.carry_pair_history``). Returns ((keys, s) the
        migrants brought, kept): kept[o] is the new row of old owned row o, -1 if it
        left. ``history`` given (a restart, a frictionless scene): the table of
        (key, s) extended by what the migrants brought, and None."""
        g = e.grains
        n = g.n_own
        dest = strip_owners(g.C[:n, K.XREF], self.edges)
        away = dest != self.rank
        # on up to three strips every other strip is a neighbour: no grain can skip one
        if self.P > 3:
            far = away & (dest != self.left) & (dest != self.right)
            if self.world.any(far.any()):
                bad = g.ids[:n][far]
                from .engine import SimulationError
                raise SimulationError(
                    f"step {e.step}: grain(s) {bad[:5].tolist()} moved farther than a "
                    "strip since the last neighbour-list build")
        by_rows = history is None
        if by_rows:
            drow = np.full(g.n_tot, -1, np.int64)
            drow[:n][away] = dest[away]
            kept = kept_rows(~away, n)
        else:
            keys, s = history
            kept = None
        out = {}
        for r in self.neighbours:
            sel = np.nonzero(dest == r)[0]
            if by_rows:
                hk, hs = leaving_histories(g.ids, e.walls.ids, drow, r, e.pa, e.pb, e.S,
                                           e.wi, e.wk, e.WS)
            else:
                m = keys_touching(keys, id_set(g.ids[sel]))
                hk, hs = keys[m], s[m]
            out[r] = (g.ids[sel].copy(), g.G[sel].copy(), g.C[sel].copy(),
                      e.force_rows(sel), hk, hs)
        nleave = int(away.sum())
        self.migrated += nleave
        if nleave:
            # the leavers' rows are filled from the end (the storage order decides no
            # bit; ``kept_rows`` gives the same moves)
            keep = ~away
            fill_holes(g.G, keep, n)
            fill_holes(g.C, keep, n)
            fill_holes(e.F, keep, n)
            fill_holes(e.A, keep, n)
            g.n_own = fill_holes(g.ids.reshape(-1, 1), keep, n)
        g.n_ghost = 0
        received = self._exchange(out)
        allk, alls = ([], []) if by_rows else ([keys], [s])
        for ids, G, C, F, hk, hs in received:
            m = ids.size
            g.ensure_capacity(g.n_own + m)
            e.ensure_force_capacity()
            g.G[g.n_own:g.n_own + m] = G
            g.C[g.n_own:g.n_own + m] = C
            e.put_force_rows(g.n_own, F)
            g.ids[g.n_own:g.n_own + m] = ids
            g.n_own += m
            allk.append(hk)
            alls.append(hs)
        # a key may come twice (both grains' copies); they are equal and the history
        # table keeps one
        keys_s = ((np.concatenate(allk), np.concatenate(alls)) if allk
                  else (np.zeros(0, np.int64), np.zeros(0)))
        return keys_s, kept

    def borders(self, e):
        """Choose the ghosts: owned grains that can be listed with a grain across a strip
        edge go to that neighbour (once per neighbour, even when P = 2 makes both edges
        face it). A pair is listed when its reference positions are closer than
        R_i + R_j + skin, so grain i is needed across an edge only within
        R_i + R_max + skin of it, not within the whole cutoff 2 R_max + skin: with the
        paper's radii (mean 0.5, max 0.9) a third of the old ghosts had no partner. The
        pair list is the same."""
        g = e.grains
        n = g.n_own
        # a margin far above rounding and far below a grain
        add = self.rmax + self.skin + 1e-9 * (self.L + 1.0)
        # the flags of the edges each neighbour faces (1: the low edge, 2: the high)
        masks = [(1 if r == self.left else 0) | (2 if r == self.right else 0)
                 for r in self.neighbours]
        masks += [0] * (2 - len(masks))
        ia, ib = edge_ghosts(g.G, g.C, n, float(self.lo), float(self.hi), add, self.rmax,
                             1, 2, masks[0], masks[1])
        out = {}
        self.send_idx = {}
        for r, idx in zip(self.neighbours, (ia, ib)):
            self.send_idx[r] = idx
            out[r] = (g.ids[idx], g.G[idx], g.C[idx])
        received = self._exchange(out)
        start = n
        self.recv_slices = {}
        total = sum(p[0].size for p in received)
        g.ensure_capacity(n + total)
        for r, (ids, G, C) in zip(self.neighbours, received):
            m = ids.size
            g.G[start:start + m] = G
            g.C[start:start + m] = C
            g.ids[start:start + m] = ids
            self.recv_slices[r] = slice(start, start + m)
            start += m
        g.n_ghost = start - n
        self._fwd_recv = {r: np.empty((sl.stop - sl.start, _NFWD))
                          for r, sl in self.recv_slices.items()}
        self._fwd_send = {r: np.empty((self.send_idx[r].size, _NFWD))
                          for r in self.neighbours}
        if self.shm:
            self._shm_fit()
            lists = [self.send_idx[r] for r in self.neighbours]
            lists += [np.zeros(0, np.int64)] * (2 - len(lists))
            self._slot, self._dup_rows, self._dup_at = ghost_slots(n, lists[0], lists[1],
                                                                   self._win_cap)

    def ghost_refs(self, e):
        """Send the ghosts' reference positions anew (a restart of a two-level list,
        whose ghosts were chosen at their master references)."""
        g = e.grains
        out = {r: g.C[self.send_idx[r]][:, [K.XREF, K.YREF]] for r in self.neighbours}
        for r, refs in zip(self.neighbours, self._exchange(out)):
            sl = self.recv_slices[r]
            g.C[sl, K.XREF] = refs[:, 0]
            g.C[sl, K.YREF] = refs[:, 1]

    def _exchange(self, out):
        """Send one object to each neighbour and receive one from each (pickled: only at
        neighbour-list builds)."""
        reqs = [self.comm.isend(out[r], dest=r, tag=11) for r in self.neighbours]
        got = [self.comm.recv(source=r, tag=11) for r in self.neighbours]
        for q in reqs:
            q.wait()
        return got

    # ---- every step --------------------------------------------------------------------
    def forward(self, e):
        """Refresh the ghosts' positions, velocities and spins: packed by a kernel into
        preallocated buffers, sent without pickling, received in place."""
        g = e.grains
        reqs = []
        for r in self.neighbours:
            buf = self._fwd_send[r]
            pack_rows(g.G, self.send_idx[r], _NFWD, buf)
            reqs.append(self.comm.Isend(buf, dest=r, tag=12))
        for r in self.neighbours:
            rb = self._fwd_recv[r]
            self.comm.Recv(rb, source=r, tag=12)
            unpack_rows(g.G, self.recv_slices[r].start, _NFWD, rb)
        MPI.Request.Waitall(reqs)

    def reduce_wall_forces(self, Wst, accs):
        """Global wall forces from every rank's fixed-point accumulators: integer sums,
        so the walls move identically on every rank and for any rank count."""
        self.comm.Allgather(accs, self._wall_buf)
        fix_merge_ranks(self._wall_buf, Wst, K.WFX, K.WFY)

    def advance(self, e, nsteps):
        """The single-rank compiled loop, step by step, with the exchanges between.
        One collective per step: the grains' closing half kick and next drift need no
        wall force, so they run before the wall-force reduction, and each rank's
        extremes of the displacements since the last build (the rebuild decision of the
        next step, ``rebuild_needed``) ride as float bits with its wall accumulators in
        the same Allgather. ``self.timers`` accumulates seconds spent in compute
        kernels, the halo refresh, rebuilds (migration, ghosts, lists) and global
        reductions (waiting for the other ranks included); what the loop costs beyond
        them is Python overhead."""
        g, w = e.grains, e.walls
        nsteps = int(nsteps)
        if nsteps <= 0:
            return
        tm = self.timers
        clock = time.perf_counter
        skin = e.prm[K.P_SKIN]
        cap = 0.5 * e.prm[K.P_CELL]
        t0 = clock()
        ext = self._ext
        open_step(g.G, e.F, g.C, g.n_own, e.prm, e.frictional, ext)
        walls_open(w.state, e.prm)
        t1 = clock()
        if self.shm:
            # the first step's ghost rows, read after this collective (two-sided
            # messages here cost ~4.5 ms on MPICH's shared-memory path, a window 50 µs)
            self.shm_pack(e, e.step % 2)
        t1b = clock()
        self.comm.Allreduce(ext, self._ext_all, op=MPI.MAX)
        need = rebuild_needed(self._ext_all, w.state, skin, cap)
        moved2 = float(self._ext_all[4])
        # the global bound on the displacements since the build and the last pass's
        # largest squared speed, as in the loop of one rank (``loop.advance``)
        bound = np.sqrt(moved2)
        v2 = float(self._ext_all[5])
        dt = e.prm[K.P_DT]
        L = e.prm[K.P_L]
        t2 = clock()
        tm["compute"] += t1 - t0
        tm["halo"] += t1b - t1
        tm["reduce"] += t2 - t1b
        send = self._step_send
        recv = self._step_recv
        nacc = e.accs.shape[0]
        # the extremes ride as float bits in the rows after the accumulators
        ext_send = send[nacc:].reshape(-1)[:N_EXT].view(np.float64)
        for k in range(nsteps):
            t1 = clock()
            if need:
                if e.master_skin is not None:
                    # a working build filters the master list at the ghosts' positions
                    # of this step: refresh them first (a master build sends them anew)
                    if not self.shm:
                        self.forward(e)
                    else:
                        self.shm_unpack(e, e.step % 2)
                e.rebuild(moved2=moved2)
                bound = 0.0
                v2 = 0.0
                t2 = clock()
                tm["rebuild"] += t2 - t1
            else:
                if not self.shm:
                    self.forward(e)
                else:
                    self.shm_unpack(e, e.step % 2)
                t2 = clock()
                tm["halo"] += t2 - t1
            # after a fused close_step the owned rows are cleared (not after a rebuild,
            # which brings migrated grains' rows)
            clear_from = 0 if (k == 0 or need) else g.n_own
            local_forces(g.G, e.F, g.n_tot, e.pa, e.pb, e.S, e.wi, e.wk, e.WS, w.gx,
                         w.side, w.state, e.prm, e.frictional, e.accs, e.prm[K.P_DT],
                         e.audit_rows, clear_from)
            e.step += 1
            last = k == nsteps - 1
            track = last or next_tracks(bound, v2, w.state, skin, cap, dt, L)
            if not last and self.shm:
                # the next step's ghost rows go to this rank's window as the pass
                # writes them, read by the neighbours after this step's collective; two
                # buffers by parity, so a write never meets a read
                close_step(g.G, e.F, g.C, g.n_own, e.prm, e.frictional, True, True,
                           e.audit_rows, ext, self._slot, self._own_flat[e.step % 2], track)
            else:
                close_step(g.G, e.F, g.C, g.n_own, e.prm, e.frictional, not last, True,
                           e.audit_rows, ext, None, None, track)
            send[:nacc] = e.accs
            if not last:
                ext_send[:] = ext
            t3 = clock()
            if not last and self.shm:
                self.shm_pack_rest(e, e.step % 2)
            t3b = clock()
            tm["halo"] += t3b - t3
            self.comm.Allgather(send, recv)
            fix_merge_ranks(recv[:, :nacc], w.state, K.WFX, K.WFY)
            t4 = clock()
            walls_close(w.state, e.prm)
            if not last:
                walls_open(w.state, e.prm)
                allx = recv[:, nacc:].reshape(self.P, -1)[:, :N_EXT].view(np.float64)
                gext = allx.max(axis=0)
                need = None
                if not track:
                    e.untracked_steps += 1
                    v2 = float(gext[5])
                    bound = grown_bound(bound, v2, w.state, dt, L)
                    if bound_safe(bound, w.state, skin, cap):
                        need = False
                    else:
                        # the bound no longer rules a rebuild out: the extremes at the
                        # positions the pass left, one more collective
                        ref_extremes(g.G, g.C, g.n_own, L, ext)
                        self.comm.Allreduce(ext, self._ext_all, op=MPI.MAX)
                        gext = self._ext_all
                if need is None:
                    need = rebuild_needed(gext, w.state, skin, cap)
                    moved2 = float(gext[4])
                    bound = np.sqrt(moved2)
            t5 = clock()
            tm["compute"] += (t3 - t2) + (t5 - t4)
            tm["reduce"] += t4 - t3b
        tm["steps"] += nsteps
