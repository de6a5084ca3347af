"""The 3- and 4-rank invariance check (SPEC §4): `mpigran run` under the project's own
mpiexec on 3 and 4 ranks gives /final and /series bitwise equal to a serial run."""
import os
import subprocess
import sys

import pytest

from mpigran.io import open_run
from mpigran.simulation import Simulation
from mpigran.domain import self_world
from scenes import assert_same_run, sheared_layer, write_scene

MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")


def run_mpi(n, scene_path, out, env=None, timeout=600):
    cmd = [MPIEXEC, "-n", str(n), sys.executable, "-m", "mpigran", "run", str(scene_path),
           "--out", str(out), "--quiet"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


@pytest.mark.skipif(not os.path.exists(MPIEXEC), reason="no mpiexec beside this Python")
@pytest.mark.parametrize("shear", ["shear_cvbc", "shear_cfbc"])
def test_three_and_four_ranks_equal_one(tmp_path, shear):
    scene = sheared_layer(shear, steps=1500)
    sp = write_scene(tmp_path / "scene.toml", scene)
    sim = Simulation(scene, tmp_path / "ser", world=self_world(), progress=False)
    sim.run()
    sim.close()
    for n in (3, 4):
        # on 4 ranks the strip edges also follow the ranks' measured work (they move at
        # rebuilds, and no bit may change)
        r = run_mpi(n, sp, tmp_path / f"p{n}",
                    env={"MPIGRAN_BALANCE": "on"} if n == 4 else None)
        assert r.returncode == 0, r.stderr
        b = open_run(tmp_path / f"p{n}")
        assert b.attrs["ranks"] == n, "mpiexec must be MPICH's, not another MPI's"
        assert_same_run(tmp_path / "ser", tmp_path / f"p{n}", f"{n} ranks")


@pytest.mark.skipif(not os.path.exists(MPIEXEC), reason="no mpiexec beside this Python")
def test_strips_narrower_than_two_halos_equal_one(tmp_path):
    """An 8x8 layer on 3 ranks: strips (~2.8 wide) narrower than twice the reach of a
    ghost (R_i + R_max + skin, up to ~2), so some grains are ghosts of both neighbours
    and their rows go to two places of the shared window at every step
    (``ghost_slots``' second places); every bit is the serial run's."""
    scene = sheared_layer("shear_cvbc", n_side=8, steps=600)
    sp = write_scene(tmp_path / "scene.toml", scene)
    sim = Simulation(scene, tmp_path / "ser", world=self_world(), progress=False)
    sim.run()
    sim.close()
    r = run_mpi(3, sp, tmp_path / "p3")
    assert r.returncode == 0, r.stderr
    b = open_run(tmp_path / "p3")
    assert b.attrs["ranks"] == 3, "mpiexec must be MPICH's, not another MPI's"
    assert_same_run(tmp_path / "ser", tmp_path / "p3", "3 narrow strips")
