"""``mpigran bench`` times the steady stepping loop: every kernel a step or a rebuild of
either kind can call is compiled, or loaded from numba's cache, in the warm-up, never in
the timed steps. A kernel's first call in a process costs milliseconds (numba loads its
machine code): at c316 on two ranks the migration's kernels, first reached at the timed
steps' first master build, made it 41 ms against 11 for the next one and a quarter of
the rebuild time of a 1000-step benchmark. Each launch is a fresh process (a process
that has already run a rebuild of each kind would pass whatever the warm-up did), one
rank and two, with the two-level list forced on so that master builds, the reordering
of the rows and (on two ranks) migrations fall in the timed steps."""
import json
import os
import subprocess
import sys

import pytest

from scenes import sheared_layer, write_scene

MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")


@pytest.mark.parametrize("ranks", [1, 2])
def test_no_kernel_is_loaded_inside_the_timed_steps(tmp_path, ranks):
    path = write_scene(tmp_path / "s.toml", sheared_layer(n_side=16))
    cmd = [sys.executable, "-m", "mpigran", "bench", str(path), "--steps", "600", "--json"]
    if ranks > 1:
        cmd = [MPIEXEC, "-n", str(ranks)] + cmd
    env = dict(os.environ, MPIGRAN_MASTER_SKIN="on")
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600,
                       stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["ranks"] == ranks
    # the compaction moves every grain: the timed steps rebuild both lists
    assert out["master_builds"] >= 2 and out["rebuilds"] > out["master_builds"]
    assert out["kernels_loaded_in_timing"] == 0
