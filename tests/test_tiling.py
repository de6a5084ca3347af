"""`[init] tile_x`: large states are copies of a compacted one side by side in x (SPEC §7).

A periodic state tiled k times is the same physical state in a box k times as long:
every copy must feel the forces of the original to rounding and move as it does, until
chaos (over many more steps than here) lets the copies drift apart.
"""
import os

import numpy as np
import pytest

from mpigran.kernels import layout as K
from mpigran.scene import parse_scene
from mpigran.system import build_system
from mpigran.simulation import Simulation
from mpigran.domain import self_world

BENCH = "/work/shared/bench/c24.data.gz"

SCENE = f"""
name = "tiled"
[contact]
mu = 0.5
[run]
dt = 0.02
[init]
lammps_data = "{BENCH}"
tile_x = {{k}}
soft_start = true
[output]
series_every = 100
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 300
"""


pytestmark = pytest.mark.skipif(not os.path.exists(BENCH), reason="no ../shared/bench")


def test_tiled_state_is_copies_with_distinct_ids():
    one = build_system(parse_scene(SCENE.format(k=1), "."))
    three = build_system(parse_scene(SCENE.format(k=3), "."))
    n = one.grains.n_own
    assert three.grains.n_own == 3 * n
    assert three.length == pytest.approx(3 * one.length, rel=1e-15)
    ids = np.concatenate([three.grains.ids[:3 * n], three.walls.ids])
    assert np.unique(ids).size == ids.size
    assert three.walls.ids.size == 3 * one.walls.ids.size
    # wall grains keep their spacing, walls their height and mass per length
    assert np.allclose(np.diff(np.sort(three.walls.gx[three.walls.side == 1])),
                       one.length / (one.walls.ids.size // 2))
    assert np.array_equal(three.walls.state[:, K.WY], one.walls.state[:, K.WY])
    assert np.allclose(three.walls.state[:, K.WMASS], 3 * one.walls.state[:, K.WMASS])
    x1 = one.grains.col(K.X)
    x3 = three.grains.col(K.X).reshape(3, n)
    for j in range(3):
        assert np.allclose(x3[j] - j * one.length, x1, rtol=0, atol=1e-12)


def test_copies_move_as_the_original(tmp_path):
    def final(k):
        sim = Simulation(parse_scene(SCENE.format(k=k), "."), tmp_path / f"k{k}",
                         world=self_world(), progress=False)
        sim.run()
        sim.close()
        e = sim.engine
        g = e.grains
        order = np.argsort(g.ids[:g.n_own])
        return g.G[:g.n_own][order], e.L, e.walls.state.copy()
    G1, L1, W1 = final(1)
    G2, L2, W2 = final(2)
    n = G1.shape[0]
    # ids of copy 1 are those of copy 0 plus a constant: sorted by id, copy 0 comes first
    for j in range(2):
        Gj = G2[j * n:(j + 1) * n]
        dx = Gj[:, K.X] - G1[:, K.X]
        dx -= L2 * np.rint(dx / L2)
        dx -= j * L1
        dx -= L1 * np.rint(dx / L1)
        assert np.max(np.abs(dx)) < 1e-8
        assert np.max(np.abs(Gj[:, K.Y] - G1[:, K.Y])) < 1e-8
        assert np.max(np.abs(Gj[:, K.VX] - G1[:, K.VX])) < 1e-8
    # the wall forces per unit length agree (the sum runs over twice the grains)
    assert W2[1, K.WFY] / L2 == pytest.approx(W1[1, K.WFY] / L1, rel=1e-8)
