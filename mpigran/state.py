"""The grain store and the construction of initial states.

The store is two row-per-grain float arrays, ``G`` (the fields a pair reads) and ``C``
(the rest), columns named in ``kernels.layout``, and an int64 id array; owned grains
come first, then ghosts. Packing for migration and checkpoints is a row selection.
"""
from dataclasses import dataclass

import numpy as np

from .kernels import layout as L_


@dataclass
class Grains:
    G: np.ndarray      # (capacity, NG)
    C: np.ndarray      # (capacity, NC)
    ids: np.ndarray    # (capacity,)
    n_own: int
    n_ghost: int = 0

    @property
    def n_tot(self):
        return self.n_own + self.n_ghost

    def ensure_capacity(self, n):
        if n <= self.ids.size:
            return
        cap = max(n, int(1.5 * self.ids.size) + 16)
        old = self.ids.size
        G = np.zeros((cap, L_.NG))
        G[:old] = self.G
        C = np.zeros((cap, L_.NC))
        C[:old] = self.C
        ids = np.zeros(cap, np.int64)
        ids[:old] = self.ids
        self.G, self.C, self.ids = G, C, ids

    def col(self, c):
        """An owned-grain column of G (positions, velocities, radii...)."""
        return self.G[:self.n_own, c]

    def ccol(self, c):
        return self.C[:self.n_own, c]

    def permute_owned(self, perm, *stores):
        """Reorder the owned grains (and the engine's per-grain stores, F and A, with
        them)."""
        from .kernels.neighbors import permute_rows
        permute_rows(self.G, perm)
        permute_rows(self.C, perm)
        for X in stores:
            permute_rows(X, perm)
        self.ids[:self.n_own] = self.ids[perm]


def make_grains(ids, x, y, vx, vy, omega, radius, mass):
    n = ids.size
    G = np.zeros((n, L_.NG))
    C = np.zeros((n, L_.NC))
    G[:, L_.X], G[:, L_.Y], G[:, L_.VX], G[:, L_.VY], G[:, L_.W] = x, y, vx, vy, omega
    G[:, L_.R] = radius
    G[:, L_.IM] = 1.0 / mass
    # disk: I = m R^2 / 2
    G[:, L_.II] = 2.0 / (mass * radius ** 2)
    C[:, L_.M] = mass
    C[:, L_.XREF], C[:, L_.YREF] = x, y
    return Grains(G, C, ids.astype(np.int64).copy(), n)


def draw_radii(n, mean, std, rmin, rmax, rng):
    """Gaussian radii redrawn outside [rmin, rmax] (SPEC §1)."""
    r = rng.normal(mean, std, n)
    bad = (r < rmin) | (r > rmax)
    while bad.any():
        r[bad] = rng.normal(mean, std, int(bad.sum()))
        bad = (r < rmin) | (r > rmax)
    return r


def grain_masses(radius, mass, model):
    if model == "area":
        # m proportional to R^2 with mean ``mass``
        return mass * radius ** 2 / np.mean(radius ** 2)
    return np.full(radius.size, float(mass))


def loose_lattice(radius, length, rng, y0, gap=0.05):
    """A tall loose box: grains on a lattice of pitch 2 max(R) + gap with a small jitter
    that keeps every pair apart. Returns x, y and the height the lattice spans."""
    n = radius.size
    pitch = 2.0 * radius.max() + gap
    nx = max(1, int(length // pitch))
    sx = length / nx
    ny = -(-n // nx)
    jit = 0.45 * gap
    k = np.arange(n)
    x = (k % nx + 0.5) * sx + rng.uniform(-jit, jit, n)
    y = y0 + (k // nx + 0.5) * pitch + rng.uniform(-jit, jit, n)
    return np.mod(x, length), y, ny * pitch
