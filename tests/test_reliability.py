"""Failing early and clearly (issue 7, the parts in place so far)."""
import numpy as np
import pytest

from mpigran.domain import self_world
from mpigran.engine import SimulationError
from mpigran.kernels import layout as K
from mpigran.scene import parse_scene, SceneError
from mpigran.simulation import Simulation

SCENE = """
name = "rel"
[grains]
n_side = 8
seed = 1
[box]
solid_fraction = 0.84
[output]
series_every = 50
[[stages]]
type = "compact"
speed = 0.2
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 500
"""


def _sim(tmp_path, overrides=()):
    return Simulation(parse_scene(SCENE, ".", overrides), tmp_path, world=self_world(),
                      progress=False)


def test_non_finite_state_stops_with_step_and_grain(tmp_path):
    sim = _sim(tmp_path)
    g = sim.engine.grains
    g.G[3, K.VX] = np.nan
    gid = int(g.ids[3])
    with pytest.raises(SimulationError, match=rf"non-finite .*{gid}"):
        sim.run()
    sim.close()


def test_grain_outside_the_walls_is_reported_not_lost(tmp_path):
    sim = _sim(tmp_path)
    g = sim.engine.grains
    g.G[5, K.Y] = sim.engine.walls.state[0, K.WY] - 3.0
    gid = int(g.ids[5])
    # caught by the jump check of the next list build or by the check at the next output
    with pytest.raises(SimulationError,
                       match=rf"{gid}\D.*(left the space between the walls|farther than)"):
        sim.run()
    sim.close()


def test_dt_above_the_stability_limit_is_refused_naming_the_limit(tmp_path):
    with pytest.raises(SceneError, match=r"run.dt: .*stability limit"):
        _sim(tmp_path, ["run.dt=0.5"])
    assert not any(tmp_path.iterdir())
