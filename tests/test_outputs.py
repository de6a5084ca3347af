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


def test_export_lammps_data_round_trip(tmp_path):
    """``export --format lammps-data`` writes the final state (free grains type 1, bottom
    wall 2, top wall 3, with velocities) so that ``[init] lammps_data`` reads back every
    position, velocity, spin and radius bitwise (17 significant digits) and rebuilds the
    same box: the way to hand one state to LAMMPS and mpigran alike."""
    from mpigran.io import lammps_data_init, read_lammps_data
    from mpigran.system import build_system
    run = mpigran.run(SCENE, tmp_path / "r")
    r = subprocess.run([sys.executable, "-m", "mpigran", "export", str(tmp_path / "r"),
                        "--format", "lammps-data"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    data = tmp_path / "r" / "final.data"
    d = read_lammps_data(data)
    fin, w = run.final, run.walls
    free = d["type"] == 1
    assert np.array_equal(d["id"][free], fin["id"])
    for k in ("x", "y", "vx", "vy", "omega", "radius"):
        assert np.array_equal(d[k][free], fin[k]), k
    for t, side in ((2, 0), (3, 1)):
        m = d["type"] == t
        order = np.argsort(w["id"][w["side"] == side])
        assert np.array_equal(d["id"][m], w["id"][w["side"] == side][order])
        assert np.array_equal(d["x"][m], w["x"][w["side"] == side][order])
        assert np.all(d["y"][m] == w["y"][w["side"] == side][0])
        assert np.all(d["radius"][m] == 0.5)
    assert d["xhi"] - d["xlo"] == w["length"][0]
    again = mpigran.parse_scene(f"""name = "again"
{lammps_data_init(data)}
[[stages]]
type = "relax"
""", ".")
    sysm = build_system(again)
    first = mpigran.parse_scene(SCENE, ".")
    assert sysm.length == w["length"][0] and sysm.dt == build_system(first).dt


AUDIT_SERIES = ("loss_damping", "loss_friction", "loss_opening", "audit_residual")


def _audit_scene(value):
    return SCENE.replace("contacts = true", f"contacts = true\nenergy_audit = {value}")


def test_energy_audit_off_changes_no_trajectory(tmp_path):
    """``[output] energy_audit = false`` compiles force loops without the audit (the
    speed of ``mpigran bench``'s like-for-like comparison with LAMMPS), ``"shear"`` (the
    default) does so in the static stages only: every state and every other series stay
    bitwise those of the run audited throughout, the contact losses not accumulated are
    NaN, and the balance of the audited stages closes."""
    on = mpigran.run(_audit_scene("true"), tmp_path / "on")
    off = mpigran.run(_audit_scene("false"), tmp_path / "off")
    shear = mpigran.run(SCENE, tmp_path / "shear")
    assert mpigran.parse_scene(SCENE, ".").output.energy_audit == "shear"
    compact = on.series["stage"] == 0
    for k in on.final:
        assert np.array_equal(on.final[k], off.final[k]), k
        assert np.array_equal(on.final[k], shear.final[k]), k
    for k in SERIES:
        if k in AUDIT_SERIES:
            assert np.all(np.isnan(off.series[k])), k
            assert np.all(np.isnan(shear.series[k][compact])), k
            assert np.all(np.isfinite(shear.series[k][~compact])), k
        else:
            assert np.array_equal(on.series[k], off.series[k], equal_nan=True), k
            assert np.array_equal(on.series[k], shear.series[k], equal_nan=True), k
    # audited throughout: the residual is small against the work of the walls and the
    # losses; audited in the shear stage only, its balance is drawn from the stage's
    # start and closes as well as the fully audited one's over the same steps
    s = on.series
    scale = np.abs(s["work_walls"]) + s["loss_damping"] + s["loss_friction"]
    assert np.all(np.isfinite(s["audit_residual"]))
    assert abs(s["audit_residual"][-1]) < 0.1 * scale[-1]
    first = np.flatnonzero(~compact)[0]
    full = s["audit_residual"][-1] - s["audit_residual"][first - 1]
    part = shear.series["audit_residual"][-1]
    assert abs(part - full) < 1e-9 * scale[-1], (part, full)


def test_export_and_report_to_an_unwritable_place(tmp_path):
    """An output path that cannot be written is one line naming it, exit 2, no traceback
    and no file left behind."""
    mpigran.run(SCENE, tmp_path / "r")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for cmd in (["export", str(tmp_path / "r"), "--format", "lammps-data", "--out",
                 str(blocker / "x.data")],
                ["export", str(tmp_path / "r"), "--format", "xyz", "--out",
                 str(blocker / "x.xyz")],
                ["report", str(tmp_path / "r"), "--out", str(blocker / "rep")]):
        r = subprocess.run([sys.executable, "-m", "mpigran", *cmd], capture_output=True,
                           text=True)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(blocker) in lines[0] and "Traceback" not in r.stderr
    assert blocker.read_text() == ""


def test_contact_snapshots_keep_the_contacts_of_two_collisions_earlier(tmp_path):
    """With contacts = true each snapshot also holds the contacts of ``contact_lag`` steps
    before it (> 2 t_col of the longest collision present, SPEC §8's lasting contacts),
    and asking for them changes no trajectory."""
    import math
    from mpigran.engine import collision_time
    from mpigran.domain import self_world
    from mpigran.scene import parse_scene
    from mpigran.simulation import Simulation
    scene = parse_scene(SCENE, ".")
    sim = Simulation(scene, tmp_path / "c", world=self_world(), progress=False)
    lag = sim.contact_lag()
    # the heaviest grain (mass 1) against a wall: m_eff = m
    t_col = collision_time(1.0, 1.0, 1.0)
    assert lag * sim.engine.dt > 2.0 * t_col and lag == math.ceil(2 * t_col / sim.engine.dt) + 1
    sim.run()
    sim.close()
    plain = mpigran.run(scene.with_overrides(["output.contacts=false",
                                              "output.snapshot_every=0"]), tmp_path / "p")
    run = mpigran.io.open_run(tmp_path / "c")
    for k in plain.series:
        assert np.array_equal(plain.series[k], run.series[k], equal_nan=True), k
    for k in plain.final:
        assert np.array_equal(plain.final[k], run.final[k]), k
    assert run.snapshots
    lasting = 0
    for step in run.snapshots:
        snap = run.snapshot(step)
        now = set(zip(snap["contact_i"].tolist(), snap["contact_j"].tolist()))
        before = list(zip(snap["prev_contact_i"].tolist(), snap["prev_contact_j"].tolist()))
        assert before == sorted(before)               # sorted like contact_i, contact_j
        lasting += len(now & set(before))
    assert lasting > 0      # a dense sheared packing keeps most of its contacts
