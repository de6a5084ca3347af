"""run.h5 layout (SPEC §5, §7), export for OVITO, the notebook API."""
import subprocess
import sys

import h5py
import numpy as np

import mpigran
from mpigran.measure import SERIES

SCENE = """
name = "layout"
[grains]
n_side = 8
seed = 5
[box]
solid_fraction = 0.84
[output]
series_every = 100
snapshot_every = 500
contacts = true
checkpoint_every = 1000
[[stages]]
type = "compact"
speed = 0.2
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 1000
"""


def test_run_file_layout_and_api(tmp_path):
    run = mpigran.run(SCENE, tmp_path / "r")
    assert set(SERIES) <= set(run.series)
    n = run.series["step"].size
    assert all(run.series[k].size == n for k in run.series)
    assert np.all(np.diff(run.series["step"]) > 0)
    with h5py.File(tmp_path / "r" / "run.h5") as f:
        assert {"mpigran_version", "scene", "ranks"} <= set(f.attrs)
        snaps = sorted(f["snapshots"])
        assert snaps and all(len(s) == 10 and s.isdigit() for s in snaps)
        assert {"contact_i", "contact_j", "fn", "ft", "id", "x", "y", "vx", "vy", "omega",
                "radius"} <= set(f["snapshots"][snaps[-1]])
        assert {"0_compact", "1_shear_cvbc"} == set(f["results"])
    fin = run.final
    assert fin["id"].size == 64 and np.all(np.diff(fin["id"]) > 0)
    hi, hj = fin["history_i"], fin["history_j"]
    assert np.all((np.diff(hi) > 0) | ((np.diff(hi) == 0) & (np.diff(hj) > 0)))
    # every free-pair history row has its partner's copy, bitwise equal
    free = np.isin(hj, fin["id"])
    rows = {(a, b): s for a, b, s in zip(hi, hj, fin["history_s"])}
    for a, b in zip(hi[free], hj[free]):
        assert rows[(b, a)] == rows[(a, b)]
    assert (tmp_path / "r" / "checkpoint.h5").exists()
    assert (tmp_path / "r" / "scene.toml").read_text() == mpigran.parse_scene(
        run.scene_text, ".").to_toml()


def test_export_xyz_and_dump(tmp_path):
    mpigran.run(SCENE, tmp_path / "r")
    for fmt, name in (("xyz", "traj.xyz"), ("lammps-dump", "traj.dump")):
        r = subprocess.run([sys.executable, "-m", "mpigran", "export", str(tmp_path / "r"),
                            "--format", fmt], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        text = (tmp_path / "r" / name).read_text()
        assert text.count("64\n") >= 2 or text.count("ITEM: NUMBER OF ATOMS\n64") >= 2


AUDIT_SERIES = ("loss_damping", "loss_friction", "loss_opening", "audit_residual")


def test_energy_audit_off_changes_no_trajectory(tmp_path):
    """``[output] energy_audit = false`` compiles force loops without the audit (the
    speed of ``mpigran bench``'s like-for-like comparison with LAMMPS): every state and
    every other series stay bitwise those of the audited run, the contact losses it did
    not accumulate are NaN, and the audited run's balance closes."""
    on = mpigran.run(SCENE, tmp_path / "on")
    off = mpigran.run(SCENE.replace("contacts = true", "contacts = true\nenergy_audit = false"),
                      tmp_path / "off")
    for k in on.final:
        assert np.array_equal(on.final[k], off.final[k]), k
    for k in SERIES:
        if k in AUDIT_SERIES:
            assert np.all(np.isnan(off.series[k])), k
        else:
            assert np.array_equal(on.series[k], off.series[k], equal_nan=True), k
    # the audited run: residual small against the work of the walls and the losses
    s = on.series
    scale = np.abs(s["work_walls"]) + s["loss_damping"] + s["loss_friction"]
    assert np.all(np.isfinite(s["audit_residual"]))
    assert abs(s["audit_residual"][-1]) < 0.1 * scale[-1]
