"""The two-level neighbour list (``neighbors.master_skin_for``; the default for systems of
at least ``MASTER_MIN_GRAINS`` grains, forced here by ``MPIGRAN_MASTER_SKIN=on``): a master
list of a wider skin, searched only when the displacements since its build may have
brought in a pair it lacks, and the working list filtered from it at every build.

- after every build the working list is exactly the pairs a direct search at the
  working skin finds (as a set: its order is the master's);
- the master list is searched less often than the working list is built (what it is
  for), and the run is bitwise the same on 1, 3 and 4 ranks;
- a restart from a checkpoint is bitwise the uninterrupted run (the master references
  travel in the checkpoint, and so does the choice of lists: a restart keeps them
  whatever the environment says then);
- the choice is the system's alone: by its size and width, never by the rank count.
"""
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

import mpigran.engine as E
from mpigran.domain import self_world
from mpigran.io import open_run, read_checkpoint_attrs
from mpigran.kernels.neighbors import find_pairs
from mpigran.simulation import Simulation
from scenes import assert_same_run, sheared_layer, write_scene

MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")
ON = {"MPIGRAN_MASTER_SKIN": "on"}


@pytest.fixture
def two_level(monkeypatch):
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "on")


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


def test_restart_is_bitwise(tmp_path, two_level, monkeypatch):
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
    # the same checkpoint restarted on two ranks (each reads its grains by the master
    # references) in a copy of the cut run
    two = tmp_path / "two"
    shutil.copytree(out, two)
    # the restart keeps the checkpoint's lists, not the environment's of the moment
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "off")
    again = Simulation(None, None, world=self_world(), progress=False, restart=str(ck))
    assert again.engine.master_skin == full.engine.master_skin
    assert again.run()
    again.close()
    assert_same_run(tmp_path / "full", out)
    if os.path.exists(MPIEXEC):
        r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-m", "mpigran", "run",
                            "--restart", str(two / "checkpoint.h5"), "--quiet"],
                           capture_output=True, text=True, timeout=600,
                           env={**os.environ, "MPIGRAN_MASTER_SKIN": "off"})
        assert r.returncode == 0, r.stderr
        assert read_checkpoint_attrs(two / "checkpoint.h5")["ranks"] == 2
        assert open_run(two).attrs["ranks_by_attempt"] == "[1, 2]"
        assert_same_run(tmp_path / "full", two, "restarted on two ranks, two-level")


def test_the_rule_is_the_systems_size_and_width(monkeypatch):
    """auto: two lists at and above ``MASTER_MIN_GRAINS`` grains in a box at least
    ``MASTER_MIN_CUTOFFS`` master cutoffs wide, one below either; on/off/a number force;
    anything else is refused. No argument is a rank count."""
    from mpigran.kernels import neighbors as NB
    skin, rmax = 0.2, 0.6
    m = NB.MASTER_SKIN_FACTOR * skin
    wide = NB.MASTER_MIN_CUTOFFS * (2 * rmax + m)
    n = NB.MASTER_MIN_GRAINS
    monkeypatch.delenv("MPIGRAN_MASTER_SKIN", raising=False)
    assert NB.master_skin_for(skin, n, wide, rmax) == pytest.approx(m)
    assert NB.master_skin_for(skin, n - 1, wide, rmax) is None
    assert NB.master_skin_for(skin, n, 0.99 * wide, rmax) is None
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "auto")
    assert NB.master_skin_for(skin, n, wide, rmax) == pytest.approx(m)
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "off")
    assert NB.master_skin_for(skin, n, wide, rmax) is None
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "on")
    assert NB.master_skin_for(skin, 10, 5.0, rmax) == pytest.approx(m)
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "0.5")
    assert NB.master_skin_for(skin, 10, 5.0, rmax) == 0.5
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "0.1")        # not above the skin: one list
    assert NB.master_skin_for(skin, n, wide, rmax) is None
    monkeypatch.setenv("MPIGRAN_MASTER_SKIN", "big")
    with pytest.raises(ValueError, match="auto, on, off"):
        NB.master_skin_for(skin, n, wide, rmax)


def test_a_bad_setting_is_one_line_and_writes_nothing(tmp_path):
    sp = write_scene(tmp_path / "scene.toml", sheared_layer("shear_cvbc", n_side=12, steps=10))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mpigran", "run", str(sp), "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "MPIGRAN_MASTER_SKIN": "wide"})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "MPIGRAN_MASTER_SKIN" in lines[0], r.stderr
    assert not out.exists()


def test_a_large_system_runs_two_lists_by_default(tmp_path, monkeypatch):
    """The rule as the engine applies it (with the threshold lowered to a test's size):
    a system above it gets the master list, below it one list."""
    from mpigran.kernels import neighbors as NB
    monkeypatch.delenv("MPIGRAN_MASTER_SKIN", raising=False)
    scene = sheared_layer("shear_cvbc", n_side=12, steps=10)
    sim = Simulation(scene, tmp_path / "a", world=self_world(), progress=False)
    n = sim.n_grains
    sim.close()
    assert sim.engine.master_skin is None              # 144 grains: one list
    monkeypatch.setattr(NB, "MASTER_MIN_GRAINS", n)
    monkeypatch.setattr(NB, "MASTER_MIN_CUTOFFS", 1)
    sim = Simulation(scene, tmp_path / "b", world=self_world(), progress=False)
    sim.close()
    assert sim.engine.master_skin == pytest.approx(NB.MASTER_SKIN_FACTOR * scene.run.skin)


def test_too_many_ranks_for_the_master_halo_names_the_way_out():
    """A box that fits two strips of the working cutoff but not of the master's: the
    refusal counts strips of the master cutoff and names the single list's count."""
    import types
    from mpigran.domain import DecompositionError, StripDomain
    rmax, skin, master = 0.5, 0.2, 0.6
    fake = types.SimpleNamespace(size=2, rank=0, comm=None)
    length = 2 * (2 * rmax + skin) + 0.1          # 2.5: strips of 1.25, cutoffs 1.2 / 1.6
    StripDomain(fake, length, rmax, skin)          # one list: two strips fit
    with pytest.raises(DecompositionError,
                       match=r"at most 1 ranks .*MPIGRAN_MASTER_SKIN=off: one list, at most 2"):
        StripDomain(fake, length, rmax, skin, master)
