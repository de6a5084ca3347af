"""mpigran against LAMMPS, trajectory by trajectory, from the very same state.

mpigran compacts and relaxes a 12x12 layer, exports it (`export --format lammps-data`),
and both codes then run CFBC from that file: LAMMPS with `gran/hooke/history` and the
fixes of jobs/lammps/in.cfbc (walls frozen, so m_eff = m_grain against them; the top
wall one body in y under F_y - N l), mpigran with `[init] lammps_data`. The applied
stress is ten times below the grains' own, so the layer expands and the top wall
accelerates: normal law, dashpot, wall dynamics and integrator are all exercised.
The top wall's x speed is 1e-9: mpigran's stage start keeps the forces of step 0
computed with the wall at rest, LAMMPS recomputes them with the new wall speed, a
difference of gamma v dt ~ 5e-11 in the first half-kick.

Skipped when LAMMPS (`lmp`) is not installed: apt-get install -y lammps.
"""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import mpigran
from mpigran.io import lammps_data_init
from mpigran.system import build_system

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IN_CFBC = os.path.join(ROOT, "jobs", "lammps", "in.cfbc")
LMP = shutil.which("lmp")
pytestmark = pytest.mark.skipif(LMP is None, reason="LAMMPS (lmp) not installed")

V = 1e-9
N = 1e-3


def _prepared(tmp_path, mu):
    prep = f"""name = "prep"
[grains]
n_side = 12
seed = 3
[contact]
mu = {mu}
[box]
solid_fraction = 0.84
[[stages]]
type = "compact"
[[stages]]
type = "relax"
"""
    mpigran.run(prep, tmp_path / "prep")
    r = subprocess.run([sys.executable, "-m", "mpigran", "export", str(tmp_path / "prep"),
                        "--format", "lammps-data"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return tmp_path / "prep" / "final.data"


def _both(tmp_path, mu, steps, every):
    data = _prepared(tmp_path, mu)
    scene = f"""name = "from_data"
{lammps_data_init(data, soft_start=True)}
[contact]
mu = {mu}
[run]
skin = 0.2
[output]
series_every = {every}
snapshot_every = {every}
[[stages]]
type = "shear_cfbc"
normal_stress = {N}
velocity = {V}
steps = {steps}
"""
    run = mpigran.run(scene, tmp_path / "mpigran")
    dt = build_system(mpigran.parse_scene(scene, ".")).dt       # mpigran's default
    lam = tmp_path / "lammps"
    lam.mkdir()
    r = subprocess.run([LMP, "-in", IN_CFBC, "-var", "data", str(data), "-var", "dt",
                        repr(dt), "-var", "v", repr(V), "-var", "N", repr(N), "-var", "mu",
                        str(mu), "-var", "ramp", "0", "-var", "steps", str(steps),
                        "-var", "every", str(every), "-var", "skin", "0.2", "-var", "dump",
                        str(every), "-log", "log.lammps", "-screen", "none"],
                       cwd=lam, capture_output=True, text=True)
    assert r.returncode == 0, (lam / "log.lammps").read_text()[-2000:]
    frames = {}
    for block in (lam / "traj.dump").read_text().split("ITEM: TIMESTEP\n")[1:]:
        lines = block.split("\n")
        n = int(lines[2])
        frames[int(lines[0])] = np.array([[float(t) for t in ln.split()]
                                          for ln in lines[8:8 + n]])
    return run, frames


def _differences(run, frames):
    """Per snapshot step: the largest |difference| of the free grains' x, y, |v|, omega
    and the largest displacement of a grain since the start (step 0 of the dump)."""
    length = float(run.walls["length"][0])
    start = frames[0]
    out = {}
    for step in run.snapshots:
        s = run.snapshot(step)
        a = frames[step]
        index = {int(i): k for k, i in enumerate(a[:, 0])}
        k = np.array([index[int(i)] for i in s["id"]])
        dx = s["x"] - a[k, 1]
        moved = s["x"] - start[k, 1]
        dx, moved = (d - length * np.round(d / length) for d in (dx, moved))
        out[step] = (np.abs(dx).max(), np.abs(s["y"] - a[k, 2]).max(),
                     np.hypot(s["vx"] - a[k, 3], s["vy"] - a[k, 4]).max(),
                     np.abs(s["omega"] - a[k, 5]).max(),
                     np.hypot(moved, s["y"] - start[k, 2]).max())
    return out


def test_frictionless_trajectory_equals_lammps(tmp_path):
    """μ = 0: the same model, so the same trajectory. Over 2000 steps, while the layer
    expands and grains move by ~0.1, positions and velocities agree to 1e-8. Measured
    here: ~1e-11; LAMMPS with k_n 1% off leaves 1e-4 after 500 steps, so any difference
    of convention (m_eff, the wall's mass, the half-step velocities) would fail."""
    run, frames = _both(tmp_path, 0.0, 2000, 500)
    diffs = _differences(run, frames)
    assert len(diffs) == 4
    for step, (dx, dy, dv, dw, moved) in diffs.items():
        assert max(dx, dy) < 1e-8 and dv < 1e-8, (step, dx, dy, dv)
        assert dw == 0.0                      # no spin without friction, in both codes
    assert diffs[2000][4] > 1e-2              # the layer did move


def test_frictional_trajectory_follows_lammps(tmp_path):
    """μ = 0.5: LAMMPS's gran/hooke/history stores the shear displacement as a vector and
    projects it onto the new tangent plane each step, which shrinks it by cos(dθ); SPEC §1
    keeps a scalar in the rotating pair frame. The difference, s dθ²/2 per step for a
    pair turning by dθ, leaves the trajectories within ~1e-6 of the grains' displacement
    after 100 steps (measured 1e-6). A difference in the tangential law itself shows far
    above that: LAMMPS with k_s 1% off leaves 1e-3 of the displacement. Asserted: below
    1e-4 of the largest displacement at every snapshot of the first 100 steps."""
    run, frames = _both(tmp_path, 0.5, 100, 20)
    diffs = _differences(run, frames)
    assert len(diffs) == 5
    for step, (dx, dy, dv, dw, moved) in diffs.items():
        assert moved > 1e-4, step
        assert max(dx, dy) < 1e-4 * moved, (step, dx, dy, moved)
