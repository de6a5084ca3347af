"""The two-level neighbour list (experimental, ``MPIGRAN_MASTER_SKIN``): a master list of
a wider skin, searched only when the displacements since its build may have brought in a
pair it lacks, and the working list filtered from it at every build.

- after every build the working list is exactly the pairs a direct search at the
  working skin finds (as a set: its order is the master's);
- the master list is searched less often than the working list is built (what it is
  for), and the run is bitwise the same on 1, 3 and 4 ranks;
- a restart from a checkpoint is bitwise the uninterrupted run (the master references
  travel in the checkpoint).
"""
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

import mpigran.engine as E
from mpigran.domain import self_world
from mpigran.io import open_run
from mpigran.kernels.neighbors import find_pairs
from mpigran.simulation import Simulation
from scenes import assert_same_run, sheared_layer, write_scene

MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")
ON = {"MPIGRAN_MASTER_SKIN": "auto"}


@pytest.fixture
def two_level(monkeypatch):
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "auto")


def test_working_list_is_the_direct_search_at_every_build(tmp_path, two_level, monkeypatch):
    seen = {"builds": 0, "bad": []}
    rebuild = E.Engine.rebuild

    def checked(self, *a, **k):
        out = rebuild(self, *a, **k)
        g = self.grains
        xo, width, periodic = self._strip_geometry()
        pa, pb, _ = find_pairs(g.G, g.C, g.ids, g.n_own, g.n_tot, self.prm, self.skin, xo,
                               width, periodic, self._rsplit)
        direct = set(zip(g.ids[pa].tolist(), g.ids[pb].tolist()))
        listed = set(zip(g.ids[self.pa].tolist(), g.ids[self.pb].tolist()))
        seen["builds"] += 1
        seen["masters"] = self.master_builds
        if direct != listed or len(listed) != self.pa.size:
            seen["bad"].append((self.step, len(direct - listed), len(listed - direct)))
        return out
    monkeypatch.setattr(E.Engine, "rebuild", checked)
    sim = Simulation(sheared_layer("shear_cvbc", n_side=12, steps=3000), tmp_path / "r",
                     world=self_world(), progress=False)
    sim.run()
    sim.close()
    assert not seen["bad"], seen["bad"][:5]
    # the point of the master list: searched at fewer builds than the working list
    assert seen["builds"] > 20 and seen["masters"] < 0.8 * seen["builds"], seen


@pytest.mark.skipif(not os.path.exists(MPIEXEC), reason="no mpiexec beside this Python")
def test_three_and_four_ranks_equal_one(tmp_path, two_level):
    scene = sheared_layer("shear_cvbc", steps=1500)
    sp = write_scene(tmp_path / "scene.toml", scene)
    sim = Simulation(scene, tmp_path / "ser", world=self_world(), progress=False)
    sim.run()
    sim.close()
    for n in (3, 4):
        cmd = [MPIEXEC, "-n", str(n), sys.executable, "-m", "mpigran", "run", str(sp),
               "--out", str(tmp_path / f"p{n}"), "--quiet"]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600,
                           env={**os.environ, **ON})
        assert r.returncode == 0, r.stderr
        assert open_run(tmp_path / f"p{n}").attrs["ranks"] == n
        assert_same_run(tmp_path / "ser", tmp_path / f"p{n}", f"{n} ranks, two-level")


def test_restart_is_bitwise(tmp_path, two_level):
    """Cut inside the shear, where the master list was built at other positions than the
    working list: the checkpoint carries the master references (C's columns 4 and 5), and
    the restarted run is the uninterrupted one bit for bit. Without them the restart
    rebuilds the master list at the working references, and its pairs come in another
    order."""
    scene = sheared_layer("shear_cvbc", n_side=12, steps=3000)
    full = Simulation(scene, tmp_path / "full", world=self_world(), progress=False)
    assert full.engine.master_skin is not None
    full.run()
    total = full.engine.step
    full.close()
    # a cut whose last build was a working one (after a master build the two
    # references are equal, and the test would not tell them apart)
    for back in (1213, 1071, 937, 811, 677, 541):
        out = tmp_path / f"cut{back}"
        cut = Simulation(scene, out, world=self_world(), progress=False)
        assert not cut.run(until_step=total - back)
        cut.close()
        ck = out / "checkpoint.h5"
        with h5py.File(ck, "r") as f:
            C = f["grains/C"][()]
        assert C.shape[1] == 6
        if not np.array_equal(C[:, 1:3], C[:, 4:6]):
            break
    else:
        pytest.fail("every cut came right after a master build")
    again = Simulation(None, None, world=self_world(), progress=False, restart=str(ck))
    assert again.run()
    again.close()
    assert_same_run(tmp_path / "full", out)
