"""Two ranks against one, bitwise (SPEC §4): the same scene run on COMM_WORLD (2 ranks)
and on COMM_SELF (each rank alone) must give identical /series and /final."""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(__file__)))
from scenes import compacted_layer, sheared_layer  # noqa: E402

from mpigran.domain import world, self_world  # noqa: E402
from mpigran.io import open_run  # noqa: E402
from mpigran.simulation import Simulation  # noqa: E402


def _differences(a, b):
    """What differs between two opened runs: /final and /series bitwise (NaN = NaN)."""
    bad = [f"final.{k}" for k in a.final if not np.array_equal(a.final[k], b.final[k])]
    return bad + [f"series.{k}" for k in a.series
                  if not np.array_equal(a.series[k], b.series[k], equal_nan=True)]


def _both(scene, base, w):
    """Run ``scene`` on the two ranks into base/par and, on rank 0, alone into base/ser;
    (serial, parallel) opened runs on rank 0, (None, None) on the other."""
    _run(scene, os.path.join(base, "par"), w)
    if not w.root:
        return None, None
    _run(scene, os.path.join(base, "ser"), self_world())
    return open_run(os.path.join(base, "ser")), open_run(os.path.join(base, "par"))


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
    assert moved > 20, "the scene must make grains migrate"
    problem = None
    if w.root:
        ser = _run(scene, os.path.join(base, "ser"), self_world())
        a = open_run(os.path.join(base, "ser"))
        b = open_run(os.path.join(base, "par"))
        bad = _differences(a, b)
        if b.attrs["ranks"] != 2:
            bad.append("ranks attribute")
        # the rebuilds on the same steps: a late one need not change a bit when no grain
        # has changed cells, so count them; and the passes that skip tracking the
        # displacements by their bound (``integrate.grown_bound``) did run on two ranks
        if ser.engine.rebuilds != par.engine.rebuilds:
            bad.append(f"rebuilds {ser.engine.rebuilds} vs {par.engine.rebuilds}")
        if not par.engine.untracked_steps > par.engine.step // 4:
            bad.append(f"untracked passes {par.engine.untracked_steps}")
        problem = ", ".join(bad) or None
    problem = w.bcast(problem)        # both ranks fail together (no hang)
    assert problem is None, f"two ranks differ from one in {problem}"


@pytest.mark.mpi(min_size=2)
def test_two_ranks_sorting_at_every_build_equal_one(tmp_path_factory, monkeypatch):
    """The two ranks re-sort their grains at every build (``engine.SORT_EVERY`` = 1), so
    every rebuild carries the histories through maps composed of the migration's kept
    rows and the sort's permutation; the one-rank run keeps the default schedule. Both
    give the same bits."""
    import mpigran.engine as engine_mod
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2"
    base = w.bcast(str(tmp_path_factory.mktemp("sort1")) if w.root else None)
    scene = sheared_layer("shear_cvbc")
    monkeypatch.setattr(engine_mod, "SORT_EVERY", 1)
    par = _run(scene, os.path.join(base, "par"), w)
    moved = int(w.int_sum([par.engine.domain.migrated])[0])
    assert moved > 20 and par.engine.rebuilds > 20
    monkeypatch.undo()
    problem = None
    if w.root:
        _run(scene, os.path.join(base, "ser"), self_world())
        bad = _differences(open_run(os.path.join(base, "ser")),
                           open_run(os.path.join(base, "par")))
        problem = ", ".join(bad) or None
    problem = w.bcast(problem)
    assert problem is None, f"two ranks sorting at every build differ from one in {problem}"


@pytest.mark.mpi(min_size=2)
def test_static_protocol_two_ranks_equal_one(tmp_path_factory):
    """Compaction, relaxation and the step strain (its affine step and the forces of
    the sheared state computed at once) give one rank's bits, G included."""
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2"
    base = w.bcast(str(tmp_path_factory.mktemp("static")) if w.root else None)
    scene = compacted_layer("static_inv", 0.88, n_side=12, seed=3, stages="""
[[stages]]
type = "relax"
[[stages]]
type = "step_strain"
""")
    a, b = _both(scene, base, w)
    problem = None
    if w.root:
        bad = _differences(a, b)
        bad += [f"results.{n}.{k}" for n in a.results for k in a.results[n]
                if not (a.results[n][k] == b.results[n].get(k) or
                        a.results[n][k] != a.results[n][k])]
        if "2_step_strain" not in a.results:
            bad.append("no step strain result")
        problem = ", ".join(bad[:8]) or None
    problem = w.bcast(problem)
    assert problem is None, f"two ranks differ from one in {problem}"


@pytest.mark.mpi(min_size=2)
def test_contact_snapshots_equal_one_ranks(tmp_path_factory):
    """Snapshots with contacts (fn, ft and the earlier moment's contact pairs) are the
    one-rank run's bit for bit: the force of a contact across a strip edge is computed
    at the ghost's current velocity, not the half-step one of the last exchange."""
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2"
    base = w.bcast(str(tmp_path_factory.mktemp("snapinv")) if w.root else None)
    scene = sheared_layer("shear_cvbc").with_overrides(["output.snapshot_every=400",
                                                        "output.contacts=true"])
    a, b = _both(scene, base, w)
    problem = None
    if w.root:
        bad = [] if a.snapshots == b.snapshots and a.snapshots else ["the snapshot list"]
        for step in a.snapshots:
            x, y = a.snapshot(step), b.snapshot(step)
            if "prev_contact_i" not in x or sorted(x) != sorted(y):
                bad.append(f"datasets at {step}")
                continue
            bad += [f"{step}.{k}" for k in x if not np.array_equal(x[k], y[k])]
        problem = ", ".join(bad[:8]) or None
    problem = w.bcast(problem)
    assert problem is None, f"two ranks differ from one in snapshot {problem}"


@pytest.mark.mpi(min_size=2)
def test_output_never_gathers_the_system_on_one_rank(tmp_path_factory, monkeypatch):
    """SPEC §7: beyond ~10^7 grains output must not need the whole system on one rank.
    The writers redistribute the rows by id range (each rank ends with one contiguous
    slice of the global id order) and rank 0 writes the slices one after another: no
    message or slice it holds has more than its share of the grains, and the file is
    the one-rank run's (above)."""
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2"
    base = w.bcast(str(tmp_path_factory.mktemp("stream")) if w.root else None)
    biggest = []
    real_recv = type(w).recv_from

    def recv(self, rank):
        piece = real_recv(self, rank)
        biggest.append(len(piece["id"] if "id" in piece else piece["grains/ids"]))
        return piece

    monkeypatch.setattr(type(w), "recv_from", recv)
    scene = sheared_layer("shear_cvbc").with_overrides(["output.snapshot_every=500",
                                                        "output.contacts=true"])
    sim = _run(scene, os.path.join(base, "par"), w)
    n = sim.n_grains
    sl = sim._rows(contacts=True)
    ids = sl["grains"]["ids"]
    assert np.all(np.diff(ids) > 0)
    every = w.allgather((ids.min(initial=n), ids.max(initial=-1), ids.size))
    assert sum(c for _, _, c in every) == n
    # contiguous ranges in rank order, each well below the whole
    assert every[0][1] < every[1][0]
    assert max(c for _, _, c in every) < 0.75 * n
    problem = None
    if w.root:
        # the pieces rank 0 received: snapshots, the final state, checkpoints
        r = open_run(os.path.join(base, "par"))
        if not biggest or max(biggest) >= 0.75 * n:
            problem = f"rank 0 received {max(biggest, default=0)} of {n} grains at once"
        elif not (r.final["id"].size == n and np.all(np.diff(r.final["id"]) > 0)):
            problem = "/final is not every grain sorted by id"
    problem = w.bcast(problem)        # every rank fails together (no hang)
    assert problem is None, problem


@pytest.mark.mpi(min_size=2)
def test_restart_reads_only_each_ranks_share(tmp_path_factory, monkeypatch):
    """A restart on several ranks reads, on each, only the grains of its strip and the
    history copies they own (block by block), and goes on to the uninterrupted result."""
    from mpigran.io import checkpoint as ckio
    w = world()
    assert w.size == 2, "launch with the project's own mpiexec -n 2"
    base = w.bcast(str(tmp_path_factory.mktemp("restart")) if w.root else None)
    scene = sheared_layer("shear_cvbc").with_overrides(["output.checkpoint_every=500"])
    full = _run(scene, os.path.join(base, "full"), w)
    cut = Simulation(scene, os.path.join(base, "cut"), world=w, progress=False)
    cut.run(until_step=full.engine.step - 700)
    cut.close()
    read = []
    real = ckio._read_rows

    def spy(group, names, keep):
        out = real(group, names, keep)
        read.append((names[0], out[names[0]].size, group[names[0]].shape[0]))
        return out

    monkeypatch.setattr(ckio, "_read_rows", spy)
    again = Simulation(None, None, world=w, progress=False,
                       restart=os.path.join(base, "cut", "checkpoint.h5"))
    got = dict((k, (m, tot)) for k, m, tot in read)
    again.run()
    again.close()
    n = full.n_grains
    ok = (got["ids"][1] == n and 0 < got["ids"][0] < n and got["i"][0] < got["i"][1]
          and int(w.int_sum([got["ids"][0]])[0]) == n)
    problem = None
    if w.root:
        a = open_run(os.path.join(base, "full"))
        b = open_run(os.path.join(base, "cut"))
        for k in a.final:
            if not np.array_equal(a.final[k], b.final[k]):
                problem = f"final.{k} differs after the restart"
    problem = w.bcast(problem)
    assert all(w.allgather(ok)), got
    assert problem is None, problem
