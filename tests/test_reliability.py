"""Failing early and clearly (issue 7, the parts in place so far)."""
import numpy as np
import pytest

from mpigran.domain import self_world
from mpigran.engine import SimulationError
from mpigran.kernels import layout as K
from mpigran.scene import parse_scene, SceneError
from mpigran.simulation import Simulation

SCENE = """
name = "rel"
[grains]
n_side = 8
seed = 1
[box]
solid_fraction = 0.84
[output]
series_every = 50
[[stages]]
type = "compact"
speed = 0.2
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 500
"""


def _sim(tmp_path, overrides=()):
    return Simulation(parse_scene(SCENE, ".", overrides), tmp_path, world=self_world(),
                      progress=False)


def test_non_finite_state_stops_with_step_and_grain(tmp_path):
    """A NaN appearing mid-run stops it at the next output, naming the step and the
    grain, and checkpoint.h5 then holds the last good state (the previous output, with
    no periodic checkpoint asked for), from which the run restarts."""
    from mpigran.io import read_checkpoint
    sim = _sim(tmp_path)
    assert sim.run(until_step=sim.engine.step + 300) is False
    g = sim.engine.grains
    good_step = sim.engine.step
    g.G[3, K.VX] = np.nan
    gid = int(g.ids[3])
    with pytest.raises(SimulationError, match=rf"non-finite .*{gid}.*last good state "
                                              rf"\(step {good_step}\)"):
        sim.run()
    sim.close()
    arrays, attrs = read_checkpoint(tmp_path / "checkpoint.h5")
    assert attrs["step"] == good_step
    assert np.all(np.isfinite(arrays["grains"]["G"]))
    again = Simulation(None, None, world=self_world(), progress=False,
                       restart=str(tmp_path / "checkpoint.h5"))
    assert again.run()
    again.close()


def test_grain_outside_the_walls_is_reported_not_lost(tmp_path):
    sim = _sim(tmp_path)
    g = sim.engine.grains
    g.G[5, K.Y] = sim.engine.walls.state[0, K.WY] - 3.0
    gid = int(g.ids[5])
    # caught by the jump check of the next list build or by the check at the next output
    with pytest.raises(SimulationError,
                       match=rf"{gid}\D.*(left the space between the walls|farther than)"):
        sim.run()
    sim.close()


def test_dt_above_the_stability_limit_is_refused_naming_the_limit(tmp_path):
    with pytest.raises(SceneError, match=r"run.dt: .*stability limit"):
        _sim(tmp_path, ["run.dt=0.5"])
    assert not any(tmp_path.iterdir())


def _data_file(tmp_path, extra_atoms, length=12.0):
    """A LAMMPS data file: a row of 12 wall grains at y = 0 and at y = 8, and the given
    free grains (id, diameter, x, y)."""
    atoms = []
    k = 100
    for i in range(12):
        atoms.append(f"{k} 2 1.0 1.0 {i + 0.5} 0.0 0.0"); k += 1
        atoms.append(f"{k} 3 1.0 1.0 {i + 0.5} 8.0 0.0"); k += 1
    for gid, dia, x, y in extra_atoms:
        atoms.append(f"{gid} 1 {dia} 1.0 {x} {y} 0.0")
    text = (f"test\n\n{len(atoms)} atoms\n3 atom types\n\n0 {length} xlo xhi\n"
            "-1 9 ylo yhi\n-0.5 0.5 zlo zhi\n\nAtoms # sphere\n\n" + "\n".join(atoms) + "\n")
    p = tmp_path / "state.data"
    p.write_text(text)
    return p


def _data_scene(path, extra=""):
    return f"""
name = "overlaps"
[init]
lammps_data = "{path}"
{extra}
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 100
"""


def test_initial_overlap_beyond_20pct_refused_naming_the_pair(tmp_path):
    """Grains 1 and 2 (radius 0.5) 0.65 apart overlap by 0.35 = 70% of a radius; grain 3
    sits clear. Refused with both ids, nothing written; accepted with a soft start."""
    data = _data_file(tmp_path, [(1, 1.0, 3.0, 4.0), (2, 1.0, 3.65, 4.0),
                                 (3, 1.0, 8.0, 4.0)])
    out = tmp_path / "run"
    with pytest.raises(SceneError, match=r"init.soft_start: .*70%.*grain 1 and grain 2"):
        Simulation(parse_scene(_data_scene(data), "."), out, world=self_world(),
                   progress=False)
    assert not out.exists()
    sim = Simulation(parse_scene(_data_scene(data, "soft_start = true"), "."), out,
                     world=self_world(), progress=False)
    sim.close()
    # a grain pressed 30% of its radius into a wall grain is refused as well
    data = _data_file(tmp_path, [(1, 1.0, 4.5, 0.85)])
    with pytest.raises(SceneError, match=r"30%.*grain 1 and wall grain"):
        Simulation(parse_scene(_data_scene(data), "."), tmp_path / "run2",
                   world=self_world(), progress=False)
    # 10% is a dense packing, not an error
    data = _data_file(tmp_path, [(1, 1.0, 3.0, 4.0), (2, 1.0, 3.95, 4.0)])
    Simulation(parse_scene(_data_scene(data), "."), tmp_path / "run3", world=self_world(),
               progress=False).close()


def test_energy_created_from_nothing_stops_the_run(tmp_path):
    """Energy that neither the initial state nor the walls supplied (velocities put in
    behind the audit's back, as an unstable integration would) stops the run at the next
    output with the numbers."""
    sim = _sim(tmp_path)
    g = sim.engine.grains
    rng = np.random.default_rng(0)
    g.G[:g.n_own, K.VX] = rng.normal(0.0, 0.05, g.n_own)
    with pytest.raises(SimulationError, match=r"step 50: energy is being created.*reduce run.dt"):
        sim.run()
    sim.close()


@pytest.mark.parametrize("factor", [0.6, 1.0, 3.0])
def test_unstable_dt_stops_with_a_diagnosis(tmp_path, factor):
    """A dt past what the packing takes (forced here past the refusal, which allows 0.3
    of the single-pair limit) blows up within a few hundred steps; the first check to
    see it (a grain outrunning the lists, lost histories, or the energy balance) stops
    the run and names dt as the suspect."""
    from mpigran.engine import stability_limit
    sim = _sim(tmp_path)
    sim.engine.prm[K.P_DT] = factor * stability_limit(1.0, 0.5, 1.0, 1.0)
    with pytest.raises(SimulationError, match=r"(unstable integration|unstable).*reduce run.dt"):
        sim.run()
    sim.close()


def test_no_false_alarm_in_a_stable_run(tmp_path):
    sim = _sim(tmp_path)
    assert sim.run()
    sim.close()


def test_overdamped_contacts_are_said_to_be(tmp_path):
    """gamma beyond critical damping (2 sqrt(2 kn/m) = 2.83 for unit masses): the t_col
    and e_n formulas no longer apply, and the log says so."""
    sim = _sim(tmp_path, ["contact.gamma=4.0"])
    sim.close()
    log = (tmp_path / "log.txt").read_text()
    assert "above critical damping" in log and "do not apply" in log


def test_unwritable_output_refused_before_any_work(tmp_path):
    """An --out under a regular file (or on a full disk) is refused at once, one line,
    exit 2, before the state is even built."""
    import subprocess
    import sys
    blocker = tmp_path / "file"
    blocker.write_text("x")
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE)
    r = subprocess.run([sys.executable, "-m", "mpigran", "run", str(scene), "--out",
                        str(blocker / "run"), "--quiet"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot write the run there" in lines[0], r.stderr
    assert "is a file, not a directory" in lines[0]


def test_a_vanished_grain_stops_the_run(tmp_path):
    """No grain is ever lost silently: the global grain count is checked at every
    output (here a grain is removed behind the engine's back)."""
    sim = _sim(tmp_path)
    sim.engine.grains.n_own -= 1
    with pytest.raises(SimulationError, match=r"1 grain\(s\) lost"):
        sim.run()
    sim.close()


def test_sigterm_checkpoints_and_exits_143(tmp_path):
    """SIGTERM: the run writes its checkpoint, says how to continue, and exits 143 (not
    0: a batch system or a sweep must know the run did not finish)."""
    import signal
    import subprocess
    import sys
    import time
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE.replace("steps = 500", "steps = 2000000"))
    p = subprocess.Popen([sys.executable, "-m", "mpigran", "run", str(scene), "--out",
                          str(tmp_path / "run"), "--quiet"], stderr=subprocess.PIPE,
                         text=True)
    log = tmp_path / "run" / "log.txt"
    t0 = time.monotonic()
    while not (log.exists() and "shear_cvbc starts" in log.read_text()):
        assert time.monotonic() - t0 < 120 and p.poll() is None
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert "continue with mpigran run --restart" in err
    assert (tmp_path / "run" / "checkpoint.h5").exists()
