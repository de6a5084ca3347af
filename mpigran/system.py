"""From a scene to an initial state: grains, walls, box, time step.

Either grains are generated (Gaussian radii, a tall loose jittered lattice between two
rows of glued wall grains) or read from a LAMMPS data file (``[init] lammps_data``).
"""
import math
from dataclasses import dataclass

import numpy as np

from .engine import collision_time, stability_limit, DENSE_SAFETY
from .kernels import layout as K
from .io import InputError, read_lammps_data
from .scene import SceneError
from .state import draw_radii, grain_masses, loose_lattice, make_grains
from .walls import Walls


@dataclass
class System:
    grains: object
    walls: object
    length: float
    rmax: float
    y_origin: float
    dt: float


def _from_lammps(scene):
    init = scene.init
    d = read_lammps_data(init.lammps_data)
    length = d["xhi"] - d["xlo"]
    typ = d["type"]
    sel = {name: np.isin(typ, getattr(init, name)) for name in
           ("free_types", "bottom_wall_types", "top_wall_types")}
    if (sel["free_types"].astype(int) + sel["bottom_wall_types"] + sel["top_wall_types"]
            > 1).any():
        raise SceneError("init: an atom type is listed as more than one of free_types, "
                         "bottom_wall_types, top_wall_types")
    unused = ~(sel["free_types"] | sel["bottom_wall_types"] | sel["top_wall_types"])
    if unused.any():
        raise SceneError(f"init.free_types: atom type {int(typ[unused][0])} of "
                         f"{init.lammps_data} is not listed as free or wall grains")
    x = np.mod(d["x"] - d["xlo"], length)
    x[x >= length] = 0.0
    walls = []
    for name in ("bottom_wall_types", "top_wall_types"):
        m = sel[name]
        if not m.any():
            raise SceneError(f"init.{name}: no atom of these types in {init.lammps_data}")
        ys = d["y"][m]
        if np.ptp(ys) > 1e-9 * max(1.0, abs(ys).max()):
            raise InputError(init.lammps_data, f"wall grains of {name} are not in one row "
                             f"(y from {ys.min()} to {ys.max()})")
        rs = d["radius"][m]
        walls.append((x[m], d["id"][m], float(ys.mean()), rs))
    rw = walls[0][3]
    if np.ptp(np.concatenate([walls[0][3], walls[1][3]])) > 1e-9:
        raise InputError(init.lammps_data, "wall grains have different diameters")
    f = sel["free_types"]
    r = d["radius"][f]
    masses = grain_masses(r, scene.grains.mass, scene.grains.mass_model)
    grains = make_grains(d["id"][f], x[f], d["y"][f], d["vx"][f], d["vy"][f],
                         d["omega"][f], r, masses)
    w = Walls.build(walls[0][0], walls[0][1], walls[0][2], walls[1][0], walls[1][1],
                    walls[1][2], float(rw[0]), scene.grains.mass, scene.walls.mass)
    return grains, w, length


def _generated(scene):
    gs = scene.grains
    rng = np.random.default_rng(gs.seed)
    n = gs.count
    r = draw_radii(n, gs.radius_mean, gs.radius_std, gs.radius_min, gs.radius_max, rng)
    area = float(math.fsum(math.pi * r * r))
    if scene.box.length is not None:
        length = float(scene.box.length)
    else:
        # a square box: h = l at the requested solid fraction
        length = math.sqrt(area / scene.box.solid_fraction)
    dw = scene.walls.grain_diameter
    rw = 0.5 * dw
    # bottom wall centres at y = 0, its inner tangent line at y = rw
    x, y, span = loose_lattice(r, length, rng, y0=rw)
    if (2 * r.max() + 0.05) > length:
        raise SceneError(f"box: length {length:.4g} is smaller than the largest grain")
    y_top = rw + max(span, length) + rw
    masses = grain_masses(r, gs.mass, gs.mass_model)
    ids = np.arange(1, n + 1)
    grains = make_grains(ids, x, y, np.zeros(n), np.zeros(n), np.zeros(n), r, masses)
    walls = Walls.regular(length, 0.0, y_top, dw, n + 1, gs.mass, scene.walls.mass)
    return grains, walls, length


def choose_dt(scene, masses):
    """dt = t_col/50 of the lightest pair unless given; refuse a dt above the stability
    limit of the stiffest mode present, with a safety factor for dense packings."""
    c = scene.contact
    m_min = float(masses.min())
    limit = DENSE_SAFETY * stability_limit(c.kn, c.ks, c.gamma, m_min)
    if scene.run.dt == "auto":
        tc = collision_time(c.kn, c.gamma, 0.5 * m_min)
        dt = tc / 50.0 if tc is not None else 0.5 * limit
        return min(dt, limit)
    dt = float(scene.run.dt)
    if dt > limit:
        raise SceneError(f"run.dt: {dt:g} is above the stability limit {limit:.4g} "
                         f"({DENSE_SAFETY} x the stiffest single-contact mode, lightest "
                         f"grain m = {m_min:g})")
    return dt


def tile_x(grains, walls, length, k):
    """k copies of a state side by side in x (SPEC §7: large states are tiled, exactly
    and at once, rather than compacted). Copy j is shifted by j l and its ids by j times
    the largest id present, so ids stay distinct; walls are tiled with the grains (their
    default mass, the sum of their grains', grows with them)."""
    if k == 1:
        return grains, walls, length
    n = grains.n_own
    G, C, ids = grains.G[:n], grains.C[:n], grains.ids[:n]
    base = int(max(ids.max(initial=0), walls.ids.max(initial=0)))
    shift = np.repeat(np.arange(k), n)
    col = {c: np.tile(G[:, c], k) for c in range(K.NG)}
    tiled = make_grains(np.tile(ids, k) + base * shift, col[K.X] + length * shift, col[K.Y],
                        col[K.VX], col[K.VY], col[K.W], col[K.R], np.tile(C[:, K.M], k))
    sides = []
    for s in (0, 1):
        lo, hi = walls.start[s], walls.start[s + 1]
        m = hi - lo
        wshift = np.repeat(np.arange(k), m)
        sides.append((np.tile(walls.gx[lo:hi], k) + length * wshift,
                      np.tile(walls.ids[lo:hi], k) + base * wshift))
    st = walls.state
    w = Walls.build(sides[0][0], sides[0][1], float(st[0, K.WY]), sides[1][0], sides[1][1],
                    float(st[1, K.WY]), walls.radius, 1.0)
    w.state[:, K.WMASS] = st[:, K.WMASS] * k
    return tiled, w, k * length


def build_system(scene):
    if scene.init.lammps_data is not None:
        grains, walls, length = _from_lammps(scene)
    else:
        grains, walls, length = _generated(scene)
    grains, walls, length = tile_x(grains, walls, length, scene.init.tile_x)
    if 2 * (2 * grains.col(K.R).max() + scene.run.skin) > length:
        raise SceneError(f"box: length {length:.4g} is below two neighbour cutoffs")
    dt = choose_dt(scene, grains.ccol(K.M))
    rmax = float(grains.col(K.R).max())
    return System(grains, walls, length, rmax, float(walls.state[0, K.WY]), dt)
