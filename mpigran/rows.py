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


def _sorted(fields, keys):
    """``fields`` (a dict of arrays, one row per entry) sorted by the fields ``keys``
    (first key first)."""
    k = [fields[name] for name in reversed(keys)]
    o = np.lexsort(k) if len(k) > 1 else np.argsort(k[0], kind="stable")
    return {f: a[o] for f, a in fields.items()}


def redistribute(world, grain_ids, rowsets):
    """``rowsets``: name -> (fields, key field names): ``fields`` a dict of arrays with
    one row per entry, sorted by those fields. Returns name -> this rank's slice of the
    global order of that set, sorted."""
    if world.size == 1:
        return {name: _sorted(fields, keys) for name, (fields, keys) in rowsets.items()}
    split = _splitters(world, grain_ids)
    send = [dict() for _ in range(world.size)]
    for name, (fields, keys) in rowsets.items():
        dest = np.searchsorted(split, fields[keys[0]], side="right")
        order = np.argsort(dest, kind="stable")
        bounds = np.searchsorted(dest[order], np.arange(world.size + 1))
        for r in range(world.size):
            sel = order[bounds[r]:bounds[r + 1]]
            send[r][name] = {f: a[sel] for f, a in fields.items()}
    got = world.alltoall(send)
    return {name: _sorted({f: np.concatenate([g[name][f] for g in got]) for f in fields},
                          keys)
            for name, (fields, keys) in rowsets.items()}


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
