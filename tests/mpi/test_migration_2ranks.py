"""Migration, ghosts and history transfer on two ranks, against a serial engine, bitwise.

Each test builds a small hand-made state, runs it with a ``StripDomain`` on the two
ranks of COMM_WORLD (each rank passing only the grains it owns) and, on every rank, the
same state with ``domain=None`` on the full store. After every step the owned grains of
each rank (x, y, vx, vy, omega) and every shear history a rank holds (pair and wall
contacts) must equal the serial run's bits, and the union of the ranks' owned grains must
be the whole system, each grain exactly once, owned by the strip of its build position.

Verdicts are broadcast so that every rank asserts the same thing (a failure on one rank
alone would leave the other in a collective of the next test), and a watchdog ends the
process if a test hangs.

Tests named after a defect (narrow strips, lost histories, huge jumps, the refusal
message at an exact fit) fail on purpose until it is fixed; their docstrings say what is
expected.

Run: /work/venv/bin/mpiexec -n 2 /work/venv/bin/python -m pytest -q --with-mpi tests/mpi
"""
import faulthandler
import os
import sys
import types

import numpy as np
import pytest

from mpigran.domain import world, StripDomain, DecompositionError
from mpigran.engine import Engine, SimulationError
from mpigran.kernels import layout as K
from mpigran.state import make_grains
from mpigran.walls import Walls

pytestmark = pytest.mark.mpi(min_size=2)

KN, KS, GAMMA, MU = 1.0, 0.5, 1.0, 0.5
DT = 0.02
SKIN = 0.2
RMAX = 0.5
HEIGHT = 12.0          # wall centre lines at y = 0 and y = HEIGHT
WALL_ID0 = 1000
FIELDS = [K.X, K.Y, K.VX, K.VY, K.W]
NAMES = ["x", "y", "vx", "vy", "omega"]


@pytest.fixture(autouse=True)
def _two_ranks_and_watchdog():
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2 (not OpenMPI's)"
    # a rank left waiting in a collective must not hang the suite
    faulthandler.dump_traceback_later(60, exit=True)
    w.barrier()
    yield
    faulthandler.cancel_dump_traceback_later()
    w.barrier()


# ---- building states -------------------------------------------------------------------
def grains_from(rows, mass=1.0):
    """rows: (id, x, y, vx, vy, omega, radius)."""
    a = np.array(rows, dtype=float)
    m = np.full(a.shape[0], float(mass))
    return make_grains(a[:, 0].astype(np.int64), a[:, 1], a[:, 2], a[:, 3], a[:, 4],
                       a[:, 5], a[:, 6], m)


def walls_for(length):
    return Walls.regular(length, 0.0, HEIGHT, 1.0, WALL_ID0, 1.0)


def engines(rows, length, mu=MU, mass=1.0, rmax=RMAX, top=None, audit=True,
            balance=False):
    """(serial engine on the full store, parallel engine on this rank's share); ``top``:
    (mode, vx, normal_stress) of the top wall, held by default. The strip edges stay
    where they start (the tests of crossings name them) unless ``balance``."""
    def walls():
        w = walls_for(length)
        if top is not None:
            w.set_mode(1, top[0], vx=top[1], normal_stress=top[2])
        return w
    ser = Engine(grains_from(rows, mass), walls(), length, KN, KS, GAMMA, mu, DT,
                 SKIN, domain=None, rmax=rmax, audit=audit)
    dom = StripDomain(world(), length, rmax, SKIN)
    dom.balance = balance
    mine = dom.select_owned(grains_from(rows, mass))
    par = Engine(mine, walls(), length, KN, KS, GAMMA, mu, DT, SKIN, domain=dom,
                 rmax=rmax, audit=audit)
    return ser, par


# ---- comparing ---------------------------------------------------------------------------
def agree(ok, msg=""):
    """The same verdict on every rank: all ranks pass, or all fail with the messages."""
    w = world()
    verdicts = w.comm.allgather((bool(ok), msg))
    bad = [f"rank {r}: {m}" for r, (o, m) in enumerate(verdicts) if not o]
    assert not bad, "; ".join(bad)


def _by_id(e):
    g = e.grains
    n = g.n_own
    return {int(i): k for k, i in enumerate(g.ids[:n])}


def pair_s(e, a, b):
    """Shear displacement of the pair of ids (a, b) in this engine's list, None if the
    pair is not listed here."""
    g = e.grains
    ia, ib = g.ids[e.pa], g.ids[e.pb]
    k = np.nonzero(((ia == a) & (ib == b)) | ((ia == b) & (ib == a)))[0]
    assert k.size <= 1, f"pair ({a}, {b}) listed {k.size} times"
    return None if k.size == 0 else float(e.S[k[0]])


def histories(e, owned_only):
    """{canonical key: s} of every nonzero pair and wall history an engine holds (on a
    rank: the pairs with at least one owned grain, which is all it lists)."""
    g = e.grains
    n = g.n_own
    out = {}
    for a, b, s in zip(e.pa, e.pb, e.S):
        if s != 0.0:
            i, j = int(g.ids[a]), int(g.ids[b])
            out[(min(i, j), max(i, j))] = s
    for a, k, s in zip(e.wi, e.wk, e.WS):
        if s != 0.0:
            out[(int(g.ids[a]), int(e.walls.ids[k]))] = s
    if owned_only:
        own = set(int(i) for i in g.ids[:n])
        out = {k: v for k, v in out.items() if k[0] in own or k[1] in own}
    return out


def bits(v):
    return np.float64(v).view(np.uint64)


def compare(ser, par, step):
    """Problems (strings) of this rank's parallel state against the serial one."""
    probs = []
    gs, gp = ser.grains, par.grains
    sidx = _by_id(ser)
    n = gp.n_own
    for k in range(n):
        gid = int(gp.ids[k])
        j = sidx.get(gid)
        if j is None:
            probs.append(f"step {step}: grain {gid} unknown to the serial run")
            continue
        a = gp.G[k, FIELDS]
        b = gs.G[j, FIELDS]
        if not np.array_equal(a.view(np.uint64), b.view(np.uint64)):
            d = {nm: (float(x), float(y)) for nm, x, y in zip(NAMES, a, b) if x != y or
                 bits(x) != bits(y)}
            probs.append(f"step {step}: grain {gid} (parallel, serial) {d}")
    # shear histories: every pair this rank lists with an owned grain, and every serial
    # history that touches an owned grain, must be here with the same bits
    hs = histories(ser, owned_only=False)
    hp = histories(par, owned_only=True)
    own = set(int(i) for i in gp.ids[:n])
    want = {k: v for k, v in hs.items() if k[0] in own or k[1] in own}
    for key in sorted(set(want) | set(hp)):
        a, b = hp.get(key), want.get(key)
        if a is None or b is None or bits(a) != bits(b):
            probs.append(f"step {step}: history {key} parallel {a} serial {b}")
    # the walls (moved by globally reduced forces) must move identically
    ws, wp = ser.walls.state, par.walls.state
    if not np.array_equal(ws.view(np.uint64), wp.view(np.uint64)):
        probs.append(f"step {step}: wall state differs: {(ws - wp).tolist()}")
    return probs


def ownership(par):
    """{id: rank} of the owned grains of every rank, on every rank; checks that every
    grain is owned exactly once, by the strip of its build position."""
    w = world()
    g = par.grains
    n = g.n_own
    mine = (w.rank, g.ids[:n].copy(), g.C[:n, K.XREF].copy())
    parts = w.comm.allgather(mine)
    own = {}
    dup = []
    wrong = []
    for r, ids, xr in parts:
        for i, x in zip(ids, xr):
            if int(i) in own:
                dup.append(int(i))
            own[int(i)] = r
            if int(par.domain.owner(x)) != r:
                wrong.append((int(i), float(x), r))
    return own, dup, wrong


def run_and_compare(ser, par, nsteps, every=1, on_step=None):
    """Advance both engines ``every`` steps at a time, comparing after each chunk.
    Returns the list of {id: owner} maps, one per chunk."""
    n_all = ser.grains.n_own
    owners = []
    for k in range(0, nsteps, every):
        ser.advance(every)
        par.advance(every)
        step = par.step
        assert ser.step == step
        probs = compare(ser, par, step)
        own, dup, wrong = ownership(par)
        if dup:
            probs.append(f"step {step}: grains owned twice {dup}")
        if len(own) != n_all:
            probs.append(f"step {step}: {len(own)} grains owned, {n_all} in the system")
        if wrong:
            probs.append(f"step {step}: owner is not the strip of XREF {wrong[:3]}")
        agree(not probs, "; ".join(probs[:4]))
        owners.append(own)
        if on_step is not None:
            on_step(step, own)
    return owners


def migrated(par):
    return int(world().int_sum([par.domain.migrated])[0])


def switch_steps(owners, gid):
    """Chunk indices at which grain ``gid`` changed owner, with (from, to)."""
    out = []
    for k in range(1, len(owners)):
        if owners[k][gid] != owners[k - 1][gid]:
            out.append((k, owners[k - 1][gid], owners[k][gid]))
    return out


# ---- (a) crossings of the middle edge in both directions on the same step ---------------
L12 = 12.0          # strips [0, 6) and [6, 12)


def test_crossings_both_ways_same_step():
    rows = [
        # id, x, y, vx, vy, omega, radius
        (1, 5.70, 3.0, +0.5, 0.0, 0.0, 0.5),     # 1 and 2 cross x = 6 on the same step,
        (2, 6.30, 4.5, -0.5, 0.0, 0.0, 0.5),     # in opposite directions
        (3, 5.00, 6.0, +0.6, 0.0, 0.0, 0.5),     # a glancing collision on the edge, after
        (4, 7.00, 6.6, -0.6, 0.0, 0.0, 0.45),    # which both cross it
        (5, 0.30, 8.0, -0.4, 0.0, 0.0, 0.5),     # the other edge (the seam), both ways
        (6, 11.60, 9.5, +0.4, 0.0, 0.0, 0.4),
        (7, 5.00, 10.0, +0.3, 0.0, 0.5, 0.5),    # a train of touching spinning grains
        (8, 5.98, 10.0, +0.3, 0.0, -0.5, 0.5),   # straddling the edge
        (9, 6.96, 10.0, +0.3, 0.0, 0.5, 0.5),
        (10, 6.10, 1.6, 0.0, 0.0, 0.0, 0.5),     # at rest on the edge: a ghost of rank 0
    ]
    ser, par = engines(rows, L12)
    owners = run_and_compare(ser, par, 300)
    s1, s2 = switch_steps(owners, 1), switch_steps(owners, 2)
    assert s1 and s2 and s1[0][1:] == (0, 1) and s2[0][1:] == (1, 0), (s1, s2)
    assert s1[0][0] == s2[0][0], f"1 and 2 must migrate at the same build: {s1} {s2}"
    for gid, way in ((3, (0, 1)), (4, (1, 0)), (5, (0, 1)), (6, (1, 0)), (8, (0, 1))):
        sw = switch_steps(owners, gid)
        assert sw and sw[0][1:] == way, (gid, sw)
    assert migrated(par) >= 8
    assert par.rebuilds > 10


# ---- (b) a sliding frictional contact across the edge, before and after migration -------
def test_sliding_contact_across_edge_keeps_history():
    rows = [
        (1, 5.75, 5.0, +0.55, +0.2, 0.0, 0.5),   # A on rank 0, B on rank 1, overlapping,
        (2, 6.73, 5.0, +0.45, -0.2, 0.0, 0.5),   # approaching and sliding; A crosses
        (3, 6.05, 8.0, -0.3, +0.05, 1.0, 0.5),   # C under D, both on rank 1 near the edge,
        (4, 6.05, 8.98, -0.3, -0.05, 1.0, 0.5),  # spinning: they migrate together
        (5, 5.97, 0.85, +0.2, -0.1, 0.0, 0.5),   # pressed on the bottom wall, crossing x = 6
    ]
    ser, par = engines(rows, L12, top=(K.CFBC, 0.01, 1e-3))
    w = world()
    log = []

    def on_step(step, own):
        ss = pair_s(ser, 1, 2)
        sp = pair_s(par, 1, 2)
        cs = pair_s(ser, 3, 4)
        cp = pair_s(par, 3, 4)
        wall5 = {k: v for k, v in histories(ser, False).items() if k[0] == 5}
        log.append((step, own[1], own[2], own[3], own[4], own[5], ss, cs,
                    w.comm.allgather(sp), w.comm.allgather(cp), wall5))

    owners = run_and_compare(ser, par, 150, on_step=on_step)
    # the pair (1, 2) is in sliding contact while 1 migrates
    sw = switch_steps(owners, 1)
    assert sw and sw[0][1:] == (0, 1), sw
    k = sw[0][0]
    before, after = log[k - 1], log[k]
    for row in (before, after):
        assert row[6] is not None and row[6] != 0.0, "pair (1, 2) must carry s across"
    # before: straddling, listed on both ranks with the serial bits; after: both on rank 1
    assert before[1] == 0 and before[2] == 1
    assert [bits(v) for v in before[8]] == [bits(before[6])] * 2, before
    assert after[1] == 1 and after[2] == 1
    assert bits(after[8][1]) == bits(after[6]), after
    # pair (3, 4): history held only by rank 1 (both ghosts on rank 0) until they both
    # migrate to rank 0 at one build, which must bring the history along
    sc = switch_steps(owners, 3)
    sd = switch_steps(owners, 4)
    assert sc and sd and sc[0] == sd[0] and sc[0][1:] == (1, 0), (sc, sd)
    k = sc[0][0]
    before, after = log[k - 1], log[k]
    assert before[7] not in (None, 0.0) and after[7] not in (None, 0.0)
    assert before[9][0] is None, "pair (3, 4) of two ghosts must not be listed on rank 0"
    assert bits(before[9][1]) == bits(before[7])
    assert after[9][0] is not None and bits(after[9][0]) == bits(after[7]), after
    # the wall contact of grain 5 carried its history across (checked by compare) and
    # the grain did migrate while in contact
    s5 = switch_steps(owners, 5)
    assert s5 and s5[0][1:] == (0, 1), s5
    k = s5[0][0]
    assert log[k - 1][10] and log[k][10], "grain 5 must touch the wall as it migrates"
    # the contacts slid (Coulomb truncation books a slip loss)
    slid = _gather_column(par, K.A_FRIC)
    assert slid[1] > 0.0 and slid[3] > 0.0 and slid[5] > 0.0, slid


def _gather_column(e, col):
    """{id: A[:, col]} (a per-grain audit column) of the owned grains of every rank."""
    g = e.grains
    n = g.n_own
    out = {}
    for ids, v in world().comm.allgather((g.ids[:n].copy(), e.A[:n, col].copy())):
        out.update({int(i): float(x) for i, x in zip(ids, v)})
    return out


# ---- (c) the periodic seam between the last strip and the first -------------------------
def test_crossings_of_the_periodic_seam():
    rows = [
        (1, 0.30, 3.0, -0.5, 0.0, 0.0, 0.5),     # 1 and 2 cross x = 0 = l on one step,
        (2, 11.70, 4.5, +0.5, 0.0, 0.0, 0.5),    # both ways
        (3, 0.15, 6.0, -0.55, +0.2, 0.0, 0.5),   # a sliding contact straddling the seam;
        (4, 11.17, 6.0, -0.45, -0.2, 0.0, 0.5),  # 3 crosses it while they touch
        (5, 11.80, 9.0, 0.0, 0.0, 0.0, 0.5),     # a collision through the seam
        (6, 0.90, 9.1, -0.5, 0.0, 0.3, 0.5),
        (7, 0.03, 0.85, -0.2, -0.1, 0.0, 0.5),   # pressed on the bottom wall at the seam
        (8, 11.75, 11.2, +0.3, +0.05, 0.0, 0.4),    # and one on the top wall,
    ]                                                # which is free in x
    ser, par = engines(rows, L12, top=(K.FREE_X, 0.0, 0.0))
    w = world()
    log = []

    def on_step(step, own):
        log.append((pair_s(ser, 3, 4), w.comm.allgather(pair_s(par, 3, 4)),
                    {k: v for k, v in histories(ser, False).items() if k[0] in (7, 8)}))

    owners = run_and_compare(ser, par, 200, on_step=on_step)
    s1, s2 = switch_steps(owners, 1), switch_steps(owners, 2)
    assert s1 and s2 and s1[0][1:] == (0, 1) and s2[0][1:] == (1, 0), (s1, s2)
    assert s1[0][0] == s2[0][0], (s1, s2)
    s3 = switch_steps(owners, 3)
    assert s3 and s3[0][1:] == (0, 1), s3
    k = s3[0][0]
    (sb, pb, _), (sa, pa, _) = log[k - 1], log[k]
    assert sb not in (None, 0.0) and sa not in (None, 0.0), "3 must migrate in contact"
    assert [bits(v) for v in pb] == [bits(sb)] * 2, (sb, pb)
    assert bits(pa[1]) == bits(sa), (sa, pa)
    for gid, way in ((7, (0, 1)), (8, (1, 0))):
        sw = switch_steps(owners, gid)
        assert sw and sw[0][1:] == way, (gid, sw)
        k = sw[0][0]
        walls = [key for key in log[k][2] if key[0] == gid]
        assert walls, f"grain {gid} must touch a wall as it crosses the seam"
    # 6 hit 5 through the seam
    vx5 = [v for ids, v in w.comm.allgather((par.grains.ids[:par.grains.n_own].tolist(),
                                             par.grains.G[:par.grains.n_own, K.VX].tolist()))
           for i, v in zip(ids, v) if i == 5]
    assert len(vx5) == 1 and vx5[0] < 0.0, vx5
    assert par.walls.state[1, K.WVX] > 0.0, "grain 8 must drag the free top wall"


# ---- (d) a strip that empties completely and fills again --------------------------------
def test_strip_empties_and_refills():
    length = 8.0       # strips [0, 4) and [4, 8); halo 1.2
    rows = [
        # a small cluster of touching grains on rank 1 drifting in -x: it leaves rank 1
        # for the middle of rank 0 (no grain, no ghost left on rank 1), then comes back
        # to rank 1 through the seam
        (1, 5.00, 5.0, -1.0, +0.02, 0.2, 0.5),
        (2, 5.98, 5.0, -1.0, -0.02, -0.2, 0.5),
        (3, 5.49, 5.85, -1.0, -0.03, 0.1, 0.5),
    ]
    ser, par = engines(rows, length)
    counts = []

    def on_step(step, own):
        counts.append(world().comm.allgather((par.grains.n_own, par.grains.n_ghost)))

    run_and_compare(ser, par, 400, on_step=on_step)
    empty = [k for k, c in enumerate(counts) if c[1] == (0, 0)]
    assert empty, "rank 1 must be left with no grain and no ghost"
    assert counts[0][1][0] == 3
    assert any(c[1][0] == 3 for c in counts[empty[-1]:]), "rank 1 must fill again"
    # and rank 0 emptied in turn
    assert any(c[0][0] == 0 for c in counts[empty[-1]:])
    assert migrated(par) >= 6


# ---- (e) too many ranks for the box ----------------------------------------------------
def test_too_many_ranks_refused_with_largest_count():
    # two ranks on a box of 2.0 with a cutoff 2 R_max + skin = 1.2: strips of 1.0
    with pytest.raises(DecompositionError, match=r"at most 1 rank"):
        StripDomain(world(), 2.0, RMAX, SKIN)
    # the largest count named is one that works, and one more does not
    for length, rmax, skin in ((10.0, 0.5, 0.2), (7.3, 0.9, 0.2), (25.0, 0.45, 0.3)):
        halo = 2 * rmax + skin
        best = max(p for p in range(1, 200) if length / p >= halo)
        StripDomain(_fake_world(best), length, rmax, skin)
        with pytest.raises(DecompositionError, match=rf"at most {best} ranks"):
            StripDomain(_fake_world(best + 1), length, rmax, skin)
        with pytest.raises(DecompositionError, match=rf"at most {best} ranks"):
            StripDomain(_fake_world(best + 7), length, rmax, skin)


def test_too_many_ranks_message_at_an_exact_fit():
    """A box that fits exactly P strips of one cutoff: P works, so P is the number the
    refusal of P + 1 must name (5.5 / 5 = 1.1 = 2 * 0.45 + 0.2 in floating point, but
    5.5 // 1.1 = 4)."""
    length, rmax, skin = 5.5, 0.45, 0.2
    StripDomain(_fake_world(5), length, rmax, skin)       # accepted: strips of 1.1
    with pytest.raises(DecompositionError, match=r"at most 5 ranks"):
        StripDomain(_fake_world(6), length, rmax, skin)


def _fake_world(size):
    """A stand-in world of ``size`` ranks for the constructor's arithmetic only."""
    return types.SimpleNamespace(size=size, rank=0, comm=None)


# ---- (f) a grain that jumps farther than a strip between builds -------------------------
def _outcome(e, nsteps):
    """None if ``nsteps`` steps ran, else the SimulationError's message."""
    try:
        e.advance(nsteps)
    except SimulationError as exc:
        return str(exc) or "SimulationError"
    return None


def test_jump_farther_than_a_strip_raises_on_all_ranks():
    """Grain 1 jumps 1.6 l in one step (farther than a strip, farther than the box), from
    x = 2 to x = 9.2 after one wrap: SimulationError on both ranks, no rank left
    waiting."""
    v = 1.6 * L12 / DT
    rows = [(1, 2.0, 3.0, v, 0.0, 0.0, 0.5),
            (2, 8.0, 6.0, 0.0, 0.0, 0.0, 0.5),
            (3, 4.0, 9.0, 0.1, 0.0, 0.0, 0.5)]
    _, par = engines(rows, L12, mu=0.0)
    verdicts = world().comm.allgather(_outcome(par, 1))
    assert all(verdicts), f"SimulationError must be raised on every rank: {verdicts}"


@pytest.mark.parametrize("jump", [0.7, 1.3])
def test_huge_jump_same_outcome_serial_and_parallel(jump):
    """The same huge jumps (``jump`` l per step, either way) must end the same way
    serially and on two ranks: both stop with SimulationError on every rank, or both go
    on, bitwise equal, with every x in [0, l) (SPEC §1: positions are wrapped into
    [0, l) on the step they leave it)."""
    v = jump * L12 / DT
    rows = [(1, 8.0, 3.0, +v, 0.0, 0.0, 0.5),
            (2, 4.0, 6.0, -v, 0.0, 0.0, 0.5),
            (3, 2.0, 9.0, 0.1, 0.0, 0.0, 0.5)]
    ser, par = engines(rows, L12, mu=0.0)
    for step in range(1, 4):
        so = _outcome(ser, 1)
        po = world().comm.allgather(_outcome(par, 1))
        xs = ser.grains.G[:ser.grains.n_own, K.X]
        detail = f"step {step}: serial {so!r}, x = {xs.tolist()}; parallel {po}"
        assert (so is None) == (po[0] is None) == (po[1] is None), detail
        if so is not None:
            return
        assert ((xs >= 0) & (xs < L12)).all(), detail
        probs = compare(ser, par, step)
        agree(not probs, "; ".join(probs[:4]))


def test_lost_history_raises_on_all_ranks_as_serially():
    """A frictional contact whose grain jumps 0.45 away in one step (more than the skin,
    less than a cutoff, so the pair drops out of the new list with its s): the serial
    engine stops with "contact histories lost"; two ranks must stop too, on both."""
    rows = [
        (1, 5.52, 5.0, 0.0, 0.0, 0.0, 0.5),     # in contact across the edge,
        (2, 6.50, 5.0, 0.0, 0.2, 0.0, 0.5),     # sliding
        (3, 2.00, 9.0, 0.0, 0.0, 0.0, 0.5),
    ]
    ser, par = engines(rows, L12)
    ser.advance(3)
    par.advance(3)
    assert pair_s(ser, 1, 2) not in (None, 0.0)
    for e in (ser, par):
        g = e.grains
        k = np.nonzero(g.ids[:g.n_own] == 2)[0]
        if k.size:
            g.G[k[0], K.VX] = 0.45 / DT               # 2 leaves its partner in one step
    so = _outcome(ser, 2)
    assert so is not None and "lost" in so, so
    po = world().comm.allgather(_outcome(par, 2))
    assert all(po), f"serial raised {so!r}; parallel must raise on every rank: {po}"


# ---- strips narrower than two cutoffs on two ranks -------------------------------------
def test_two_strips_narrower_than_two_cutoffs():
    """l = 3.9, cutoff 1.2: strips of 1.95 (allowed: >= one cutoff). Grain 2 on rank 1 is
    within a cutoff of both of rank 1's edges, so rank 0 receives it once, as a ghost at
    its own x; grain 1 on rank 0 touches it across x = 1.95. Both ranks must see the
    contact (the serial run does)."""
    length = 3.9
    rows = [(1, 1.85, 5.0, 0.0, 0.0, 0.0, 0.5),
            (2, 2.80, 5.0, 0.0, 0.0, 0.0, 0.5),
            (3, 0.60, 8.0, 0.0, 0.0, 0.0, 0.5)]
    ser, par = engines(rows, length)
    listed = world().comm.allgather(pair_s(par, 1, 2))
    assert None not in listed, f"pair (1, 2) listed on ranks: {listed}"
    run_and_compare(ser, par, 20)


def test_two_narrow_strips_scene_equals_serial(tmp_path_factory):
    """The same defect on a real scene: the 4x4 sheared layer (l = 3.59, cutoff 1.68) is
    accepted on two ranks (strips of 1.79) and must give the serial /final and /series."""
    from mpigran.domain import self_world
    from mpigran.io import open_run
    from mpigran.simulation import Simulation
    sys.path.insert(0, os.path.dirname(os.path.dirname(__file__)))
    from scenes import sheared_layer
    w = world()
    base = w.bcast(str(tmp_path_factory.mktemp("narrow")) if w.root else None)
    scene = sheared_layer(n_side=4, steps=1000)
    for name, wd in (("par", w), ("ser", self_world() if w.root else None)):
        if wd is None:
            continue
        sim = Simulation(scene, os.path.join(base, name), world=wd, progress=False)
        sim.run()
        sim.close()
    verdict = (True, "")
    if w.root:
        a, b = open_run(os.path.join(base, "ser")), open_run(os.path.join(base, "par"))
        bad = [k for k in a.final if a.final[k].shape != b.final[k].shape
               or not np.array_equal(a.final[k], b.final[k])]
        bad += [f"series.{k}" for k in a.series if not np.array_equal(a.series[k], b.series[k], equal_nan=True)]
        verdict = (not bad, f"2 ranks differ from 1 in {bad}")
    ok, msg = w.bcast(verdict)
    assert ok, msg


def test_ghosts_are_the_grains_within_their_reach_of_an_edge():
    """A grain goes across a strip edge as a ghost only within R_i + R_max + skin of it,
    the farthest it can be listed with a grain over there. S (R = 0.2) sits just inside
    that reach of the edge x = 6 and B (R_max) just across it: their pair, closer than
    R_S + R_B + skin, must be listed on both ranks exactly as serially. T (R = 0.2) lies
    beyond its reach but within the whole cutoff 2 R_max + skin: it is no ghost."""
    reach = 0.2 + RMAX + SKIN
    rows = [
        (1, 6.0 - reach + 1e-6, 5.0, 0.0, 0.0, 0.0, 0.2),     # S, rank 0
        (2, 6.0 + 1e-7, 5.0, 0.0, 0.0, 0.0, RMAX),            # B, rank 1
        (3, 6.0 - reach - 0.1, 8.0, 0.0, 0.0, 0.0, 0.2),      # T, rank 0
        # the same across rank 1's lower edge
        (5, 6.0 + reach - 1e-6, 3.0, 0.0, 0.0, 0.0, 0.2),     # S', rank 1
        (6, 6.0 - 1e-7, 3.0, 0.0, 0.0, 0.0, RMAX),            # B', rank 0
        (7, 6.0 + reach + 0.1, 10.0, 0.0, 0.0, 0.0, 0.2),     # T', rank 1
        (4, 9.0, 7.0, 0.0, 0.0, 0.0, 0.5),
    ]
    ser, par = engines(rows, L12)
    w = world()
    g = par.grains
    ghosts = set(int(i) for i in g.ids[g.n_own:g.n_tot])
    listed = (pair_s(par, 1, 2) is not None, pair_s(par, 5, 6) is not None)
    every = w.comm.allgather((w.rank, sorted(ghosts), listed))
    assert pair_s(ser, 1, 2) is not None and pair_s(ser, 5, 6) is not None, \
        "the serial list must hold (S, B) and (S', B')"
    agree(all(all(e[2]) for e in every), f"(S, B), (S', B') listed per rank: {every}")
    on = {e[0]: e[1] for e in every}
    agree(1 in on[1] and 3 not in on[1], f"rank 1's ghosts {on[1]}: S must be one, T not")
    agree(5 in on[0] and 7 not in on[0], f"rank 0's ghosts {on[0]}: S' must be one, T' not")
    run_and_compare(ser, par, 20)


def test_halo_through_shared_memory_on_one_node():
    """Two ranks of one node refresh their ghosts through shared-memory windows (no halo
    message); ``MPIGRAN_HALO=messages`` keeps messages. Either way the run equals the
    serial one bit for bit. Advances of 25 steps: the first step of an advance refreshes
    by message, the others through the windows."""
    expect = os.environ.get("MPIGRAN_HALO", "") != "messages"
    rows = [
        (1, 5.75, 5.0, +0.55, +0.2, 0.0, 0.5),
        (2, 6.73, 5.0, +0.45, -0.2, 0.0, 0.5),
        (3, 0.3, 7.0, -0.2, 0.0, 0.5, 0.5),
        (4, 11.5, 7.1, +0.1, 0.0, -0.5, 0.5),
    ]
    ser, par = engines(rows, L12)
    agree(par.domain.shm == expect, f"shm {par.domain.shm}, expected {expect}")
    run_and_compare(ser, par, 200, every=25)


# ---- strip edges that follow the ranks' work ----------------------------------------------
def _dense_rows(seed, speed):
    """A box of touching grains with random motions: 11 rows of 11, 0.98 apart (radii
    0.5: every neighbour touches), many of them across both edges."""
    rng = np.random.default_rng(seed)
    rows = []
    gid = 1
    for j in range(11):
        for i in range(11):
            x = (0.55 + 1.09 * i + 0.3 * (j % 2)) % L12
            y = 0.7 + 0.98 * j
            v = rng.normal(0.0, speed, 3)
            rows.append((gid, x, y, v[0], v[1], v[2], 0.5 - 0.04 * rng.random()))
            gid += 1
    return rows


def test_edges_follow_the_work_and_change_no_bit():
    """Rank 0 reports far more compute time: at the rebuilds its strip shrinks (by at
    most a quarter halo a move, never below half its equal width), the grains change
    owners with their histories, and every bit stays the serial run's."""
    ser, par = engines(_dense_rows(5, 0.3), L12, audit=False, balance=True)
    dom = par.domain
    w = world()

    def slow_rank0(step, own):
        if w.rank == 0:
            dom.timers["compute"] += 1.0

    run_and_compare(ser, par, 600, every=20, on_step=slow_rank0)
    edge = float(dom.edges[1])
    quarter = 0.25 * dom.halo
    agree(dom.rebalances >= 2 and edge < 6.0 - quarter and edge >= 3.0,
          f"{dom.rebalances} moves, edge at {edge}")
    agree(migrated(par) > 0, "no grain changed owner")
