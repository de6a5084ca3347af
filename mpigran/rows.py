"""Per-grain rows of every rank, in global id order, written without gathering them.

A snapshot, the final state and a checkpoint hold arrays sorted by grain id (SPEC §5),
so files from different rank counts compare directly. Gathering the whole system on
rank 0 would cap a run at what one node holds; instead (SPEC §7: beyond ~10^7 grains
output must not need the whole system on one rank) the rows are first redistributed
by id range — a sample sort: every rank ends with one contiguous, sorted slice of the
global order — and rank 0 then writes the slices rank after rank, holding one at a
time (``io.Streamed``).

A row set is rows keyed by (key, second key): grains by id, history copies by (owner,
partner), contacts by (i, j). All row sets are split by the same id ranges of their
first key, so each rank's slice of each set is contiguous in that set's global order.
"""
import numpy as np

from .io import Streamed

SAMPLES_PER_RANK = 64


def _splitters(world, ids):
    """P - 1 id boundaries that split the global ids into P nearly equal ranges."""
    ids = np.sort(np.asarray(ids, np.int64))
    k = min(SAMPLES_PER_RANK, ids.size)
    sample = ids[np.linspace(0, ids.size - 1, k).astype(np.int64)] if k else ids[:0]
    every = np.sort(np.concatenate(world.allgather(sample)))
    if every.size == 0:
        return np.zeros(world.size - 1, np.int64)
    pos = (np.arange(1, world.size) * every.size) // world.size
    return every[pos]


def _order(rowset):
    key, key2, _ = rowset
    return np.lexsort((key2, key)) if key2 is not None else np.argsort(key, kind="stable")


def redistribute(world, grain_ids, rowsets):
    """``rowsets``: name -> (key, second key or None, {field: array with one row per
    key}). Returns the same structure holding this rank's slice of the global order of
    each set, sorted."""
    if world.size == 1:
        out = {}
        for name, rs in rowsets.items():
            o = _order(rs)
            key, key2, fields = rs
            out[name] = (key[o], None if key2 is None else key2[o],
                         {f: a[o] for f, a in fields.items()})
        return out
    split = _splitters(world, grain_ids)
    send = [dict() for _ in range(world.size)]
    for name, (key, key2, fields) in rowsets.items():
        dest = np.searchsorted(split, key, side="right")
        order = np.argsort(dest, kind="stable")
        bounds = np.searchsorted(dest[order], np.arange(world.size + 1))
        for r in range(world.size):
            sel = order[bounds[r]:bounds[r + 1]]
            send[r][name] = (key[sel], None if key2 is None else key2[sel],
                             {f: a[sel] for f, a in fields.items()})
    got = world.alltoall(send)
    out = {}
    for name in rowsets:
        parts = [g[name] for g in got]
        key = np.concatenate([p[0] for p in parts])
        key2 = None if parts[0][1] is None else np.concatenate([p[1] for p in parts])
        fields = {f: np.concatenate([p[2][f] for p in parts]) for f in parts[0][2]}
        o = _order((key, key2, None))
        out[name] = (key[o], None if key2 is None else key2[o],
                     {f: a[o] for f, a in fields.items()})
    return out


def stream(world, fields):
    """This rank's slice of some datasets (``{name: array}``, the same names and dtypes
    on every rank, slices in rank order) as one ``io.Streamed`` on rank 0, which pulls
    the other ranks' slices while it writes; None on the other ranks, which send theirs
    (blocking until rank 0 takes it). Rank 0 must write it before its next collective
    call."""
    lengths = world.gather({k: len(v) for k, v in fields.items()})
    if not world.root:
        world.send_to_root(fields)
        return None

    def pieces():
        yield fields
        for r in range(1, world.size):
            yield world.recv_from(r)

    spec = {k: (v.dtype, v.shape[1:]) for k, v in fields.items()}
    return Streamed(spec, lengths, pieces())
