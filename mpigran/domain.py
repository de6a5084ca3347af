"""Parallel layout: strips along x, ghosts, migration and global reductions.

The only module that imports mpi4py. ``World`` wraps the communicator with the
reductions the rest of mpigran needs (exact float sums, integer sums, gathers to rank
0); ``StripDomain`` cuts the periodic box into one strip per rank, keeps the ghosts of
each strip up to date every step and migrates grains at neighbour-list rebuilds.
"""
import os
import sys

import numpy as np
from mpi4py import MPI

from .kernels.exact import exact_sum, exact_partials, acc_clear, acc_add, acc_value
from .kernels import layout as K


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
        a = np.asarray(a, dtype=np.int64)
        if self.size == 1:
            return a
        out = np.empty_like(a)
        self.comm.Allreduce(a, out, op=MPI.SUM)
        return out

    def max(self, x):
        return x if self.size == 1 else self.comm.allreduce(x, op=MPI.MAX)

    def any(self, flag):
        return bool(flag) if self.size == 1 else self.comm.allreduce(bool(flag), op=MPI.LOR)

    def gather(self, obj):
        """List of every rank's object on rank 0, None elsewhere."""
        if self.size == 1:
            return [obj]
        return self.comm.gather(obj, root=0)

    def bcast(self, obj):
        return obj if self.size == 1 else self.comm.bcast(obj, root=0)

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


def world():
    global _WORLD
    if _WORLD is None:
        _WORLD = World()
    return _WORLD


class StripDomain:
    """One strip of the periodic box per rank (implemented in issue 3)."""

    def __init__(self, world, length, rmax, skin):
        raise NotImplementedError("multi-rank runs are not available yet")
