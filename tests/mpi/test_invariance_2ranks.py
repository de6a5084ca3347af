"""Two ranks against one, bitwise (SPEC §4): the same scene run on COMM_WORLD (2 ranks)
and on COMM_SELF (each rank alone) must give identical /series and /final."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(__file__)))
from scenes import sheared_layer  # noqa: E402

from mpigran.domain import world, self_world  # noqa: E402
from mpigran.io import open_run  # noqa: E402
from mpigran.simulation import Simulation  # noqa: E402


def _run(scene, out, w):
    sim = Simulation(scene, out, world=w, progress=False)
    sim.run()
    sim.close()
    return sim


@pytest.mark.mpi(min_size=2)
@pytest.mark.parametrize("shear", ["shear_cvbc", "shear_cfbc"])
def test_two_ranks_equal_one(tmp_path_factory, shear):
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2"
    base = w.bcast(str(tmp_path_factory.mktemp("inv")) if w.root else None)
    scene = sheared_layer(shear)
    par = _run(scene, os.path.join(base, "par"), w)
    moved = int(w.int_sum([par.engine.domain.migrated])[0])
    if w.root:
        _run(scene, os.path.join(base, "ser"), self_world())
        a = open_run(os.path.join(base, "ser"))
        b = open_run(os.path.join(base, "par"))
        assert b.attrs["ranks"] == 2
        assert moved > 20, "the scene must make grains migrate"
        for k in a.final:
            assert np.array_equal(a.final[k], b.final[k]), k
        for k in a.series:
            assert np.array_equal(a.series[k], b.series[k], equal_nan=True), k
    w.barrier()
