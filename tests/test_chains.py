"""Gas, chains, islands and spanning (SPEC §8) on built configurations whose answer is
known by construction, and the inertial and stiffness numbers against hand values.

The inputs have the form a snapshot gives: free grains ``id, x, y, radius``, contacts
``contact_i, contact_j, fn`` (wall grains with their own ids) and, for the duration
criterion, the pairs of an earlier moment ``prev_contact_i, prev_contact_j``."""
import math

import numpy as np
import pytest

from mpigran.analysis import chains as ch
from mpigran.analysis import inertial_number, stiffness_number

N = 1e-4          # the normal stress of the load threshold
D = 1.0           # mean diameter: every grain below has radius 0.5 unless said otherwise
STRONG = 1.0 * N * D        # well above 0.1 N d
WEAK = 0.09 * N * D         # just below it


def hex_layer(nx=12, ny=10):
    """Touching grains of diameter 1 on a triangular lattice, nx per row, ny rows,
    periodic in x (length nx), between two wall rows that continue the lattice.
    Returns (snapshot arrays without contacts, walls tuple, all positions by id)."""
    s = math.sqrt(3) / 2
    j, i = np.divmod(np.arange(nx * ny), nx)
    x = i + 0.5 * (j % 2)
    y = j * s
    n = x.size
    wx = np.concatenate([np.arange(nx) + 0.5, np.arange(nx) + 0.5 * (ny % 2)])
    wy = np.concatenate([np.full(nx, -s), np.full(nx, ny * s)])
    side = np.repeat([0, 1], nx)
    wid = n + 1 + np.arange(2 * nx)
    snap = {"id": np.arange(1, n + 1), "x": x, "y": y, "radius": np.full(n, 0.5)}
    walls = (wid, wx, wy, np.full(2 * nx, 0.5), side, float(nx))
    return snap, walls


def touching_pairs(snap, walls, tol=1e-6):
    """(i, j) ids of every touching pair, free-free and free-wall (min image in x)."""
    wid, wx, wy, wr, _, length = walls
    ids = np.concatenate([snap["id"], wid])
    x = np.concatenate([snap["x"], wx])
    y = np.concatenate([snap["y"], wy])
    r = np.concatenate([snap["radius"], wr])
    dx = x[:, None] - x[None, :]
    dx -= length * np.round(dx / length)
    dist = np.hypot(dx, y[:, None] - y[None, :])
    free = np.arange(ids.size) < snap["id"].size
    a, b = np.nonzero((dist < r[:, None] + r[None, :] + tol) & np.triu(np.ones_like(dist,
                                                                               bool), 1)
                      & (free[:, None] | free[None, :]))
    return ids[a], ids[b]


def with_contacts(snap, ci, cj, fn, prev=True):
    out = dict(snap, contact_i=np.asarray(ci), contact_j=np.asarray(cj),
               fn=np.asarray(fn, float))
    if prev is True:
        out["prev_contact_i"], out["prev_contact_j"] = out["contact_i"], out["contact_j"]
    elif prev is not None:
        out["prev_contact_i"], out["prev_contact_j"] = prev
    return out


def pocket(snap, centre_id, radius=1.01, length=None):
    """Ids of the grains within ``radius`` of grain ``centre_id`` (min image in x)."""
    k = centre_id - 1
    dx = snap["x"] - snap["x"][k]
    if length:
        dx -= length * np.round(dx / length)
    return snap["id"][np.hypot(dx, snap["y"] - snap["y"][k]) < radius]


def pocket_config(centre_id):
    """A hex layer where every contact is load-bearing except those touching the grains
    of the 7-grain pocket around ``centre_id``, which carry a force below the threshold:
    the pocket is gas, ringed by chain grains."""
    snap, walls = hex_layer()
    ci, cj = touching_pairs(snap, walls)
    gas = pocket(snap, centre_id, length=walls[5])
    soft = np.isin(ci, gas) | np.isin(cj, gas)
    return with_contacts(snap, ci, cj, np.where(soft, WEAK, STRONG)), walls, gas


# ---------------------------------------------------------------- I and kappa

def test_inertial_number_by_hand():
    # gamma_dot = 2e-4 / 20 = 1e-5; rho_g = pi / (pi / 4) = 4; sqrt(4 / 1e-4) = 200
    assert inertial_number(2e-4, 20.0, 1e-4, math.pi, math.pi / 4) == pytest.approx(2e-3)
    assert inertial_number(2e-4, 20.0, 1e-4, math.pi, math.pi / 4, d=2.0) == \
        pytest.approx(4e-3)
    # I ∝ v / sqrt(N): four times N at twice v is the same I
    assert inertial_number(4e-4, 20.0, 4e-4, math.pi, math.pi / 4) == pytest.approx(2e-3)
    # unit-mass grains of diameter 1 at a mean radius 0.5: rho_g = 4 / pi
    n = 576
    I = inertial_number(1e-4, 24.0, 1e-6, float(n), n * math.pi * 0.25)
    assert I == pytest.approx(1e-4 / 24 * math.sqrt(4 / math.pi / 1e-6))
    assert np.isnan(inertial_number(1e-4, 24.0, 0.0, 1.0, 1.0))
    np.testing.assert_allclose(inertial_number(np.array([1e-4, 1e-3]), 10.0, 1e-2, 1.0,
                                               1.0), [1e-4, 1e-3])


def test_stiffness_number_by_hand():
    assert stiffness_number(1.0, 1e-3) == pytest.approx(1e3)
    assert stiffness_number(2.0, 1e-7) == pytest.approx(2e7)
    np.testing.assert_allclose(stiffness_number(1.0, np.array([1e-2, 1e-6])), [1e2, 1e6])
    assert np.isnan(stiffness_number(1.0, 0.0))


# ---------------------------------------------------------------- gas and chains

def test_ring_of_chains_around_a_gas_pocket():
    snap, walls, gas = pocket_config(centre_id=5 * 12 + 6)      # row 5, grain 6
    res = ch.snapshot_chains(snap, walls, N, d=D)
    assert gas.size == 7 and res.lasting and res.note is None
    assert res.gas == 7 and res.single == 0 and res.chain == res.grains - 7
    assert res.islands == 1 and list(res.island_sizes) == [7]
    assert res.gas_fraction == pytest.approx(7 / res.grains)
    np.testing.assert_array_equal(snap["id"][res.cls == 0], np.sort(gas))
    assert res.spanning                                  # the chains fill the rest
    # the threshold is 0.1 N d: at a tenth of N the pocket's weak forces bear load too
    low = ch.snapshot_chains(snap, walls, N / 10, d=D)
    assert low.gas == 0 and low.islands == 0 and low.chain == low.grains


def test_two_pockets_are_two_islands():
    snap, walls, gas1 = pocket_config(centre_id=2 * 12 + 3)
    _, _, gas2 = pocket_config(centre_id=7 * 12 + 9)
    soft = np.isin(snap["contact_i"], np.r_[gas1, gas2]) | \
        np.isin(snap["contact_j"], np.r_[gas1, gas2])
    snap["fn"] = np.where(soft, WEAK, STRONG)
    res = ch.snapshot_chains(snap, walls, N, d=D)
    assert res.gas == 14 and res.islands == 2 and list(res.island_sizes) == [7, 7]
    assert res.island_mean == 7.0 and res.island_max == 7
    # the labels put each pocket in one island
    lab = res.label
    assert len(set(lab[gas1 - 1])) == 1 and len(set(lab[gas2 - 1])) == 1
    assert lab[gas1[0] - 1] != lab[gas2[0] - 1]


def test_island_across_the_periodic_seam():
    snap, walls, gas = pocket_config(centre_id=4 * 12 + 1)      # row 4, grain 0 (x = 0)
    xs = snap["x"][gas - 1]
    assert xs.min() < 1 and xs.max() > 10                # the pocket straddles the seam
    res = ch.snapshot_chains(snap, walls, N, d=D)
    assert res.gas == 7 and res.islands == 1 and list(res.island_sizes) == [7]
    # without the periodic images the same pocket falls apart in two
    wid, wx, wy, wr, side, length = walls
    x = np.concatenate([snap["x"], wx])
    y = np.concatenate([snap["y"], wy])
    r = np.concatenate([snap["radius"], wr])
    n = snap["id"].size
    flat = ch.laguerre_neighbours(x, y, r, None)
    _, sizes = ch.gas_islands(res.cls == 0, flat[(flat < n).all(axis=1)])
    assert sizes.size == 2 and sizes.sum() == 7


def test_single_column_joins_the_walls():
    """A column of touching grains from a bottom-wall grain to a top-wall grain, every
    contact lasting and loaded; scattered small grains apart from it are gas."""
    k, nx = 8, 12
    col_y = np.arange(k, dtype=float)
    gx = np.array([1.5, 2.5, 8.5, 9.5, 2.0, 9.0])
    gy = np.array([1.0, 3.5, 2.0, 5.5, 6.0, 4.0])
    x = np.concatenate([np.full(k, 5.0), gx])
    y = np.concatenate([col_y, gy])
    r = np.concatenate([np.full(k, 0.5), np.full(gx.size, 0.3)])
    n = x.size
    ids = np.arange(1, n + 1)
    wid = n + 1 + np.arange(2 * nx)
    wx = np.tile(np.arange(nx, dtype=float), 2)
    wy = np.repeat([-1.0, float(k)], nx)
    walls = (wid, wx, wy, np.full(2 * nx, 0.5), np.repeat([0, 1], nx), float(nx))
    bottom_under, top_over = wid[5], wid[nx + 5]         # the wall grains at x = 5
    ci = np.r_[ids[:k - 1], ids[0], ids[k - 1]]
    cj = np.r_[ids[1:k], bottom_under, top_over]
    snap = with_contacts({"id": ids, "x": x, "y": y, "radius": r}, ci, cj,
                         np.full(ci.size, STRONG))
    res = ch.snapshot_chains(snap, walls, N, d=D)
    assert res.spanning
    assert (res.cls[:k] == 2).all() and (res.cls[k:] == 0).all()
    assert res.chain == k and res.gas == gx.size and res.single == 0
    # the gas grains on either side of the column meet across the periodic seam
    assert res.islands == 1 and res.island_max == gx.size
    # one contact of the column did not last (a collision): the path is broken, and the
    # two grains at the break keep one load-bearing contact each
    broken = np.ones(ci.size, bool)
    broken[3] = False
    snap2 = with_contacts(snap, ci, cj, snap["fn"], prev=(ci[broken], cj[broken]))
    res2 = ch.snapshot_chains(snap2, walls, N, d=D)
    assert not res2.spanning and res2.single == 2
    assert (res2.cls[[3, 4]] == 1).all()


def test_all_gas_layer():
    snap, walls = hex_layer()
    ci, cj = touching_pairs(snap, walls)
    snap = with_contacts(snap, ci, cj, np.full(ci.size, WEAK))
    res = ch.snapshot_chains(snap, walls, N, d=D)
    assert res.grains == snap["id"].size          # wall grains are neither gas nor chain
    assert res.gas_fraction == 1.0 and res.chain == 0 and res.single == 0
    assert res.islands == 1 and res.island_max == res.grains
    assert not res.spanning


def test_brief_collision_is_not_a_chain():
    """Two grains pressed hard together (a collision's force, far above the threshold)
    whose contact is not in the earlier moment's pairs: neither is a chain grain. When
    the contact lasted, each has one load-bearing contact."""
    snap, walls = hex_layer()
    a, b = 3 * 12 + 4, 3 * 12 + 5                          # ids of two neighbours
    ci, cj = np.array([a]), np.array([b])
    fresh = with_contacts(snap, ci, cj, [100 * N], prev=(np.zeros(0, int), np.zeros(0, int)))
    res = ch.snapshot_chains(fresh, walls, N, d=D)
    assert res.lasting and res.gas == res.grains and res.chain == 0 and res.single == 0
    # the same pair in the earlier moment, stored the other way round
    lasted = with_contacts(snap, ci, cj, [100 * N], prev=(cj, ci))
    res = ch.snapshot_chains(lasted, walls, N, d=D)
    assert res.single == 2 and res.gas == res.grains - 2
    # no earlier pairs stored at all: the force threshold alone, and it says so
    bare = with_contacts(snap, ci, cj, [100 * N], prev=None)
    res = ch.snapshot_chains(bare, walls, N, d=D)
    assert not res.lasting and res.note == ch.NO_LASTING_NOTE and res.single == 2


def test_lasting_matches_either_orientation():
    ci, cj = np.array([1, 2, 5, 7]), np.array([3, 9, 6, 8])
    got = ch.lasting_contacts(ci, cj, np.array([9, 5, 1]), np.array([2, 6, 4]))
    np.testing.assert_array_equal(got, [False, True, True, False])


def test_wall_contacts_count_for_chains():
    """A grain held between a bottom-wall grain and a top-wall grain (two load-bearing
    contacts, both with walls) is a chain grain and spans the layer."""
    ids = np.array([1])
    walls = (np.array([2, 3, 4, 5]), np.array([0.0, 1.0, 0.0, 1.0]),
             np.array([-1.0, -1.0, 1.0, 1.0]), np.full(4, 0.5), np.array([0, 0, 1, 1]),
             2.0)
    snap = with_contacts({"id": ids, "x": np.array([0.0]), "y": np.array([0.0]),
                          "radius": np.array([0.5])}, [1, 4], [2, 1], [STRONG, STRONG])
    res = ch.snapshot_chains(snap, walls, N, d=D)
    assert res.chain == 1 and res.spanning and res.grains == 1


# ---------------------------------------------------------------- Laguerre neighbours

def test_square_lattice_has_four_laguerre_neighbours():
    """Equal disks on a square lattice: each cell is a square, so each grain away from
    the free top and bottom rows has exactly its four lattice neighbours (qhull's
    diagonals through co-circular quadruples are dropped)."""
    nx, ny = 8, 7
    j, i = np.divmod(np.arange(nx * ny), nx)
    e = ch.laguerre_neighbours(i.astype(float), j.astype(float), np.full(i.size, 0.5),
                               float(nx))
    deg = np.bincount(e.ravel(), minlength=i.size)
    inner = (j > 0) & (j < ny - 1)
    assert (deg[inner] == 4).all()
    dx = (i[e[:, 0]] - i[e[:, 1]]).astype(float)
    dx -= nx * np.round(dx / nx)
    assert np.allclose(np.hypot(dx, j[e[:, 0]] - j[e[:, 1]]), 1.0)


def test_laguerre_neighbours_weigh_the_radii():
    """A rhombus A(0,0), B(2,0), C(1,±0.9): with equal radii the short diagonal CD is the
    (Delaunay) edge; with large A and B and small C and D the radical cells of A and B
    meet instead."""
    x = np.array([0.0, 2.0, 1.0, 1.0])
    y = np.array([0.0, 0.0, 0.9, -0.9])
    eq = {tuple(p) for p in ch.laguerre_neighbours(x, y, np.full(4, 0.5))}
    big = {tuple(p) for p in ch.laguerre_neighbours(x, y, np.array([0.9, 0.9, 0.3, 0.3]))}
    assert (2, 3) in eq and (0, 1) not in eq
    assert (0, 1) in big and (2, 3) not in big


def test_run_means():
    snap, walls, _ = pocket_config(centre_id=5 * 12 + 6)
    full, _ = hex_layer()
    ci, cj = touching_pairs(full, walls)
    gas_all = with_contacts(full, ci, cj, np.full(ci.size, WEAK))
    a = ch.snapshot_chains(snap, walls, N, d=D)
    b = ch.snapshot_chains(gas_all, walls, N, d=D)
    m = ch.run_means([a, b])
    assert m["snapshots"] == 2 and m["spanning_fraction"] == 0.5
    assert m["gas_fraction"] == pytest.approx(0.5 * (7 / a.grains + 1.0))
    assert m["islands_mean"] == 1.0
    assert m["island_size_distribution"] == {7: 1, a.grains: 1}
