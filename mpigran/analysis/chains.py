"""Gas and chains of one snapshot (SPEC §8): load-bearing contacts, chain and gas grains,
gas islands under radical Voronoi (Laguerre) neighbours, and whether load-bearing
contacts span the layer from wall to wall.

- A contact is *load-bearing* when its normal force exceeds ``0.1 N d̄`` (N the applied
  normal stress of a CFBC run, or the measured <N> of a CVBC run) and it is not a
  collision: it also existed ``lag`` >= 2 t_col steps before the snapshot
  (``prev_contact_i, prev_contact_j`` in the snapshot group). Without those datasets the
  force threshold is used alone, and the result says so (``lasting = False``): at low N
  collision forces exceed chain forces, so the gas is then counted partly as chains.
- A *chain grain* has >= 2 load-bearing contacts (wall contacts count), a *gas grain*
  none; grains with one are counted apart (``single``). Wall grains are neither.
- *Gas islands*: connected components of gas grains under Laguerre neighbours, periodic
  in x. The Laguerre (power) triangulation is the lower convex hull of the lifted points
  (x, y, x² + y² − R²) (``scipy.spatial.ConvexHull``); periodicity by image copies
  shifted by ±l; wall grains take part in the triangulation (they bound the cells of
  the grains beside them) but are never gas.
- *Spanning*: a path of load-bearing contacts from a bottom-wall grain to a top-wall
  grain (connected components of the load-bearing graph, ``scipy.sparse.csgraph``).

Everything here is vectorised numpy/scipy over grains and contacts; a caller loops over
snapshots only.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
import scipy.spatial
from scipy.sparse.csgraph import connected_components

LOAD_FRACTION = 0.1    # F_n > 0.1 N d̄ (SPEC §8)

NO_LASTING_NOTE = ("the snapshot has no prev_contact_i/prev_contact_j: load-bearing by the "
                   "force threshold alone, so collisions may count as chains")


def _pair_keys(i, j, base):
    """One integer per unordered pair (lower id first), for set operations on pairs."""
    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    return np.minimum(i, j) * base + np.maximum(i, j)


def lasting_contacts(contact_i, contact_j, prev_i, prev_j):
    """True for each contact (contact_i, contact_j) that is also among the earlier
    moment's pairs (prev_i, prev_j); either orientation of a pair matches."""
    ci = np.asarray(contact_i, np.int64)
    cj = np.asarray(contact_j, np.int64)
    pi = np.asarray(prev_i, np.int64)
    pj = np.asarray(prev_j, np.int64)
    if ci.size == 0:
        return np.zeros(0, bool)
    base = int(max(ci.max(), cj.max(), pi.max(initial=0), pj.max(initial=0))) + 1
    return np.isin(_pair_keys(ci, cj, base), _pair_keys(pi, pj, base))


def load_bearing(fn, N, d=1.0, lasting=None):
    """Mask of load-bearing contacts: fn > 0.1 N d and (when ``lasting`` is given) the
    contact has lasted. Returns (mask, note): note is None, or says that the duration
    criterion was not applied."""
    fn = np.asarray(fn, float)
    mask = fn > LOAD_FRACTION * float(N) * float(d)
    if lasting is None:
        return mask, NO_LASTING_NOTE
    return mask & np.asarray(lasting, bool), None


def grain_classes(ids, contact_i, contact_j, bearing):
    """Number of load-bearing contacts of each free grain (``ids``; contacts with other
    ids, the wall grains, count for the free grain at the other end) and its class:
    2 chain (>= 2), 0 gas (none), 1 single (one). Returns (count, cls)."""
    ids = np.asarray(ids, np.int64)
    order = np.argsort(ids)
    sid = ids[order]
    ends = np.concatenate([np.asarray(contact_i, np.int64)[bearing],
                           np.asarray(contact_j, np.int64)[bearing]])
    pos = np.searchsorted(sid, ends)
    pos = np.minimum(pos, max(sid.size - 1, 0))
    free = sid.size > 0
    hit = (sid[pos] == ends) if free else np.zeros(ends.size, bool)
    count = np.zeros(ids.size, np.int64)
    count[order] = np.bincount(pos[hit], minlength=sid.size)
    return count, np.minimum(count, 2)


def laguerre_neighbours(x, y, radius, length=None):
    """Radical Voronoi (Laguerre) neighbour pairs (a, b), a < b, of the points
    (x, y) with radii ``radius``, periodic in x with period ``length`` (None: not).

    The lower convex hull of the lifted points (x, y, x² + y² − R²) is the power
    triangulation. Four or more co-circular (in the power sense) points, as in a square
    lattice, make coplanar lower facets that qhull splits by an arbitrary diagonal whose
    Laguerre cells only touch at a point: edges whose dual Laguerre edge has zero length
    (both adjacent facets with the same power centre) are dropped. A grain hidden by its
    neighbours (no Laguerre cell) has no neighbours."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    r = np.asarray(radius, float)
    n = x.size
    if n < 2:
        return np.zeros((0, 2), np.int64)
    shifts = (0.0,) if length is None else (0.0, -float(length), float(length))
    px = np.concatenate([x + s for s in shifts])
    py = np.tile(y, len(shifts))
    pw = np.tile(r * r, len(shifts))
    # centre the coordinates: the lifted z then stays small against qhull's tolerances
    cx, cy = px.mean(), py.mean()
    px, py = px - cx, py - cy
    hull = scipy.spatial.ConvexHull(np.c_[px, py, px * px + py * py - pw])
    eq = hull.equations
    lower = eq[:, 2] < -1e-12
    nz = np.where(lower, eq[:, 2], -1.0)
    centre = np.c_[-eq[:, 0] / (2 * nz), -eq[:, 1] / (2 * nz)]
    scale = max(float(np.ptp(px)), float(np.ptp(py)), 1.0)
    facets = np.flatnonzero(lower)
    simp = hull.simplices[facets]
    nb = hull.neighbors[facets]
    edges, keep = [], []
    for k in range(3):                       # the edge opposite vertex k of each facet
        e = simp[:, [(k + 1) % 3, (k + 2) % 3]]
        other = nb[:, k]
        dual = np.where(lower[other],
                        np.hypot(*(centre[facets] - centre[other]).T), np.inf)
        edges.append(e)
        keep.append(dual > 1e-9 * scale)
    e = np.concatenate(edges)[np.concatenate(keep)]
    image = e // n
    e = e % n
    e = e[(image == 0).any(axis=1) & (e[:, 0] != e[:, 1])]
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0) if e.size else np.zeros((0, 2), np.int64)


def gas_islands(gas, edges):
    """Connected components of the gas grains (mask over the free grains) under the
    neighbour pairs ``edges`` (indices into the same grains). Returns (label per grain,
    -1 for grains that are not gas; sizes of the islands, largest first)."""
    gas = np.asarray(gas, bool)
    label = np.full(gas.size, -1, np.int64)
    ng = int(gas.sum())
    if ng == 0:
        return label, np.zeros(0, np.int64)
    where = np.full(gas.size, -1, np.int64)
    where[gas] = np.arange(ng)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    both = gas[edges[:, 0]] & gas[edges[:, 1]] if edges.size else np.zeros(0, bool)
    a, b = where[edges[both, 0]], where[edges[both, 1]]
    graph = scipy.sparse.coo_matrix((np.ones(a.size), (a, b)), shape=(ng, ng))
    nc, lab = connected_components(graph, directed=False)
    sizes = np.bincount(lab, minlength=nc)
    # islands numbered largest first
    rank = np.empty(nc, np.int64)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(nc)
    label[gas] = rank[lab]
    return label, np.sort(sizes)[::-1]


def spans(contact_i, contact_j, bearing, bottom_ids, top_ids):
    """Whether a path of load-bearing contacts joins a bottom-wall grain to a top-wall
    grain."""
    ci = np.asarray(contact_i, np.int64)[bearing]
    cj = np.asarray(contact_j, np.int64)[bearing]
    bottom = np.asarray(bottom_ids, np.int64)
    top = np.asarray(top_ids, np.int64)
    if ci.size == 0 or bottom.size == 0 or top.size == 0:
        return False
    nodes, inv = np.unique(np.concatenate([ci, cj, bottom, top]), return_inverse=True)
    m = ci.size
    graph = scipy.sparse.coo_matrix((np.ones(m), (inv[:m], inv[m:2 * m])),
                                    shape=(nodes.size, nodes.size))
    _, lab = connected_components(graph, directed=False)
    lb = lab[inv[2 * m:2 * m + bottom.size]]
    lt = lab[inv[2 * m + bottom.size:]]
    return bool(np.intersect1d(lb, lt).size)


@dataclass
class ChainSnapshot:
    """Gas and chain measures of one snapshot."""

    grains: int                     # free grains
    chain: int
    gas: int
    single: int
    islands: int
    island_sizes: np.ndarray        # largest first
    spanning: bool
    lasting: bool                   # the duration criterion was applied
    note: str | None = None
    cls: np.ndarray = field(default=None, repr=False)      # per grain: 0 gas, 1, 2 chain
    label: np.ndarray = field(default=None, repr=False)    # island per grain, -1 not gas
    bearing: np.ndarray = field(default=None, repr=False)  # per contact

    @property
    def gas_fraction(self):
        return self.gas / self.grains if self.grains else float("nan")

    @property
    def chain_fraction(self):
        return self.chain / self.grains if self.grains else float("nan")

    @property
    def single_fraction(self):
        return self.single / self.grains if self.grains else float("nan")

    @property
    def island_mean(self):
        return float(self.island_sizes.mean()) if self.island_sizes.size else 0.0

    @property
    def island_max(self):
        return int(self.island_sizes[0]) if self.island_sizes.size else 0


def snapshot_chains(snap, walls, N, d=None):
    """Gas and chain measures of a snapshot.

    ``snap``: the snapshot's arrays (``id, x, y, radius, contact_i, contact_j, fn`` and,
    when the run kept them, ``prev_contact_i, prev_contact_j``). ``walls``: the wall
    grains at that moment, (ids, x, y, radius, side, length), side 0 bottom, 1 top.
    ``N``: the normal stress of the load threshold (applied for CFBC, measured <N> for
    CVBC). ``d``: the mean grain diameter (default 2 × the snapshot's mean radius)."""
    ids = np.asarray(snap["id"], np.int64)
    r = np.asarray(snap["radius"], float)
    d = 2.0 * float(r.mean()) if d is None else float(d)
    wid, wx, wy, wr, side, length = walls
    side = np.asarray(side)
    ci, cj, fn = snap["contact_i"], snap["contact_j"], snap["fn"]
    lasting = None
    if "prev_contact_i" in snap and "prev_contact_j" in snap:
        lasting = lasting_contacts(ci, cj, snap["prev_contact_i"], snap["prev_contact_j"])
    bearing, note = load_bearing(fn, N, d, lasting)
    _, cls = grain_classes(ids, ci, cj, bearing)
    n = ids.size
    edges = laguerre_neighbours(np.concatenate([snap["x"], wx]),
                                np.concatenate([snap["y"], wy]),
                                np.concatenate([r, wr]), length)
    edges = edges[(edges < n).all(axis=1)]
    label, sizes = gas_islands(cls == 0, edges)
    span = spans(ci, cj, bearing, np.asarray(wid)[side == 0], np.asarray(wid)[side == 1])
    return ChainSnapshot(grains=n, chain=int((cls == 2).sum()), gas=int((cls == 0).sum()),
                         single=int((cls == 1).sum()), islands=int(sizes.size),
                         island_sizes=sizes, spanning=span, lasting=lasting is not None,
                         note=note, cls=cls, label=label, bearing=bearing)


def run_means(snaps):
    """Means over a run's snapshots (a list of ChainSnapshot): gas, chain and single
    fractions, islands, mean and largest island size, the spanning fraction, and the
    pooled island-size distribution (size -> count)."""
    if not snaps:
        return {}
    pooled = np.concatenate([s.island_sizes for s in snaps])
    sizes, counts = np.unique(pooled, return_counts=True)
    return {
        "snapshots": len(snaps),
        "gas_fraction": float(np.mean([s.gas_fraction for s in snaps])),
        "chain_fraction": float(np.mean([s.chain_fraction for s in snaps])),
        "single_fraction": float(np.mean([s.single_fraction for s in snaps])),
        "islands_mean": float(np.mean([s.islands for s in snaps])),
        "island_size_mean": float(np.mean([s.island_mean for s in snaps])),
        "island_size_max": float(np.mean([s.island_max for s in snaps])),
        "spanning_fraction": float(np.mean([s.spanning for s in snaps])),
        "lasting": all(s.lasting for s in snaps),
        "island_size_distribution": {int(k): int(c) for k, c in zip(sizes, counts)},
    }
