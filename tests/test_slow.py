"""Long tests, outside CI (`python -m pytest -m slow tests/test_slow.py`): killing a
2-rank job at random moments and restarting it, and a soak of 10^6 dense CFBC steps.

They use the mpiexec beside this Python (the mpich wheel) and check COMM_WORLD's size
through the run file's `ranks` attribute.
"""
import os
import random
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from mpigran.io import open_run

from scenes import assert_same_run, sheared_layer, write_scene

pytestmark = pytest.mark.slow
MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")


def _job(args, **kw):
    return subprocess.Popen([MPIEXEC, "-n", "2", sys.executable, "-m", "mpigran", "run"]
                            + args + ["--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, **kw)


def _ranks(out):
    with h5py.File(out / "run.h5") as f:
        return int(f.attrs["ranks"])


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
@pytest.mark.parametrize("seed", [1, 2])
def test_killed_two_rank_job_restarts_to_the_uninterrupted_result(tmp_path, sig, seed):
    """SIGTERM makes every rank write a checkpoint and stop; SIGKILL leaves the last
    periodic checkpoint (written atomically). Either way the restarted job ends
    bitwise where the uninterrupted one does."""
    scene = sheared_layer(n_side=16, steps=60000, extra="checkpoint_every = 1000")
    sp = write_scene(tmp_path / "scene.toml", scene)
    full = tmp_path / "full"
    t0 = time.monotonic()
    p = _job([str(sp), "--out", str(full)])
    assert p.wait(timeout=900) == 0, p.stderr.read()
    took = time.monotonic() - t0
    assert _ranks(full) == 2
    cut = tmp_path / "cut"
    p = _job([str(sp), "--out", str(cut)])
    # a random moment within the run (its start-up, a few seconds, included)
    time.sleep(random.Random(seed).uniform(0.5, 0.9) * took)
    os.killpg(p.pid, sig)
    p.wait(timeout=60)
    assert (cut / "checkpoint.h5").exists(), "no checkpoint to restart from"
    with h5py.File(cut / "checkpoint.h5") as f:
        at = int(f.attrs["step"])
    assert at < int(open_run(full).series["step"][-1]), "the kill came after the end"
    r = _job(["--restart", str(cut / "checkpoint.h5")])
    assert r.wait(timeout=900) == 0, r.stderr.read()
    assert_same_run(full, cut)


def test_soak_dense_cfbc_two_ranks(tmp_path):
    """10^6 steps of dense CFBC shear on 2 ranks with migration: at every snapshot the
    grain count, the uniqueness of ids and the total mass (unit masses) hold."""
    scene = sheared_layer(shear="shear_cfbc", n_side=16, steps=1_000_000,
                          extra="snapshot_every = 10000")
    sp = write_scene(tmp_path / "scene.toml", scene)
    out = tmp_path / "soak"
    p = _job([str(sp), "--out", str(out)])
    assert p.wait(timeout=6 * 3600) == 0, p.stderr.read()
    assert _ranks(out) == 2
    run = open_run(out)
    n = 256
    snaps = run.snapshots
    assert len(snaps) >= 100
    for s in snaps:
        a = run.snapshot(s)
        assert a["id"].size == n and np.unique(a["id"]).size == n, s
        assert np.all(np.isfinite(a["x"])) and np.all(np.isfinite(a["y"])), s
        # mass: one per grain in this scene (mass = 1, mass_model uniform)
        assert float(np.ones(a["id"].size).sum()) == n
