"""Job teardown and refusals under MPI (SPEC §5 Reliability, §4): `mpigran run` under the
project's own mpiexec.

- a failure on one rank ends the whole job at once, with a non-zero status, and the
  other rank does not hang in a collective;
- a rank count the box cannot be cut into is refused before the run with one line on
  stderr naming the largest rank count that works, and nothing is written.

The numba cache is warmed in this process first, so that the wall times measured are
those of the jobs and not of a first compilation.
"""
import os
import signal
import subprocess
import sys
import time

import h5py
import pytest

from scenes import sheared_layer, write_scene

MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")

pytestmark = pytest.mark.skipif(not os.path.exists(MPIEXEC),
                                reason="no mpiexec beside this Python")


@pytest.fixture(scope="module", autouse=True)
def _warm_cache():
    from mpigran.warm import warm
    warm()


def run_job(n, scene_path, out, env=None, timeout=60):
    """`mpigran run` on ``n`` ranks; returns (returncode, stdout, stderr, seconds).
    A job still running after ``timeout`` seconds is killed with its whole process group
    and reported as a hang."""
    cmd = [MPIEXEC, "-n", str(n), sys.executable, "-m", "mpigran", "run", str(scene_path),
           "--out", str(out), "--quiet"]
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, **(env or {})}, start_new_session=True)
    try:
        so, se = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        so, se = p.communicate()
        pytest.fail(f"job hung for {timeout} s: {' '.join(cmd)}\n{se[-2000:]}")
    return p.returncode, so, se, time.monotonic() - t0


@pytest.mark.parametrize("rank", [1, 0])
def test_failure_on_one_rank_ends_the_job(tmp_path, rank):
    # ~5 s of work on two ranks unharmed; the fault comes at the first output at or
    # after step 200, early in the compaction
    scene = sheared_layer(n_side=8, steps=3000)
    sp = write_scene(tmp_path / "scene.toml", scene)
    out = tmp_path / "out"
    rc, so, se, secs = run_job(2, sp, out, env={"MPIGRAN_FAULT": f"{rank}:200"})
    assert rc != 0, se
    assert secs < 30, f"the job took {secs:.1f} s to end after the fault"
    assert f"injected failure on rank {rank}" in se, se
    # the healthy rank was ended too: the run never reached its end (the checkpoint
    # written at the end of a run, with no checkpoint_every, is missing)
    assert (out / "run.h5").exists()
    assert not (out / "checkpoint.h5").exists(), "the run went on after the failure"


def test_failure_free_run_of_the_same_scene_finishes(tmp_path):
    """The control for the test above: without the fault the same job ends normally."""
    scene = sheared_layer(n_side=8, steps=300)
    sp = write_scene(tmp_path / "scene.toml", scene)
    rc, so, se, secs = run_job(2, sp, tmp_path / "out")
    assert rc == 0, se
    assert (tmp_path / "out" / "checkpoint.h5").exists()
    with h5py.File(tmp_path / "out" / "run.h5", "r") as f:
        assert "final" in f and f.attrs["ranks"] == 2


def _one_line_error(se):
    lines = [ln for ln in se.splitlines() if ln.strip()]
    assert "Traceback" not in se, se
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{se}"
    return lines[0]


@pytest.mark.parametrize("ranks", [3, 8])
def test_too_many_ranks_refused_with_one_line(tmp_path, ranks):
    # l = 3.59 with a neighbour cutoff 2 R_max + skin = 1.68: two strips fit, not three
    scene = sheared_layer(n_side=4, steps=300)
    sp = write_scene(tmp_path / "scene.toml", scene)
    out = tmp_path / "out"
    rc, so, se, secs = run_job(ranks, sp, out, timeout=120)
    assert rc == 2, (rc, se)
    line = _one_line_error(se)
    assert line.startswith("mpigran: error:"), line
    assert f"{ranks} ranks" in line and "at most 2 ranks" in line, line
    assert not out.exists(), "a refused run must write nothing"
    # promptly: no rank left waiting in a collective (a hang runs into run_job's kill at
    # 120 s). Eight ranks oversubscribed on two cores take 10-25 s only to start Python,
    # numpy, numba and MPI (23 s seen once on the 2-vCPU CI host)
    assert secs < 45


def test_box_of_one_strip_refused_with_one_line(tmp_path):
    """A box narrower than two neighbour cutoffs cannot be run at all (its single strip
    would see a grain's images on both sides): refused on two ranks as serially, one
    line, nothing written."""
    scene = sheared_layer(n_side=3, steps=300)
    sp = write_scene(tmp_path / "scene.toml", scene)
    out = tmp_path / "out"
    rc, so, se, secs = run_job(2, sp, out)
    assert rc == 2, (rc, se)
    line = _one_line_error(se)
    assert line.startswith("mpigran: error: box:"), line
    assert not out.exists()
